"""How lumpy an animation without ground truth gets: the README's demo figures.

    python benchmarks/demo_roughness.py vfa-demo [more output folders] [--frames 5 50]

Per frame of each ``vfa animate``/``vfa demo`` output folder (``animation.npz``): every frame is
first rigidly aligned onto the avatar's rest shape (the head's motion removed), then

- **roughness**: the mean change of each vertex's umbrella Laplacian against the rest shape
  (:func:`vfa.evaluation.surface.roughness` with the rest shape as the reference), which a rigid
  or smooth deformation hardly changes and bumps do;
- **non-rigid motion**: the mean distance of the aligned vertices from the rest shape (how much the
  face itself moved, for scale);

and over all frames and vertices, the angle between each frame's vertex normals (area-weighted face
normals) and the rest shape's, as a player that lights every frame with the glb's rest normals gets
them wrong: as animated, and with the head's motion removed (what the deformation alone turns).

The rest shape is the avatar file named in the folder's ``summary.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def angles_deg(n: np.ndarray, n0: np.ndarray) -> np.ndarray:
    """Angle in degrees between unit normals ``n (...,V,3)`` and ``n0 (V,3)``."""
    return np.degrees(np.arccos(np.clip((n * n0).sum(-1), -1.0, 1.0)))


def measure(folder: Path) -> dict:
    """``{'roughness_mm': (T,), 'nonrigid_mm': (T,), 'normal_deg': (T,V), 'normal_aligned_deg': (T,V)}``
    of one output folder."""
    from vfa.evaluation.surface import roughness, umbrella_operator
    from vfa.geometry.mesh import Mesh, load_mesh
    from vfa.retarget.rigid import apply_rigid, kabsch

    summary = json.loads((folder / "summary.json").read_text())
    rest = np.asarray(load_mesh(summary["avatar"]).source_vertices, np.float64)
    with np.load(folder / "animation.npz") as z:
        P, faces = np.asarray(z["positions"], np.float64), np.asarray(z["faces"])
    if P.shape[1:] != rest.shape:
        raise ValueError(f"{folder}: {P.shape[1]} animated vertices, the avatar has {len(rest)}")
    scale = 1e3 * float(summary.get("avatar_frame", {}).get("metres_per_unit", 1.0))
    A = np.stack([apply_rigid(p, *kabsch(p, rest)) for p in P])
    R = np.broadcast_to(rest, A.shape)
    used = np.unique(faces)  # vertices on no face have no normal
    shape = Mesh(rest, faces)  # area-weighted vertex normals of any positions on these faces
    n0 = shape.vertex_normals()[used]
    return {"roughness_mm": roughness(A, R, umbrella_operator(faces, len(rest))) * scale,
            "nonrigid_mm": np.linalg.norm(A - R, axis=-1).mean(1) * scale,
            "normal_deg": np.stack([angles_deg(shape.vertex_normals(p)[used], n0) for p in P]),
            "normal_aligned_deg": np.stack([angles_deg(shape.vertex_normals(a)[used], n0) for a in A])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--frames", type=int, nargs="+", default=[5, 50])
    a = ap.parse_args()
    for f in a.folders:
        try:
            m = measure(f)
        except (OSError, KeyError, ValueError) as e:
            sys.exit(f"{f}: cannot measure ({e})")
        cols = [f"frame {t}: roughness {m['roughness_mm'][t]:.3f} mm, non-rigid motion {m['nonrigid_mm'][t]:.2f} mm"
                for t in a.frames if t < len(m["roughness_mm"])]
        na, nr = m["normal_deg"], m["normal_aligned_deg"]
        cols.append(f"normals against the rest normals: {na.mean():.1f} deg mean, {np.percentile(na, 95):.1f} p95; "
                    f"head motion removed {nr.mean():.1f} / {np.percentile(nr, 95):.1f}")
        print(f"{f}: " + " | ".join(cols))


if __name__ == "__main__":
    main()
