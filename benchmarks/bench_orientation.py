"""The same avatar in 6 orientations and 3 unit scales animates to the same motion in its own frame.

The bundled avatar (``src/vfa/assets/demo/avatar.obj``, Y-up, metres) is rewritten as OBJ files
whose ``v`` lines are ``k * M @ v`` for the orientations Y-up, Z-up (Blender: ``(x, -z, y)``),
camera frame (y down, facing -z), facing +X, rolled 90 and 180 degrees about the view axis, and
``k`` = 1 (m), 100 (cm), 1000 (mm). Each is animated with ``vfa animate`` (bundled checkpoint,
bundled driving clip, detected units and orientation); the positions are mapped back
(``P / k @ M``) and compared with the Y-up metre run. Prints one row per file: detected
units/up/front, detection score, max and mean difference in mm.

    python benchmarks/bench_orientation.py [--frames 16] [--out /tmp/vfa-orient]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

ORIENTATIONS = {
    "y-up": np.eye(3),
    "z-up": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),  # (x, y, z) -> (x, -z, y)
    "camera": np.diag([1.0, -1.0, -1.0]),  # y down, facing -z
    "facing+x": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
    "roll90": np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]),
    "roll180": np.diag([-1.0, -1.0, 1.0]),
}
SCALES = {"m": 1.0, "cm": 100.0, "mm": 1000.0}


def write_variant(src: Path, dst: Path, M: np.ndarray, k: float) -> None:
    """``src`` OBJ with every ``v x y z`` replaced by ``k * M @ (x, y, z)``; material and
    texture copied beside it."""
    lines = []
    for line in src.read_text().splitlines():
        if line.startswith("v "):
            xyz = np.array(line.split()[1:4], dtype=np.float64)
            x, y, z = k * (M @ xyz)
            line = f"v {x:.10g} {y:.10g} {z:.10g}"
        lines.append(line)
    dst.write_text("\n".join(lines) + "\n")
    for extra in src.parent.glob(src.stem + ".*"):
        if extra.suffix.lower() != ".obj":
            shutil.copy(extra, dst.parent / extra.name)


def measure(frames: int = 16, out: Path | None = None, orientations=None, scales=None,
            verbose: bool = True) -> list[dict]:
    from vfa.commands.demo import demo_paths
    from vfa.pipeline import AnimateOptions, animate

    avatar, driving = demo_paths()
    root = Path(out) if out else Path(tempfile.mkdtemp(prefix="vfa-orient-"))
    root.mkdir(parents=True, exist_ok=True)
    rows, ref = [], None
    for oname in orientations or ORIENTATIONS:
        for sname in scales or SCALES:
            M, k = ORIENTATIONS[oname], SCALES[sname]
            d = root / f"{oname}-{sname}"
            d.mkdir(exist_ok=True)
            mesh = d / "avatar.obj"
            write_variant(avatar, mesh, M, k)
            t = time.perf_counter()
            summary = animate(mesh, driving, d / "out", AnimateOptions(max_frames=frames, preview=False,
                                                                       threads=1), progress=False)
            P = np.load(d / "out" / "animation.npz")["positions"].astype(np.float64)
            back = (P / k) @ M  # into the Y-up metre frame
            if ref is None:
                ref = back
            diff_mm = np.linalg.norm(back - ref, axis=-1) * 1000.0
            motion_mm = np.linalg.norm(back - back[:1], axis=-1).max() * 1000.0
            f = summary["avatar_frame"]
            row = {"file": f"{oname}-{sname}", "units": f["units"], "up": f["up_axis"], "front": f["front_axis"],
                   "score": f["score"], "frames": summary["frames"], "max_diff_mm": float(diff_mm.max()),
                   "mean_diff_mm": float(diff_mm.mean()), "max_motion_mm": float(motion_mm),
                   "seconds": round(time.perf_counter() - t, 1)}
            rows.append(row)
            if verbose:
                print(f"{row['file']:14s} units {row['units']:3s} up {row['up']} front {row['front']} "
                      f"score {row['score']}  frames {row['frames']}  max diff {row['max_diff_mm']:.2e} mm  "
                      f"mean {row['mean_diff_mm']:.2e} mm  (largest motion {row['max_motion_mm']:.2f} mm)  "
                      f"{row['seconds']} s", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--out", default=None)
    ap.add_argument("--json", default=None, help="also write the rows here")
    a = ap.parse_args()
    rows = measure(a.frames, a.out)
    worst = max(r["max_diff_mm"] for r in rows)
    print(f"worst max difference over {len(rows)} files: {worst:.2e} mm")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
