"""The paper's Tables 1-3 from scratch on the synthetic world: every model trained by the project's
trainer at one budget, evaluated on the held-out identities.

    python benchmarks/paper_tables.py gen    --data runs/synth64 --size 64     # vfa synth
    python benchmarks/paper_tables.py train  --data runs/synth64 --out runs/paper_tables --steps 300
    python benchmarks/paper_tables.py eval   --data runs/synth64 --out runs/paper_tables
    python benchmarks/paper_tables.py cross  --data runs/synth64 --out runs/paper_tables  # Table 2
    python benchmarks/paper_tables.py tables --out runs/paper_tables          # print from results.json
    python benchmarks/paper_tables.py all    ...                             # train, eval, cross, tables
    python benchmarks/paper_tables.py eval   ... --real runs/real64           # + real captures (vfa prepare)

Models (``MODELS``): VFA (``tiny-64`` widened to 24 channels at its two finest levels so that
M = 20 fits; M = 5, beta from the decoder feature), FOMM, OSFV and DaGAN (``<arch>-64``), and the
ablations: M = 0 / 10 / 20, beta from the warped masked feature. Each trains ``--steps`` optimizer
steps of batch ``--batch`` at one learning rate on the same data and seed (stage ``generator``);
VFA then distils its dense flow generator for ``--flow-steps`` steps (stage ``flow``, not part of
the reconstruction metrics: the baselines' own flow needs none). ``train`` skips a model whose run
already has its ``model.safetensors``.

Evaluation (same-identity reconstruction, as the paper): per test clip, source = frame 0, driving
= every ``--stride``-th later frame, by ``vfa evaluate`` (L1 in 0..255, LPIPS, AKD, AED, CSIM,
depth L1 in the network's normalised depth, L_sm; LPIPS and FID only with their networks' weights,
"n/m" otherwise) into ``<out>/evaluate/``, plus, here, the flow ablation: the end-point error in
pixels of each flow against the synthetic world's exact flow and the L1 of the source warped by it
(VFA: the generator's own final flow and the distilled dense flow). ``--real DIR``: the same
metrics on real captures prepared by ``vfa prepare --size 64 --split test`` (depth estimated for
RGB videos; no ground truth, so no flow figures), into ``<out>/evaluate-real/``.

Cross-identity retargeting (Table 2; ``cross``): ``vfa evaluate --cross`` with FOMM, OSFV, DaGAN
and VFA (and the rows ``still`` and ``driving copy``) on the test clips, each source clip's frame 0
driven by ``--pairs`` clips of other identities (seed ``--seed``), every ``--stride``-th frame, into
``<out>/cross/`` (``--real DIR``: also ``<out>/cross-real/``): video FID only with the 3D
ResNeXt-101's weights (``--video-fid-weights`` or ``VFA_VIDEO_FID_WEIGHTS``), CSIM to the source and
pose / expression agreement with the driving frames without any.

Cost is printed: wall time and steps per model; results land in ``<out>/results.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

WIDE_64 = {"channels": [32, 32, 32, 24, 24]}  # tiny-64 with M <= 24 possible

# name -> (TrainConfig.model, model_overrides, has a dense flow stage)
MODELS: dict[str, tuple[str, dict, bool]] = {
    "vfa": ("tiny-64", dict(WIDE_64), True),
    "fomm": ("fomm-64", {}, False),
    "osfv": ("osfv-64", {}, False),
    "dagan": ("dagan-64", {}, False),
    "vfa-m0": ("tiny-64", dict(WIDE_64, depth_dict_size=0), False),
    "vfa-m10": ("tiny-64", dict(WIDE_64, depth_dict_size=10), False),
    "vfa-m20": ("tiny-64", dict(WIDE_64, depth_dict_size=20), False),
    "vfa-beta-warped": ("tiny-64", dict(WIDE_64, depth_beta_input="warped"), False),
}

# the paper's numbers as printed (strings keep their digits)
PAPER_T1 = {  # MMFace4D columns of Table 1: L1, LPIPS, AKD, AED, CSIM, depth L1, L_sm
    "FOMM": ("10.61", "0.123", "2.822", "0.537", "0.839", "0.040", "0.019"),
    "OSFV": ("9.32", "0.121", "2.612", "0.528", "0.842", "0.037", "0.017"),
    "DaGAN": ("8.13", "0.104", "2.502", "0.529", "0.844", "0.036", "0.015"),
    "VFA": ("8.04", "0.104", "2.312", "0.440", "0.844", "0.030", "0.015"),
}
PAPER_T2 = {"FOMM": ("46.86", "42.55", "42.29"), "OSFV": ("45.18", "42.81", "42.18"),
            "DaGAN": ("46.02", "42.01", "41.18"), "VFA": ("44.47", "40.87", "40.69")}
PAPER_T3 = {0: ("8.64", "0.118", "0.043"), 5: ("8.04", "0.104", "0.030"), 10: ("8.71", "0.116", "0.036"),
            20: ("8.73", "0.119", "0.035")}
LABELS = {"fomm": "FOMM", "osfv": "OSFV", "dagan": "DaGAN", "vfa": "VFA"}


def _log(msg):
    print(f"paper_tables: {msg}", file=sys.stderr, flush=True)


def cmd_gen(a):
    subprocess.run([sys.executable, "-m", "vfa.cli", "synth", "--out", a.data, "--size", str(a.size),
                    "--people", str(a.people), "--test-people", str(a.test_people), "--clips-per-person",
                    str(a.clips), "--frames", str(a.frames), "--vertices", "4000", "--seed", str(a.seed)],
                   check=True)


def _train_one(a, name, stage="generator", init=None):
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer

    model, overrides, _ = MODELS[name]
    out = Path(a.out) / name / stage
    done = sorted(out.glob("*/model.safetensors"))
    if done:
        _log(f"{name} {stage}: already trained ({done[-1]})")
        return done[-1], None
    steps = a.steps if stage == "generator" else a.flow_steps
    cfg = TrainConfig.of(model=model, model_overrides=overrides, stage=stage, init=init, data=a.data, split="train",
                      batch_size=a.batch, steps=steps, lr=a.lr, ckpt_every=steps, log_every=25, image_every=0,
                      pairs_per_clip=16, seed=a.seed, keep_checkpoints=1, desc=f"{name}-{stage}",
                      max_minutes=a.max_minutes)
    t = time.time()
    res = Trainer(cfg, out_dir=out).run()
    sec = time.time() - t
    path = Path(res["run_dir"]) / "model.safetensors"
    _log(f"{name} {stage}: {res['step']} steps in {sec / 60:.1f} min -> {path}")
    return path, {"steps": int(res["step"]), "minutes": round(sec / 60, 2)}


def cmd_train(a):
    torch.set_num_threads(a.threads)
    cost_path = Path(a.out) / "cost.json"
    cost = json.loads(cost_path.read_text()) if cost_path.is_file() else {}
    for name in a.models or list(MODELS):
        path, c = _train_one(a, name)
        if c is not None:
            cost[name] = c
        if MODELS[name][2]:
            _, c = _train_one(a, name, "flow", init=str(path))
            if c is not None:
                cost[f"{name}-flow"] = c
        cost_path.parent.mkdir(parents=True, exist_ok=True)
        cost_path.write_text(json.dumps(cost, indent=1))


@torch.no_grad()
def evaluate(model, data: str, split: str = "test", stride: int = 4) -> dict:
    """Same-identity reconstruction metrics of one model (see the module docstring)."""
    from vfa.animation.layers import identity_grid, warp
    from vfa.data import layout
    from vfa.data.correspondence import ClipFlows
    from vfa.data.depthnorm import DepthNorm
    from vfa.data.preprocess import resize_color, resize_depth, to_tensor
    from vfa.training.losses import flow_loss, smooth_loss

    size = model.config.size
    model = model.eval()
    has_dense = hasattr(model, "flow_generator")
    acc: dict[str, list] = {}

    def add(k, v):
        acc.setdefault(k, []).append(float(v))

    refs = layout.list_clips(data, split)
    if not refs:
        raise SystemExit(f"no {split} clips under {data}")
    for ref in refs:
        meta = layout.read_meta(ref)
        norm = DepthNorm.from_dict(meta["depth_norm"])
        n = int(meta["n_frames"])
        idx = [0] + list(range(stride, n, stride))
        frames = layout.read_frames(ref, idx)
        ts = [to_tensor(resize_color(f.color, size), resize_depth(f.depth, size), norm) for f in frames]
        drv = torch.stack(ts[1:])
        src = ts[0][None].expand(len(drv), -1, -1, -1)
        out = model(src, drv)
        pred = out["rgbd"].clamp(-1, 1)
        add("l1", ((pred[:, :3] - drv[:, :3]).abs() * 127.5).mean())
        add("depth_l1", (pred[:, 3] - drv[:, 3]).abs().mean())
        add("l_sm", smooth_loss(pred[:, 3:], drv[:, 3:]))
        add("base_l1", ((src[:, :3] - drv[:, :3]).abs() * 127.5).mean())
        add("base_depth_l1", (src[:, 3] - drv[:, 3]).abs().mean())
        flows = {"own": out["flow"]}
        if has_dense:
            flows["dense"] = model.dense_flow(src, drv)["flow"]
        gt = None
        if ref.gt_path.is_file():
            cf = ClipFlows(ref.gt_path, (meta["width"], meta["height"]), size)
            pairs = [cf(0, j) for j in idx[1:]]
            gt = torch.stack([torch.from_numpy(f) for f, _ in pairs]).to(drv.dtype)
            ok = torch.stack([torch.from_numpy(v) for _, v in pairs])
            add("base_flow_epe_px", flow_loss(identity_grid(size, size).expand(len(drv), -1, -1, -1), gt, ok))
        for k, f in flows.items():
            add(f"{k}_warp_l1", ((warp(src, f)[:, :3] - drv[:, :3]).abs() * 127.5).mean())
            if gt is not None:
                add(f"{k}_flow_epe_px", flow_loss(f, gt, ok))
    r = {k: float(np.mean(v)) for k, v in acc.items()}
    r["clips"], r["pairs"] = len(refs), len(refs) * (len(idx) - 1)
    return r


@torch.no_grad()
def sample_strip(models: dict, data: str, path: Path, split: str = "test", frames=(12, 28)) -> Path:
    """A picture: per driving frame of the first test clip, a colour row and a depth row of
    source | driving | each model's output (in ``models`` order); written to ``path`` (PNG)."""
    from PIL import Image

    from vfa.data import layout
    from vfa.data.depthnorm import DepthNorm
    from vfa.data.preprocess import resize_color, resize_depth, to_tensor

    ref = layout.list_clips(data, split)[0]
    meta = layout.read_meta(ref)
    norm = DepthNorm.from_dict(meta["depth_norm"])
    n = int(meta["n_frames"])
    idx = [0] + [min(i, n - 1) for i in frames]
    size = next(iter(models.values())).config.size
    ts = [to_tensor(resize_color(f.color, size), resize_depth(f.depth, size), norm)
          for f in layout.read_frames(ref, idx)]
    drv = torch.stack(ts[1:])
    src = ts[0][None].expand(len(drv), -1, -1, -1)
    cols = [src, drv] + [m.eval()(src, drv)["rgbd"].clamp(-1, 1) for m in models.values()]
    rows = []
    for b in range(len(drv)):
        rows.append(torch.cat([(c[b, :3] + 1) / 2 for c in cols], dim=-1))
        rows.append(torch.cat([((c[b, 3:4] + 1) / 2).expand(3, -1, -1) for c in cols], dim=-1))
    img = (torch.cat(rows, dim=-2).permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img).resize((img.shape[1] * 2, img.shape[0] * 2), Image.NEAREST).save(path)
    return path


