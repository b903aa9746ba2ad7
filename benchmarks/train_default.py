"""Train the default ``small-128`` checkpoint on the synthetic world and measure it.

    python benchmarks/train_default.py gen   --data runs/synth128            # vfa synth
    python benchmarks/train_default.py train --data runs/synth128 --out runs/default --steps 3000
    python benchmarks/train_default.py train ... --init <model> --set lambda_flow=10 [--set ...]
    python benchmarks/train_default.py eval  --data runs/synth128 --model runs/default/<run>/...

``train`` resumes the newest run under ``--out`` when there is one (so it can be stopped and
started again). ``eval`` reports, on the held-out ``test`` split (identities never seen in
training), for pairs (source = frame 0, driving = every ``--stride``-th later frame):

- color L1 in 0..255 levels (mean over pixels and RGB) and depth L1 in normalised depth units
  (the network's [-1, 1] channel) and in millimetres over pixels that are foreground in the
  driving frame, for the model (``rgbd`` clamped to [-1, 1]) and for the no-motion baseline
  (output = source);
- ``dense_*``: the same for the dense flow generator's own frame (``m * warp(S, Phi) + (1-m) *
  inpaint``, what stage ``flow`` distils), and ``dense_vs_generator_l1`` against the generator;
- ``flow_epe_px`` / ``base_flow_epe_px``: for clips with ground truth, the mean end-point error
  in pixels of the dense flow ``Phi`` (what the retargeter consumes) against the exact flow
  (:mod:`vfa.data.correspondence`, pixels visible in both frames), and of no motion;
- with ``--checkpoints RUN_DIR``, the same for every checkpoint of a run: the training curve.

Figures are printed as JSON lines; nothing here asserts.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch


def cmd_gen(a):
    if Path(a.data).is_dir() and any(Path(a.data).iterdir()):
        print(f"{a.data} exists: vfa synth completes missing clips only", file=sys.stderr)
    subprocess.run(["vfa", "synth", "--out", a.data, "--people", str(a.people),
                    "--clips-per-person", str(a.clips), "--frames", str(a.frames), "--size",
                    str(a.size), "--test-people", str(a.test_people), "--seed", str(a.seed)],
                   check=True)


def cmd_train(a):
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer, list_checkpoints

    out = Path(a.out)
    runs = sorted(p for p in out.glob("0*") if list_checkpoints(p)) if out.is_dir() else []
    cfg = TrainConfig.of(model="small-128", stage=a.stage, init=a.init, data=a.data, split="train",
                      batch_size=a.batch,
                      steps=a.steps, lr=a.lr, ckpt_every=a.ckpt_every, log_every=10,
                      image_every=a.ckpt_every, pairs_per_clip=16, seed=a.seed,
                      num_workers=a.workers, keep_checkpoints=40, desc=f"small-128-synth-{a.stage}",
                      lr_schedule=a.schedule, lr_decay_start=a.decay_start)
    cfg = cfg.apply_overrides(a.set or [])
    tr = Trainer(cfg, out_dir=out, resume=runs[-1] if runs else None)
    res = tr.run()
    print(json.dumps({"run_dir": str(res["run_dir"]), "step": res["step"],
                      "last": res["last"]}))


@torch.no_grad()
def evaluate(model, data: str, split: str = "test", stride: int = 4, device="cpu") -> dict:
    from vfa.data import layout
    from vfa.data.depthnorm import DepthNorm
    from vfa.data.preprocess import to_tensor, resize_color, resize_depth

    size = model.config.size
    model = model.to(device).eval()
    acc = {f"{n}_{k}": [] for n in ("model", "base", "dense") for k in ("l1", "dl1", "dmm")}
    refs = layout.list_clips(data, split)
    if not refs:
        raise SystemExit(f"no {split} clips under {data}")
    from vfa.animation.layers import identity_grid
    from vfa.data.correspondence import ClipFlows
    from vfa.training.losses import flow_loss

    for ref in refs:
        meta = layout.read_meta(ref)
        norm = DepthNorm.from_dict(meta["depth_norm"])
        n = int(meta["n_frames"])
        idx = [0] + list(range(stride, n, stride))
        frames = layout.read_frames(ref, idx)
        ts = [to_tensor(resize_color(f.color, size), resize_depth(f.depth, size), norm)
              for f in frames]
        src = ts[0][None].to(device)
        drv = torch.stack(ts[1:]).to(device)
        res = model.dense_flow(src.expand(len(drv), -1, -1, -1), drv)
        out = res["rgbd"].clamp(-1, 1)
        dense = res["reconstruction"].clamp(-1, 1)  # the dense flow generator's own frame
        if ref.gt_path.is_file():
            flows = ClipFlows(ref.gt_path, (meta["width"], meta["height"]), size)
            gts = [flows(0, j) for j in idx[1:]]
            gt = torch.stack([torch.from_numpy(f) for f, _ in gts]).to(device)
            ok = torch.stack([torch.from_numpy(v) for _, v in gts]).to(device)
            ident = identity_grid(size, size, device).expand(len(drv), -1, -1, -1)
            acc.setdefault("flow_epe_px", []).append(flow_loss(res["flow"], gt, ok).item())
            acc.setdefault("base_flow_epe_px", []).append(flow_loss(ident, gt, ok).item())
        acc.setdefault("dense_vs_generator_l1", []).append(
            ((dense[:, :3] - out[:, :3]).abs() * 127.5).mean().item())
        for name, pred in (("model", out), ("base", src.expand_as(drv)), ("dense", dense)):
            acc[f"{name}_l1"].append(((pred[:, :3] - drv[:, :3]).abs() * 127.5).mean().item())
            acc[f"{name}_dl1"].append((pred[:, 3] - drv[:, 3]).abs().mean().item())
            fg = drv[:, 3] > norm.background + norm.margin / 2
            dmm = (pred[:, 3] - drv[:, 3]).abs() * norm.half_range_m * 1000
            acc[f"{name}_dmm"].append(dmm[fg].mean().item())
    r = {k: float(np.mean(v)) for k, v in acc.items()}
    r["clips"] = len(refs)
    r["pairs_per_clip"] = len(idx) - 1
    return r


def cmd_eval(a):
    from vfa.animation.persist import load_pretrained
    from vfa.training.trainer import list_checkpoints, load_checkpoint

    torch.set_num_threads(a.threads)
    paths = list_checkpoints(Path(a.checkpoints)) if a.checkpoints else [Path(a.model)]
    for p in paths:
        t = time.time()
        m = load_pretrained(p)
        step = None
        if p.suffix == ".pt":
            step = load_checkpoint(p)["step"]
        r = evaluate(m, a.data, a.split, a.stride)
        print(json.dumps({"model": str(p), "step": step, **r, "sec": round(time.time() - t, 1)}),
              flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("gen")
    g.add_argument("--data", default="runs/synth128")
    g.add_argument("--people", type=int, default=10)
    g.add_argument("--test-people", type=int, default=2)
    g.add_argument("--clips", type=int, default=3)
    g.add_argument("--frames", type=int, default=40)
    g.add_argument("--size", type=int, default=128)
    g.add_argument("--seed", type=int, default=0)
    t = sub.add_parser("train")
    t.add_argument("--data", default="runs/synth128")
    t.add_argument("--out", default="runs/default")
    t.add_argument("--steps", type=int, default=3000)
    t.add_argument("--batch", type=int, default=4)
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--ckpt-every", type=int, default=200)
    t.add_argument("--workers", type=int, default=0)
    t.add_argument("--stage", choices=["generator", "flow"], default="generator")
    t.add_argument("--init", help="start weights (stage flow: the trained generator), checkpoint or model file")
    t.add_argument("--schedule", choices=["constant", "cosine"], default="constant")
    t.add_argument("--decay-start", type=int, default=0, help="cosine: first decaying step")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="any training option, e.g. lambda_flow=10 rec_depth_weight=8 (repeatable)")
    e = sub.add_parser("eval")
    e.add_argument("--data", default="runs/synth128")
    e.add_argument("--model", help="checkpoint or model.safetensors")
    e.add_argument("--checkpoints", help="run directory: evaluate each checkpoint")
    e.add_argument("--split", default="test")
    e.add_argument("--stride", type=int, default=4)
    e.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    {"gen": cmd_gen, "train": cmd_train, "eval": cmd_eval}[a.cmd](a)


if __name__ == "__main__":
    main()
