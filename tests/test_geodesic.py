"""Geodesic k-nearest controllers, each checked against an exact or brute-force reference."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import Delaunay

from vfa.geometry.geodesic import (GeodesicSolver, KNNResult, _unfold, knn_euclidean, knn_geodesic,
                                   surface_points)


def disk_mesh(n=1500, seed=0):
    """Irregular Delaunay triangulation of a unit disk in z=0 (geodesic = Euclidean: convex)."""
    rng = np.random.default_rng(seed)
    r = np.sqrt(rng.random(n))
    a = rng.random(n) * 2 * np.pi
    ring = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    xy = np.concatenate([np.stack([r * np.cos(a), r * np.sin(a)], 1) * 0.98, np.stack([np.cos(ring), np.sin(ring)], 1)])
    F = Delaunay(xy).simplices
    return np.c_[xy, np.zeros(len(xy))], F.astype(np.int64)


def sphere_mesh(subdiv=4, jitter=0.25, seed=0, R=1.0):
    m = trimesh.creation.icosphere(subdivisions=subdiv, radius=R)
    V = m.vertices.copy()
    rng = np.random.default_rng(seed)
    V += rng.standard_normal(V.shape) * jitter * m.edges_unique_length.mean()
    V = R * V / np.linalg.norm(V, axis=1, keepdims=True)
    return V, m.faces.astype(np.int64)


def slit_mesh(n=41):
    """Unit square grid (z=0) with a horizontal slit (the "mouth") from x=0.3 to x=0.7 at y=0.5:
    the rows above and below the slit are not connected there. Returns V, F, slit end points."""
    xs = np.linspace(0, 1, n)
    X, Y = np.meshgrid(xs, xs)
    V = np.c_[X.ravel(), Y.ravel(), np.zeros(n * n)]
    idx = np.arange(n * n).reshape(n, n)
    F = []
    mid = (n - 1) // 2
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = idx[i, j], idx[i, j + 1], idx[i + 1, j], idx[i + 1, j + 1]
            F += [[a, b, d], [a, d, c]]
    F = np.array(F)
    # duplicate the vertices of row `mid` strictly inside the slit for the faces above it
    j0, j1 = round(0.3 * (n - 1)), round(0.7 * (n - 1))  # slit ends stay connected
    inside = [idx[mid, j] for j in range(j0 + 1, j1)]
    dup = {v: len(V) + k for k, v in enumerate(inside)}
    V = np.concatenate([V, V[inside]])
    above = V[F].mean(1)[:, 1] > 0.5
    for v, w in dup.items():
        F[above & (F == v).any(1)] = np.where(F[above & (F == v).any(1)] == v, w, F[above & (F == v).any(1)])
    return V, F


def exact_sphere(V, p, R=1.0):
    u = V / np.linalg.norm(V, axis=1, keepdims=True)
    return R * np.arccos(np.clip(u @ (p / np.linalg.norm(p)), -1, 1))


def test_unfold_recovers_the_point_on_the_far_side():
    rng = np.random.default_rng(1)
    X, Y, P0 = rng.random((3, 50, 2))
    # Z: P0 mirrored across the line XY, so the unfolded point on the far side of Z is P0
    e = (Y - X) / np.linalg.norm(Y - X, axis=1, keepdims=True)
    foot = X + ((P0 - X) * e).sum(1, keepdims=True) * e
    Z = 2 * foot - P0
    P = _unfold(X, Y, np.linalg.norm(P0 - X, axis=1), np.linalg.norm(P0 - Y, axis=1), Z)
    assert np.allclose(P, P0, atol=1e-9)


def test_strip_edges_on_a_flat_mesh_are_straight_lines():
    """Unfolding a flat strip is an isometry: every graph edge is the straight segment between
    its end vertices, and each richer graph holds the poorer one's edges."""
    from vfa.geometry.geodesic import build_surface_graph

    V, F = disk_mesh(n=600)
    edges = {}
    for strips in (1, 2, 3, 4):
        lo, hi, w, _ = build_surface_graph(V, F, strips)
        assert np.allclose(w, np.linalg.norm(V[lo] - V[hi], axis=1), rtol=1e-9, atol=1e-12)
        edges[strips] = set(zip(lo.tolist(), hi.tolist()))
    assert edges[1] < edges[2] < edges[3] < edges[4]
    assert len(edges[4]) > 3 * len(edges[1])


