"""Screenshots of viewer.html in a headless Chromium, for the README.

    python scripts/viewer_screenshots.py vfa-demo [--frames 0 40 55] [--docs docs]

Writes ``docs/viewer_frames.png`` (the textured avatar as the viewer draws it, lit, at three
frames, front and turned 35 degrees) and ``docs/viewer_page.png`` (the whole page, preview.mp4
seeked to the middle frame). Needs ``chromium`` (``apt-get install chromium``).
"""

from __future__ import annotations

import argparse
import io
import json
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from vfa.export.headless import HeadlessBrowser
from vfa.export.serve import ViewerServer


def _png(b: bytes) -> Image.Image:
    return Image.open(io.BytesIO(b)).convert("RGB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir")
    ap.add_argument("--frames", type=int, nargs=3, default=[0, 40, 55])
    ap.add_argument("--docs", default=str(Path(__file__).resolve().parents[1] / "docs"))
    ap.add_argument("--size", type=int, default=320)
    args = ap.parse_args()
    docs = Path(args.docs)
    tiles = []
    with ViewerServer(args.out_dir) as s, HeadlessBrowser() as b:
        for yaw in (0, 35):
            row = []
            for f in args.frames:
                b.open(f"{s.url}?frame={f}&size={args.size}&yaw={yaw}", args.size, args.size)
                assert b.wait_title() == "vfa-ready"
                st = json.loads(b.evaluate("document.getElementById('status').textContent"))
                img = _png(b.screenshot())
                ImageDraw.Draw(img).text((8, 6), f"frame {st['frame']}  ({st['frame'] / st['fps']:.2f} s)",
                                         fill=(235, 235, 235))
                row.append(np.asarray(img))
            tiles.append(np.concatenate(row, axis=1))
        Image.fromarray(np.concatenate(tiles, axis=0)).save(docs / "viewer_frames.png", optimize=True)
        b.open(s.url, 1280, 600)
        assert b.wait_title() == "vfa-ready"
        mid = args.frames[1]
        b.evaluate(f"""new Promise((ok) => {{ const v = document.getElementById('video');
            const go = () => {{ v.addEventListener('seeked', () => setTimeout(ok, 300), {{once: true}});
                               v.currentTime = ({mid} + 0.5) / {st['fps']}; }};
            if (v.readyState >= 1) go(); else v.addEventListener('loadedmetadata', go, {{once: true}}); }})""",
                   await_promise=True)
        _png(b.screenshot()).save(docs / "viewer_page.png", optimize=True)
    print(f"wrote {docs / 'viewer_frames.png'} and {docs / 'viewer_page.png'}")


if __name__ == "__main__":
    main()
