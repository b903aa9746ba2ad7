"""Refinement of the 468-vertex template: regular subdivision + bi-Laplacian smoothing.

Every template triangle is split into ``n**2`` triangles (``n`` points per edge), which gives
``468 + (n-1) E + (n-1)(n-2)/2 F`` vertices: n=2 -> 1,790, n=5 -> 10,868, n=11 -> 52,028
(the ~2k / 10k / 50k densities). Vertices ``0..467`` stay the landmarks and keep their
positions (the scheme interpolates); new boundary vertices follow Catmull-Rom curves through
the boundary landmarks; all other new vertices minimise the squared uniform Laplacian, which
turns the polygonal template into a smooth surface.

The smoothing is one linear operator ``M (V, 468)`` with rows summing to one, so it commutes
with similarity transforms and applies to any per-vertex field (positions, UVs, expression
displacements, skinning weights): :meth:`Refinement.apply`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from vfa.synthetic.template import N_LANDMARKS, boundary_loops


def vertex_count(n: int, n_vertices: int = N_LANDMARKS, n_edges: int = 1322, n_faces: int = 852) -> int:
    """Vertices after an ``n``-split of the template."""
    return n_vertices + (n - 1) * n_edges + (n - 1) * (n - 2) // 2 * n_faces


def split_for(target_vertices: int) -> int:
    """The split ``n >= 1`` whose vertex count is nearest ``target_vertices``."""
    if target_vertices < 1:
        raise ValueError(f"target_vertices must be positive, got {target_vertices}")
    return min(range(1, 40), key=lambda n: abs(vertex_count(n) - target_vertices))


def _lattice(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Barycentric lattice ``(P, 3)`` ints summing to n and its triangles ``(n*n, 3)``."""
    pts = [(n - i - j, i, j) for j in range(n + 1) for i in range(n + 1 - j)]
    index = {p: k for k, p in enumerate(pts)}
    tris = []
    for j in range(n):
        for i in range(n - j):
            a, b, c = index[(n - i - j, i, j)], index[(n - i - j - 1, i + 1, j)], index[(n - i - j - 1, i, j + 1)]
            tris.append((a, b, c))
            if i + j < n - 1:
                d = index[(n - i - j - 2, i + 1, j + 1)]
                tris.append((b, d, c))
    return np.array(pts, dtype=np.int64), np.array(tris, dtype=np.int64)


@dataclass
class Refinement:
    """An ``n``-split of the template with its smoothing operator.

    ``faces (F, 3)`` fine triangles (winding follows the template's ``faces``);
    ``parent_face (V,)`` and ``parent_bary (V, 3)``: where each fine vertex sits on the template
    (linear, before smoothing); ``n_vertices`` = V.
    """

    n: int
    template_faces: np.ndarray
    faces: np.ndarray
    parent_face: np.ndarray
    parent_bary: np.ndarray
    _boundary: sp.csr_matrix  # (V_c, 468): constrained fine vertices from landmarks
    _constrained: np.ndarray
    _free: np.ndarray
    _solve: object
    _k_fc: sp.csr_matrix

    @property
    def n_vertices(self) -> int:
        return len(self.parent_face)

    def apply(self, values: np.ndarray) -> np.ndarray:
        """Smooth fine-mesh field ``(V, C)`` (or ``(V,)``) from template values ``(468, C)``."""
        vals = np.asarray(values, dtype=np.float64)
        flat = vals.reshape(vals.shape[0], -1)
        out = np.empty((self.n_vertices, flat.shape[1]), dtype=np.float64)
        xc = self._boundary @ flat
        out[self._constrained] = xc
        if len(self._free):
            rhs = -(self._k_fc @ xc)
            out[self._free] = self._solve(rhs) if rhs.ndim == 1 else np.column_stack(
                [self._solve(rhs[:, i]) for i in range(rhs.shape[1])]
            )
        return out.reshape((self.n_vertices,) + vals.shape[1:])


def _catmull_rom(t: float) -> np.ndarray:
    t2, t3 = t * t, t * t * t
    return 0.5 * np.array([-t3 + 2 * t2 - t, 3 * t3 - 5 * t2 + 2, -3 * t3 + 4 * t2 + t, t3 - t2])


