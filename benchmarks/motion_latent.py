"""What the motion latent of a trained network sees: per expression, how far the motion magnitudes move.

    python benchmarks/motion_latent.py MODEL [--data runs/synth128b --split test --pairs 8]

MODEL: a model file/directory or a trainer ``step-*.pt``. Prints, for a held-out synthetic identity
rendered with each expression at 0.8 (head still) against its neutral face, ``|dz|`` (encoder
latent) and ``|dA|`` (motion magnitudes, which alone carry the driving motion into the generator),
also with only the colour or only the depth of the expressive frame. A motion the latent does not
register cannot reach the flow. With a trainer checkpoint trained with
``lambda_motion`` and ``--data``, it also prints how well the motion-code read-out
(:class:`vfa.training.losses.MotionCodeProbe`) predicts each code entry on that split's frames
(correlation, RMSE in code units). With ``--readout DATA [DATA ...]`` (synthetic worlds), it fits
a ridge regression from the frozen network's ``A`` (and from the encoder latent ``z``) to the
motion codes on the ``train`` split's frames and prints each code's correlation on those frames
and on the ``test`` split's (people never in training): what the motion path carries, for any
model file, without a probe trained alongside it.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch
from expression_visibility import correlations  # benchmarks/, beside this script


def expression_response(model, identity: int = 0, world_seed: int = 0, amount: float = 0.8) -> dict:
    """``{expression: (|dz|, |dA|, |dA| colour only, |dA| depth only)}`` for a held-out identity,
    each expression at ``amount``; "colour only" pairs the expression's colour with the neutral
    depth, "depth only" the neutral colour with the expression's depth (which channel the
    motion latent reads the expression from)."""
    from vfa.data.depthnorm import DepthNorm
    from vfa.data.preprocess import to_tensor
    from vfa.synthetic.expressions import EXPRESSIONS
    from vfa.synthetic.identity import sample_identity
    from vfa.synthetic.world import build_head

    head = build_head(sample_identity(world_seed, "test", identity))
    cam = head.camera(model.config.size)
    pose = np.zeros(6)
    neutral = head.render(cam, np.zeros(len(EXPRESSIONS)), pose)
    norm = DepthNorm.from_reference(neutral.depth)

    def encode(color, depth):
        with torch.no_grad():
            z, _, a = model.encode(to_tensor(color, depth, norm)[None])
        return z[0], a[0]

    z0, a0 = encode(neutral.color, neutral.depth)
    out = {}
    for k, name in enumerate(EXPRESSIONS):
        e = np.zeros(len(EXPRESSIONS))
        e[k] = amount
        r = head.render(cam, e, pose)
        z, a = encode(r.color, r.depth)
        a_colour = encode(r.color, neutral.depth)[1]
        a_depth = encode(neutral.color, r.depth)[1]
        out[name] = tuple(float(x) for x in ((z - z0).norm(), (a - a0).norm(), (a_colour - a0).norm(),
                                              (a_depth - a0).norm()))
    return out


def probe_report(ckpt: dict, model, data: str, split: str, pairs: int) -> list[tuple[str, float, float]]:
    """``[(code name, correlation, rmse)]`` of the checkpoint's motion-code read-out on ``split``."""
    from vfa.data.datasets import PairDataset
    from vfa.synthetic.expressions import MOTION_CODE_NAMES
    from vfa.training.config import TrainConfig
    from vfa.training.losses import MotionCodeProbe

    sd = ckpt["motion_probe"]
    probe = MotionCodeProbe(sd["weight"].shape[1], sd["weight"].shape[0],
                            TrainConfig.from_dict(ckpt["train_config"]).loss.motion_code_scale, sd["code_std"])
    probe.load_state_dict(sd)
    ds = PairDataset(data, model.config.size, split=split, pairs_per_clip=pairs, motion_targets=True,
                     augment=False, seed=3)
    X = torch.stack([ds[i]["driving"] for i in range(len(ds))])
    Y = torch.stack([ds[i]["motion"][1] for i in range(len(ds))]).numpy()
    with torch.no_grad():
        A = torch.cat([model.encode(X[k:k + 16])[2] for k in range(0, len(X), 16)])
        P = probe(A).numpy()
    rows = []
    for k, name in enumerate(MOTION_CODE_NAMES):
        c = float(np.corrcoef(P[:, k], Y[:, k])[0, 1]) if Y[:, k].std() > 0 else float("nan")
        rows.append((name, c, float(np.sqrt(((P[:, k] - Y[:, k]) ** 2).mean()))))
    return rows