def cmd_eval(a):
    from vfa.animation.persist import load_pretrained

    torch.set_num_threads(a.threads)
    res_path = Path(a.out) / "results.json"
    results = json.loads(res_path.read_text()) if res_path.is_file() else {}
    loaded = {}
    for name in a.models or list(MODELS):
        stage = "flow" if MODELS[name][2] else "generator"
        paths = sorted((Path(a.out) / name / stage).glob("*/model.safetensors"))
        if not paths:
            _log(f"{name}: not trained, skipped")
            continue
        t = time.time()
        model = load_pretrained(paths[-1])
        if name in ("fomm", "osfv", "dagan", "vfa"):
            loaded[name] = model
        results[name] = dict(evaluate(model, a.data, a.split, a.stride), model=str(paths[-1]),
                             parameters=sum(p.numel() for p in model.parameters()))
        _log(f"{name}: evaluated in {time.time() - t:.0f} s: l1 {results[name]['l1']:.2f}")
        res_path.write_text(json.dumps(results, indent=1))
    # the project's evaluation (vfa evaluate: LPIPS, AKD, AED, CSIM, FID where their networks are given)
    ckpts = [(name, results[name]["model"]) for name in MODELS if name in results]
    cmd = [sys.executable, "-m", "vfa.cli", "evaluate", "--data", a.data, "--split", a.split, "--frame-step",
           str(a.stride), "--still", "--out", str(Path(a.out) / "evaluate"), "--no-progress"]
    for name, path in ckpts:
        cmd += ["--checkpoint", path, "--name", name]
    t = time.time()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    _log(f"vfa evaluate of {len(ckpts)} models in {time.time() - t:.0f} s -> {Path(a.out) / 'evaluate'}")
    if a.real:  # the metrics that need no ground truth, on real captures (vfa prepare clips)
        real = [sys.executable, "-m", "vfa.cli", "evaluate", "--data", a.real, "--split", a.real_split,
                "--frame-step", str(a.stride), "--still", "--out", str(Path(a.out) / "evaluate-real"),
                "--no-progress"] + cmd[cmd.index("--checkpoint"):] if ckpts else []
        if real:
            t = time.time()
            subprocess.run(real, check=True, stdout=subprocess.DEVNULL)
            _log(f"vfa evaluate on real clips {a.real} in {time.time() - t:.0f} s -> {Path(a.out) / 'evaluate-real'}")
    if loaded:
        order = {k: loaded[k] for k in ("fomm", "osfv", "dagan", "vfa") if k in loaded}
        p = sample_strip(order, a.data, Path(a.out) / "samples.png", a.split)
        _log(f"samples (source | driving | {' | '.join(order)}; colour above depth): {p}")


