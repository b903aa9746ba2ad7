"""Geodesic k-nearest controllers on a triangle mesh: exact on a surface graph, a few seconds at 100k vertices.

The paper weights each vertex by its 10 nearest controllers in *geodesic* distance, so that the
upper lip is not driven by the lower lip across the mouth gap. The authors ran one heat-method
solve per vertex (hours at 100k vertices). Here :class:`GeodesicSolver` is built once per mesh and
answers "the ``k`` nearest sources of every vertex, with distances" for hundreds of sources at once.

Method (chosen by measurement, see ``benchmarks/bench_retarget.py``):

* A graph whose edges are surface paths: the mesh edges, plus for every pair of adjacent
  triangles the straight line between their two far corners in the unfolded pair ("2-strip"),
  plus the same across strips of three and four triangles unfolded into one plane ("3-" and
  "4-strip"), each kept only when the unfolded segment crosses every shared edge (so it lies on
  the surface). Every edge length is the length of a real path on the surface, so graph
  distances are upper bounds of the geodesic distance and never cut across a gap (lips, eyelids,
  nostrils). The extra edges raise the number of directions a shortest path can take from 6 to
  about 24 per vertex, which cuts the metrication error of plain edge Dijkstra (~10% median on a
  regular icosphere) to ~1% (measured: ``tests/test_geodesic.py``, ``benchmarks/bench_retarget.py``).
  On a perfectly regular mesh 3-strips add nothing (their segment runs through a vertex), hence 4.
* Sources are surface points (triangle + barycentrics), joined to their triangle's corners and,
  unfolded, to the far corners of the three adjacent triangles by straight surface segments.
* One ``k``-label Dijkstra (``vfa.geometry._kernels``, compiled with numba) from all sources
  at once: every vertex keeps the ``k`` best labels (source, distance) it has been offered and
  passes on only those, which is exact on the graph (a source among the ``k`` nearest of ``v`` is
  among the ``k`` nearest of every vertex on its shortest path to ``v``). The cost is that of about
  ``k`` single-source Dijkstras over the whole mesh, whatever the number of sources, and no vertex
  is far from the sources any more: the back of a head gets its exact graph distances too.
  On several cores the sources are cut into bands, one run per band and thread, each dropping
  the labels another run's ``k``-th distances already beat (so each run covers about its own
  band); the merged labels are the single run's.
* Components (separate eyeballs, teeth, ...) that hold no source are bound to the ``k`` nearest
  sources by Euclidean distance (``KNNResult.euclidean_fallback``): they have no surface path to any
  controller, and Euclidean proximity makes an eyeball follow its eyelids and teeth the lips.
  Components that hold fewer than ``k`` sources keep the ones they hold (the rest of the row is
  padded with index -1, distance inf).

Distances are in mesh units, float64.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "GeodesicSolver",
    "KNNResult",
    "knn_geodesic",
    "knn_euclidean",
    "edge_distance_from",
    "surface_points",
    "mesh_hash",
    "default_cache_dir",
    "default_threads",
    "source_groups",
    "merge_knn",
]


@dataclass
class KNNResult:
    """The ``k`` nearest sources of each vertex.

    index ``(V, k) int64`` (-1 = no source, then ``dist`` is inf); dist ``(V, k) float64``
    sorted ascending per row; ``method``: 'geodesic' or 'euclidean' per vertex is recorded in
    ``euclidean_fallback (V,) bool`` (True where a vertex's component held no source).
    """

    index: np.ndarray
    dist: np.ndarray
    euclidean_fallback: np.ndarray

    def save(self, path) -> None:
        from vfa.errors import atomic_path

        path = Path(path)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, index=self.index, dist=self.dist, euclidean_fallback=self.euclidean_fallback)

    @classmethod
    def load(cls, path) -> "KNNResult":
        with np.load(path) as z:
            return cls(z["index"], z["dist"], z["euclidean_fallback"])


# ---------------------------------------------------------------------- hashing / cache
def mesh_hash(vertices: np.ndarray, faces: np.ndarray, *extra) -> str:
    """Content hash (sha1 hex) of a mesh (and any extra arrays/values)."""
    h = hashlib.sha1()
    for a in (vertices, faces) + extra:
        a = np.ascontiguousarray(np.asarray(a))
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def default_cache_dir() -> Path:
    """``$VFA_CACHE_DIR`` or ``~/.cache/vfa`` (``$XDG_CACHE_HOME/vfa``)."""
    if os.environ.get("VFA_CACHE_DIR"):
        return Path(os.environ["VFA_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "vfa"


# ---------------------------------------------------------------------- graph construction
def _unfold(X, Y, lx, ly, Z):
    """2D position of a point at distances ``lx`` from X and ``ly`` from Y (2D, (N,2) each) on the
    opposite side of line XY from Z."""
    e = Y - X
    L = np.linalg.norm(e, axis=1)
    L = np.maximum(L, 1e-300)
    a = (lx**2 - ly**2 + L**2) / (2 * L)
    h = np.sqrt(np.maximum(lx**2 - a**2, 0.0))
    eu = e / L[:, None]
    n = np.stack([-eu[:, 1], eu[:, 0]], axis=1)
    side = np.sign(((Z - X) * n).sum(1))
    side[side == 0] = 1
    return X + a[:, None] * eu - (side * h)[:, None] * n


def _cross2(a, b):
    return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]


def _segments_cross(P, Q, A, B, tol=1e-12):
    """Whether segment PQ crosses segment AB (strictly inside AB, 2D, vectorised)."""
    d = Q - P
    e = B - A
    den = _cross2(d, e)
    ok = np.abs(den) > tol * (np.linalg.norm(d, axis=1) * np.linalg.norm(e, axis=1) + 1e-300)
    den = np.where(ok, den, 1.0)
    s = _cross2(A - P, e) / den  # along PQ
    r = _cross2(A - P, d) / den  # along AB
    return ok & (s > 0) & (s < 1) & (r > 1e-9) & (r < 1 - 1e-9)


def face_layout(vertices: np.ndarray, faces: np.ndarray):
    """Per-face 2D layout for unfolding: ``nb, far (F,3)`` (face across the edge opposite each
    corner and its far vertex, -1 = none: a boundary or non-manifold edge), ``P2 (F,3,2)``
    (corner 0 at the origin, corner 1 on +x) and ``U (F,3,2)`` (the far vertex across each edge
    unfolded into the face's plane, NaN = none). Compiled loops
    (``vfa.geometry._kernels.face_neighbours``, ``face_frames``)."""
    from vfa.geometry._kernels import face_frames, face_neighbours

    V = np.ascontiguousarray(vertices, dtype=np.float64)
    Fc = np.ascontiguousarray(faces, dtype=np.int64)
    if len(Fc) == 0:
        return (np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64), np.zeros((0, 3, 2)),
                np.zeros((0, 3, 2)))
    nb, far = face_neighbours(Fc)
    return (nb, far) + face_frames(V, Fc, nb, far)


def build_surface_graph(vertices: np.ndarray, faces: np.ndarray, strips: int = 4):
    """Undirected edges ``(i, j, w)`` of surface paths (see module docstring): ``i < j``, sorted
    by ``(i, j)``, each vertex pair once with its shortest path length.

    ``strips``: 1 = mesh edges only, 2 = + unfolded adjacent-triangle pairs, 3 = + unfolded
    strips of three triangles, 4 = + strips of four (compiled loops over the faces,
    ``vfa.geometry._kernels.strip_edges`` and ``unique_edges``). Also returns the per-face layout
    ``(nb, far, P2, U)`` (:func:`face_layout`) used to join sources to their surroundings, or
    None for ``strips=1``. The strips of a large mesh are found in face ranges, one per thread
    (:func:`default_threads`); the edge set is the same.
    """
    from vfa.geometry._kernels import strip_edges_of, unique_edges

    V = np.ascontiguousarray(vertices, dtype=np.float64)
    Fc = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
    layout = None
    i = j = np.zeros(0, np.int64)
    w = np.zeros(0)
    if strips >= 2 and len(Fc):
        layout = face_layout(V, Fc)
        P = default_threads() if len(Fc) >= 50_000 else 1  # a thread's start is not free
        cuts = np.linspace(0, len(Fc), P + 1).astype(np.int64)
        parts = run_threads(strip_edges_of, [(V, Fc, *layout, strips, int(a), int(b))
                                             for a, b in zip(cuts[:-1], cuts[1:])])
        i, j, w = (np.concatenate([q[c] for q in parts]) for c in range(3))
    # one edge set whatever the order of the pieces (unique_edges keeps each pair's shortest)
    return unique_edges(len(V), V, Fc, i, j, w) + (layout,)


def surface_points(vertices: np.ndarray, faces: np.ndarray, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Points on triangles: ``tri (K,)``, ``bary (K,3)`` -> ``(K,3)``."""
    return np.einsum("kc,kcd->kd", np.asarray(bary, dtype=np.float64), vertices[faces[tri]])


def default_threads() -> int:
    """Threads for :meth:`GeodesicSolver.knn` and the graph's strips: the cores this process may
    use, at most 4 (more groups of sources overlap more, and the runs share the memory bus)."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(4, n))


def run_threads(kernel, calls: list[tuple]) -> list:
    """``[kernel(*c) for c in calls]``, each call in its own thread when there are several (the
    compiled kernels release the GIL), in the order of ``calls``."""
    if len(calls) == 1:
        return [kernel(*calls[0])]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(len(calls)) as pool:
        return list(pool.map(lambda c: kernel(*c), calls))


def source_groups(points: np.ndarray, n: int) -> np.ndarray:
    """``(K,) int64`` group of each point ``(K, 3)``: ``n`` groups of (nearly) equal size, cut
    along the points' principal axis, so that each group is a compact band of the surface."""
    K = len(points)
    if n <= 1 or K == 0:
        return np.zeros(K, np.int64)
    c = points - points.mean(0)
    axis = np.linalg.svd(c, full_matrices=False)[2][0]
    order = np.argsort(c @ axis, kind="stable")
    group = np.empty(K, np.int64)
    group[order] = np.arange(K) * n // K
    return group


def merge_knn(index: list, dist: list, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest of several ``(V, k)`` label sets of the same vertices (-1 / inf = none):
    rows ordered by distance, then source index (so equal distances come out in one order).
    Returns ``index (V, k) int64``, ``dist (V, k) float64``
    (``vfa.geometry._kernels.merge_labels``)."""
    from vfa.geometry._kernels import merge_labels

    I = np.ascontiguousarray(np.concatenate(index, axis=1), dtype=np.int64)
    D = np.ascontiguousarray(np.concatenate(dist, axis=1), dtype=np.float64)
    return merge_labels(I, D, k)


# ---------------------------------------------------------------------- solver
class GeodesicSolver:
    """Geodesic ``k``-nearest-source queries on one mesh; build once per avatar.

    Args:
        vertices: ``(V, 3)`` float.
        faces: ``(F, 3)`` int.
        strips: graph richness (1 to 4; 4 = default, see the module docstring).

    The graph (``O(F)`` edges, about 26 per vertex at ``strips=4``) is built in the constructor
    (compiled loops, about 0.4 s CPU at 100k vertices); :meth:`knn` then costs one ``k``-label
    Dijkstra over it.
    """

    def __init__(self, vertices, faces, strips: int = 4):
        V = np.asarray(vertices, dtype=np.float64)
        F = np.asarray(faces, dtype=np.int64)
        if V.ndim != 2 or V.shape[1] != 3:
            raise ValueError(f"vertices should be a (V, 3) array, got shape {V.shape}")
        if F.ndim != 2 or F.shape[1] != 3 or (F.size and (F.min() < 0 or F.max() >= len(V))):
            raise ValueError(f"faces should be an (F, 3) array of indices into {len(V)} vertices")
        if strips not in (1, 2, 3, 4):
            raise ValueError(f"strips must be 1, 2, 3 or 4, got {strips}")
        self.vertices, self.faces, self.strips = V, F, strips
        self.n = len(V)
        i, j, w, self._layout = build_surface_graph(V, F, strips)
        # csgraph treats 0 as "no edge": floor tiny lengths
        self._i, self._j, self._w = i, j, np.maximum(w, 1e-12 * max(self._scale(), 1e-300))
        self.n_edges = len(self._w)
        self._vgraph = None
        self._labels = None

    # ------------------------------------------------------------------ disk cache
    _ARRAYS = ("_i", "_j", "_w")
    _LAYOUT = ("nb", "far", "P2", "U")

    @classmethod
    def cached(cls, vertices, faces, strips: int = 4, cache_dir=True) -> "GeodesicSolver":
        """Build or load the solver for this mesh content from ``cache_dir`` (``True`` =
        :func:`default_cache_dir`, None/False = no cache). A corrupt entry is rebuilt."""
        if cache_dir is None or cache_dir is False:
            return cls(vertices, faces, strips=strips)
        V = np.asarray(vertices, dtype=np.float64)
        F = np.asarray(faces, dtype=np.int64)
        cdir = default_cache_dir() if cache_dir is True else Path(cache_dir)
        path = cdir / "geodesic" / f"graph-{mesh_hash(V, F, np.array([strips]))}.npz"
        if path.exists():
            try:
                with np.load(path) as z:
                    self = cls.__new__(cls)
                    self.vertices, self.faces, self.strips, self.n = V, F, strips, len(V)
                    for name in cls._ARRAYS:  # indices may be stored as int32: the kernels take int64
                        a = z[name]
                        setattr(self, name, a.astype(np.int64) if a.dtype.kind == "i" else a)
                    if "nb" in z:  # entries of earlier releases kept the layout
                        self._layout = tuple(z[n] for n in cls._LAYOUT)
                    else:
                        self._layout = face_layout(V, F) if strips >= 2 and len(F) else None
                    self.n_edges = len(self._w)
                    self._vgraph = None
                    self._labels = None
                    self.loaded_from_cache = True
                    return self
            except Exception:  # unreadable entry: rebuild below
                pass
        self = cls(V, F, strips=strips)
        from vfa.errors import atomic_path

        # the edges only, indices as int32 where they fit: a third of the bytes of the edges and
        # layout in int64 (the write was 0.1 s of a 100k-vertex cold bind); the layout is
        # recomputed on load (0.04 s)
        small = self.n < 2**31
        arrays = {name: getattr(self, name).astype(np.int32) if small and name != "_w" else getattr(self, name)
                  for name in cls._ARRAYS}
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
        self.loaded_from_cache = False
        return self

    def _scale(self) -> float:
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0))) if self.n else 1.0

    def _source_edges(self, tri: np.ndarray, bary: np.ndarray):
        """Straight surface segments from each source (a surface point) to its triangle's
        corners and to the unfolded far corners of the adjacent triangles: ``(source, vertex,
        length)`` arrays, one (the shortest) per pair, sorted by source. Also the points
        ``(S, 3)``."""
        S = len(tri)
        pts = surface_points(self.vertices, self.faces, tri, bary)
        corners = self.faces[tri]  # (S,3)
        sn = np.arange(S)
        nodes = [corners.ravel()]
        snode = [np.repeat(sn, 3)]
        sw = [np.linalg.norm(self.vertices[corners] - pts[:, None, :], axis=2).ravel()]
        if self._layout is not None:
            # straight segments from the source to the far vertices of the adjacent triangles,
            # unfolded, where they cross the shared edge (as the 2-strip graph edges)
            nb, far, P2, U = self._layout
            p2 = np.einsum("sc,scd->sd", bary, P2[tri])
            for k in range(3):
                a, b = (k + 1) % 3, (k + 2) % 3
                ok = (nb[tri, k] >= 0) & _segments_cross(p2, U[tri, k], P2[tri, a], P2[tri, b])
                nodes.append(far[tri[ok], k])
                snode.append(sn[ok])
                sw.append(np.linalg.norm(U[tri[ok], k] - p2[ok], axis=1))
        nodes, snode = np.concatenate(nodes), np.concatenate(snode)
        sw = np.maximum(np.concatenate(sw), 1e-12 * max(self._scale(), 1e-300))
        o = np.lexsort((sw, nodes, snode))
        snode, nodes, sw = snode[o], nodes[o], sw[o]
        first = np.r_[True, (snode[1:] != snode[:-1]) | (nodes[1:] != nodes[:-1])]
        return snode[first], nodes[first], sw[first], pts

    def _graph(self, tri: np.ndarray, bary: np.ndarray):
        """CSR graph with one extra node per source, with out-edges only (a source emits; no
        path passes through it): :meth:`_source_edges`. The vertex rows are the cached surface
        graph's, unchanged."""
        from scipy.sparse import csr_matrix

        S = len(tri)
        snode, nodes, sw, pts = self._source_edges(tri, bary)
        base = self._vertex_graph()
        N = self.n + S
        counts = np.bincount(snode, minlength=S)
        indptr = np.concatenate([base.indptr, base.indptr[-1] + np.cumsum(counts)])
        G = csr_matrix((np.concatenate([base.data, sw]), np.concatenate([base.indices, nodes]), indptr),
                       shape=(N, N))
        return G, pts

    def distance(self, tri, bary) -> np.ndarray:
        """Distances from one surface point (``tri`` int, ``bary (3,)``) to every vertex ``(V,)``
        (inf on other components)."""
        from scipy.sparse.csgraph import dijkstra

        G, _ = self._graph(np.array([tri]), np.asarray(bary, dtype=np.float64).reshape(1, 3))
        return dijkstra(G, directed=True, indices=self.n)[: self.n]

    def distance_from_vertices(self, sources) -> np.ndarray:
        """Graph distance ``(V,)`` of every vertex from the nearest of the vertex set ``sources``
        (one multi-source Dijkstra; inf on components without a source)."""
        from scipy.sparse.csgraph import dijkstra

        src = np.asarray(sources, dtype=np.int64).reshape(-1)
        return np.asarray(dijkstra(self._vertex_graph(), directed=False, indices=src, min_only=True))

    def knn(self, tri, bary, k: int = 10, threads: int | None = None) -> KNNResult:
        """The ``k`` nearest sources of every vertex by geodesic distance (exact on the surface
        graph: one ``k``-label Dijkstra, module docstring).

        Args:
            tri: ``(K,)`` triangle of each source; bary: ``(K,3)`` its barycentrics.
            k: neighbours per vertex.
            threads: parallel runs (None: :func:`default_threads`). The sources are cut into
                that many groups along their longest axis, one ``k``-label Dijkstra per group
                runs in its own thread, and each prunes its labels with the others' ``k``-th
                distances as they go (``vfa.geometry._kernels.knn_labels``), so a group's labels
                stop where another group's sources are nearer. The merged labels are the same as
                one run's, whatever the timing (ties aside).

        Returns a :class:`KNNResult`. Vertices of components without any source get the ``k``
        nearest sources by Euclidean distance (``euclidean_fallback`` True); vertices of
        components with fewer than ``k`` sources keep those (the rest of the row -1 / inf).
        """
        from scipy.spatial import cKDTree

        from vfa.geometry._kernels import knn_labels

        tri = np.asarray(tri, dtype=np.int64).reshape(-1)
        bary = np.asarray(bary, dtype=np.float64).reshape(-1, 3)
        S = len(tri)
        if S == 0:
            raise ValueError("knn needs at least one source")
        if len(bary) != S:
            raise ValueError(f"tri {tri.shape} and bary {bary.shape} disagree")
        if tri.min() < 0 or tri.max() >= len(self.faces):
            raise ValueError("source triangle index out of range")
        if not np.all(np.isfinite(bary)):
            raise ValueError("source barycentrics must be finite")
        if k < 1:
            raise ValueError(f"k must be at least 1, got {k}")
        if threads is not None and (int(threads) != threads or threads < 1):
            raise ValueError(f"threads must be a positive integer, got {threads}")
        k_eff = min(k, S)
        snode, nodes, sw, pts = self._source_edges(tri, bary)
        G = self._vertex_graph()
        P = max(1, min(default_threads() if threads is None else int(threads), S // k_eff))
        group = source_groups(pts, P)[snode]
        bound = np.full((P, self.n), np.inf)  # each run's k-th distances, read by the others
        runs = []
        for p in range(P):
            m = group == p
            runs.append((G.indptr, G.indices, G.data, nodes[m].astype(np.int64), snode[m].astype(np.int64), sw[m],
                         self.n, k_eff, bound, p))
        parts = run_threads(knn_labels, runs)
        # one order for equal distances, however many runs
        best_i, best_d = merge_knn([q[0] for q in parts], [q[1] for q in parts], k_eff)
        # components without any source: Euclidean
        fallback = ~np.isfinite(best_d[:, 0])
        if fallback.any():
            de, ie = cKDTree(pts).query(self.vertices[fallback], k=k_eff)
            best_d[fallback] = de.reshape(-1, k_eff)
            best_i[fallback] = ie.reshape(-1, k_eff)
        if k_eff < k:
            best_d = np.pad(best_d, ((0, 0), (0, k - k_eff)), constant_values=np.inf)
            best_i = np.pad(best_i, ((0, 0), (0, k - k_eff)), constant_values=-1)
        return KNNResult(best_i, best_d, fallback)

    @property
    def component_labels(self) -> np.ndarray:
        """``(V,)`` connected component of each vertex (of the surface graph)."""
        if getattr(self, "_labels", None) is None:
            from scipy.sparse.csgraph import connected_components

            self._labels = connected_components(self._vertex_graph(), directed=False)[1]
        return self._labels

    def _vertex_graph(self):
        """The symmetric surface graph as a scipy CSR matrix ``(V, V)`` (built by
        ``vfa.geometry._kernels.symmetric_csr``, the layout scipy gives the same entries)."""
        if self._vgraph is None:
            from scipy.sparse import csr_matrix

            from vfa.geometry._kernels import symmetric_csr

            indptr, indices, data = symmetric_csr(self.n, self._i, self._j, self._w)
            if len(indices) < 2**31 - 1:
                indptr, indices = indptr.astype(np.int32), indices.astype(np.int32)
            self._vgraph = csr_matrix((data, indices, indptr), shape=(self.n, self.n))
        return self._vgraph


# ---------------------------------------------------------------------- one-off functions
def knn_geodesic(vertices, faces, tri, bary, k: int = 10, strips: int = 4, cache_dir=None) -> KNNResult:
    """One-off :meth:`GeodesicSolver.knn`; cached on disk by content of (mesh, sources, k) when
    ``cache_dir`` is given (``True`` = :func:`default_cache_dir`)."""
    path = None
    if cache_dir is not None and cache_dir is not False:
        cdir = default_cache_dir() if cache_dir is True else Path(cache_dir)
        key = mesh_hash(np.asarray(vertices, np.float64), np.asarray(faces, np.int64),
                        np.asarray(tri, np.int64), np.asarray(bary, np.float64), np.array([k, strips]))
        path = cdir / "geodesic" / f"{key}.npz"
        if path.exists():
            try:
                return KNNResult.load(path)
            except Exception:  # a corrupt cache entry is recomputed
                pass
    res = GeodesicSolver.cached(vertices, faces, strips=strips, cache_dir=cache_dir).knn(tri, bary, k=k)
    if path is not None:
        res.save(path)
    return res


def edge_distance_from(vertices, faces, sources) -> np.ndarray:
    """Mesh-edge (Dijkstra) distance ``(V,)`` from the nearest of the vertex set ``sources``:
    :meth:`GeodesicSolver.distance_from_vertices` on the edge graph (``strips=1``), the coarse,
    cheap geodesic the synthetic world's expression fields are defined with."""
    return GeodesicSolver(vertices, faces, strips=1).distance_from_vertices(sources)


def knn_euclidean(vertices, points, k: int = 10) -> KNNResult:
    """The ``k`` nearest ``points (K,3)`` of every vertex by Euclidean distance (paper ablation)."""
    from scipy.spatial import cKDTree

    V = np.asarray(vertices, dtype=np.float64)
    P = np.asarray(points, dtype=np.float64)
    k_eff = min(k, len(P))
    d, i = cKDTree(P).query(V, k=k_eff)
    d, i = d.reshape(len(V), k_eff), i.reshape(len(V), k_eff).astype(np.int64)
    if k_eff < k:
        d = np.pad(d, ((0, 0), (0, k - k_eff)), constant_values=np.inf)
        i = np.pad(i, ((0, 0), (0, k - k_eff)), constant_values=-1)
    return KNNResult(i, d, np.zeros(len(V), dtype=bool))