@pytest.mark.parametrize("strips, max_median", [(1, 0.12), (2, 0.04), (4, 0.02)])
def test_planar_disk_against_euclidean(strips, max_median):
    V, F = disk_mesh()
    s = GeodesicSolver(V, F, strips=strips)
    rng = np.random.default_rng(2)
    errs = []
    for f in rng.choice(len(F), 8, replace=False):
        b = rng.dirichlet([1, 1, 1])
        p = b @ V[F[f]]
        d = s.distance(f, b)
        ex = np.linalg.norm(V - p, axis=1)
        m = ex > 0.05
        assert np.all(d[m] >= ex[m] - 1e-9), "graph distances must be upper bounds (surface paths)"
        errs.append((d[m] - ex[m]) / ex[m])
    med = np.median(np.concatenate(errs))
    assert med <= max_median
    if strips == 4:
        assert med < 0.02


def test_sphere_against_exact_arcs_and_richer_graph_helps():
    V, F = sphere_mesh(subdiv=4)
    rng = np.random.default_rng(3)
    med = {}
    for strips in (1, 4):
        s = GeodesicSolver(V, F, strips=strips)
        errs = []
        for f in rng.choice(len(F), 5, replace=False):
            b = rng.dirichlet([1, 1, 1])
            d = s.distance(f, b)
            ex = exact_sphere(V, b @ V[F[f]])
            m = (ex > 0.1) & (ex < 1.0)
            errs.append((d[m] - ex[m]) / ex[m])
        med[strips] = np.median(np.concatenate(errs))
    assert med[4] < 0.02
    assert med[1] > 3 * med[4]


def test_against_potpourri3d_exact_paths_on_bumpy_mesh():
    pp3d = pytest.importorskip("potpourri3d")
    V, F = sphere_mesh(subdiv=3, jitter=0.1)
    V = V * (1 + 0.08 * np.sin(3 * V[:, :1]) * np.cos(2 * V[:, 1:2]))  # not a sphere any more
    s = GeodesicSolver(V, F)
    ef = pp3d.EdgeFlipGeodesicSolver(V, F)
    rng = np.random.default_rng(4)
    rel = []
    for src in rng.choice(len(V), 4, replace=False):
        f = np.nonzero((F == src).any(1))[0][0]
        b = (F[f] == src).astype(float)
        d = s.distance(f, b)
        for dst in rng.choice(len(V), 25, replace=False):
            if dst == src:
                continue
            path = ef.find_geodesic_path(int(src), int(dst))
            ex = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
            if ex > 0.2:
                rel.append((d[dst] - ex) / ex)
    rel = np.array(rel)
    assert np.median(rel) < 0.02
    # edge-flip paths are locally shortest (they start from the edge-Dijkstra path), so a few can
    # be longer than our global graph distance; nearly all are shorter or equal
    assert np.mean(rel >= -1e-6) > 0.9


def brute_knn(s, tri, bary, k):
    D = np.stack([s.distance(t, b) for t, b in zip(tri, bary)], axis=1)  # (V, S)
    order = np.argsort(D, axis=1, kind="stable")[:, :k]
    return order, np.take_along_axis(D, order, axis=1)


def test_knn_matches_brute_force_dijkstra():
    V, F = sphere_mesh(subdiv=4)
    rng = np.random.default_rng(5)
    # sources on a cap only: the far side of the sphere is far from every source
    cap = np.nonzero(V[F].mean(1)[:, 2] > 0.3)[0]
    tri = rng.choice(cap, 60, replace=False)
    bary = rng.dirichlet([1, 1, 1], 60)
    s = GeodesicSolver(V, F)
    res = s.knn(tri, bary, k=10)
    ref_i, ref_d = brute_knn(s, tri, bary, 10)
    # everywhere, near the sources and on the far side: the brute force on the same graph
    assert np.allclose(res.dist, ref_d, rtol=1e-12, atol=0)
    assert np.mean(res.index == ref_i) > 0.999  # (exact ties may swap)
    assert np.all(np.diff(res.dist, axis=1) >= 0)
    assert res.index.min() >= 0 and res.index.max() < 60