TABLE2_MODELS = ("fomm", "osfv", "dagan", "vfa")


def _trained(a, name):
    """The newest ``model.safetensors`` of ``name``'s last stage under ``--out``, or None."""
    stage = "flow" if MODELS[name][2] else "generator"
    paths = sorted((Path(a.out) / name / stage).glob("*/model.safetensors"))
    return paths[-1] if paths else None


def cmd_cross(a):
    """Table 2's evaluation: ``vfa evaluate --cross`` on ``--data`` (and ``--real``)."""
    ckpts = [(n, _trained(a, n)) for n in TABLE2_MODELS]
    for n, p in ckpts:
        if p is None:
            _log(f"{n}: not trained, left out of Table 2")
    ckpts = [(n, p) for n, p in ckpts if p is not None]
    cost_path = Path(a.out) / "cost.json"
    cost = json.loads(cost_path.read_text()) if cost_path.is_file() else {}
    for data, split, folder in ((a.data, a.split, "cross"), (a.real, a.real_split, "cross-real")):
        if not data:
            continue
        cmd = [sys.executable, "-m", "vfa.cli", "evaluate", "--cross", "--data", data, "--split", split,
               "--frame-step", str(a.stride), "--pairs-per-source", str(a.pairs), "--seed", str(a.seed),
               "--still", "--out", str(Path(a.out) / folder), "--no-progress"]
        if a.video_fid_weights:
            cmd += ["--video-fid-weights", a.video_fid_weights]
        for n, p in ckpts:
            cmd += ["--checkpoint", str(p), "--name", n]
        t = time.time()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        sec = time.time() - t
        cost[f"evaluate-{folder}"] = {"minutes": round(sec / 60, 2)}
        _log(f"vfa evaluate --cross on {data} in {sec:.0f} s -> {Path(a.out) / folder}")
    cost_path.parent.mkdir(parents=True, exist_ok=True)
    cost_path.write_text(json.dumps(cost, indent=1))


