"""Train a VFA model's encoder alone to carry the synthetic clips' motion codes; the generator is left as it is.

    python scripts/pretrain_encoder.py --init src/vfa/assets/checkpoints/default-small-128 \\
        --data runs/photos128 runs/photos128x runs/photos128x2 --out runs/r8/enc.safetensors \\
        [--minutes 40] [--steps N] [--batch 4] [--lr 1e-3] [--keep 1.0] [--seed 0] [--reader 32,64,96,128,128]

An experiment beyond the paper (round 8 of the CPU campaign: README, "Measured figures", after
round 7). Each step encodes the source and driving frames of a batch of pairs and trains:

* the encoder (``net_app`` and the motion MLP) and a linear read-out
  (:class:`vfa.training.losses.MotionCodeProbe`, the one ``lambda_motion`` uses) so that the
  motion magnitudes ``A`` predict each frame's ground-truth motion code (expression parameters
  and head pose, :func:`vfa.synthetic.expressions.motion_code`);
* plus ``keep`` times the relative squared change of the latent ``z`` and of every skip feature
  against the starting encoder's on the same frames, so that what the generator reads stays
  close to what it was trained on.

With ``--reader W1,W2,...`` (round 11) the encoder stays as it is and a plain CNN of those widths
(:class:`vfa.animation.encoder.MotionReader`, ``ModelConfig.motion_reader``, not in the paper) is
added to the model and trained alone, its output added to ``A``, to the same read-out; it starts
at zero, so the model starts as ``--init`` left it. As the encoder is frozen, every training frame
is read once (no augmentation) and its ``fc(z)`` computed once; then each step trains on
``--batch`` frames drawn from memory (the frozen encoder would otherwise take 4/5 of a step).

Adam (0.9, 0.999), the read-out at 10x ``lr``. Writes the whole model (generator unchanged) to
``--out`` (``.safetensors``, atomically) for ``vfa train --init``; prints the mean losses every 200
steps. Worlds without ground-truth motion codes (real videos) are refused.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time


def keep_loss(z, feats, z0, feats0):
    """``|z - z0|^2 / |z0|^2`` (means over the batch) plus the same for each skip feature,
    averaged over the features: how far the encoder's outputs moved from the starting ones."""
    rel = ((z - z0) ** 2).mean() / (z0**2).mean().clamp_min(1e-12)
    feat = sum(((f - g) ** 2).mean() / (g**2).mean().clamp_min(1e-12) for f, g in zip(feats, feats0))
    return rel + feat / max(len(feats0), 1)


def with_reader(model, widths):
    """``model`` rebuilt with a :class:`~vfa.animation.encoder.MotionReader` of ``widths`` (its
    other weights copied; the reader starts at zero, so the outputs are unchanged)."""
    import dataclasses

    from vfa.animation.model import RGBDAnimator

    new = RGBDAnimator(dataclasses.replace(model.config, motion_reader=widths))
    missing, unexpected = new.load_state_dict(model.state_dict(), strict=False)
    if unexpected or any(not k.startswith("encoder.reader.") for k in missing):
        raise ValueError(f"the weights do not fit a model with a motion reader: {missing[:3]} {unexpected[:3]}")
    return new