@pytest.mark.parametrize("threads", [2, 3, 5])
def test_parallel_source_groups_match_brute_force(threads):
    """Sources cut into groups, one pruned run per thread (each dropping labels that another
    run's k-th distance beats): the merged labels equal the brute force's, on a cap of sources
    (the far side of the sphere sees all groups compete) and on separate components."""
    V1, F1 = sphere_mesh(subdiv=4)
    V2, F2 = sphere_mesh(subdiv=2, R=0.3)
    V = np.concatenate([V1, V2 + [0, 0, 3]])
    F = np.concatenate([F1, F2 + len(V1)])
    rng = np.random.default_rng(11)
    cap = np.nonzero(V[F].mean(1)[:, 2] > 0.3)[0]
    tri = rng.choice(cap, 80, replace=False)
    bary = rng.dirichlet([1, 1, 1], 80)
    s = GeodesicSolver(V, F)
    ref_i, ref_d = brute_knn(s, tri, bary, 10)
    res = s.knn(tri, bary, k=10, threads=threads)
    one = s.knn(tri, bary, k=10, threads=1)
    assert np.allclose(res.dist, ref_d, rtol=1e-12, atol=0)
    assert np.mean(res.index == ref_i) > 0.999
    assert np.array_equal(res.index, one.index) and np.array_equal(res.dist, one.dist)


def test_merge_knn_against_a_sort():
    """The merge of label sets: the k smallest by (distance, index), -1 / inf padding last."""
    from vfa.geometry.geodesic import merge_knn

    rng = np.random.default_rng(3)
    V, k = 300, 4
    parts_i, parts_d = [], []
    for p in range(3):
        d = np.round(rng.random((V, k)), 1)  # many equal distances
        i = rng.permutation(V * k).reshape(V, k) % 50 + 50 * p  # groups hold distinct sources
        none = rng.random((V, k)) < 0.3
        parts_i.append(np.where(none, -1, i))
        parts_d.append(np.where(none, np.inf, d))
    I, D = merge_knn(parts_i, parts_d, k)
    for v in range(V):
        cand = sorted((d, i) for p in range(3) for i, d in zip(parts_i[p][v], parts_d[p][v]) if i >= 0)[:k]
        cand += [(np.inf, -1)] * (k - len(cand))
        assert [c[1] for c in cand] == list(I[v]) and [c[0] for c in cand] == list(D[v])


def test_knn_kernel_prunes_with_the_other_runs_bounds():
    """The kernel's ``bound`` rows: a run writes its k-th distances in its own row and drops
    labels that another row already beats, so a vertex where the other run is nearer gets none
    of this run's labels."""
    from vfa.geometry._kernels import knn_labels

    # a path graph 0 - 1 - 2 - 3 - 4, unit edges; one source at vertex 0
    n = 5
    indptr = np.array([0, 1, 3, 5, 7, 8])
    indices = np.array([1, 0, 2, 1, 3, 2, 4, 3])
    w = np.ones(8)
    seed = (np.array([0]), np.array([0]), np.array([0.0]))
    bound = np.full((2, n), np.inf)
    i, d = knn_labels(indptr, indices, w, *seed, n, 1, bound, 0)
    assert np.array_equal(d[:, 0], [0, 1, 2, 3, 4]) and np.array_equal(bound[0], [0, 1, 2, 3, 4])
    # another run already holds a label at distance 1.5 at vertex 2: this run stops there
    bound = np.full((2, n), np.inf)
    bound[1, 2] = 1.5
    i, d = knn_labels(indptr, indices, w, *seed, n, 1, bound, 0)
    assert np.array_equal(d[:2, 0], [0, 1]) and np.isinf(d[2:, 0]).all() and (i[2:, 0] == -1).all()


def test_bad_thread_count():
    V, F = sphere_mesh(subdiv=1)
    for bad in (0, -1, 1.5):
        with pytest.raises(ValueError, match="threads"):
            GeodesicSolver(V, F).knn([0], [[1, 0, 0]], threads=bad)


