"""scripts/frame_strip.py: the README's frame strips from preview videos."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "frame_strip.py"


def _video(path, n, value_of):
    import av

    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=10)
        s.width, s.height, s.pix_fmt = 32, 16, "yuv420p"
        s.options = {"crf": "0"}
        for i in range(n):
            img = np.full((16, 32, 3), value_of(i), np.uint8)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def _run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True)


def test_fractions_pick_the_same_rows_from_clips_of_any_length(tmp_path):
    from PIL import Image

    a, b = tmp_path / "a.mp4", tmp_path / "b.mp4"
    _video(a, 5, lambda i: 40 * i)        # frames 0..4: 0, 40, 80, 120, 160
    _video(b, 9, lambda i: 20 * i + 10)   # frames 0..8: 10, 30, ..., 170
    out = tmp_path / "strip.png"
    r = _run(a, b, out, "--at", 0, 0.5, 1, "--scale", 1)
    assert r.returncode == 0, r.stderr
    img = np.asarray(Image.open(out).convert("L"), dtype=float)
    assert img.shape == (6 * 16, 32)
    rows = img.reshape(6, 16, 32).mean(axis=(1, 2))
    # a: frames 0, 2, 4; b: frames 0, 4, 8 (the grey levels, within video compression)
    assert np.allclose(rows, [0, 80, 160, 10, 90, 170], atol=4)
    assert not list(tmp_path.glob("*.tmp.png"))


def test_frame_indices_and_errors(tmp_path):
    a = tmp_path / "a.mp4"
    _video(a, 4, lambda i: 50 * i)
    out = tmp_path / "s.png"
    assert _run(a, out, "--frames", 1, 3).returncode == 0
    r = _run(a, out, "--frames", 7, 9)
    assert r.returncode != 0 and "none of frames [7, 9] exist (4 frames)" in r.stderr
    assert "Traceback" not in r.stderr
    r = _run(a, out, "--at", 1.5)
    assert r.returncode != 0 and "--at: fractions must lie in [0, 1]" in r.stderr
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video")
    r = _run(bad, out)
    assert r.returncode != 0 and r.stderr.startswith(f"{bad}: cannot read the video") and "Traceback" not in r.stderr
