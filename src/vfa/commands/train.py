"""``vfa train --config CFG --data DIR --out runs/``: train the RGBD animation network.

One process on CPU or GPU; several with ``torchrun --nproc_per_node N -m vfa.cli train ...``
(or ``torchrun ... $(which vfa) train ...``), multi-node as torchrun arranges it. Options given
on the command line override the config file; ``--set key=value`` overrides any config option.
"""

from __future__ import annotations

import argparse

HELP = "train the RGBD animation network (stage 'generator') or distil the dense flow ('flow')"


def _pos_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _pos_float(text: str) -> float:
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {v}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="training config (.json / .yaml); defaults when omitted")
    p.add_argument("--data", nargs="+", help="training data: dataset roots (DESIGN layout, e.g. vfa synth "
                                             "or vfa prepare output), RGBD folders or RGB videos; several "
                                             "folders train on their clips together (overrides the config's 'data')")
    p.add_argument("--out", default="runs", help="parent of the numbered run directories "
                                                 "(default runs/)")
    p.add_argument("--resume", help="checkpoint file or run directory to continue exactly")
    p.add_argument("--model", help="model preset: tiny-64, small-128, paper-256 (VFA), or a baseline: "
                                   "fomm-64, fomm-128, osfv-64, osfv-128, dagan-64, dagan-128")
    p.add_argument("--stage", choices=["generator", "flow"], help="what to train")
    p.add_argument("--init", help="start weights (stage 'flow': the trained generator)")
    p.add_argument("--steps", type=_pos_int, help="total optimizer steps")
    p.add_argument("--batch-size", type=_pos_int, help="micro-batch per process")
    p.add_argument("--grad-accum", type=_pos_int, help="micro-batches per optimizer step")
    p.add_argument("--lr", type=_pos_float, help="Adam learning rate")
    p.add_argument("--precision", choices=["auto", "fp32", "bf16", "fp16"],
                   help="auto: fp32 on CPU, bf16 (else fp16) on GPU")
    p.add_argument("--depth-scale-m", type=_pos_float,
                   help="RGBD folders: metres per depth unit (default: the folder's meta.json, "
                        "TUM's 1/5000, else 0.001 = mm), as vfa animate reads them")
    p.add_argument("--device", help="cpu, cuda, cuda:N (default: the local GPU, else CPU)")
    p.add_argument("--ckpt-every", type=_pos_int, help="steps between checkpoints")
    p.add_argument("--workers", type=int, help="DataLoader worker processes")
    p.add_argument("--seed", type=int, help="random seed")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config option (value parsed as JSON), repeatable")
    p.add_argument("--dry-run", action="store_true",
                   help="resolve the config, check data and model, print the plan, write nothing")


def run(args: argparse.Namespace) -> int:
    import json

    from vfa.training.config import TrainConfig
    from vfa.outputs import check_out_dir
    from vfa.training.trainer import Trainer, load_checkpoint, resolve_resume

    if args.resume:  # the run continues in the checkpoint's run directory
        check_out_dir(resolve_resume(args.resume).parent)
    else:
        check_out_dir(args.out)  # before any work
    if args.config:
        cfg = TrainConfig.load(args.config)
    elif args.resume:
        cfg = TrainConfig.from_dict(load_checkpoint(resolve_resume(args.resume))["train_config"])
    else:
        cfg = TrainConfig()
    data = args.data if not args.data or len(args.data) > 1 else args.data[0]
    over = {"data": data, "model": args.model, "stage": args.stage, "init": args.init,
            "steps": args.steps, "batch_size": args.batch_size, "grad_accum": args.grad_accum,
            "lr": args.lr, "precision": args.precision, "depth_scale_m": args.depth_scale_m,
            "ckpt_every": args.ckpt_every, "num_workers": args.workers, "seed": args.seed}
    cfg = cfg.replace(**{k: v for k, v in over.items() if v is not None}).apply_overrides(args.set)
    trainer = Trainer(cfg, out_dir=args.out, resume=args.resume, device=args.device)
    try:
        if args.dry_run:
            summary = trainer.setup(dry_run=True)
            from pathlib import Path

            from vfa.training.trainer import next_run_dir

            where = (resolve_resume(args.resume).parent.parent if args.resume
                     else next_run_dir(Path(args.out), trainer.describe()))
            if trainer.rank == 0:
                print(json.dumps({"run_dir": str(where), "config": cfg.to_dict(),
                                  "summary": summary}, indent=1))
            return 0
        result = trainer.run()
    finally:
        trainer.close()
    return 130 if result["interrupted"] else 0