def test_knn_pairs_against_potpourri3d_exact_geodesics():
    """The pairs the weights use (each vertex's 10 nearest sources) against exact polyhedral
    geodesics (potpourri3d's edge-flip solver) on a bumpy, irregular mesh; sources at vertices."""
    pp3d = pytest.importorskip("potpourri3d")
    V, F = sphere_mesh(subdiv=3, jitter=0.25, seed=7)
    V = V * (1 + 0.08 * np.sin(3 * V[:, :1]) * np.cos(2 * V[:, 1:2]))
    rng = np.random.default_rng(8)
    src = rng.choice(np.nonzero(V[:, 2] > 0.2)[0], 40, replace=False)  # a "face": one side
    tri = np.array([np.nonzero((F == v).any(1))[0][0] for v in src])
    bary = (F[tri] == src[:, None]).astype(float)
    res = GeodesicSolver(V, F).knn(tri, bary, k=10)
    ef = pp3d.EdgeFlipGeodesicSolver(V, F)
    rel = []
    for v in rng.choice(len(V), 60, replace=False):  # near the sources and on the far side
        for j in range(10):
            s_v = int(src[res.index[v, j]])
            if s_v == v:
                continue
            path = ef.find_geodesic_path(int(v), s_v)
            ex = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
            rel.append((res.dist[v, j] - ex) / ex)
    rel = np.array(rel)
    assert len(rel) > 500
    assert np.median(rel) < 0.015
    assert np.percentile(rel, 95) < 0.05
    # edge-flip paths are locally shortest, so a few may be longer than the graph's global ones
    assert np.mean(rel >= -1e-6) > 0.9


def test_slit_separates_lips_euclidean_does_not():
    V, F = slit_mesh()
    s = GeodesicSolver(V, F)
    # one source just above the slit centre, one just below
    def point_at(xy):
        f = np.argmin(np.linalg.norm(V[F].mean(1)[:, :2] - xy, axis=1))
        b = np.linalg.solve(np.c_[V[F[f]][:, :2], np.ones(3)].T, np.r_[xy, 1.0])
        return f, b

    (fa, ba), (fb, bb) = point_at((0.5, 0.52)), point_at((0.5, 0.48))
    res = s.knn([fa, fb], [ba, bb], k=2)
    eu = knn_euclidean(V, surface_points(V, F, np.array([fa, fb]), np.array([ba, bb])), k=2)
    v_up = np.argmin(np.linalg.norm(V[:, :2] - (0.5, 0.525), axis=1))
    # a vertex on the upper lip, one row above the slit, 4.5 cm from the lower source...
    d_geo = res.dist[v_up][res.index[v_up] == 1][0]
    d_eu = eu.dist[v_up][eu.index[v_up] == 1][0]
    assert abs(d_eu - 0.045) < 1e-9
    # ...but on the surface the path goes round an end of the slit (x = 0.3 or 0.7, y = 0.5)
    exact = np.hypot(0.2, 0.025) + np.hypot(0.2, 0.02)
    assert d_geo >= exact - 1e-9
    assert (d_geo - exact) / exact < 0.02
    assert res.index[v_up][0] == 0 and eu.index[v_up][0] == 0


def test_component_without_sources_falls_back_to_euclidean():
    V1, F1 = sphere_mesh(subdiv=2)
    V2, F2 = sphere_mesh(subdiv=1, R=0.2)
    V2 = V2 + [0, 0, 1.5]  # an "eyeball" in front of the face, no controller on it
    V = np.concatenate([V1, V2])
    F = np.concatenate([F1, F2 + len(V1)])
    rng = np.random.default_rng(6)
    tri = rng.choice(len(F1), 20, replace=False)
    bary = rng.dirichlet([1, 1, 1], 20)
    res = GeodesicSolver(V, F).knn(tri, bary, k=5)
    eye = np.arange(len(V1), len(V))
    assert res.euclidean_fallback[eye].all() and not res.euclidean_fallback[: len(V1)].any()
    eu = knn_euclidean(V[eye], surface_points(V, F, tri, bary), k=5)
    assert np.array_equal(res.index[eye], eu.index)
    assert np.allclose(res.dist[eye], eu.dist)


def test_fewer_sources_than_k_pads():
    V, F = sphere_mesh(subdiv=2)
    res = GeodesicSolver(V, F).knn([0, 5, 9], np.full((3, 3), 1 / 3), k=10)
    assert res.index.shape == (len(V), 10)
    assert (res.index[:, 3:] == -1).all() and np.isinf(res.dist[:, 3:]).all()
    assert (res.index[:, :3] >= 0).all()