def build_refinement(template_faces: np.ndarray, n: int) -> Refinement:
    """Split each of ``template_faces (852, 3)`` (oriented) ``n`` ways; factor the smoothing."""
    if n < 1:
        raise ValueError(f"split n must be >= 1, got {n}")
    tf = np.asarray(template_faces, dtype=np.int64)
    nv0 = N_LANDMARKS
    e_all = np.sort(np.concatenate([tf[:, [0, 1]], tf[:, [1, 2]], tf[:, [2, 0]]]), axis=1)
    edges, inv = np.unique(e_all, axis=0, return_inverse=True)
    inv = inv.reshape(3, -1).T  # (F, 3): edge index of (c0c1, c1c2, c2c0)
    n_e, n_f = len(edges), len(tf)
    n_int = (n - 1) * (n - 2) // 2
    pts, ltris = _lattice(n)
    table = np.empty((n_f, len(pts)), dtype=np.int64)
    base_e, base_f = nv0, nv0 + n_e * (n - 1)
    interior_k = 0
    for p, (a, b, c) in enumerate(pts.tolist()):
        if max(a, b, c) == n:  # a corner
            table[:, p] = tf[:, [a, b, c].index(n)]
        elif min(a, b, c) == 0:  # an edge
            if c == 0:
                e, k, lo = inv[:, 0], b, tf[:, 0]  # from c0 towards c1, k steps
            elif a == 0:
                e, k, lo = inv[:, 1], c, tf[:, 1]
            else:
                e, k, lo = inv[:, 2], a, tf[:, 2]
            forward = edges[e, 0] == lo
            kk = np.where(forward, k, n - k)
            table[:, p] = base_e + e * (n - 1) + kk - 1
        else:
            table[:, p] = base_f + np.arange(n_f) * n_int + interior_k
            interior_k += 1
    faces = table[:, ltris].reshape(-1, 3)
    nv = base_f + n_f * n_int
    parent_face = np.empty(nv, dtype=np.int64)
    parent_bary = np.empty((nv, 3), dtype=np.float64)
    parent_face[table.ravel()] = np.repeat(np.arange(n_f), len(pts))
    parent_bary[table.ravel()] = np.tile(pts / n, (n_f, 1))

    # Constrained vertices: landmarks, and new vertices on boundary edges (Catmull-Rom).
    rows, cols, vals = list(range(nv0)), list(range(nv0)), [1.0] * nv0
    constrained = list(range(nv0))
    if n > 1:
        for loop in boundary_loops(tf):
            m = len(loop)
            for i in range(m):
                p0, p1, p2, p3 = loop[(i - 1) % m], loop[i], loop[(i + 1) % m], loop[(i + 2) % m]
                a, b = min(p1, p2), max(p1, p2)
                e = np.searchsorted(edges[:, 0] * nv0 + edges[:, 1], a * nv0 + b)
                for k in range(1, n):
                    kk = k if a == p1 else n - k
                    vid = base_e + e * (n - 1) + kk - 1
                    w = _catmull_rom(k / n)
                    r = len(constrained)
                    constrained.append(vid)
                    rows += [r] * 4
                    cols += [p0, p1, p2, p3]
                    vals += w.tolist()
    constrained = np.array(constrained, dtype=np.int64)
    boundary = sp.csr_matrix((vals, (rows, cols)), shape=(len(constrained), nv0))
    free_mask = np.ones(nv, dtype=bool)
    free_mask[constrained] = False
    free = np.flatnonzero(free_mask)

    # Uniform Laplacian L = I - D^-1 A; minimise |L x|^2 over the free vertices.
    i = faces[:, [0, 1, 2, 1, 2, 0]].ravel()
    j = faces[:, [1, 2, 0, 0, 1, 2]].ravel()
    adj = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(nv, nv))
    adj.data[:] = 1.0
    deg = np.asarray(adj.sum(1)).ravel()
    lap = sp.identity(nv, format="csr") - sp.diags(1.0 / deg) @ adj
    k = (lap.T @ lap).tocsr()
    k_ff = k[free][:, free].tocsc()
    k_fc = k[free][:, constrained].tocsr()
    solve = spla.factorized(k_ff) if len(free) else None
    return Refinement(n, tf, faces, parent_face, parent_bary, boundary, constrained, free, solve, k_fc)


@functools.lru_cache(maxsize=8)
def refinement(n: int) -> Refinement:
    """Cached :func:`build_refinement` of the (oriented) template triangles."""
    from vfa.synthetic.template import face_template

    return build_refinement(face_template(PHOTO_FOR_FACES).faces, n)


#: The template faces' winding is the same for every photo; orientation comes from this one.
PHOTO_FOR_FACES = "astronaut"
