"""A picture of a few frames of one or more preview videos, stacked (for the README).

    python scripts/frame_strip.py vfa-demo/preview.mp4 docs/demo_strip.png --frames 0 15 30 45 59
    python scripts/frame_strip.py a/preview.mp4 b/preview.mp4 docs/strip.png --at 0 0.333 0.667 1

``--frames`` picks frame indices; ``--at`` picks positions as fractions of each video's length
(0: the first frame, 1: the last), so that clips of different lengths give the same rows.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np


def _frame_count(path: str) -> int:
    """Frames in the video: the container's count, or a decoding pass where it has none."""
    import av

    with av.open(path) as c:
        n = c.streams.video[0].frames
        return n if n > 0 else sum(1 for _ in c.decode(video=0))


def _frames(path: str, want: list[int]) -> list[np.ndarray]:
    """Frames ``want`` (indices, in that order; those past the end left out), decoding once and
    keeping only those (a 1000-frame preview is most of a gigabyte as arrays)."""
    import av

    keep = set(want)
    got = {}
    with av.open(path) as c:
        for i, f in enumerate(c.decode(video=0)):
            if i in keep:
                got[i] = f.to_ndarray(format="rgb24")
    return [got[i] for i in want if i in got]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("videos", nargs="+", help="preview videos, then the output picture")
    pick = ap.add_mutually_exclusive_group()
    pick.add_argument("--frames", type=int, nargs="+", help="frame indices (default 0 15 30 45)")
    pick.add_argument("--at", type=float, nargs="+", help="fractions of each video's length, 0..1")
    ap.add_argument("--scale", type=float, default=0.75)
    args = ap.parse_args()
    if len(args.videos) < 2:
        ap.error("give at least one video and the output picture")
    *videos, out = args.videos
    if args.at is not None and any(not 0 <= a <= 1 for a in args.at):
        sys.exit(f"--at: fractions must lie in [0, 1], got {args.at}")
    from PIL import Image

    rows = []
    for path in videos:
        try:
            n = _frame_count(path)
            if args.at is not None:
                want = [round(a * (n - 1)) for a in args.at]
            else:
                want = args.frames or [0, 15, 30, 45]
            got = _frames(path, want)
        except Exception as e:  # noqa: BLE001 - one line for the user, whatever PyAV raised
            sys.exit(f"{path}: cannot read the video ({e})")
        if not got:
            sys.exit(f"{path}: none of frames {want} exist ({n} frames)")
        rows += got
    if len({r.shape for r in rows}) > 1:
        sys.exit("the videos' frames differ in size: " + ", ".join(sorted({str(r.shape[:2]) for r in rows})))
    img = Image.fromarray(np.concatenate(rows, axis=0))
    img = img.resize((int(img.width * args.scale), int(img.height * args.scale)), Image.LANCZOS)
    tmp = out + ".tmp.png"
    img.save(tmp)
    os.replace(tmp, out)
    print(f"wrote {out} ({len(rows)} frames)")


if __name__ == "__main__":
    main()