def test_cache_round_trip_and_corrupt_entry(tmp_path):
    V, F = sphere_mesh(subdiv=3)
    tri, bary = np.arange(0, 200, 10), np.full((20, 3), 1 / 3)
    a = GeodesicSolver.cached(V, F, cache_dir=tmp_path)
    assert not a.loaded_from_cache
    b = GeodesicSolver.cached(V, F, cache_dir=tmp_path)
    assert b.loaded_from_cache
    ra, rb = a.knn(tri, bary), b.knn(tri, bary)
    assert np.array_equal(ra.index, rb.index) and np.array_equal(ra.dist, rb.dist)
    # stored small (int32 indices, no layout), loaded as built
    entry = next((tmp_path / "geodesic").glob("graph-*.npz"))
    with np.load(entry) as z:
        assert z["_i"].dtype == np.int32 and "nb" not in z
    assert b._i.dtype == np.int64 and np.array_equal(b._i, a._i) and np.array_equal(b._w, a._w)
    assert all(np.array_equal(x, y) for x, y in zip(a._layout, b._layout))
    # an entry of an earlier release (int64 indices and the layout) still loads
    np.savez(entry, _i=a._i, _j=a._j, _w=a._w, **dict(zip(GeodesicSolver._LAYOUT, a._layout)))
    old = GeodesicSolver.cached(V, F, cache_dir=tmp_path)
    assert old.loaded_from_cache and np.array_equal(old.knn(tri, bary).index, ra.index)
    for f in (tmp_path / "geodesic").glob("graph-*.npz"):
        f.write_bytes(b"garbage")
    c = GeodesicSolver.cached(V, F, cache_dir=tmp_path)
    assert not c.loaded_from_cache
    # a different mesh does not hit the same entry
    d = GeodesicSolver.cached(V * 1.01, F, cache_dir=tmp_path)
    assert not d.loaded_from_cache
    r1 = knn_geodesic(V, F, tri, bary, cache_dir=tmp_path)
    r2 = knn_geodesic(V, F, tri, bary, cache_dir=tmp_path)
    assert np.array_equal(r1.index, r2.index) and np.array_equal(r1.index, ra.index)
    path = tmp_path / "x.npz"
    r1.save(path)
    assert np.array_equal(KNNResult.load(path).dist, r1.dist)


def test_edge_distance_from_matches_networkx():
    import networkx as nx

    from vfa.geometry.geodesic import edge_distance_from

    V, F = sphere_mesh(subdiv=2, seed=9)
    G = nx.Graph()
    for f in F:
        for a, b in ((0, 1), (1, 2), (2, 0)):
            G.add_edge(int(f[a]), int(f[b]), weight=float(np.linalg.norm(V[f[a]] - V[f[b]])))
    src = [3, 17, 101]
    ref = nx.multi_source_dijkstra_path_length(G, src)
    d = edge_distance_from(V, F, src)
    assert np.allclose(d, [ref[i] for i in range(len(V))], rtol=1e-12, atol=0)


def test_bad_input():
    V, F = sphere_mesh(subdiv=1)
    with pytest.raises(ValueError, match="vertices"):
        GeodesicSolver(V[:, :2], F)
    with pytest.raises(ValueError, match="faces"):
        GeodesicSolver(V, F + len(V))
    s = GeodesicSolver(V, F)
    with pytest.raises(ValueError, match="at least one"):
        s.knn([], np.zeros((0, 3)))
    with pytest.raises(ValueError, match="out of range"):
        s.knn([len(F)], [[1, 0, 0]])
    with pytest.raises(ValueError, match="finite"):
        s.knn([0], [[np.nan, 0, 0]])


