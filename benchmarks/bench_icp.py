"""Cost of the head pose's ICP (``vfa animate --head depth``) per frame, at several depth sizes.

    python benchmarks/bench_icp.py [--sizes 128 256 576] [--points 400] [--repeat 20]

A bumpy head-sized surface is rendered, moved by 3 degrees and a few millimetres and rendered
again; ``--points`` depth pixels of the first render are aligned to the second
(:func:`vfa.geometry.icp.icp_point_to_plane`, compiled; normals at the paired pixels only). For
comparison, the cost of the whole frame's normals (:func:`vfa.geometry.icp.depth_normals`), which
the ICP computed per frame before it took them at the paired pixels alone. Median of
``--repeat`` runs, one thread.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def bumpy_head_depth(size: int, R=np.eye(3), t=np.zeros(3)):
    """Depth ``(size, size)`` metres and ``K`` of a bumpy ellipsoid 0.5 m away, moved by ``(R, t)``."""
    import trimesh

    from vfa.geometry.camera import Camera
    from vfa.geometry.mesh import Mesh
    from vfa.geometry.render import Renderer

    s = trimesh.creation.icosphere(subdivisions=5)
    V = np.asarray(s.vertices, dtype=np.float64)
    r = 1 + 0.08 * np.sin(5 * V[:, 0]) * np.cos(4 * V[:, 1]) + 0.05 * np.sin(7 * V[:, 2] + 1)
    c = np.array([0.0, 0.0, 0.5])
    V = (V * r[:, None] * np.array([0.075, 0.1, 0.06])) @ R.T + c + t
    f = 300.0 * size / 128
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1]])
    res = Renderer(Mesh.from_arrays(V, np.asarray(s.faces))).render(Camera(K, size, size), shading="none")
    return res.depth.astype(np.float64), K


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256, 576])
    ap.add_argument("--points", type=int, default=400)
    ap.add_argument("--repeat", type=int, default=20)
    a = ap.parse_args()
    import torch
    from scipy.spatial.transform import Rotation

    from vfa.geometry.icp import backproject, depth_normals, icp_point_to_plane

    torch.set_num_threads(1)
    R = Rotation.from_euler("yxz", (3.0, 2.0, -1.0), degrees=True).as_matrix()
    for size in a.sizes:
        d0, K = bumpy_head_depth(size)
        d1, _ = bumpy_head_depth(size, R, np.array([0.002, 0.001, -0.004]))
        P = backproject(d0, K)[d0 > 0]
        P = P[np.random.default_rng(0).choice(len(P), min(a.points, len(P)), replace=False)]
        out = icp_point_to_plane(P, d1, K, np.eye(3), np.zeros(3))  # compiles on the first call
        err = np.degrees(np.arccos(np.clip((np.trace(out[0] @ R.T) - 1) / 2, -1, 1)))
        ti, tn = [], []
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            icp_point_to_plane(P, d1, K, np.eye(3), np.zeros(3))
            ti.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            depth_normals(backproject(d1, K), d1 > 0)
            tn.append(time.perf_counter() - t0)
        print(f"{size}x{size}: ICP {1e3 * np.median(ti):.2f} ms per frame ({out[2]} pairs, rotation off by "
              f"{err:.3f} deg) | the whole frame's normals alone {1e3 * np.median(tn):.2f} ms")


if __name__ == "__main__":
    main()
