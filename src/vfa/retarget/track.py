"""Tracking controllers through a backward flow and an animated depth map (paper Sec. 3.2).

The flow ``Phi (H, W, 2)`` is *backward* (DESIGN "Flow"): in ``grid_sample`` coordinates with
``align_corners=False``, ``Phi[p]`` says where pixel ``p`` of the animated frame samples the
source. A controller seen at source pixel ``q`` therefore moved to the ``p`` with
``g(p) = q`` (``g`` = ``Phi`` in pixels). :func:`invert_flow_at` solves that for all controllers
at once by the fixed-point iteration ``p <- p + (q - g(p))`` on the bilinearly sampled flow,
vectorised over controllers. The animated depth at ``p`` then unprojects it with ``P^-1``.

A controller is dropped for the frame (reason counted) when the iteration does not converge or
leaves the image, when its depth footprint touches background (0) or NaN, or when the depth
varies by more than ``max_depth_jump_m`` across the 2x2 pixels it is interpolated from (it sits on
an occlusion edge and its depth belongs to neither side).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["bilinear", "invert_flow_at", "TrackResult", "track_controllers", "REASONS"]

REASONS = ("outside", "not_converged", "background", "depth_jump", "nan")


def _footprint(shape_hw, uv):
    """Integer corners and fractional offsets of bilinear lookups at ``uv (K,2)`` pixels."""
    H, W = shape_hw
    u = np.clip(np.nan_to_num(uv[:, 0], nan=0.0), 0, W - 1)
    v = np.clip(np.nan_to_num(uv[:, 1], nan=0.0), 0, H - 1)
    u0 = np.minimum(np.floor(u).astype(np.int64), W - 2) if W > 1 else np.zeros(len(u), np.int64)
    v0 = np.minimum(np.floor(v).astype(np.int64), H - 2) if H > 1 else np.zeros(len(v), np.int64)
    return u0, v0, u - u0, v - v0


def bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``img (H, W[, C])`` at pixels ``uv (K, 2)`` (clamped to the image) ->
    ``(K[, C])``. Pixel centres at integer coordinates."""
    H, W = img.shape[:2]
    u0, v0, fu, fv = _footprint((H, W), uv)
    u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
    if img.ndim == 3:
        fu, fv = fu[:, None], fv[:, None]
    f64 = np.float64
    a = img[v0, u0].astype(f64) * (1 - fu) + img[v0, u1].astype(f64) * fu
    b = img[v1, u0].astype(f64) * (1 - fu) + img[v1, u1].astype(f64) * fu
    return a * (1 - fv) + b * fv


def invert_flow_at(flow_px: np.ndarray, q: np.ndarray, iters: int = 30, tol_px: float = 0.01,
                   grid: bool = False):
    """Animated-frame pixels ``p (K,2)`` with ``g(p) = q`` for a backward flow in pixels.

    Args:
        flow_px: ``(H, W, 2)`` source pixel sampled by each animated pixel (``g``); with
            ``grid=True`` it is in ``grid_sample`` coordinates (``align_corners=False``) and only
            the sampled values are converted (the conversion is affine, so it commutes with the
            bilinear lookup).
        q: ``(K, 2)`` source pixels.
    Returns ``(p (K,2), residual_px (K,))``. Each step moves ``p`` by the current mismatch, which
    converges when ``g`` is close to a local translation (``|I - Dg| < 1``); the residual tells
    the caller which controllers did not.
    """
    from vfa.geometry._kernels import invert_flow

    q = np.ascontiguousarray(q, dtype=np.float64).reshape(-1, 2)
    flow = np.ascontiguousarray(flow_px)
    if not np.issubdtype(flow.dtype, np.floating):
        flow = flow.astype(np.float64)
    p = np.empty_like(q)
    res = np.empty(len(q))
    # one compiled loop over the points (the same steps as a vectorised iteration over the still
    # unconverged ones, which costs ~10 numpy calls per step)
    invert_flow(flow, q, int(iters), float(tol_px), bool(grid), p, res)
    return p, res


@dataclass
class TrackResult:
    """One frame of tracking: ``positions (K,3)`` world (NaN where dropped), ``pixels (K,2)`` in
    the animated frame, ``valid (K,)`` bool, ``counts`` of dropped controllers per reason."""

    positions: np.ndarray
    pixels: np.ndarray
    valid: np.ndarray
    counts: dict = field(default_factory=dict)


def track_controllers(
    flow_px: np.ndarray,
    depth_m: np.ndarray,
    camera,
    source_uv: np.ndarray,
    max_depth_jump_m: float = 0.01,
    iters: int = 30,
    tol_px: float = 0.01,
    max_residual_px: float = 0.5,
    grid: bool = False,
    P_inv: np.ndarray | None = None,
) -> TrackResult:
    """Move controllers from source pixels ``source_uv (K,2)`` through the backward flow
    ``flow_px (H,W,2)`` (pixels) and unproject them with the animated depth ``depth_m (H,W)``
    (metres, 0 = background) and ``camera`` (``P^-1``). A controller whose flow residual stays
    above ``max_residual_px`` after ``iters`` steps is dropped as not converged."""
    H, W = depth_m.shape
    p, res = invert_flow_at(flow_px, source_uv, iters=iters, tol_px=tol_px, grid=grid)
    K = len(p)
    reason = np.full(K, -1)
    inside = (p[:, 0] >= 0) & (p[:, 0] <= W - 1) & (p[:, 1] >= 0) & (p[:, 1] <= H - 1)
    nan_flow = ~np.isfinite(res) & inside
    reason[~inside] = 0
    reason[(reason < 0) & (~np.isfinite(p).all(1) | nan_flow)] = 4
    reason[(reason < 0) & (res > max_residual_px)] = 1  # the iteration did not settle
    u0, v0, fu, fv = _footprint((H, W), np.nan_to_num(p))
    u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
    corners = np.stack([depth_m[v0, u0], depth_m[v0, u1], depth_m[v1, u0], depth_m[v1, u1]], axis=1)
    corners = corners.astype(np.float64)
    nan_d = ~np.isfinite(corners).any(axis=1) | ~np.isfinite(corners).all(axis=1)
    reason[(reason < 0) & nan_d] = 4
    cz = np.nan_to_num(corners)
    reason[(reason < 0) & (cz <= 0).any(axis=1)] = 2
    reason[(reason < 0) & (cz.max(1) - cz.min(1) > max_depth_jump_m)] = 3
    valid = reason < 0
    w00, w01 = (1 - fu) * (1 - fv), fu * (1 - fv)
    w10, w11 = (1 - fu) * fv, fu * fv
    z = cz[:, 0] * w00 + cz[:, 1] * w01 + cz[:, 2] * w10 + cz[:, 3] * w11  # bilinear
    X = np.full((K, 3), np.nan)
    if valid.any():
        # the paper's v = P^-1 (x d, y d, d, 1)^T
        Pi = camera.P_inv if P_inv is None else P_inv
        zz = z[valid, None]
        h = np.concatenate([p[valid] * zz, zz], axis=1)
        X[valid] = h @ Pi[:3, :3].T + Pi[:3, 3]
    counts = {name: int((reason == i).sum()) for i, name in enumerate(REASONS)}
    return TrackResult(positions=X, pixels=p, valid=valid, counts=counts)
