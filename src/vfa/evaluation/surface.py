"""Surface-quality measures of an animation against 3D truth (DESIGN "How we measure animation").

- **roughness**: per frame, the mean over vertices of ``|L(P_t) - L(T_t)|`` with ``L`` the umbrella
  Laplacian (each vertex minus the mean of its mesh neighbours): how much local bumpiness the method
  adds that the truth does not have (a rigidly moved or smoothly deformed surface adds none);
- **jitter**: per frame, the mean ``|P_{t+1} - 2 P_t + P_{t-1}|`` (second difference of vertex
  positions), reported next to the truth's own;
- **error**: per frame, the mean vertex distance to the truth; **error_aligned** the same after the
  best rigid alignment of the frame onto the truth (the non-rigid motion's error alone).

All take ``(T, V, 3)`` arrays and an optional vertex subset; distances in the arrays' unit.
"""

from __future__ import annotations

import numpy as np

__all__ = ["umbrella_operator", "roughness", "jitter", "frame_errors", "aligned_errors", "rigidity_errors",
           "surface_report"]


def umbrella_operator(faces: np.ndarray, n_vertices: int):
    """Sparse ``(V, V)`` umbrella Laplacian ``L = I - D^-1 A`` of the mesh's edge graph (float64).
    Isolated vertices get a zero row."""
    import scipy.sparse as sp

    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    e = e[e[:, 0] != e[:, 1]]
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(n_vertices, n_vertices)).tocsr()
    deg = np.asarray(A.sum(axis=1)).ravel()
    inv = np.divide(1.0, deg, out=np.zeros_like(deg), where=deg > 0)
    L = sp.diags((deg > 0).astype(np.float64)) - sp.diags(inv) @ A
    return L.tocsr()


def roughness(P: np.ndarray, T: np.ndarray, L, vertices: np.ndarray | None = None) -> np.ndarray:
    """``(T,)`` per-frame mean over ``vertices`` of ``|L P_t - L T_t|`` for ``P, T (T, V, 3)``."""
    P = np.asarray(P, dtype=np.float64)
    G = np.asarray(T, dtype=np.float64)
    sel = slice(None) if vertices is None else vertices
    out = np.empty(len(P))
    for t in range(len(P)):
        d = L @ (P[t] - G[t])  # L is linear
        out[t] = np.linalg.norm(d[sel], axis=1).mean()
    return out


def jitter(P: np.ndarray, vertices: np.ndarray | None = None) -> np.ndarray:
    """``(T,)`` per-frame mean ``|P_{t+1} - 2 P_t + P_{t-1}|`` (NaN at the first and last frame)."""
    P = np.asarray(P, dtype=np.float64)
    sel = slice(None) if vertices is None else vertices
    out = np.full(len(P), np.nan)
    if len(P) >= 3:
        acc = P[2:, sel] - 2 * P[1:-1, sel] + P[:-2, sel]
        out[1:-1] = np.linalg.norm(acc, axis=-1).mean(axis=1)
    return out


def frame_errors(P: np.ndarray, T: np.ndarray, vertices: np.ndarray | None = None) -> np.ndarray:
    """``(T,)`` per-frame mean vertex distance."""
    sel = slice(None) if vertices is None else vertices
    return np.linalg.norm(np.asarray(P, np.float64)[:, sel] - np.asarray(T, np.float64)[:, sel], axis=-1).mean(1)


def aligned_errors(P: np.ndarray, T: np.ndarray, vertices: np.ndarray | None = None) -> np.ndarray:
    """``(T,)`` per-frame mean vertex distance after the best rigid alignment (Kabsch over
    ``vertices``) of each predicted frame onto the truth: the error of the non-rigid motion alone."""
    from vfa.retarget.rigid import apply_rigid, kabsch

    sel = slice(None) if vertices is None else vertices
    out = np.empty(len(P))
    for t in range(len(P)):
        p, g = np.asarray(P[t], np.float64)[sel], np.asarray(T[t], np.float64)[sel]
        out[t] = np.linalg.norm(apply_rigid(p, *kabsch(p, g)) - g, axis=1).mean()
    return out


def rigidity_errors(P: np.ndarray, rest: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """``(T,)`` per-frame mean distance of ``P[t, vertices]`` from the best rigid motion of
    ``rest[vertices]`` onto them (0 for a part that moves rigidly)."""
    from vfa.retarget.rigid import apply_rigid, kabsch

    r = np.asarray(rest, np.float64)[vertices]
    out = np.empty(len(P))
    for t in range(len(P)):
        p = np.asarray(P[t], np.float64)[vertices]
        out[t] = np.linalg.norm(apply_rigid(r, *kabsch(r, p)) - p, axis=1).mean()
    return out


def surface_report(P: np.ndarray, T: np.ndarray, faces: np.ndarray, vertices: np.ndarray | None = None,
                   window: int = 50, L=None) -> dict:
    """Per-frame curves and summaries (mm, for arrays in metres): ``error``, ``error_aligned``
    (:func:`aligned_errors`), ``roughness``,
    ``jitter`` (with ``jitter_truth``), each as the mean over all frames, the first ``window`` and
    the last ``window`` frames."""
    L = umbrella_operator(faces, P.shape[1]) if L is None else L
    curves = {"error": frame_errors(P, T, vertices), "error_aligned": aligned_errors(P, T, vertices),
              "roughness": roughness(P, T, L, vertices),
              "jitter": jitter(P, vertices), "jitter_truth": jitter(T, vertices)}
    out = {}
    for k, c in curves.items():
        c = c * 1e3
        out[k] = {"mean": float(np.nanmean(c)), "first": float(np.nanmean(c[:window])),
                  "last": float(np.nanmean(c[-window:])), "per_frame": [round(float(x), 4) for x in c]}
    return out
