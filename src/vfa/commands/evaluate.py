"""``vfa evaluate --data DIR --checkpoint CKPT [--checkpoint CKPT2 ...]``: same-identity
reconstruction on held-out clips (the paper's Table 1), one table row per checkpoint.

Prints the table and writes ``evaluation.md``, ``evaluation.csv``, ``evaluation.json`` and
``evaluation.png`` (the first clip's first driving frames, then each model's reconstruction, color
and depth) into ``--out`` (all or nothing). See :mod:`vfa.evaluation.reconstruction` for what is measured.
LPIPS and FID need their networks' weights (nothing is downloaded): ``--lpips-weights`` (the lpips
package's ``weights/v0.1/alex.pth`` or ``vgg.pth``) with ``--lpips-backbone`` (torchvision's
``alexnet-owt-7be5be79.pth`` or ``vgg16-397923af.pth``), ``--fid-weights`` (pytorch-fid's
``pt_inception-2015-12-05-6726825d.pth``), or the environment variables ``VFA_LPIPS_WEIGHTS``,
``VFA_LPIPS_BACKBONE``, ``VFA_FID_WEIGHTS``. Without them both are reported as not measured.

``vfa evaluate --cross ...``: cross-identity motion retargeting instead (the paper's Table 2): each
source clip's frame 0 driven by clips of other identities (:mod:`vfa.evaluation.cross_identity`),
one row per checkpoint with video FID (only with ``--video-fid-weights``: kenshohara's
``resnext-101-kinetics.pth``, or ``VFA_VIDEO_FID_WEIGHTS``), identity kept (CSIM to the source) and
motion transferred (pose / expression agreement with the driving frame); ``--still`` adds the rows
``still`` (source frame) and ``driving copy`` (driving frame). Writes ``cross_identity.md/.csv/.json/.png``
into ``--out`` (Table 1's files there are left alone).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from vfa.commands._args import float_range, int_range

HELP = ("score checkpoints on held-out clips: same-identity reconstruction (L1, LPIPS, AKD, AED, CSIM, "
        "depth, FID) or, with --cross, cross-identity retargeting (video FID, identity, motion)")

OUTPUT_NAMES = ("evaluation.md", "evaluation.csv", "evaluation.json", "evaluation.png")
CROSS_OUTPUT_NAMES = ("cross_identity.md", "cross_identity.csv", "cross_identity.json", "cross_identity.png")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True,
                   help="held-out data: dataset root (DESIGN layout; its --split is used), RGBD "
                        "folders or RGB videos / frame folders")
    p.add_argument("--checkpoint", action="append", default=[], metavar="CKPT",
                   help="model to score (model.safetensors / its folder / trainer checkpoint); "
                        "repeat for one table row each")
    p.add_argument("--name", action="append", default=[],
                   help="row label of each --checkpoint, in order (default: its path)")
    p.add_argument("--still", action="store_true",
                   help="add the row 'still': the source frame itself as every reconstruction (no "
                        "motion, the floor); with --cross also 'driving copy' (the driving frame: "
                        "all motion, none of the source's identity)")
    p.add_argument("--size", type=int_range(8), default=None,
                   help="frame size of the 'still' row without --checkpoint (default 128)")
    p.add_argument("--split", default="test", help="dataset-layout split (default test)")
    p.add_argument("--out", default="runs/evaluate",
                   help="folder for evaluation.md/.csv/.json/.png (default runs/evaluate)")
    p.add_argument("--max-clips", type=int_range(1),
                   help="evaluate the first N clips only (--cross: the first N as sources)")
    p.add_argument("--max-frames", type=int_range(1),
                   help="driving frames per clip at most (after the source frame 0)")
    p.add_argument("--frame-step", type=int_range(1), default=1,
                   help="use every N-th driving frame (default 1)")
    p.add_argument("--batch-size", type=int_range(1), default=8, help="driving frames per forward")
    p.add_argument("--depth-scale-m", type=float_range(1e-9, 1e3), default=None,
                   help="RGBD folders: metres per depth unit (default: the folder's meta.json, TUM's "
                        "1/5000, else 0.001 = mm), as vfa animate and vfa train read them")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:N (default: cpu)")
    p.add_argument("--lpips-weights", default=os.environ.get("VFA_LPIPS_WEIGHTS"),
                   help="LPIPS v0.1 linear layers (lpips' alex.pth / vgg.pth); env VFA_LPIPS_WEIGHTS")
    p.add_argument("--lpips-backbone", default=os.environ.get("VFA_LPIPS_BACKBONE"),
                   help="torchvision AlexNet or VGG16 ImageNet weights (which one is read from the "
                        "file); env VFA_LPIPS_BACKBONE")
    p.add_argument("--fid-weights", default=os.environ.get("VFA_FID_WEIGHTS"),
                   help="pytorch-fid's pt_inception-2015-12-05 weights; env VFA_FID_WEIGHTS")
    p.add_argument("--no-faces", action="store_true", help="skip AKD/AED/CSIM (dlib)")
    p.add_argument("--akd-landmarks", choices=["dlib", "mediapipe"], default="dlib",
                   help="landmarks of AKD: dlib's 68 points (default; FAN's layout, as the paper) "
                        "or MediaPipe FaceMesh's 468")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    g = p.add_argument_group("cross-identity retargeting (--cross; the paper's Table 2)")
    g.add_argument("--cross", action="store_true",
                   help="drive each source clip's frame 0 with clips of OTHER identities (person "
                        "folders of the dataset layout; other formats: each clip its own) instead of "
                        "reconstructing its own clip; --max-clips caps the source clips; LPIPS and "
                        "image FID do not apply (no ground truth) and their weights are not read")
    g.add_argument("--pairs-per-source", type=int_range(1), default=1,
                   help="driving clips per source clip, drawn from the other identities (default 1)")
    g.add_argument("--seed", type=int, default=0, help="seed of the pairing (default 0)")
    g.add_argument("--video-fid-weights", default=os.environ.get("VFA_VIDEO_FID_WEIGHTS"),
                   help="video FID's 3D ResNeXt-101: kenshohara/3D-ResNets-PyTorch's "
                        "resnext-101-kinetics.pth (or safetensors in its key layout); env "
                        "VFA_VIDEO_FID_WEIGHTS; without it video FID is not measured")
    g.add_argument("--video-frames", type=int_range(16), default=32,
                   help="frames of each video for video FID, its middle ones (default 32, the paper)")


def load_model(path):
    """A model with the network's forward contract from any checkpoint the project reads
    (:func:`vfa.animation.persist.load_pretrained`)."""
    from vfa.animation.persist import load_pretrained

    return load_pretrained(path)


def run(args: argparse.Namespace) -> int:
    from vfa.errors import InputError
    from vfa.evaluation.reconstruction import EvalOptions, csv_text, evaluate_models, find_eval_clips, table
    from vfa.outputs import check_out_dir

    check_out_dir(args.out)  # before any work
    if args.cross:
        return run_cross(args)
    _check_rows(args)
    if bool(args.lpips_weights) != bool(args.lpips_backbone):
        given = args.lpips_weights or args.lpips_backbone
        raise InputError("LPIPS needs both --lpips-weights (linear layers) and --lpips-backbone "
                         "(AlexNet/VGG16)", given)
    find_eval_clips(args.data, args.split, args.depth_scale_m)  # bad data: the error before loading anything
    names = _names(args)
    models = {n: load_model(c) for n, c in zip(names, args.checkpoint)}
    if args.still:
        from vfa.evaluation.reconstruction import StillModel

        if "still" in models:
            raise InputError("--still adds a row named 'still'; give the checkpoint another --name")
        size = _still_size(args, models)
        models["still"] = StillModel(size)
    lpips = fid = None
    if args.lpips_weights:
        from vfa.evaluation.lpips import load_lpips

        lpips = load_lpips(args.lpips_weights, args.lpips_backbone)
    if args.fid_weights:
        from vfa.evaluation.fid import load_fid_inception

        fid = load_fid_inception(args.fid_weights)
    opts = EvalOptions(split=args.split, max_clips=args.max_clips, max_frames=args.max_frames,
                       frame_step=args.frame_step, batch_size=args.batch_size,
                       depth_scale_m=args.depth_scale_m, faces=not args.no_faces,
                       akd_landmarks=args.akd_landmarks,
                       device=args.device or "cpu")
    preview: dict = {}
    report = evaluate_models(models, args.data, opts, lpips=lpips, fid=fid,
                             progress=not args.no_progress, preview=preview)
    report["checkpoints"] = dict(zip(names, map(str, args.checkpoint)))
    return _write(args.out, OUTPUT_NAMES, table(report), csv_text(report), report, preview)


def _check_rows(args) -> None:
    """Something to evaluate, and one ``--name`` per ``--checkpoint`` when names are given."""
    from vfa.errors import InputError

    if not args.checkpoint and not args.still:
        raise InputError("nothing to evaluate: give --checkpoint (repeatable) and/or --still")
    if args.name and len(args.name) != len(args.checkpoint):
        raise InputError(f"{len(args.name)} --name for {len(args.checkpoint)} --checkpoint")


def _still_size(args, models: dict) -> int:
    """Frame size of the rows ``--still`` adds: ``--size``, else the first checkpoint's, else 128."""
    first = next(iter(models.values()), None)
    return args.size or (first.config.size if first is not None else 128)


