"""Mesh retarget benchmarks: weight precompute and per-frame deform (figures, not asserts).

    python benchmarks/bench_retarget.py [--sizes 10000 100000] [--controllers 478] [--frames 30] [--strips 4]

Prints, for each mesh size:
  * geodesic solver build (graph) and k=10 weight time for K controllers, cold and from cache;
  * geodesic accuracy against exact distances over the pairs the weights use (each vertex's 10
    nearest controllers): the test mesh is a jittered icosphere cap (a face-sized 10 cm radius
    sphere), where exact geodesics are great-circle arcs;
  * the authors' approach, one heat-method solve per vertex (potpourri3d): the solver's setup and
    the median CPU time of a sample of solves (200, or 20 above 20k vertices), measured on each
    mesh size, times the number of vertices (``--authors-max`` sets the largest size it runs on);
  * per-frame deform (tracking + unprojection + blend) at 256x256 with an oracle-like smooth flow.

Wall times scale with the machine's load (printed first); CPU times less so. The first run after
an install also compiles the numba kernels once (``vfa.geometry._kernels``, cached on disk).
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import trimesh


def cap_mesh(n_target: int, seed: int = 0, R: float = 0.1):
    """A jittered icosphere cap with about ``n_target`` vertices, on the sphere of radius R (a
    face-sized 10 cm): the smallest icosphere with enough vertices, cut at the height that keeps
    ``n_target`` of them (a cap z > c R holds a fraction (1 - c) / 2 of the area)."""
    sub = 1
    while 10 * 4**sub + 2 < n_target:
        sub += 1
    m = trimesh.creation.icosphere(subdivisions=sub, radius=R)
    V = m.vertices.copy()
    rng = np.random.default_rng(seed)
    V += rng.standard_normal(V.shape) * 0.25 * m.edges_unique_length.mean()
    V = R * V / np.linalg.norm(V, axis=1, keepdims=True)
    keep = V[:, 2] > (1 - 2 * min(1.0, n_target / len(V))) * R - 1e-12
    F = m.faces[keep[m.faces].all(1)]
    t = trimesh.Trimesh(V, F, process=False)
    t.remove_unreferenced_vertices()
    return np.asarray(t.vertices), np.asarray(t.faces, dtype=np.int64)


def controllers_on(V, F, K, seed=1, zmin=0.5):
    """K random surface points on the front (z > zmin R) -- where a face's landmarks are."""
    rng = np.random.default_rng(seed)
    R = np.linalg.norm(V, axis=1).max()
    front = np.nonzero(V[F].mean(1)[:, 2] > zmin * R)[0]
    tri = rng.choice(front, K, replace=False)
    return tri, rng.dirichlet([1, 1, 1], K)


def bench_weights(V, F, K, authors: bool, strips: int = 4):
    from vfa.geometry.geodesic import GeodesicSolver, default_threads, surface_points

    tri, bary = controllers_on(V, F, K)
    with tempfile.TemporaryDirectory() as cache:
        t0, c0 = time.perf_counter(), time.process_time()
        s = GeodesicSolver.cached(V, F, strips=strips, cache_dir=cache)
        t_build, c_build = time.perf_counter() - t0, time.process_time() - c0
        t0 = time.perf_counter()
        s2 = GeodesicSolver.cached(V, F, strips=strips, cache_dir=cache)
        t_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    s.knn(tri, bary, k=10)  # the first call: imports, compiled-code cache, the CSR rows
    t_first = time.perf_counter() - t0
    times, cpu = [], []
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.process_time()
        res = s2.knn(tri, bary, k=10)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t_knn, c_knn = float(np.median(times)), float(np.median(cpu))
    # accuracy: exact great-circle arcs to the chosen controllers
    R = np.linalg.norm(V, axis=1).mean()
    P = surface_points(V, F, tri, bary)
    U = V / np.linalg.norm(V, axis=1, keepdims=True)
    Pu = P / np.linalg.norm(P, axis=1, keepdims=True)
    ex = R * np.arccos(np.clip(np.einsum("vd,vkd->vk", U, Pu[res.index]), -1, 1))
    ok = ex > 1e-3 * R
    rel = (res.dist[ok] - ex[ok]) / ex[ok]
    near = (ex[:, 0] < 0.1 * R)[:, None] & ok  # vertices among the controllers
    rel_near = (res.dist[near] - ex[near]) / ex[near]
    # exact k-nearest labels
    sample = np.random.default_rng(2).choice(len(V), min(2000, len(V)), replace=False)
    A = R * np.arccos(np.clip(U[sample] @ Pu.T, -1, 1))
    exact_knn = np.argsort(A, 1)[:, :10]
    agree = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(exact_knn, res.index[sample])])
    print(f"  V={len(V):,} F={len(F):,} K={K}: graph build {t_build:.2f} s (cached load {t_load:.3f} s), "
          f"k=10 weights {t_knn:.3f} s (median of 3)")
    print(f"    cold total (build + weights) {t_build + t_knn:.2f} s wall, {c_build + c_knn:.2f} s CPU "
          f"(build {c_build:.2f} + weights {c_knn:.2f}); with the graph cached {t_load + t_knn:.2f} s wall")
    print(f"    as the first bind of a process sees it (build + the first knn call, which loads its compiled "
          f"code and builds the CSR rows): {t_build + t_first:.2f} s wall; knn threads {default_threads()}")
    print(f"    geodesic error vs exact arcs: median {100 * np.median(rel):.2f}% (vertices among the "
          f"controllers {100 * np.median(rel_near):.2f}%), p95 {100 * np.percentile(rel, 95):.2f}%; "
          f"k-NN label agreement {100 * agree:.1f}%")
    if authors:
        import potpourri3d as pp3d

        c0 = time.process_time()
        hs = pp3d.MeshHeatMethodDistanceSolver(V, F)
        c_setup = time.process_time() - c0
        n = 200 if len(V) <= 20000 else 20
        verts = np.random.default_rng(3).choice(len(V), n, replace=False)
        per = []
        for v in verts:
            c0 = time.process_time()
            hs.compute_distance(int(v))
            per.append(time.process_time() - c0)
        per = float(np.median(per))
        print(f"    authors' approach (one heat solve per vertex, potpourri3d), CPU: setup {c_setup:.2f} s + "
              f"{per * 1e3:.1f} ms per solve (median of {n} solves on this mesh), for all {len(V):,} vertices "
              f"{c_setup + per * len(V):.0f} s = {(c_setup + per * len(V)) / 3600:.2f} h")


