"""Rigid motion: weighted Kabsch fits, robust (IRLS) head-pose fits, and the stable landmarks.

- :func:`kabsch`: the best rotation and translation (no scale, float64) taking points ``P`` onto
  ``Q`` in the weighted least-squares sense.
- :func:`robust_rigid`: :func:`kabsch` inside iteratively reweighted least squares with Tukey's
  biweight (points moving unlike the rest -- a mouth, a wrong depth -- get weight 0), started from
  a RANSAC-like best of a few minimal subsets so that up to about half the points may be outliers.
- :data:`STABLE_LANDMARKS`: MediaPipe FaceMesh landmarks away from the mouth, the eyes and the
  brows (nose bridge and dorsum, upper forehead, temples, upper cheekbones): what moves with the
  skull when a face talks, blinks and smiles.

Rigid transforms are ``(R (3,3), t (3,))`` acting as ``x -> R x + t`` on row vectors ``x @ R.T + t``.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["kabsch", "robust_rigid", "apply_rigid", "invert_rigid", "STABLE_LANDMARKS", "rotation_angle_deg"]

#: MediaPipe landmarks that move with the skull (nose bridge/dorsum, upper forehead, temples,
#: upper cheekbones); none on the lips, lids or brows.
STABLE_LANDMARKS = (
    # nose bridge and dorsum, nose tip
    6, 168, 197, 195, 5, 4, 1, 122, 351, 196, 419, 3, 248, 174, 399,
    # upper forehead
    10, 151, 9, 108, 337, 109, 338, 67, 297, 69, 299, 104, 333, 103, 332,
    # temples and the sides of the head
    21, 251, 54, 284, 71, 301, 162, 389, 127, 356, 139, 368, 34, 264,
    # upper cheekbones below the eyes
    116, 345, 117, 346, 118, 347, 119, 348, 100, 329, 47, 277, 126, 355, 143, 372,
)


def kabsch(P: np.ndarray, Q: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Best rigid ``(R, t)`` with ``Q ~ P @ R.T + t`` for ``P, Q (N, 3)`` and weights ``w (N,)``
    (None = equal), in float64. A proper rotation (det +1). Fewer than 3 points with positive
    weight, or all of them on a line, give the best rotation the data allow (identity when none)."""
    from vfa.geometry._kernels import kabsch_weighted

    P = np.ascontiguousarray(P, dtype=np.float64).reshape(-1, 3)
    Q = np.ascontiguousarray(Q, dtype=np.float64).reshape(-1, 3)
    w = np.ones(len(P)) if w is None else np.ascontiguousarray(w, dtype=np.float64).reshape(-1)
    if len(P) == 0 or w.sum() <= 0:
        return np.eye(3), np.zeros(3)
    return kabsch_weighted(P, Q, w)  # compiled: the fit runs several times per frame


@functools.lru_cache(maxsize=64)
def _subsets(n: int, n_starts: int, seed: int) -> np.ndarray:
    """``(n_starts, 4)`` random 4-point subsets of ``n`` points (seeded: the same every call)."""
    rng = np.random.default_rng(seed)
    sub = np.argsort(rng.random((n_starts, n)), axis=1)[:, :4]
    sub.flags.writeable = False
    return sub


def _kabsch_batch(P: np.ndarray, Q: np.ndarray):
    """:func:`kabsch` (equal weights) of ``(S, n, 3)`` point sets at once -> ``R (S,3,3)``, ``t (S,3)``."""
    cp, cq = P.mean(1), Q.mean(1)
    H = np.einsum("sni,snj->sij", P - cp[:, None], Q - cq[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("sji,skj->sik", Vt, U)))
    d = np.where(d == 0, 1.0, d)
    D = np.ones((len(P), 3))
    D[:, 2] = d
    R = np.einsum("sji,sj,skj->sik", Vt, D, U)  # V diag(d) U^T
    return R, cq - np.einsum("sij,sj->si", R, cp)


def apply_rigid(X: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``X (..., 3) -> X @ R.T + t``."""
    return np.asarray(X, dtype=np.float64) @ np.asarray(R).T + np.asarray(t)


def invert_rigid(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The inverse transform ``(R.T, -R.T t)``."""
    R = np.asarray(R, dtype=np.float64)
    return R.T, -R.T @ np.asarray(t, dtype=np.float64)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def robust_rigid(P: np.ndarray, Q: np.ndarray, valid: np.ndarray | None = None, w0: np.ndarray | None = None,
                 min_scale: float = 1e-3, iters: int = 8, n_starts: int = 16, seed: int = 0):
    """Robust rigid fit ``Q ~ P @ R.T + t`` over the ``valid`` rows of ``P, Q (N, 3)``.

    A few random minimal (4-point) subsets and the all-points fit are scored by the number of
    points within ``3 * min_scale``; from the best, Tukey-biweight IRLS with the cut-off
    ``4.685 * max(sigma, min_scale)``, ``sigma`` from the median residual norm (1.54 sigma for
    3D Gaussian residuals). ``w0 (N,)``: prior weights.
    Returns ``(R, t, weights (N,))`` (the final IRLS weights; 0 for invalid rows), or None with
    fewer than 3 valid points.
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    N = len(P)
    ok = np.ones(N, bool) if valid is None else np.asarray(valid, bool).copy()
    ok &= np.isfinite(P).all(1) & np.isfinite(Q).all(1)
    prior = np.ones(N) if w0 is None else np.asarray(w0, dtype=np.float64)
    ok &= prior > 0
    idx = np.flatnonzero(ok)
    if len(idx) < 3:
        return None
    Pi, Qi, wi = P[idx], Q[idx], prior[idx]
    tol = 3 * min_scale

    def residual(Rt):
        return np.linalg.norm(apply_rigid(Pi, *Rt) - Qi, axis=1)

    R, t = kabsch(Pi, Qi, wi)
    best = ((residual((R, t)) < tol) * wi).sum()
    if len(idx) >= 8 and n_starts > 0:  # minimal subsets, all at once
        sub = _subsets(len(idx), n_starts, seed)
        Rs, ts = _kabsch_batch(Pi[sub], Qi[sub])
        res = np.linalg.norm(np.einsum("sij,nj->sni", Rs, Pi) + ts[:, None] - Qi[None], axis=2)
        scores = ((res < tol) * wi).sum(1)
        k = int(np.argmax(scores))
        if scores[k] > best:
            R, t = Rs[k], ts[k]
    from vfa.geometry._kernels import tukey_irls

    R, t, w = tukey_irls(np.ascontiguousarray(Pi), np.ascontiguousarray(Qi), np.ascontiguousarray(wi, dtype=np.float64),
                         np.ascontiguousarray(R, dtype=np.float64), np.ascontiguousarray(t, dtype=np.float64),
                         float(min_scale), int(iters))
    out_w = np.zeros(N)
    out_w[idx] = w
    return R, t, out_w
