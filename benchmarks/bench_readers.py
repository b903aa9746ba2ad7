"""Reader / dataset-layout speed figures (printed, never asserted).

    python benchmarks/bench_readers.py [--frames 150]

- dataset clips (256x256): ClipWriter frames/s, iter_clip frames/s, read_frames latency of a
  random training pair, bytes per frame;
- Azure Kinect: stream open (calibration + ray/undistortion tables) and per-frame decode +
  undistort + registration on the real recording in ../shared/data/azure-kinect when present.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from vfa.data import layout
from vfa.data.rgbd_io import open_rgbd

REAL_MKV = Path(__file__).resolve().parents[2] / "shared" / "data" / "azure-kinect" / "recording.mkv"


def _face_like(i, rng):
    yy, xx = np.mgrid[0:256, 0:256]
    inside = ((xx - 128 - 10 * np.sin(i / 9)) / 80) ** 2 + ((yy - 128) / 105) ** 2 < 1
    color = np.zeros((256, 256, 3), np.uint8)
    tex = np.stack([150 + 50 * np.sin(xx / 7 + i / 5), 110 + 40 * np.cos(yy / 9), 90 + 20 * np.sin((xx + yy) / 13)], -1)
    color[inside] = tex[inside].astype(np.uint8)
    depth = np.where(inside, 0.6 + 0.02 * np.cos(xx / 40) + rng.normal(0, 5e-4, inside.shape), 0).astype(np.float32)
    return color, depth


def bench_layout(n):
    rng = np.random.default_rng(0)
    frames = [_face_like(i, rng) for i in range(n)]
    with tempfile.TemporaryDirectory() as root:
        t = time.perf_counter()
        with layout.ClipWriter(root, "train", "p0", "c0", 30, layout.nominal_K(256, 256)) as w:
            for c, d in frames:
                w.write(c, d)
        t_write = time.perf_counter() - t
        ref = w.ref
        size = ref.color_path.stat().st_size + ref.depth_path.stat().st_size
        t = time.perf_counter()
        k = sum(1 for _ in layout.iter_clip(ref))
        t_iter = time.perf_counter() - t
        pairs = [sorted(rng.choice(n, 2, replace=False).tolist()) for _ in range(20)]
        t = time.perf_counter()
        for p in pairs:
            layout.read_frames(ref, p)
        t_pair = (time.perf_counter() - t) / len(pairs)
    print(f"layout 256x256, {n} frames: write {n / t_write:.0f} frames/s, iter_clip "
          f"{k / t_iter:.0f} frames/s, read_frames(pair) {1e3 * t_pair:.1f} ms, "
          f"{size / n / 1024:.1f} KiB/frame (color+depth)")


def bench_azure():
    if not REAL_MKV.is_file():
        print("azure kinect: recording absent, skipped")
        return
    t = time.perf_counter()
    s = open_rgbd(REAL_MKV)
    t_open = time.perf_counter() - t
    reps = 5
    t = time.perf_counter()
    for _ in range(reps):
        for f in s:
            pass
    t_frame = (time.perf_counter() - t) / reps
    raw = np.full((576, 640), 1000, np.uint16)
    t = time.perf_counter()
    for _ in range(reps):
        s.registration(raw)
    t_reg = (time.perf_counter() - t) / reps
    print(f"azure kinect {s.color_mode}/{s.depth_mode}: open {1e3 * t_open:.0f} ms, per frame "
          f"(demux + MJPEG + undistort + register) {1e3 * t_frame:.0f} ms, registration alone "
          f"{1e3 * t_reg:.0f} ms")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=150, help="frames in the layout clip")
    args = ap.parse_args()
    bench_layout(args.frames)
    bench_azure()
