"""Render time of the CPU renderer at 256^2 and 512^2 for about 10k and 100k faces.

    python benchmarks/bench_render.py [--repeats 5]

Prints the median wall time of ``Renderer.render`` (BVH built once, not timed) and, separately,
the BVH build time, for a bumpy sphere filling the view like a face crop.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import trimesh

from vfa.geometry.camera import frame_mesh
from vfa.geometry.mesh import Mesh
from vfa.geometry.render import Renderer


def _mesh(n_faces: int) -> Mesh:
    """A bumpy UV sphere (about ``n_faces`` faces), face-sized (16 cm)."""
    n = int(round((n_faces / 4) ** 0.5))
    s = trimesh.creation.uv_sphere(radius=0.08, count=[n, n])
    rng = np.random.default_rng(0)
    v = s.vertices * (1 + 0.02 * rng.standard_normal((len(s.vertices), 1)))
    return Mesh.from_arrays(v, s.faces)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(f"{'faces':>8} {'size':>6} {'bvh ms':>8} {'render ms':>10}")
    for n in (10_000, 100_000):
        mesh = _mesh(n)
        t0 = time.perf_counter()
        r = Renderer(mesh)
        r.render(frame_mesh(mesh.vertices, 16, 16))  # embree commits the scene lazily
        bvh_ms = (time.perf_counter() - t0) * 1e3
        for size in (256, 512):
            cam = frame_mesh(mesh.vertices, size, size, front=(0, 0, 1))
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                r.render(cam)
                times.append(time.perf_counter() - t0)
            print(f"{len(mesh.faces):>8} {size:>5}^2 {bvh_ms:>8.1f} {np.median(times) * 1e3:>10.1f}")


if __name__ == "__main__":
    main()