def _layout_reference(V, F):
    """Slow reference of ``face_layout``: edge -> face corners by a dict, then ``_unfold``."""
    corners = {}
    for f, tri in enumerate(F.tolist()):
        for k in range(3):
            a, b = tri[(k + 1) % 3], tri[(k + 2) % 3]
            corners.setdefault((min(a, b), max(a, b)), []).append((f, k))
    nb = np.full((len(F), 3), -1)
    far = np.full((len(F), 3), -1)
    for pair in corners.values():
        if len(pair) == 2:  # manifold edge: exactly two face corners
            for (f, k), (g, _) in (pair, pair[::-1]):
                nb[f, k] = g
                off = [c for c in F[g] if c not in (F[f, (k + 1) % 3], F[f, (k + 2) % 3])]
                far[f, k] = off[0] if off else F[g, 0]
    P2 = np.zeros((len(F), 3, 2))
    U = np.full((len(F), 3, 2), np.nan)
    for f, (i0, i1, i2) in enumerate(F):
        ex = (V[i1] - V[i0]) / max(np.linalg.norm(V[i1] - V[i0]), 1e-300)
        cx = (V[i2] - V[i0]) @ ex
        P2[f, 1, 0] = np.linalg.norm(V[i1] - V[i0])
        P2[f, 2] = cx, np.linalg.norm(V[i2] - V[i0] - cx * ex)
        for k in range(3):
            if nb[f, k] >= 0:
                a, b, p = F[f, (k + 1) % 3], F[f, (k + 2) % 3], far[f, k]
                U[f, k] = _unfold(P2[f, [(k + 1) % 3]], P2[f, [(k + 2) % 3]], np.linalg.norm(V[p] - V[a])[None],
                                  np.linalg.norm(V[p] - V[b])[None], P2[f, [k]])[0]
    return nb, far, P2, U


def test_compiled_graph_build_matches_slow_references():
    """face_layout, the edge dedupe and the CSR rows (compiled) against dict/scipy references,
    on a closed sphere with a fin (non-manifold edge), a duplicated face and a degenerate face."""
    from scipy.sparse import csr_matrix

    from vfa.geometry._kernels import strip_edges, symmetric_csr
    from vfa.geometry.geodesic import build_surface_graph, face_layout

    V, F = sphere_mesh(subdiv=2)
    V = np.r_[V, [[2.0, 2.0, 2.0]]]
    F = np.r_[F, [[F[0, 0], F[0, 1], len(V) - 1]], F[5:6], [[F[7, 0], F[7, 0], F[7, 1]]]]
    nb, far, P2, U = face_layout(V, F)
    rnb, rfar, rP2, rU = _layout_reference(V, F)
    assert np.array_equal(nb, rnb) and np.array_equal(far, rfar)
    assert (nb[0] == -1).sum() >= 1 and (nb == -1).any()  # the fin's edge is non-manifold
    assert np.allclose(P2, rP2, rtol=0, atol=1e-14)
    assert np.allclose(U, rU, rtol=0, atol=1e-12, equal_nan=True)
    assert np.array_equal(np.isnan(U), np.isnan(rU))
    i, j, w, _ = build_surface_graph(V, F, 4)
    best = {}
    si, sj, sw = strip_edges(V, F, nb, far, P2, U, 4)
    mesh = [(F[f, c], F[f, (c + 1) % 3]) for f in range(len(F)) for c in range(3)]
    for a, b, length in [(a, b, np.linalg.norm(V[a] - V[b])) for a, b in mesh] + list(zip(si, sj, sw)):
        if a != b:
            key = (min(a, b), max(a, b))
            best[key] = min(best.get(key, np.inf), length)
    keys = sorted(best)
    assert np.array_equal(np.c_[i, j], np.array(keys))
    assert np.allclose(w, [best[k] for k in keys], rtol=1e-15, atol=0)
    indptr, indices, data = symmetric_csr(len(V), i, j, w)
    ref = csr_matrix((np.r_[w, w], (np.r_[i, j], np.r_[j, i])), shape=(len(V), len(V)))
    assert np.array_equal(indptr, ref.indptr) and np.array_equal(indices, ref.indices)
    assert np.array_equal(data, ref.data)


def test_threaded_graph_build_is_the_single_loop_graph(monkeypatch):
    """A mesh large enough for the strips to be found in face ranges, one per thread: the same
    edges, bit for bit, as one loop over all faces."""
    import vfa.geometry.geodesic as geo
    from vfa.geometry._kernels import strip_edges, unique_edges

    V, F = sphere_mesh(subdiv=6, jitter=0.2)  # 81,920 faces
    assert len(F) >= 50_000
    monkeypatch.setattr(geo, "default_threads", lambda: 3)
    i, j, w, layout = geo.build_surface_graph(V, F)
    ri, rj, rw = unique_edges(len(V), V, F, *strip_edges(V, F, *geo.face_layout(V, F), 4))
    assert np.array_equal(i, ri) and np.array_equal(j, rj) and np.array_equal(w, rw)
