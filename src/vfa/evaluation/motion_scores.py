"""How much of the true motion an animation explains (DESIGN "How we measure animation against 3D truth").

All functions take predicted and true vertex tracks ``(T, V, 3)`` in the same frame and units
(metres), frame 0 being the rest pose both start from, and compute in float64:

- :func:`explained_with_pose`: ``1 - err(method) / err(no motion)``, the mean per-vertex distance
  over all frames with absolute positions (head pose included);
- :func:`explained_expression`: the same after removing the rigid part per frame: the method's
  frame and the rest mesh are each rigidly aligned (:func:`kabsch`) to the true frame first;
- :func:`explained_deforming`: as :func:`explained_expression`, but only on the vertices that truly
  deform in that frame: those still more than ``threshold_m`` (2 mm) away from the true frame after
  the rest mesh is rigidly aligned to it.

1 is perfect, 0 no better than not moving, negative worse than not moving. ``frames`` restricts
any of them to some frames (a segment with one expression); a score with nothing to explain (no
motion at all in those frames) is ``nan``.
"""

from __future__ import annotations

import numpy as np

DEFORM_THRESHOLD_M = 0.002


def kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation ``R (3, 3)`` and translation ``t (3,)`` minimising ``sum |R a + t - b|^2`` over
    the rows of ``A (V, 3)`` and ``B (V, 3)`` (no reflection), float64."""
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    ca, cb = A.mean(0), B.mean(0)
    H = (A - ca).T @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d if d != 0 else 1.0])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def rigid_align(P: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Each frame of ``P (T, V, 3)`` rigidly aligned to the same frame of ``gt (T, V, 3)``."""
    P = np.asarray(P, dtype=np.float64)
    out = np.empty_like(P)
    for t in range(len(P)):
        R, tr = kabsch(P[t], gt[t])
        out[t] = P[t] @ R.T + tr
    return out


def _frames(T: int, frames) -> np.ndarray:
    return np.arange(T) if frames is None else np.asarray(frames, dtype=np.int64)


def _ratio(err_method: float, err_rest: float) -> float:
    return float("nan") if not err_rest > 0 else float(1.0 - err_method / err_rest)


def _dist(a, b) -> np.ndarray:
    return np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1)


def explained_with_pose(P: np.ndarray, gt: np.ndarray, frames=None) -> float:
    """``1 - mean|P - gt| / mean|gt_0 - gt|`` over ``frames`` (all by default) and vertices."""
    f = _frames(len(gt), frames)
    rest = np.broadcast_to(np.asarray(gt[0], np.float64), gt[f].shape)
    return _ratio(_dist(P[f], gt[f]).mean(), _dist(rest, gt[f]).mean())


def rest_aligned(gt: np.ndarray, frames=None) -> np.ndarray:
    """The rest mesh ``gt[0]`` rigidly aligned to each of ``gt[frames]``: ``(T', V, 3)``."""
    f = _frames(len(gt), frames)
    return rigid_align(np.broadcast_to(np.asarray(gt[0], np.float64), gt[f].shape), gt[f])


def explained_expression(P: np.ndarray, gt: np.ndarray, frames=None) -> float:
    """Explained motion with the rigid part removed per frame (both sides aligned to the truth)."""
    f = _frames(len(gt), frames)
    g = np.asarray(gt[f], np.float64)
    return _ratio(_dist(rigid_align(P[f], g), g).mean(), _dist(rest_aligned(gt, f), g).mean())


def deforming_mask(gt: np.ndarray, frames=None, threshold_m: float = DEFORM_THRESHOLD_M) -> np.ndarray:
    """``(T', V)`` bool: the vertices still more than ``threshold_m`` from the true frame after the
    rest mesh is rigidly aligned to it."""
    f = _frames(len(gt), frames)
    return _dist(rest_aligned(gt, f), gt[f]) > threshold_m


def explained_deforming(P: np.ndarray, gt: np.ndarray, frames=None,
                        threshold_m: float = DEFORM_THRESHOLD_M) -> float:
    """Explained motion on the truly deforming vertices (:func:`deforming_mask`), rigid part
    removed per frame; ``nan`` when no vertex deforms in ``frames``."""
    f = _frames(len(gt), frames)
    g = np.asarray(gt[f], np.float64)
    rest = rest_aligned(gt, f)
    m = _dist(rest, g) > threshold_m
    if not m.any():
        return float("nan")
    return _ratio(_dist(rigid_align(P[f], g), g)[m].mean(), _dist(rest, g)[m].mean())


def motion_scores(P: np.ndarray, gt: np.ndarray, frames=None) -> dict:
    """The three explained-motion scores, the mean error with pose (mm) and the deforming vertices'
    count, for one method."""
    f = _frames(len(gt), frames)
    return {"with_pose": explained_with_pose(P, gt, f),
            "expression": explained_expression(P, gt, f),
            "deforming": explained_deforming(P, gt, f),
            "mean_mm": float(_dist(P[f], gt[f]).mean() * 1e3),
            "deforming_vertex_frames": int(deforming_mask(gt, f).sum())}
