"""Peak memory of ``vfa animate`` against clip length: it must stay flat.

    python benchmarks/bench_animate_memory.py --seconds 30 300 [--checkpoint PATH] [--motion vfa]

Builds driving clips of the requested lengths (30 fps) by looping the bundled demo clip, runs
``vfa animate`` on each in a fresh process (``--no-preview`` unless ``--preview``) and prints
the peak resident memory (``ru_maxrss`` of the child) and the frames/s.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def make_clip(root: Path, seconds: float, fps: float = 30.0) -> Path:
    from vfa.commands.demo import demo_paths
    from vfa.data.layout import ClipWriter, iter_clip, read_meta
    from vfa.data.readers.clip import clip_ref_for

    _, demo_clip = demo_paths()
    ref = clip_ref_for(demo_clip)
    frames = list(iter_clip(ref))
    meta = read_meta(ref)
    n = int(round(seconds * fps))
    with ClipWriter(root, "test", "loop", f"s{int(seconds)}", fps=fps, K=meta["K"]) as w:
        for i in range(n):
            k = i % (2 * len(frames) - 2)  # ping-pong keeps the motion continuous
            f = frames[k if k < len(frames) else 2 * len(frames) - 2 - k]
            w.write(f.color, f.depth)
    return root / "test" / "loop" / "color" / f"s{int(seconds)}.mp4"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, nargs="+", default=[30.0, 300.0])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--motion", default="vfa")
    ap.add_argument("--preview", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    from vfa.commands.demo import demo_paths

    avatar, _ = demo_paths()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for seconds in args.seconds:
            clip = make_clip(tmp / "clips", seconds)
            cmd = [sys.executable, "-m", "vfa.cli", "animate", "--avatar", str(avatar), "--driving",
                   str(clip), "--out", str(tmp / f"out{int(seconds)}"), "--motion", args.motion,
                   "--threads", str(args.threads)]
            if args.checkpoint:
                cmd += ["--checkpoint", args.checkpoint]
            if not args.preview:
                cmd.append("--no-preview")
            before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
            summary = json.loads((tmp / f"out{int(seconds)}" / "summary.json").read_text())
            note = "" if peak_mb * 1024 > before else " (peak not above an earlier run's)"
            print(f"clip {seconds:6.0f} s ({summary['frames']} frames): peak RSS {peak_mb:7.1f} MB{note}, "
                  f"{summary['frames_per_second']:.2f} frames/s, wall {wall:.0f} s")


if __name__ == "__main__":
    main()
