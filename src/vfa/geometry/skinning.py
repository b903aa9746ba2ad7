"""Controller weights and LBS-style blending (paper Sec. 3.2).

Each vertex is driven by its ``k`` nearest controllers with ``w_ij = 1 / (d_ij^2 + eps)``,
normalised over the row. Weights live in a sparse ``(V, K)`` matrix so that one frame's blend is
one pass over its rows (two sparse products for the rigid option), and so that per-frame renormalisation over the controllers that could be
tracked is exact: with ``m`` the ``(K,)`` 0/1 validity of the frame,

    ``v' = v + (W @ (m * t)) / (W @ m)``               (translations, the paper)
    ``v' = (sum_j w_j m_j (R_j (v - c_j) + c'_j)) / (W @ m)``   (per-controller rigid option)

A vertex none of whose controllers is valid this frame gets the mean translation of the valid
controllers (and is counted); see :func:`blend`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SkinWeights", "inverse_square_weights", "blend", "kabsch_rotations"]


def inverse_square_weights(dist: np.ndarray, eps: float) -> np.ndarray:
    """``(V, k)`` distances (inf = no controller) -> ``(V, k)`` weights ``1/(d^2+eps)``, rows sum
    to 1 (rows with no finite distance are all zero)."""
    d = np.asarray(dist, dtype=np.float64)
    if eps <= 0:
        raise ValueError(f"eps must be > 0, got {eps}")
    w = np.where(np.isfinite(d), 1.0 / (np.where(np.isfinite(d), d, 0.0) ** 2 + eps), 0.0)
    s = w.sum(axis=1, keepdims=True)
    return np.divide(w, s, out=np.zeros_like(w), where=s > 0)


@dataclass
class SkinWeights:
    """Sparse controller weights.

    index ``(V, k) int64`` (-1 = none), weight ``(V, k) float64`` (rows sum to 1), ``n_controllers``
    K. ``matrix`` is the ``(V, K)`` CSR form used by :func:`blend`.
    """

    index: np.ndarray
    weight: np.ndarray
    n_controllers: int

    def __post_init__(self):
        from scipy.sparse import csr_matrix

        idx = np.asarray(self.index, dtype=np.int64)
        w = np.asarray(self.weight, dtype=np.float64)
        if idx.shape != w.shape or idx.ndim != 2:
            raise ValueError(f"index {idx.shape} and weight {w.shape} must be equal (V, k) shapes")
        ok = idx >= 0
        if ok.any() and idx[ok].max() >= self.n_controllers:
            raise ValueError("controller index out of range")
        V = len(idx)
        rows = np.repeat(np.arange(V), idx.shape[1]).reshape(V, -1)
        self.index, self.weight = idx, w
        self.matrix = csr_matrix((w[ok], (rows[ok], idx[ok])), shape=(V, self.n_controllers))
        self.matrix.sum_duplicates()
        # float32 copy for the per-frame rigid blend (displacements, not positions: float32
        # keeps them to ~1e-7 relative, far below a micrometre at face scale)
        self.matrix32 = self.matrix.astype(np.float32)
        # dense rows for the compiled blend of translations (padding -> controller 0, weight 0),
        # unless padding would more than a quarter the work (rows of very different lengths)
        self.blend_dense = idx.size <= 1.25 * max(self.matrix.nnz, 1)
        self.blend_index = np.where(ok, idx, 0).astype(np.int32) if self.blend_dense else None
        self.blend_weight = np.where(ok, w, 0.0) if self.blend_dense else None

    @classmethod
    def from_knn(cls, index, dist, n_controllers: int, eps: float) -> "SkinWeights":
        """From ``k``-nearest results (``index``, ``dist`` ``(V, k)``) with ``w = 1/(d^2+eps)``."""
        return cls(np.asarray(index), inverse_square_weights(dist, eps), int(n_controllers))


def kabsch_rotations(rest: np.ndarray, moved: np.ndarray, neighbours: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per-controller best rotation of its neighbourhood (Kabsch, no scale).

    rest, moved ``(K, 3)``; neighbours ``(K, n)`` indices (including the controller itself);
    valid ``(K,)`` bool. Returns ``(K, 3, 3)``; identity where fewer than 3 valid neighbours.
    """
    m = valid[neighbours].astype(np.float64)  # (K,n)
    P = rest[neighbours]
    Q = moved[neighbours]
    cnt = m.sum(1)
    cp = (m[..., None] * P).sum(1) / np.maximum(cnt, 1)[:, None]
    cq = (m[..., None] * Q).sum(1) / np.maximum(cnt, 1)[:, None]
    H = np.einsum("kn,kni,knj->kij", m, P - cp[:, None], Q - cq[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("kij,kjl->kil", U, Vt)))
    D = np.ones((len(H), 3))
    D[:, 2] = d
    R = np.einsum("kji,kj,klj->kil", Vt, D, U)  # V diag(d) U^T
    R[cnt < 3] = np.eye(3)
    return R


