"""``vfa synth --out DIR``: a synthetic RGBD face world with ground truth, in the dataset layout."""

from __future__ import annotations

import argparse
from pathlib import Path

from vfa.commands._args import float_range, int_range

HELP = "write synthetic RGBD face clips with ground-truth meshes (train/test split by identity)"


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected I/N, like 0/4, got {text!r}") from None
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"needs 0 <= I < N, got {text!r}")
    return i, n


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="dataset root to write (<out>/<split>/<person>/...)")
    p.add_argument("--people", type=int_range(1, 100000), default=10,
                   help="identities in all, train + test (default 10)")
    p.add_argument("--clips-per-person", type=int_range(1, 10000), default=4,
                   help="clips per identity (default 4)")
    p.add_argument("--frames", type=int_range(1, 100000), default=64, help="frames per clip (default 64)")
    p.add_argument("--size", type=int_range(32, 2048, even=True), default=256,
                   help="crop width and height in pixels (default 256)")
    p.add_argument("--seed", type=int_range(0, 2**62), default=0, help="world seed (default 0)")
    p.add_argument("--test-people", type=int_range(0, 100000), default=None,
                   help="held-out identities for the test split (default: a fifth, >= 1 if people >= 2)")
    p.add_argument("--fps", type=float_range(1, 240, " frames per second"), default=30.0,
                   help="frame rate (default 30)")
    p.add_argument("--vertices", type=int_range(468, 200000), default=10000,
                   help="face surface density, about this many vertices (default 10000)")
    p.add_argument("--blink-every", type=float, nargs=2, metavar=("MIN_S", "MAX_S"), default=None,
                   help="seconds between blinks, drawn uniformly (default 2 6; shorter gives "
                        "training data more blinks)")
    p.add_argument("--expressive-per-s", type=float_range(0, 10, " events per second"), default=None,
                   metavar="RATE",
                   help="expressive events per second: 1-3 random expressions (smiles, puckers, brows, "
                        "winks, ...) rise and fall together within a clip (default 0, 0.5 with "
                        "--randomize; more gives training pairs more expression change)")
    p.add_argument("--head-motion", type=float_range(0, 10, ""), default=None, metavar="SCALE",
                   help="a factor on the head's pose ranges (default 1; 0: a still head, the expression "
                        "alone moves)")
    # vfa.synthetic.expressions.TRAJECTORY_STYLES, not imported here (0.3 s at every command's start)
    p.add_argument("--expressions", choices=("talking", "single"), default=None,
                   help="talking (default): speech, slow affect, blinks and --expressive-per-s events; "
                        "single: a neutral face making one expression at a time (jaw, smile, pucker, "
                        "brows, a blink or wink, ...), each from neutral and back")
    p.add_argument("--photos", default=None, metavar="DIR",
                   help="take the identities from the face photos in DIR (quality-filtered, split "
                        "train/test by person; written to OUT/photos.json); default: the two "
                        "bundled photos")
    p.add_argument("--test-fraction", type=float, default=0.2,
                   help="with --photos: about this fraction of the usable photos is held out (default 0.2)")
    p.add_argument("--randomize", action="store_true",
                   help="a random look per clip (framing, field of view, light, colour, sensor-like "
                        "depth noise and holes) and wider head motion and expressions")
    p.add_argument("--shard", type=_shard, default=(0, 1), metavar="I/N",
                   help="write only every N-th clip of the plan starting at I (run N processes, "
                        "I = 0..N-1, to use N cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from vfa.synthetic.clips import default_test_people, synthesize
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
    photos = None
    split_file = Path(args.out) / "photos.json"
    if args.photos is not None and split_file.is_file():
        from vfa.synthetic.photos import PhotoSplit

        # resuming: the world's identities stand on the split it was started with
        try:
            photos = PhotoSplit.read(split_file)
        except (ValueError, KeyError) as e:
            raise InputError(f"unreadable photo split ({e}); remove it to split anew", split_file) from None
        print(f"vfa synth: resuming with the photo split in {split_file} "
              f"({len(photos.train)} train, {len(photos.test)} test photos)")
    elif args.photos is not None:
        from vfa.synthetic.photos import split_photos

        if not 0.0 < args.test_fraction < 1.0:
            raise InputError(f"--test-fraction must be between 0 and 1, got {args.test_fraction}")
        try:
            photos = split_photos(args.photos, args.test_fraction if test_people else 0.0,
                                  min_test=1 if test_people else 0, progress=not args.quiet)
        except FileNotFoundError as e:
            raise InputError(str(e)) from None
        if not photos.train:
            raise InputError(f"{args.photos}: no usable face photo for the train split "
                             f"({len(photos.checks)} photos checked)")
        if test_people and not photos.test:
            raise InputError(f"{args.photos}: too few usable photos to hold any out for the test split "
                             f"(use --test-people 0)")
        print(f"vfa synth: {len(photos.train)} train and {len(photos.test)} test photos usable of "
              f"{len(photos.checks)} (see {args.out}/photos.json)")
    res = synthesize(args.out, args.people, args.clips_per_person, args.frames, size=args.size,
                     seed=args.seed, test_people=test_people, fps=args.fps,
                     n_vertices=args.vertices, progress=not args.quiet,
                     blink_interval_s=args.blink_every, photos=photos, randomize=args.randomize,
                     shard=args.shard, expressive_per_s=args.expressive_per_s,
                     head_motion=args.head_motion, style=args.expressions)
    print(f"vfa synth: {res['written']} clips written, {res['skipped']} already complete, "
          f"{res['clips']} in all, under {args.out}")
    return 0