def bench_deform(V, F, K, frames: int):
    from vfa.geometry.camera import frame_mesh, pixel_to_grid
    from vfa.geometry.mesh import Mesh
    from vfa.retarget.controllers import Controllers
    from vfa.retarget.retarget import MeshRetargeter
    from vfa.geometry.geodesic import surface_points

    mesh = Mesh.from_arrays(V, F)
    cam = frame_mesh(mesh.vertices, 256, 256, front=(0, 0, 1))
    tri, bary = controllers_on(mesh.vertices, mesh.faces, K)
    pts = surface_points(mesh.vertices, mesh.faces, tri, bary)
    ctrl = Controllers(tri, bary, pts, np.arange(K))
    from vfa.retarget.retarget import NETWORK_FILTERS

    t0 = time.perf_counter()
    configs = {"paper": {"head": None, "rigid_parts": False}, "translation": {}, "network": NETWORK_FILTERS,
               "rigid": {"blend_mode": "rigid"}}
    rts = {m: MeshRetargeter(mesh, cam, controllers=ctrl, cache_dir=None, **kw) for m, kw in configs.items()}
    t_build = time.perf_counter() - t0
    depth = rts["translation"].rest_depth
    v, u = np.mgrid[0:256, 0:256].astype(np.float64)
    out, cpu = {}, {}
    for mode, rt in rts.items():
        ts, cs = [], []
        for f in range(frames):
            a = 2.0 * np.sin(f / 5)
            src = np.stack([u + a * np.sin(v / 40), v + a * np.cos(u / 50)], -1)
            flow = pixel_to_grid(src, 256, 256).astype(np.float32)
            t0, c0 = time.perf_counter(), time.process_time()
            rt.deform(flow, depth)
            ts.append(time.perf_counter() - t0)
            cs.append(time.process_time() - c0)
        out[mode] = ts
        cpu[mode] = cs
        tr = rt.track(flow, depth)
    t0 = time.perf_counter()
    for _ in range(frames):
        rts["translation"].track(flow, depth)
    t_track = (time.perf_counter() - t0) / frames
    print(f"  per-frame deform at 256x256, V={mesh.n_vertices:,}, K={K} (built {len(rts)} retargeters in "
          f"{t_build:.1f} s): the paper's blend of translations {1e3 * np.median(out['paper']):.1f} ms; "
          f"default (head factored out, rigid parts) {1e3 * np.median(out['translation']):.1f} ms "
          f"(p90 {1e3 * np.percentile(out['translation'], 90):.1f}); with vfa animate's NETWORK_FILTERS "
          f"{1e3 * np.median(out['network']):.1f} ms; per-controller rigid blend {1e3 * np.median(out['rigid']):.1f} ms; "
          f"of which tracking {1e3 * t_track:.2f} ms; {int(tr.valid.sum())}/{K} controllers tracked")
    print("    CPU per frame (median): " + ", ".join(f"{m} {1e3 * np.median(c):.1f} ms" for m, c in cpu.items()))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[10000, 100000])
    p.add_argument("--controllers", type=int, default=478)
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--no-authors", action="store_true", help="skip the per-vertex heat baseline")
    p.add_argument("--strips", type=int, default=4, choices=[1, 2, 3, 4],
                   help="surface graph richness (vfa.geometry.geodesic; the retargeter uses 4)")
    p.add_argument("--authors-max", type=int, default=20000,
                   help="largest mesh size the heat baseline runs on (default 20000; 100000 times it there)")
    p.add_argument("--deform-only", action="store_true", help="only the per-frame deform timings")
    a = p.parse_args(argv)
    import os

    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (timings scale with it)")
    print("weights (geodesic k=10):")
    for n in ([] if a.deform_only else a.sizes):
        V, F = cap_mesh(n)
        bench_weights(V, F, a.controllers, authors=(not a.no_authors and n <= a.authors_max), strips=a.strips)
    print("per-frame deform:")
    V, F = cap_mesh(max(a.sizes))
    bench_deform(V, F, a.controllers, a.frames)


if __name__ == "__main__":
    main()