def blend(
    rest: np.ndarray,
    weights: SkinWeights,
    translations: np.ndarray,
    valid: np.ndarray | None = None,
    rotations: np.ndarray | None = None,
    centers: np.ndarray | None = None,
    transform: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, int]:
    """Blend controller motions onto vertices.

    Args:
        rest: ``(V, 3)`` rest positions.
        weights: :class:`SkinWeights` over K controllers.
        translations: ``(K, 3)`` controller displacement ``c'_j - c_j``.
        valid: ``(K,)`` bool, controllers tracked this frame (None = all).
        rotations: ``(K, 3, 3)`` optional per-controller rotations (about ``centers (K, 3)``).
        transform: ``(R (3,3), t (3,))``: a rigid motion applied to the result, ``x @ R.T + t``
            (in the same pass over the vertices for a blend of translations).

    Returns ``(V, 3)`` deformed positions (float64) and the number of vertices that had no valid
    controller (they get the mean translation of the valid ones; all stay at rest if none is
    valid). A blend of translations is one compiled pass in float64
    (:func:`vfa.geometry._kernels.blend_translations`).
    """
    K = weights.n_controllers
    t = np.asarray(translations, dtype=np.float64)
    if t.shape != (K, 3):
        raise ValueError(f"translations should be ({K}, 3), got {t.shape}")
    m = np.ones(K) if valid is None else np.asarray(valid, dtype=np.float64)
    t = np.where(m[:, None] > 0, t, 0.0)
    fallback = (t * m[:, None]).sum(0) / m.sum() if m.sum() > 0 else np.zeros(3)
    if rotations is None:
        from vfa.geometry._kernels import blend_translations, blend_translations_csr

        R, tr = (np.eye(3), np.zeros(3)) if transform is None else transform
        out = np.empty((len(rest), 3))
        tm = np.concatenate([t * m[:, None], m[:, None]], axis=1)
        args = (np.ascontiguousarray(rest, dtype=np.float64), tm, fallback,
                np.ascontiguousarray(R, dtype=np.float64), np.asarray(tr, dtype=np.float64), out)
        if weights.blend_dense:
            n_bad = blend_translations(weights.blend_index, weights.blend_weight, *args)
        else:
            W = weights.matrix
            n_bad = blend_translations_csr(W.indptr, W.indices, W.data, *args)
        return out, int(n_bad)
    R = np.where(m[:, None, None] > 0, rotations, np.eye(3))
    c = np.asarray(centers, dtype=np.float64)
    # v' - v = sum_j w_j ((R_j - I) v + b_j) / sum_j w_j with b_j = t_j + (I - R_j) c_j: every
    # term is a small displacement, so the float32 sparse product loses nothing that matters
    b = t + c - np.einsum("kij,kj->ki", R, c)
    cols = np.concatenate([(R - np.eye(3)).reshape(K, 9) * m[:, None], b * m[:, None], m[:, None]], axis=1)
    acc = weights.matrix32 @ cols.astype(np.float32)
    den = acc[:, 12].astype(np.float64)
    A = acc[:, :9].reshape(-1, 3, 3)
    num = (np.einsum("vij,vj->vi", A, rest.astype(np.float32)) + acc[:, 9:12]).astype(np.float64)
    ok = den > 1e-6
    disp = np.divide(num, den[:, None], out=np.zeros_like(num), where=ok[:, None])
    n_bad = int((~ok).sum())
    if n_bad:
        disp[~ok] = fallback
    out = rest + disp
    if transform is not None:
        out = out @ np.asarray(transform[0]).T + np.asarray(transform[1])
    return out, n_bad