def _cross_report(out: Path, folder: str) -> dict | None:
    path = out / folder / "cross_identity.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _table2(p, out: Path) -> None:
    """Table 2: the paper's video FID beside ours, then the measures that need no weights."""
    reps = [(f, _cross_report(out, f)) for f in ("cross", "cross-real")]
    reps = [(f, r) for f, r in reps if r is not None]
    p("Table 2. Cross-identity motion retargeting (video FID: lower is better)")
    heads = " | ".join(f"ours: video FID, {'synthetic' if f == 'cross' else 'real'}" for f, _ in reps)
    p("| Method | paper: Vox2->Vox2 | MM->Vox2 | MM->MM |" + (f" {heads} |" if reps else " ours |"))
    p("|---|---|---|---|" + "---|" * max(len(reps), 1))
    for label in ("FOMM", "OSFV", "DaGAN", "VFA"):
        key = label.lower()
        cells = []
        for f, r in reps:
            row = next((x for x in r["rows"] if x["model"] == key), None)
            cells.append("not run" if row is None else _f(row["video_fid"], ".2f"))
        p(f"| {label} | {' | '.join(PAPER_T2[label])} | " + (" | ".join(cells) if cells else "not run")
          + " |")
    for f, r in reps:
        if "video_fid" in r["not_measured"]:
            p(f"n/m ({f}): {r['not_measured']['video_fid']}")
    for f, r in reps:
        p("")
        p(f"Table 2, the measures that need no downloaded weights ({'synthetic test clips' if f == 'cross' else 'real captures'} "
          f"{r['data']}: {len(r['pairs'])} pairs of {r['clips']} clips, {r['identities']} identities, "
          f"driving frame step {r['options']['frame_step']})")
        p("| Method | CSIM to source (identity kept, higher) | pose err (lower) | pose corr (higher) | "
          "expr err (lower) | expr corr (higher) | frames with faces |")
        p("|---|---|---|---|---|---|---|")
        rows = {x["model"]: x for x in r["rows"]}
        for label, key in (("FOMM", "fomm"), ("OSFV", "osfv"), ("DaGAN", "dagan"), ("VFA (ours)", "vfa"),
                           ("no motion (output = source)", "still"),
                           ("driving frame (all motion, no identity)", "driving copy")):
            x = rows.get(key)
            if x is None:
                continue
            p(f"| {label} | {_f(x['csim_source'], '.3f')} | {_f(x['pose_err'], '.3f')} | "
              f"{_f(x['pose_corr'], '.2f')} | {_f(x['expr_err'], '.3f')} | {_f(x['expr_corr'], '.2f')} | "
              f"{x['face_frames']} of {x['frames']} |")


