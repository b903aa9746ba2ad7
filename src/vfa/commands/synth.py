"""``vfa synth --out DIR``: a synthetic RGBD face world with ground truth, in the dataset layout."""

from __future__ import annotations

import argparse

HELP = "write synthetic RGBD face clips with ground-truth meshes (train/test split by identity)"


def _int_in(lo: int, hi: int, even: bool = False):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be between {lo} and {hi}, got {value}")
        if even and value % 2:
            raise argparse.ArgumentTypeError(f"must be even (H.264 colour), got {value}")
        return value

    return parse


def _fps(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 1.0 <= value <= 240.0:
        raise argparse.ArgumentTypeError(f"must be between 1 and 240 frames per second, got {value}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="dataset root to write (<out>/<split>/<person>/...)")
    p.add_argument("--people", type=_int_in(1, 100000), default=10,
                   help="identities in all, train + test (default 10)")
    p.add_argument("--clips-per-person", type=_int_in(1, 10000), default=4,
                   help="clips per identity (default 4)")
    p.add_argument("--frames", type=_int_in(1, 100000), default=64, help="frames per clip (default 64)")
    p.add_argument("--size", type=_int_in(32, 2048, even=True), default=256,
                   help="crop width and height in pixels (default 256)")
    p.add_argument("--seed", type=_int_in(0, 2**62), default=0, help="world seed (default 0)")
    p.add_argument("--test-people", type=_int_in(0, 100000), default=None,
                   help="held-out identities for the test split (default: a fifth, >= 1 if people >= 2)")
    p.add_argument("--fps", type=_fps, default=30.0, help="frame rate (default 30)")
    p.add_argument("--vertices", type=_int_in(468, 200000), default=10000,
                   help="face surface density, about this many vertices (default 10000)")
    p.add_argument("--blink-every", type=float, nargs=2, metavar=("MIN_S", "MAX_S"), default=None,
                   help="seconds between blinks, drawn uniformly (default 2 6; shorter gives "
                        "training data more blinks)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from vfa.data.synthetic.clips import default_test_people, synthesize
    from vfa.errors import InputError
    from vfa.outputs import check_out_dir

    check_out_dir(args.out)  # before any work
    test_people = default_test_people(args.people) if args.test_people is None else args.test_people
    if test_people > args.people:
        raise InputError(f"--test-people ({test_people}) cannot exceed --people ({args.people})")
    if args.blink_every is not None:
        lo, hi = args.blink_every
        if not 0.2 <= lo <= hi:
            raise InputError(f"--blink-every needs 0.2 <= MIN_S <= MAX_S seconds, got {lo} {hi}")
    res = synthesize(args.out, args.people, args.clips_per_person, args.frames, size=args.size,
                     seed=args.seed, test_people=test_people, fps=args.fps,
                     n_vertices=args.vertices, progress=not args.quiet,
                     blink_interval_s=args.blink_every)
    print(f"vfa synth: {res['written']} clips written, {res['skipped']} already complete, "
          f"{res['clips']} in all, under {args.out}")
    return 0