def train_reader(model, worlds, a) -> int:
    """``--reader``: the motion reader alone against the read-out, on cached frames and ``fc(z)``."""
    import numpy as np
    import torch
    from tqdm import tqdm

    from vfa.animation.persist import save_model
    from vfa.synthetic.expressions import MOTION_CODE_NAMES
    from vfa.training.losses import MotionCodeProbe

    enc = model.encoder.eval()
    X, A0, C = [], [], []
    clips = [(ds, k, c) for ds, codes in worlds for k in range(len(ds.clips))
             if (c := ds.motion_codes(k, False)) is not None]
    with torch.no_grad():
        for ds, k, code in tqdm(clips, desc="frames and fc(z)", unit="clip"):
            x = ds.frames(k, range(min(ds.clips[k].n_frames, len(code))))
            X.append(x)
            A0.append(torch.cat([enc.fc(enc(x[i:i + 32])[0]) for i in range(0, len(x), 32)]))
            C.append(torch.from_numpy(np.asarray(code[:len(x)], np.float32)))
    X, A0, C = torch.cat(X), torch.cat(A0), torch.cat(C)
    print(f"{len(X)} frames cached", flush=True)
    for p in model.parameters():
        p.requires_grad_(False)
    for p in enc.reader.parameters():
        p.requires_grad_(True)
    probe = MotionCodeProbe(model.config.motion_dim, len(MOTION_CODE_NAMES), 4.0,
                            C.numpy().std(0).clip(min=0.05), seed=a.seed)
    opt = torch.optim.Adam([{"params": enc.reader.parameters(), "lr": a.lr},
                            {"params": probe.parameters(), "lr": 10 * a.lr}], betas=(0.9, 0.999))
    g = torch.Generator().manual_seed(a.seed)
    enc.reader.train()
    t0, step, hist = time.time(), 0, []
    while step < a.steps and time.time() - t0 < 60 * a.minutes:
        idx = torch.randint(0, len(X), (a.batch,), generator=g)
        loss = probe.loss(A0[idx] + enc.reader(X[idx]), C[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        hist.append(loss.item())
        if step % 200 == 0:
            print(f"step {step}: read-out {np.mean(hist[-200:]):.3f} ({time.time() - t0:.0f} s)", flush=True)
    for p in model.parameters():
        p.requires_grad_(True)
    save_model(model, a.out, extra_metadata={"step": str(step), "stage": "motion-reader-pretrain"})
    print(f"wrote {a.out}: {step} reader steps, read-out {np.mean(hist[-200:]) if hist else float('nan'):.3f} "
          "(mean of the last 200)")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--init", required=True, help="model to start from (file or directory)")
    ap.add_argument("--data", nargs="+", required=True, help="vfa synth worlds with ground truth (train split)")
    ap.add_argument("--out", required=True, help="output model file (.safetensors)")
    ap.add_argument("--minutes", type=float, default=40.0)
    ap.add_argument("--steps", type=int, default=10**9)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--keep", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reader", default=None,
                    help="widths of a motion reader to add and train alone (comma-separated), e.g. 32,64,96,128,128")
    a = ap.parse_args(argv)
    try:
        reader = tuple(int(c) for c in a.reader.split(",")) if a.reader else ()
    except ValueError:
        print(f"pretrain_encoder: --reader {a.reader!r}: expected comma-separated widths", file=sys.stderr)
        return 2
    if not a.out.endswith(".safetensors"):
        print(f"pretrain_encoder: {a.out}: the output should be a .safetensors file", file=sys.stderr)
        return 2

    import numpy as np
    import torch
    from torch.utils.data import ConcatDataset, DataLoader

    from vfa.animation.persist import load_pretrained, save_model
    from vfa.data.datasets import PairDataset
    from vfa.errors import InputError
    from vfa.synthetic.expressions import MOTION_CODE_NAMES
    from vfa.training.losses import MotionCodeProbe

    torch.manual_seed(a.seed)
    try:
        model = load_pretrained(a.init)
        if reader:
            model = with_reader(model, reader)
        worlds = []
        for root in a.data:
            ds = PairDataset(root, model.config.size, split="train", pairs_per_clip=16, motion_targets=True,
                             seed=a.seed)
            codes = [c for k in range(len(ds.clips)) if (c := ds.motion_codes(k, False)) is not None]
            if not codes:
                raise InputError("no ground-truth motion codes (gt/<clip>.npz): not a synthetic world", root)
            worlds.append((ds, codes))
    except (InputError, ValueError) as e:
        print(f"pretrain_encoder: {e}", file=sys.stderr)
        return 2
    if reader:
        return train_reader(model, worlds, a)
    enc = model.encoder
    start = copy.deepcopy(enc).eval()
    for p in start.parameters():
        p.requires_grad_(False)
    std = np.concatenate([c for _, codes in worlds for c in codes]).std(0).clip(min=0.05)
    probe = MotionCodeProbe(model.config.motion_dim, len(MOTION_CODE_NAMES), 4.0, std, seed=a.seed)
    opt = torch.optim.Adam([{"params": enc.parameters(), "lr": a.lr},
                            {"params": probe.parameters(), "lr": 10 * a.lr}], betas=(0.9, 0.999))
    loader = DataLoader(ConcatDataset([ds for ds, _ in worlds]), batch_size=a.batch, shuffle=True, drop_last=True)
    if len(loader) == 0:
        print(f"pretrain_encoder: fewer training pairs than one batch of {a.batch} in {', '.join(a.data)}",
              file=sys.stderr)
        return 2
    enc.train()
    t0, step, hist = time.time(), 0, []
    while step < a.steps and time.time() - t0 < 60 * a.minutes:
        for b in loader:
            x = torch.cat([b["source"], b["driving"]])
            code = torch.cat([b["motion"][:, 0], b["motion"][:, 1]])
            valid = torch.cat([b["motion_valid"], b["motion_valid"]])
            z, feats = enc(x)
            read = probe.loss(enc.magnitudes(z, x), code, valid)
            with torch.no_grad():
                z0, feats0 = start(x)
            keep = keep_loss(z, feats, z0, feats0)
            opt.zero_grad()
            (read + a.keep * keep).backward()
            opt.step()
            step += 1
            hist.append((read.item(), keep.item()))
            if step % 200 == 0:
                r, k = np.mean(hist[-200:], axis=0)
                print(f"step {step}: read-out {r:.3f} keep {k:.4f} ({time.time() - t0:.0f} s)", flush=True)
            if step >= a.steps or time.time() - t0 >= 60 * a.minutes:
                break
    save_model(model, a.out, extra_metadata={"step": str(step), "stage": "encoder-pretrain"})
    r, k = np.mean(hist[-200:], axis=0) if hist else (float("nan"), float("nan"))
    print(f"wrote {a.out}: {step} steps, read-out {r:.3f}, keep {k:.4f} (means of the last 200)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