def ridge_readout(model, roots: list[str], pairs: int, lam: float = 100.0) -> dict:
    """``{"A": (train corr, test corr), "z": (...)}``, each ``(K,)`` over the motion codes, of a
    ridge regression (features standardised on the training frames, weight ``lam``) fitted on
    the ``train`` split's driving frames of ``roots`` and applied to the ``test`` split's."""
    from vfa.data.datasets import PairDataset

    def features(split):
        Z, A, Y = [], [], []
        for root in roots:
            ds = PairDataset(root, model.config.size, split=split, pairs_per_clip=pairs, motion_targets=True,
                             augment=False, seed=3)
            for k in range(0, len(ds), 32):
                items = [ds[i] for i in range(k, min(k + 32, len(ds)))]
                with torch.no_grad():
                    z, _, a = model.encode(torch.stack([it["driving"] for it in items]))
                Z.append(z.numpy())
                A.append(a.numpy())
                Y.append(np.stack([it["motion"][1].numpy() for it in items]))
        return np.concatenate(Z), np.concatenate(A), np.concatenate(Y).astype(np.float64)

    Ztr, Atr, Ytr = features("train")
    Zte, Ate, Yte = features("test")
    return {"A": ridge_correlations(Atr, Ytr, Ate, Yte, lam), "z": ridge_correlations(Ztr, Ytr, Zte, Yte, lam)}


def ridge_correlations(Xtr, Ytr, Xte, Yte, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Ridge regression ``Xtr (N,D) -> Ytr (N,K)`` (features standardised on ``Xtr``, targets
    centred, penalty ``lam``), then the Pearson correlation of each target column between the
    prediction and the truth on the fitting rows and on ``Xte, Yte``: ``((K,), (K,))``, nan where
    a column does not vary."""
    mu, sd = Xtr.mean(0), Xtr.std(0) + 1e-6
    a, b = (Xtr - mu) / sd, (Xte - mu) / sd
    W = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (Ytr - Ytr.mean(0)))
    return correlations(a @ W, Ytr), correlations(b @ W, Yte)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("--data", default=None, help="synthetic dataset root (for the read-out report)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--pairs", type=int, default=8, help="pairs per clip for the read-out report")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--readout", nargs="+", default=None, metavar="DATA",
                    help="synthetic worlds: ridge read-out of the motion codes from A and z, train -> test split")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from vfa.animation.persist import load_pretrained
    from vfa.errors import InputError

    try:
        model = load_pretrained(a.model).eval()
    except InputError as e:
        sys.exit(f"motion_latent: {e}")
    print(f"{'expression (0.8)':18s} {'|dz|':>7s} {'|dA|':>7s} {'|dA| colour only':>17s} {'|dA| depth only':>16s}")
    for name, (dz, da, dc, dd) in expression_response(model).items():
        print(f"{name:18s} {dz:7.3f} {da:7.3f} {dc:17.3f} {dd:16.3f}")
    if a.readout:
        from vfa.synthetic.expressions import MOTION_CODE_NAMES

        res = ridge_readout(model, a.readout, a.pairs)
        print(f"\nridge read-out of the motion codes ({', '.join(a.readout)}; {a.pairs} pairs per clip), "
              "correlation on the training / held-out frames:")
        print(f"{'code':12s} {'from A':>13s} {'from z':>13s}")
        for k, name in enumerate(MOTION_CODE_NAMES):
            print(f"{name:12s} {res['A'][0][k]:6.2f} {res['A'][1][k]:6.2f} {res['z'][0][k]:6.2f} {res['z'][1][k]:6.2f}")
    if a.model.endswith(".pt") and a.data:
        from vfa.training.trainer import load_checkpoint

        ckpt = load_checkpoint(a.model)
        if ckpt.get("motion_probe") is None:
            print("(no motion-code read-out in this checkpoint: trained without lambda_motion)")
            return
        print(f"\nmotion-code read-out on {a.data} split {a.split}:")
        print(f"{'code':12s} {'corr':>6s} {'rmse':>6s}")
        for name, c, e in probe_report(ckpt, model, a.data, a.split, a.pairs):
            print(f"{name:12s} {c:6.2f} {e:6.3f}")


if __name__ == "__main__":
    main()
