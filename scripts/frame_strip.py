"""A picture of a few frames of a preview video, stacked (for the README).

    python scripts/frame_strip.py vfa-demo/preview.mp4 docs/demo_strip.png --frames 0 15 30 45 59
"""

from __future__ import annotations

import argparse

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("video")
    ap.add_argument("out")
    ap.add_argument("--frames", type=int, nargs="+", default=[0, 15, 30, 45])
    ap.add_argument("--scale", type=float, default=0.75)
    args = ap.parse_args()
    import av
    from PIL import Image

    want = set(args.frames)
    got = {}
    with av.open(args.video) as c:
        for i, f in enumerate(c.decode(video=0)):
            if i in want:
                got[i] = f.to_ndarray(format="rgb24")
    rows = [got[i] for i in args.frames if i in got]
    if not rows:
        raise SystemExit(f"{args.video}: none of frames {args.frames} exist")
    img = Image.fromarray(np.concatenate(rows, axis=0))
    img = img.resize((int(img.width * args.scale), int(img.height * args.scale)), Image.LANCZOS)
    img.save(args.out)
    print(f"wrote {args.out} ({len(rows)} frames)")


if __name__ == "__main__":
    main()
