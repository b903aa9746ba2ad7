"""``vfa prepare CAPTURE... --out DIR``: real captures (RGBD or plain RGB video) as training clips."""

from __future__ import annotations

import argparse

from vfa.commands._args import int_range

HELP = "turn real captures (RGBD, or RGB video with estimated depth) into training clips of the dataset layout"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("captures", nargs="+", help="driving captures: Azure Kinect .mkv, Record3D .r3d, RGBD "
                                               "folders, clips, or plain RGB videos (depth estimated)")
    p.add_argument("--out", required=True, help="dataset root to write into (e.g. a vfa synth world)")
    p.add_argument("--split", default="train", help="the split to write (default train)")
    p.add_argument("--size", type=int_range(16, 1024), default=128,
                   help="face crop side in pixels, the network's size (default 128)")
    p.add_argument("--max-frames", type=int_range(1), default=None, help="at most this many frames per clip")
    p.add_argument("--stride", type=int_range(1), default=1, help="keep every N-th frame (default 1)")


def run(args: argparse.Namespace) -> int:
    import re
    import sys
    from pathlib import Path

    from vfa.data.prepare import prepare_clip
    from vfa.errors import InputError
    from vfa.outputs import check_out_dir

    check_out_dir(args.out)
    failed = []
    for path in args.captures:
        name = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(path).stem)[:80] or "clip"
        try:
            r = prepare_clip(path, args.out, person=f"real-{name}", clip="c000", size=args.size,
                             split=args.split, max_frames=args.max_frames, stride=args.stride, progress=True)
        except InputError as err:  # one bad capture does not stop the others
            if len(args.captures) == 1:
                raise
            print(f"vfa: error: {err}", file=sys.stderr)
            failed.append(path)
            continue
        print(f"{path}: {r['frames']} frames ({r['frames_without_face']} without a face left out), "
              f"depth {r['depth']}, {r['fps']:g} fps -> {args.out}/{args.split}/real-{name}")
    if failed:
        raise InputError(f"{len(failed)} of {len(args.captures)} captures not prepared (above)", args.out)
    return 0
