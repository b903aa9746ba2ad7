"""Wavefront OBJ with shared vertices and per-corner texture coordinates.

trimesh writes one vertex per (position, uv) pair, which multiplies the vertex count along UV
seams and changes the vertex order a point cache refers to. This writer keeps one ``v`` line per
mesh vertex (in order) and separate ``vt`` lines, so ``load_mesh`` gives back exactly the
written vertices and :class:`~vfa.geometry.mesh.Mesh` order.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vfa.errors import atomic_path


def write_obj(path, vertices, faces, corner_uv=None, texture=None) -> None:
    """Write ``vertices (V,3)``, ``faces (F,3)`` and optionally ``corner_uv (F,3,2)`` with a
    ``texture (H,W,3) uint8`` (saved as ``<stem>.png`` with a ``<stem>.mtl`` beside ``path``).
    Every file is written atomically."""
    from PIL import Image

    path = Path(path)
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"expected (V,3) vertices and (F,3) faces, got {V.shape} and {F.shape}")
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise ValueError("face indices out of range")
    lines = []
    textured = corner_uv is not None and texture is not None
    if textured:
        uv = np.asarray(corner_uv, dtype=np.float64).reshape(-1, 2)
        if len(uv) != 3 * len(F):
            raise ValueError(f"corner_uv should be ({len(F)}, 3, 2), got {np.shape(corner_uv)}")
        uv_unique, uv_index = np.unique(np.round(uv, 7), axis=0, return_inverse=True)
        uv_index = uv_index.reshape(-1, 3)
        mtl, png = path.with_suffix(".mtl"), path.with_suffix(".png")
        with atomic_path(png) as tmp:
            Image.fromarray(np.asarray(texture, dtype=np.uint8)).save(tmp, format="PNG")
        with atomic_path(mtl) as tmp:
            tmp.write_text(f"newmtl skin\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {png.name}\n")
        lines.append(f"mtllib {mtl.name}")
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in V]
    if textured:
        lines += [f"vt {u:.7g} {v:.7g}" for u, v in uv_unique]
        lines.append("usemtl skin")
        lines += [f"f {a + 1}/{ta + 1} {b + 1}/{tb + 1} {c + 1}/{tc + 1}"
                  for (a, b, c), (ta, tb, tc) in zip(F, uv_index)]
    else:
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
