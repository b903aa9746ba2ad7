"""Spatial and temporal filters of controller motion (not in the paper).

- :func:`smooth_on_graph`: Laplacian smoothing ``x <- x + lam (mean of neighbours - x)``, ``iters``
  times, over the controllers' geodesic neighbourhoods (controllers not tracked this frame neither
  give nor take): noise in single controllers (a wrong depth under one of them) is spread out.
- :func:`smooth_vertices`: the same with the mesh's umbrella operator on a per-vertex field (the
  authors' code smooths that way, lambda 0.6, 5 iterations): the mouth and eye openings are holes
  of the mesh, so the lips do not mix.
- :class:`OneEuro`: the One-Euro filter (Casiez et al., CHI 2012) on ``(K, 3)`` tracks, vectorised:
  a low-pass whose cut-off grows with the speed, so slow motion is steadied and fast motion
  (a jaw opening) keeps up. Rows not observed in a frame keep their state; a row seen again after a
  gap starts afresh.
- :class:`CenteredSmoother`: a centred Gaussian over time on a stream of arrays, ``r = ceil(2
  sigma)`` frames late: it sees the frames after a frame as well as those before, so it steadies
  without the lag a causal filter (One-Euro) puts on fast motion.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["smooth_on_graph", "smooth_vertices", "smoothed_weights", "OneEuro", "CenteredSmoother",
           "centered_weights"]


def smooth_on_graph(x: np.ndarray, neighbours: np.ndarray, valid: np.ndarray, lam: float = 0.6,
                    iters: int = 5) -> np.ndarray:
    """``x (K, C)`` smoothed over ``neighbours (K, n)`` (indices; a row's own index is ignored)
    among the ``valid (K,)`` rows; invalid rows are returned unchanged."""
    x = np.asarray(x, dtype=np.float64).copy()
    K = len(x)
    nb = np.asarray(neighbours)
    m = valid[nb] & (nb != np.arange(K)[:, None])
    cnt = m.sum(1)
    upd = valid & (cnt > 0)
    for _ in range(iters):
        mean = (np.where(m[..., None], x[nb], 0.0)).sum(1) / np.maximum(cnt, 1)[:, None]
        x[upd] += lam * (mean[upd] - x[upd])
    return x


def smooth_vertices(x: np.ndarray, L, lam: float = 0.6, iters: int = 5) -> np.ndarray:
    """``x (V, C)`` smoothed with ``x <- x - lam L x`` (``L`` the umbrella operator ``I - D^-1 A``,
    :func:`vfa.evaluation.surface.umbrella_operator`), ``iters`` times."""
    x = np.asarray(x)
    for _ in range(iters):
        x = x - lam * (L @ x)
    return x


def smoothed_weights(skin, faces: np.ndarray, lam: float = 0.6, iters: int = 5, prune: float = 1e-3):
    """Skin weights with :func:`smooth_vertices` folded in: ``S W`` for ``S = (I - lam L)^iters``
    (``L`` the umbrella operator of ``faces``), so that blending with them gives the smoothed
    displacements of blending with ``skin`` (:class:`vfa.geometry.skinning.SkinWeights`). Entries
    below ``prune`` x their row's largest are dropped and the rows renormalised (rows sum to 1
    as before: ``L`` annihilates constants)."""
    from vfa.evaluation.surface import umbrella_operator
    from vfa.geometry.skinning import SkinWeights

    W = skin.matrix.tocsr().astype(np.float64)
    V, K = W.shape
    L = umbrella_operator(faces, V)
    for _ in range(int(iters)):
        W = (W - lam * (L @ W)).tocsr()
    W.eliminate_zeros()
    rowmax = np.zeros(V)
    np.maximum.at(rowmax, np.repeat(np.arange(V), np.diff(W.indptr)), np.abs(W.data))
    keep = np.abs(W.data) >= prune * np.repeat(rowmax, np.diff(W.indptr))
    W.data = np.where(keep, W.data, 0.0)
    W.eliminate_zeros()
    n = np.diff(W.indptr)
    k = max(int(n.max()) if len(n) else 1, 1)
    index = np.full((V, k), -1, dtype=np.int64)
    weight = np.zeros((V, k))
    rows = np.repeat(np.arange(V), n)
    cols = np.arange(len(W.data)) - np.repeat(W.indptr[:-1], n)
    index[rows, cols] = W.indices
    weight[rows, cols] = W.data
    s = weight.sum(1, keepdims=True)
    weight = np.divide(weight, s, out=np.zeros_like(weight), where=np.abs(s) > 1e-12)
    return SkinWeights(index, weight, K)


class OneEuro:
    """One-Euro filter of ``(K, C)`` tracks sampled at ``fps``.

    ``min_cutoff`` (Hz) sets the smoothing at rest, ``beta`` (per unit of speed, 1/(unit/s)) how
    fast the cut-off rises with speed, ``d_cutoff`` (Hz) the low-pass of the speed estimate.
    ``__call__(x (K, C), valid (K,)) -> (K, C)``: invalid rows are passed through.
    """

    def __init__(self, fps: float = 30.0, min_cutoff: float = 1.0, beta: float = 0.0, d_cutoff: float = 1.0):
        if fps <= 0 or min_cutoff <= 0 or d_cutoff <= 0 or beta < 0:
            raise ValueError("OneEuro needs fps, min_cutoff, d_cutoff > 0 and beta >= 0")
        self.fps, self.min_cutoff, self.beta, self.d_cutoff = float(fps), float(min_cutoff), float(beta), float(d_cutoff)
        self.reset()

    def reset(self) -> None:
        self._x = None
        self._dx = None
        self._seen = None

    def _alpha(self, cutoff):
        tau = 1.0 / (2 * math.pi * cutoff)
        return 1.0 / (1.0 + tau * self.fps)

    def __call__(self, x: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        valid = np.ones(len(x), bool) if valid is None else np.asarray(valid, bool)
        if self._x is None:
            self._x = np.where(valid[:, None], x, 0.0)
            self._dx = np.zeros_like(x)
            self._seen = valid.copy()
            return x.copy()
        fresh = valid & ~self._seen
        cont = valid & self._seen
        dx = (x - self._x) * self.fps
        a_d = self._alpha(self.d_cutoff)
        dx_hat = a_d * dx + (1 - a_d) * self._dx
        speed = np.linalg.norm(dx_hat, axis=1)
        a = self._alpha(self.min_cutoff + self.beta * speed)[:, None]
        x_hat = a * x + (1 - a) * self._x
        out = x.copy()
        out[cont] = x_hat[cont]
        self._dx[cont] = dx_hat[cont]
        self._x[cont] = x_hat[cont]
        self._x[fresh] = x[fresh]
        self._dx[fresh] = 0.0
        self._seen = valid.copy()  # a row lost this frame starts afresh when seen again
        return out


def centered_weights(sigma: float) -> np.ndarray:
    """The ``2r + 1`` weights of a centred Gaussian of ``sigma`` frames, ``r = ceil(2 sigma)``,
    summing to 1."""
    if not sigma > 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    r = math.ceil(2 * sigma)
    k = np.arange(-r, r + 1, dtype=np.float64)
    w = np.exp(-0.5 * (k / sigma) ** 2)
    return w / w.sum()


class CenteredSmoother:
    """A centred Gaussian over a stream of same-shaped arrays, with the stream's ends held.

    Output ``t`` is ``sum_k w_k x[clamp(t + k, 0, n - 1)]`` (:func:`centered_weights`, ``k`` in
    ``-r..r``), so it is ready once input ``t + r`` has arrived (or at :meth:`flush`): a delay of
    ``r`` frames. With ``pin_first`` the first output is the first input unchanged (the reference
    pose stays the rest pose). :meth:`push` takes one input and returns the outputs now ready, in
    order; :meth:`flush` returns the rest. It holds the last ``2r + 1`` inputs (a ring) and makes
    each output in one pass over them. Linear with weights summing to 1: affine maps of the inputs
    commute with it.
    """

    def __init__(self, sigma: float, pin_first: bool = True):
        self.w = centered_weights(sigma)
        self.r = (len(self.w) - 1) // 2
        self.pin_first = pin_first
        self._ring = None  # (2r + 1, N) float64: input i in row i % (2r + 1)
        self._n = 0  # inputs seen
        self._next = 0  # next output index

    def _output(self, t: int) -> np.ndarray:
        if t == 0 and self.pin_first:  # output 0 is due before input 2r + 1 overwrites row 0
            return self._ring[0].reshape(self._shape).copy()
        m = len(self.w)
        coef = np.zeros(m)
        np.add.at(coef, np.clip(np.arange(t - self.r, t + self.r + 1), 0, self._n - 1) % m, self.w)
        return (coef @ self._ring).reshape(self._shape)  # one pass over the window (BLAS)

    def push(self, x) -> list[np.ndarray]:
        x = np.asarray(x, dtype=np.float64)
        if self._ring is None:
            self._shape = x.shape
            self._ring = np.zeros((len(self.w), x.size))  # unwritten rows get weight 0: must not be NaN
        elif x.shape != self._shape:
            raise ValueError(f"CenteredSmoother: input of shape {x.shape} after {self._shape}")
        self._ring[self._n % len(self.w)] = x.reshape(-1)
        self._n += 1
        ready = []
        while self._next + self.r < self._n:
            ready.append(self._output(self._next))
            self._next += 1
        return ready

    def flush(self) -> list[np.ndarray]:
        ready = []
        while self._next < self._n:
            ready.append(self._output(self._next))
            self._next += 1
        return ready