def _write(out, names: tuple, text: str, csv: str, report: dict, preview: dict) -> int:
    """The table as ``names`` (.md, .csv, .json, .png in that order) into ``out``, as one unit;
    prints the table and where it went."""
    import json

    from vfa.outputs import OutputSet

    md, csv_name, js, png = names
    with OutputSet(out, names) as o:
        (o.dir / md).write_text(text + "\n")
        (o.dir / csv_name).write_text(csv)
        (o.dir / js).write_text(json.dumps(report, indent=1))
        if preview:
            from PIL import Image

            from vfa.evaluation.reconstruction import preview_image

            Image.fromarray(preview_image(preview)).save(o.dir / png)
        o.commit()
    print(text)
    print(f"\nwritten: {', '.join(str(Path(out) / n) for n in names)}")
    return 0


def _names(args) -> list[str]:
    """Row names of the ``--checkpoint``s (``--name`` or the paths), checked to differ."""
    from vfa.errors import InputError

    names = args.name or [str(c) for c in args.checkpoint]
    if len(set(names)) != len(names):
        raise InputError("two rows would have the same name; give --name for each --checkpoint")
    return names


def run_cross(args: argparse.Namespace) -> int:
    """``vfa evaluate --cross``: the cross-identity table (module docstring)."""
    from vfa.errors import InputError
    from vfa.evaluation.cross_identity import (CrossOptions, DrivingCopy, StillModel, clip_identity,
                                               csv_text, evaluate_cross, make_pairs, table)
    from vfa.evaluation.reconstruction import find_eval_clips

    _check_rows(args)
    # bad data and a single identity: the error before loading anything
    clips, _ = find_eval_clips(args.data, args.split, args.depth_scale_m)
    make_pairs([clip_identity(c) for c in clips], args.pairs_per_source, args.seed, args.max_clips,
               args.data)
    names = _names(args)
    fid = None
    if args.video_fid_weights:
        from vfa.evaluation.video_fid import load_video_fid

        fid = load_video_fid(args.video_fid_weights)
    models = {n: load_model(c) for n, c in zip(names, args.checkpoint)}
    if args.still:
        for extra in ("still", "driving copy"):
            if extra in models:
                raise InputError("--still adds rows named 'still' and 'driving copy'; give the "
                                 "checkpoint another --name")
        size = _still_size(args, models)
        models["still"] = StillModel(size)
        models["driving copy"] = DrivingCopy(size)
    opts = CrossOptions(split=args.split, pairs_per_source=args.pairs_per_source, seed=args.seed,
                        max_sources=args.max_clips, max_frames=args.max_frames,
                        frame_step=args.frame_step, batch_size=args.batch_size,
                        video_frames=args.video_frames, depth_scale_m=args.depth_scale_m,
                        faces=not args.no_faces, device=args.device or "cpu")
    preview: dict = {}
    report = evaluate_cross(models, args.data, opts, video_fid=fid, progress=not args.no_progress,
                            preview=preview)
    report["checkpoints"] = dict(zip(names, map(str, args.checkpoint)))
    return _write(args.out, CROSS_OUTPUT_NAMES, table(report), csv_text(report), report, preview)
