"""Rigid alignment of a point set to a depth image: projective point-to-plane ICP.

Used by ``vfa animate --head depth`` (:mod:`vfa.retarget.headpose`) to refine the head pose fitted
on a few landmarks with every depth pixel of the rigid upper face. Data association is projective
(each transformed point is projected into the depth image and paired with the pixel it lands on,
as depth-camera trackers do), the error is point-to-plane against the image's normals, and each
Gauss-Newton step is weighted by Tukey's biweight so that pixels that moved non-rigidly (a frown
on the forehead), occlusions and holes count little.
"""

from __future__ import annotations

import numpy as np

__all__ = ["backproject", "depth_normals", "icp_point_to_plane", "icp_point_to_plane_reference",
           "rotation_from_rotvec"]


def backproject(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth ``(H,W)`` metres and intrinsics ``K (3,3)`` -> camera-frame points ``(H,W,3)`` float64
    (pixel centres at integer coordinates; depth 0 gives the camera centre)."""
    d = np.asarray(depth_m, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    H, W = d.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    return np.stack([(u - K[0, 2]) * d / K[0, 0], (v - K[1, 2]) * d / K[1, 1], d], axis=-1)


def depth_normals(points: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals of a point map ``(H,W,3)`` from central differences, facing the camera (-z),
    and where they exist ``(H,W) bool``: the pixel and its four neighbours valid, not on the border."""
    X = np.asarray(points, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    du = np.zeros_like(X)
    dv = np.zeros_like(X)
    du[:, 1:-1] = X[:, 2:] - X[:, :-2]
    dv[1:-1] = X[2:] - X[:-2]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1)
    ok = valid.copy()
    ok[:, 1:-1] &= valid[:, 2:] & valid[:, :-2]
    ok[1:-1] &= valid[2:] & valid[:-2]
    ok[[0, -1], :] = False
    ok[:, [0, -1]] = False
    ok &= norm > 0
    n = n / np.maximum(norm, 1e-300)[..., None]
    n[n[..., 2] > 0] *= -1.0
    return n, ok


def rotation_from_rotvec(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector ``(3,)`` -> ``(3,3)``."""
    w = np.asarray(w, dtype=np.float64)
    a = float(np.linalg.norm(w))
    if a < 1e-15:
        return np.eye(3)
    k = w / a
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * (Kx @ Kx)


def _sample_points(d: np.ndarray, K: np.ndarray, u: np.ndarray, v: np.ndarray):
    """Bilinear depth at pixel positions ``u, v (N,)`` (inside ``[0, W-1) x [0, H-1)``) back-projected
    -> ``(points (N,3), ok (N,))``; ok where all four depth samples are foreground."""
    H, W = d.shape
    u0 = np.clip(np.floor(u).astype(np.int64), 0, W - 2)
    v0 = np.clip(np.floor(v).astype(np.int64), 0, H - 2)
    fu, fv = u - u0, v - v0
    a, b, c, e = d[v0, u0], d[v0, u0 + 1], d[v0 + 1, u0], d[v0 + 1, u0 + 1]
    ok = (a > 0) & (b > 0) & (c > 0) & (e > 0)
    z = (1 - fv) * ((1 - fu) * a + fu * b) + fv * ((1 - fu) * c + fu * e)
    return np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1), ok


def icp_point_to_plane(P: np.ndarray, depth_m: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                       iters: int = 15, max_dist: float = 0.01, min_scale: float = 2e-4,
                       min_points: int = 30, tol: float = 1e-7):
    """Align ``P (N,3)`` (camera-frame points of a reference frame) to ``depth_m (H,W)`` (metres,
    0 = none) seen through ``K (3,3)``, starting from the rigid motion ``(R (3,3), t (3,))``.

    Per iteration: ``Y = P R^T + t`` is projected into the image and paired with the depth there
    (bilinear, back-projected) and the normal of the nearest pixel; pairs whose point-to-plane
    residual exceeds ``max_dist`` (metres), off the image or next to a hole are dropped; the rest are weighted by
    Tukey's biweight (cut-off ``4.685 x max(1.4826 x MAD, min_scale)``) and one linearised step
    ``min sum w ((Y + w x Y + dt - Q) . n)^2`` is taken. Stops when a step (rotation vector and
    translation together) is below ``tol``.

    Returns ``(R, t, n_used)`` (``n_used``: pairs with a positive weight at the last step), or None
    when fewer than ``min_points`` pairs remain. The iterations run compiled
    (:func:`vfa.geometry._kernels.icp_point_to_plane`, which computes the normals at the paired
    pixels only, so a frame costs the same at any resolution); :func:`icp_point_to_plane_reference`
    is the same algorithm in numpy.
    """
    from vfa.geometry._kernels import icp_point_to_plane as kernel

    P = np.ascontiguousarray(P, dtype=np.float64)
    R = np.array(R, dtype=np.float64, order="C")
    t = np.array(t, dtype=np.float64).reshape(3)
    K = np.ascontiguousarray(K, dtype=np.float64)
    d = np.ascontiguousarray(depth_m, dtype=np.float64)
    n_used = kernel(P, d, K, R, t, int(iters), float(max_dist), float(min_scale), int(min_points),
                    float(tol))
    return None if n_used < 0 else (R, t, int(n_used))


def icp_point_to_plane_reference(P, depth_m, K, R, t, iters: int = 15, max_dist: float = 0.01,
                                 min_scale: float = 2e-4, min_points: int = 30, tol: float = 1e-7):
    """:func:`icp_point_to_plane` in numpy, one array operation at a time (the tests' reference)."""
    P = np.asarray(P, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64).copy()
    t = np.asarray(t, dtype=np.float64).copy()
    K = np.asarray(K, dtype=np.float64)
    d = np.asarray(depth_m, dtype=np.float64)
    H, W = d.shape
    N, has_n = depth_normals(backproject(d, K), d > 0)
    n_used = 0
    for _ in range(iters):
        Y = P @ R.T + t
        z = np.where(Y[:, 2] > 1e-9, Y[:, 2], np.nan)
        with np.errstate(invalid="ignore"):
            u = K[0, 0] * Y[:, 0] / z + K[0, 2]
            v = K[1, 1] * Y[:, 1] / z + K[1, 2]
            inside = (u >= 0) & (u < W - 1) & (v >= 0) & (v < H - 1)
        u = np.where(inside, u, 0.0)
        v = np.where(inside, v, 0.0)
        Q, ok = _sample_points(d, K, u, v)
        ui, vi = np.round(u).astype(np.int64), np.round(v).astype(np.int64)
        ok &= inside & has_n[vi, ui]
        n = N[vi, ui]
        r = ((Y - Q) * n).sum(1)
        ok &= np.abs(r) < max_dist
        if ok.sum() < min_points:
            return None
        Yo, no, ro = Y[ok], n[ok], r[ok]
        cut = 4.685 * max(1.4826 * float(np.median(np.abs(ro - np.median(ro)))), min_scale)
        w = np.where(np.abs(ro) < cut, (1 - (ro / cut) ** 2) ** 2, 0.0)
        n_used = int((w > 0).sum())
        if n_used < min_points:
            return None
        A = np.concatenate([np.cross(Yo, no), no], axis=1)  # d r / d (omega, dt)
        Aw = A * w[:, None]
        step = np.linalg.solve(Aw.T @ A + 1e-12 * np.eye(6), -(Aw.T @ ro))
        dR = rotation_from_rotvec(step[:3])
        R, t = dR @ R, dR @ t + step[3:]
        if np.linalg.norm(step) < tol:
            break
    return R, t, n_used
