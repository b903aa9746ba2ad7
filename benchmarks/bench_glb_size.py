"""Size of ``animation.glb`` for a 600-frame clip of a 5k- and a 50k-vertex textured avatar, with
the rest normals only (what ``vfa animate`` writes) and with per-frame morph-target normals.

    python benchmarks/bench_glb_size.py [--frames 600] [--avatars demo remeshed:46000]

``demo``: the bundled ``avatar.obj`` (4.9k vertices, 512x640 texture); ``remeshed:N``: the
synthetic world's remeshed face with N face vertices plus its mouth, teeth and eyes
(``make_avatar("remeshed", N)``: about 50k vertices for N = 46000). The motion is synthetic (the
size does not depend on it: floats are stored uncompressed). Prints the vertex count after
splitting at UV seams, the texture's PNG size, the file size, the morph data per frame and the
write time.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from vfa.synthetic.avatars import make_avatar
from vfa.export.gltf import png_bytes, glb_vertex_layout, write_glb
from vfa.geometry.mesh import Mesh


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--avatars", nargs="+", default=["demo", "remeshed:46000"])
    args = ap.parse_args()
    T = args.frames
    print(f"{'vertices':>9} {'glb verts':>9} {'texture MB':>10} {'normals':>12} {'glb MB':>8} "
          f"{'MB/frame':>9} {'write s':>8}")
    for name in args.avatars:
        if name == "demo":
            from vfa.commands.demo import demo_paths
            from vfa.geometry.mesh import load_mesh

            mesh = load_mesh(demo_paths()[0])
        else:
            h = make_avatar("remeshed", n_vertices=int(name.split(":")[1]), seed=0).head
            mesh = Mesh.from_arrays(h.vertices(), h.faces, corner_uv=h.corner_uv, texture=h.texture)
        V = mesh.source_vertices
        span = V.max(0) - V.min(0)
        t = np.arange(T)[:, None, None] / 30.0
        frames = (V[None] + 0.01 * span * np.sin(2 * np.pi * (t + V[None, :, :1] / span[0]))).astype(np.float32)
        N = len(glb_vertex_layout(mesh).vertex_source)
        tex_mb = len(png_bytes(mesh.texture)) / 1e6
        for normals in (False, True):
            with tempfile.TemporaryDirectory() as d:
                p = Path(d) / "a.glb"
                t0 = time.perf_counter()
                write_glb(p, mesh, frames, fps=30, morph_normals=normals)
                dt = time.perf_counter() - t0
                size = p.stat().st_size / 1e6
            per_frame = N * 12 * (2 if normals else 1) / 1e6
            label = "per frame" if normals else "rest only"
            print(f"{len(V):>9} {N:>9} {tex_mb:>10.2f} {label:>12} {size:>8.1f} {per_frame:>9.3f} {dt:>8.1f}",
                  flush=True)


if __name__ == "__main__":
    main()