def _f(v, fmt):
    return "n/m" if v is None else format(v, fmt)


def _evaluate_rows(out: Path, folder: str = "evaluate") -> tuple[dict, dict]:
    """``vfa evaluate``'s rows by model name and its not-measured reasons ({} when it did not run)."""
    path = out / folder / "evaluation.json"
    if not path.is_file():
        return {}, {}
    rep = json.loads(path.read_text())
    return {r["model"]: r for r in rep["rows"]}, rep.get("not_measured", {})


def cmd_tables(a):
    results = json.loads((Path(a.out) / "results.json").read_text())
    ev, not_measured = _evaluate_rows(Path(a.out))
    cost_path = Path(a.out) / "cost.json"
    cost = json.loads(cost_path.read_text()) if cost_path.is_file() else {}
    lines = []
    p = lines.append
    first = next(iter(results.values()))
    p(f"Synthetic world {a.data}: {first['clips']} held-out clips, {first['pairs']} pairs "
      f"(source = frame 0, driving = every {a.stride}th frame). Ours beside the paper's MMFace4D "
      f"columns. L1 in 0..255 levels; our depth L1 and L_sm in the network's normalised depth "
      f"([-1,1] per clip), the paper's in its own normalisation: compare orderings, not values. "
      f"n/m: not measured.")
    p("")
    p("Table 1. Same-identity reconstruction (lower is better but CSIM)")
    p("| Method | L1 | LPIPS | AKD | AED | CSIM | Depth L1 | L_sm | paper: L1 | LPIPS | AKD | AED | CSIM | Depth L1 | L_sm |")
    p("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for label, key in (("FOMM", "fomm"), ("OSFV", "osfv"), ("DaGAN", "dagan"), ("VFA (ours)", "vfa"),
                       ("no motion (output = source)", "still")):
        pp = " | ".join(PAPER_T1.get(label.split()[0], ("",) * 7))
        r = ev.get(key)
        if r is None:  # our own figures when vfa evaluate has not run
            o = results.get(key)
            if o is None:
                p(f"| {label} | not run | | | | | | | {pp} |")
                continue
            r = {"l1": o["l1"], "depth_l1": o["depth_l1"], "l_sm": o["l_sm"]}
        p(f"| {label} | {_f(r.get('l1'), '.2f')} | {_f(r.get('lpips'), '.3f')} | {_f(r.get('akd'), '.3f')} | "
          f"{_f(r.get('aed'), '.3f')} | {_f(r.get('csim'), '.3f')} | {_f(r.get('depth_l1'), '.4f')} | "
          f"{_f(r.get('l_sm'), '.4f')} | {pp} |")
    real, _ = _evaluate_rows(Path(a.out), "evaluate-real")
    if real:
        clips = json.loads((Path(a.out) / "evaluate-real" / "evaluation.json").read_text()).get("clips", [])
        p("")
        p(f"Table 1, real captures ({len(clips)} clips prepared by vfa prepare, depth estimated from "
          f"MediaPipe's face mesh; no ground truth, so no flow error)")
        p("| Method | L1 | LPIPS | AKD | AED | CSIM | Depth L1 | L_sm |")
        p("|---|---|---|---|---|---|---|---|")
        for label, key in (("FOMM", "fomm"), ("OSFV", "osfv"), ("DaGAN", "dagan"), ("VFA (ours)", "vfa"),
                           ("no motion (output = source)", "still")):
            r = real.get(key)
            if r is not None:
                p(f"| {label} | {_f(r.get('l1'), '.2f')} | {_f(r.get('lpips'), '.3f')} | {_f(r.get('akd'), '.3f')} | "
                  f"{_f(r.get('aed'), '.3f')} | {_f(r.get('csim'), '.3f')} | {_f(r.get('depth_l1'), '.4f')} | "
                  f"{_f(r.get('l_sm'), '.4f')} |")
    p("")
    _table2(p, Path(a.out))
    p("")
    p("Table 3. Depth motion dictionary size M (VFA)")
    p("| M | L1 | LPIPS | Depth L1 | paper L1 | paper LPIPS | paper Depth L1 |")
    p("|---|---|---|---|---|---|---|")
    for m, key in ((0, "vfa-m0"), (5, "vfa"), (10, "vfa-m10"), (20, "vfa-m20")):
        r, pp = ev.get(key) or results.get(key), PAPER_T3[m]
        ours = f"{r['l1']:.2f} | {_f(r.get('lpips'), '.3f')} | {r['depth_l1']:.4f}" if r else "not run | | "
        p(f"| {m} | {ours} | {pp[0]} | {pp[1]} | {pp[2]} |")
    p("")
    p("Ablations beyond the paper (VFA, M = 5)")
    p("| Variant | L1 | Depth L1 | flow EPE px | warped-source L1 |")
    p("|---|---|---|---|---|")
    for label, key in (("beta from the decoder feature (default)", "vfa"),
                       ("beta from the warped masked feature (authors' code)", "vfa-beta-warped")):
        r = results.get(key)
        if r:
            p(f"| {label} | {r['l1']:.2f} | {r['depth_l1']:.4f} | {_f(r.get('own_flow_epe_px'), '.2f')} | "
              f"{r['own_warp_l1']:.2f} |")
    r = results.get("vfa")
    if r and "dense_flow_epe_px" in r:
        p(f"| flow at inference: generator's own final flow | | | {_f(r.get('own_flow_epe_px'), '.2f')} | "
          f"{r['own_warp_l1']:.2f} |")
        p(f"| flow at inference: distilled dense flow (default) | | | {_f(r.get('dense_flow_epe_px'), '.2f')} | "
          f"{r['dense_warp_l1']:.2f} |")
        p(f"| no motion (identity flow) | | | {_f(r.get('base_flow_epe_px'), '.2f')} | {r['base_l1']:.2f} |")
    for key in ("fomm", "osfv", "dagan"):
        r = results.get(key)
        if r:
            p(f"| {LABELS[key]}'s own flow (for comparison) | | | {_f(r.get('own_flow_epe_px'), '.2f')} | "
              f"{r['own_warp_l1']:.2f} |")
    for k, why in not_measured.items():
        p(f"n/m {k}: {why}")
    p("")
    train = {k: c for k, c in cost.items() if "steps" in c}
    if train:
        total = sum(c["minutes"] for c in train.values())
        p("Cost: " + ", ".join(f"{k} {c['steps']} steps {c['minutes']:.1f} min" for k, c in train.items())
          + f"; {total:.1f} min of training in all (wall clock, 1 CPU thread).")
    ev = {k: c for k, c in cost.items() if "steps" not in c}
    if ev:
        p("Evaluation: " + ", ".join(f"{k} {c['minutes']:.1f} min" for k, c in ev.items()) + ".")
    print("\n".join(lines))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    cmds = {}
    for name in ("gen", "train", "eval", "cross", "tables", "all"):
        s = sub.add_parser(name)
        s.add_argument("--data", default="runs/synth64")
        s.add_argument("--out", default="runs/paper_tables")
        s.add_argument("--models", nargs="*", choices=list(MODELS), help="a subset (default: all)")
        s.add_argument("--steps", type=int, default=300, help="generator-stage optimizer steps per model")
        s.add_argument("--flow-steps", type=int, default=100, help="VFA dense flow distillation steps")
        s.add_argument("--batch", type=int, default=4)
        s.add_argument("--lr", type=float, default=1e-3)
        s.add_argument("--max-minutes", type=float, default=0.0, help="wall-clock cap per run (0: none)")
        s.add_argument("--seed", type=int, default=0)
        s.add_argument("--stride", type=int, default=4)
        s.add_argument("--real", default=None, help="eval: also score real captures, a dataset root "
                                                    "written by vfa prepare at the models' size")
        s.add_argument("--real-split", default="test", help="the split of --real (default test)")
        s.add_argument("--pairs", type=int, default=1, help="cross: driving clips per source clip")
        s.add_argument("--video-fid-weights", default=os.environ.get("VFA_VIDEO_FID_WEIGHTS"),
                       help="cross: kenshohara's resnext-101-kinetics.pth (video FID; else n/m)")
        s.add_argument("--split", default="test")
        s.add_argument("--threads", type=int, default=1)
        s.add_argument("--size", type=int, default=64)
        s.add_argument("--people", type=int, default=6)
        s.add_argument("--test-people", type=int, default=2)
        s.add_argument("--clips", type=int, default=2)
        s.add_argument("--frames", type=int, default=32)
        cmds[name] = s
    a = p.parse_args(argv)
    if a.cmd == "all":
        cmd_train(a)
        cmd_eval(a)
        cmd_cross(a)
        cmd_tables(a)
    else:
        {"gen": cmd_gen, "train": cmd_train, "eval": cmd_eval, "cross": cmd_cross,
         "tables": cmd_tables}[a.cmd](a)


if __name__ == "__main__":
    main()
