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
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from vfa.commands._args import float_range, int_range

HELP = "score checkpoints on held-out clips: same-identity reconstruction (L1, LPIPS, AKD, AED, CSIM, depth, FID)"

OUTPUT_NAMES = ("evaluation.md", "evaluation.csv", "evaluation.json", "evaluation.png")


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
                        "motion, the floor)")
    p.add_argument("--size", type=int_range(8), default=None,
                   help="frame size of the 'still' row without --checkpoint (default 128)")
    p.add_argument("--split", default="test", help="dataset-layout split (default test)")
    p.add_argument("--out", default="runs/evaluate",
                   help="folder for evaluation.md/.csv/.json/.png (default runs/evaluate)")
    p.add_argument("--max-clips", type=int_range(1), help="evaluate the first N clips only")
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


def load_model(path):
    """A model with the network's forward contract from any checkpoint the project reads
    (:func:`vfa.animation.persist.load_pretrained`)."""
    from vfa.animation.persist import load_pretrained

    return load_pretrained(path)


def run(args: argparse.Namespace) -> int:
    import json

    from vfa.errors import InputError
    from vfa.evaluation.reconstruction import EvalOptions, csv_text, evaluate_models, find_eval_clips, table
    from vfa.outputs import OutputSet, check_out_dir

    check_out_dir(args.out)  # before any work
    if not args.checkpoint and not args.still:
        raise InputError("nothing to evaluate: give --checkpoint (repeatable) and/or --still")
    if args.name and len(args.name) != len(args.checkpoint):
        raise InputError(f"{len(args.name)} --name for {len(args.checkpoint)} --checkpoint")
    if bool(args.lpips_weights) != bool(args.lpips_backbone):
        given = args.lpips_weights or args.lpips_backbone
        raise InputError("LPIPS needs both --lpips-weights (linear layers) and --lpips-backbone "
                         "(AlexNet/VGG16)", given)
    find_eval_clips(args.data, args.split, args.depth_scale_m)  # bad data: the error before loading anything
    names = args.name or [str(c) for c in args.checkpoint]
    if len(set(names)) != len(names):
        raise InputError("two rows would have the same name; give --name for each --checkpoint")
    models = {n: load_model(c) for n, c in zip(names, args.checkpoint)}
    if args.still:
        from vfa.evaluation.reconstruction import StillModel

        if "still" in models:
            raise InputError("--still adds a row named 'still'; give the checkpoint another --name")
        first = next(iter(models.values()), None)
        size = args.size or (first.config.size if first is not None else 128)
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
    text = table(report)
    with OutputSet(args.out, OUTPUT_NAMES) as o:
        (o.dir / "evaluation.md").write_text(text + "\n")
        (o.dir / "evaluation.csv").write_text(csv_text(report))
        (o.dir / "evaluation.json").write_text(json.dumps(report, indent=1))
        if preview:
            from PIL import Image

            from vfa.evaluation.reconstruction import preview_image

            Image.fromarray(preview_image(preview)).save(o.dir / "evaluation.png")
        o.commit()
    print(text)
    print(f"\nwritten: {', '.join(str(Path(args.out) / n) for n in OUTPUT_NAMES)}")
    return 0
