"""Is an expression visible in the network's frames? A small plain CNN reads it from one frame.

    python benchmarks/expression_visibility.py --data runs/photos128x runs/photos128x2 [--steps 1500]

A control for the motion encoder (README, "Why smiles, puckers and blinks do not come through"):
a 5-layer CNN (strided 4x4 convolutions, LeakyReLU, no equalised learning rate), trained from
scratch with Adam to regress the synthetic clips' expression code ``(9,)`` from a single colour
frame of the ``train`` split, then scored by the Pearson correlation of each code entry over the
frames of the ``test`` split (people never in training) and over 2000 training frames. If this
network reads an expression and the motion encoder's read-out (``benchmarks/motion_latent.py
--data``) does not, the information is in the pixels and the encoder is what misses it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn


def load_split(roots: list[Path], split: str) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """Every frame ``(N,H,W,3) uint8`` of a split's clips with ground truth, its code ``(N,9)``, the names."""
    from vfa.data.layout import iter_clip, list_clips
    from vfa.errors import InputError

    X, Y, names = [], [], ()
    for root in roots:
        try:
            refs = [r for r in list_clips(root, split) if r.gt_path.is_file()]
        except InputError:  # no such folder or split: no clips from this root
            refs = []
        for ref in refs:
            frames = [f.color for f in iter_clip(ref)]
            with np.load(ref.gt_path) as z:
                code, names = z["expression"], tuple(str(n) for n in z["expression_names"])
            n = min(len(frames), len(code))
            X.append(np.stack(frames[:n]))
            Y.append(code[:n])
    if not X:
        raise FileNotFoundError(f"no clips with ground truth under {', '.join(f'{r}/{split}' for r in roots)}")
    return np.concatenate(X), np.concatenate(Y).astype(np.float64), names


def reader(size: int, outputs: int) -> nn.Module:
    """The plain CNN: five stride-2 convolutions to ``size/32`` squared, then a linear layer."""
    ch = [3, 32, 64, 96, 128, 128]
    layers: list[nn.Module] = []
    for a, b in zip(ch[:-1], ch[1:]):
        layers += [nn.Conv2d(a, b, 4, 2, 1), nn.LeakyReLU(0.2)]
    return nn.Sequential(*layers, nn.Flatten(), nn.Linear(ch[-1] * (size // 32) ** 2, outputs))


def correlations(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Pearson correlation of each column (nan where the truth does not vary)."""
    p, t = pred - pred.mean(0), truth - truth.mean(0)
    den = np.sqrt((p**2).sum(0) * (t**2).sum(0))
    return np.where(den > 0, (p * t).sum(0) / np.where(den > 0, den, 1), np.nan)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", nargs="+", type=Path, required=True, help="vfa synth worlds (train and test splits)")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    t0 = time.time()
    try:
        Xtr, Ytr, names = load_split(a.data, "train")
        Xte, Yte, _ = load_split(a.data, "test")
    except (OSError, KeyError, ValueError) as e:
        sys.exit(f"expression_visibility: {e}")
    print(f"{len(Xtr)} training frames, {len(Xte)} held-out frames ({time.time() - t0:.0f} s)", flush=True)

    def tensor(X):
        return torch.from_numpy(X).permute(0, 3, 1, 2).float() / 127.5 - 1

    Xtr_t, Xte_t = tensor(Xtr), tensor(Xte)
    mu, sd = Ytr.mean(0), Ytr.std(0) + 1e-6
    Ytr_t = torch.from_numpy((Ytr - mu) / sd).float()
    net = reader(Xtr.shape[1], Ytr.shape[1])
    opt = torch.optim.Adam(net.parameters(), a.lr)
    g = torch.Generator().manual_seed(a.seed)
    for step in range(1, a.steps + 1):
        idx = torch.randint(0, len(Xtr_t), (a.batch,), generator=g)
        loss = ((net(Xtr_t[idx]) - Ytr_t[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 250 == 0 or step == a.steps:
            print(f"step {step}/{a.steps}: loss {loss.item():.3f} ({time.time() - t0:.0f} s)", flush=True)

    def predict(X):
        with torch.no_grad():
            return torch.cat([net(X[i:i + 256]) for i in range(0, len(X), 256)]).numpy() * sd + mu

    n = min(2000, len(Xtr_t))
    held, train = correlations(predict(Xte_t), Yte), correlations(predict(Xtr_t[:n]), Ytr[:n])
    print(f"{'expression':12s} held-out corr   train corr")
    for name, h, t in zip(names, held, train):
        print(f"{name:12s} {h:14.2f}   {t:10.2f}")


if __name__ == "__main__":
    main()
