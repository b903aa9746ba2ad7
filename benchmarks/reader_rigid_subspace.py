"""Which directions of the motion dictionary move the head, and how much of a motion reader's term
lies along them; optionally a copy of the model whose reader cannot move the head.

    python benchmarks/reader_rigid_subspace.py MODEL --data runs/photos128s runs/photos128x
        [--sources 48] [--pairs 96] [--threshold 0.5 ...] [--out DIR]

For source frames of the worlds' training splits, the Jacobian of the generator's output with
respect to the 20 motion magnitudes ``A`` at the source's own latent (central differences):
each direction ``i`` gives a field ``J_i`` of the final flow (px) and the animated depth (mm, as
px: 1.5 mm = 1 px), on the source's foreground. Its *rigid part* is its least-squares fit by a
per-channel affine field (``a + b x + c y``: a 2D affine flow, a depth plane), what a head's rigid
motion does to a roughly planar face; the rest is the non-rigid part (an expression). Over all
sources, ``M_rigid = sum <R J_i, R J_j>`` and ``M_all = sum <J_i, J_j>`` (20 x 20) and their
generalised eigenvectors ``E`` (``M_rigid e = lam M_all e``): ``lam`` is the rigid share of the
output change along ``e``, 0 = pure expression, 1 = pure head motion.

Printed: ``lam``, and the rigid share of each of the dictionary's own directions; for ``--pairs``
pairs (source, driving) of each world (at most one per clip), the reader's difference's mean square per magnitude
(split by whether the pair's expression codes differ by less than 0.05: what it answers to the pose
alone), and how the reader's term ``r(D) - r(S)`` spreads over the
directions ``E`` (the share of its output change ``c_e^2`` per ``lam`` band, ``c = E^-1 (r(D) -
r(S))``; ``sum_e lam_e c_e^2 / sum_e c_e^2`` its rigid share), against the encoder's own
``fc(z_D) - fc(z_S)``. With ``--out``: for each ``--threshold``, the model with the reader's output layer
multiplied by ``P = E diag(lam < threshold) E^-1`` (the reader's term keeps only the directions
whose rigid share is below the threshold), ``DIR/rigid-free-<threshold>/model.safetensors``.

Beyond the paper (the motion reader is): a fixed linear map on the reader's output, folded into
its last layer, so the file loads and runs everywhere an unprojected one does.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

DEPTH_MM_PER_PX = 1.5  # depth changes are compared with flows at 1.5 mm per pixel (a face ~ 0.15 m / 100 px)


def affine_basis(fg: torch.Tensor) -> torch.Tensor:
    """Orthonormal basis ``(N, 3)`` of the fields ``1, x, y`` on the ``N`` foreground pixels of
    ``fg (H,W) bool`` (x, y in [-1, 1])."""
    H, W = fg.shape
    y, x = torch.meshgrid(torch.linspace(-1, 1, H, dtype=torch.float64),
                          torch.linspace(-1, 1, W, dtype=torch.float64), indexing="ij")
    B = torch.stack([torch.ones_like(x), x, y], -1)[fg]
    q, _ = torch.linalg.qr(B)
    return q


def output_fields(model, z_s, feats, base, eps: float, half_range_m: float):
    """Central-difference Jacobian of the generator's final flow (px) and depth (px-equivalent)
    with respect to each magnitude at ``base (B,K)``: ``(K, B, H, W, 3)`` float64."""
    K = base.shape[1]
    size = model.config.size
    cols = []
    for i in range(K):
        outs = []
        for sign in (1.0, -1.0):
            a = base.clone()
            a[:, i] += sign * eps
            o = model.generator(z_s + model.motion(a), feats)
            flow_px = o["flows"][-1].double() * (size / 2)
            depth_px = -o["rgbd"][:, 3].double() * half_range_m * 1000.0 / DEPTH_MM_PER_PX
            outs.append(torch.cat([flow_px, depth_px[..., None]], -1))
        cols.append((outs[0] - outs[1]) / (2 * eps))
    return torch.stack(cols)


def accumulate(J, fg):
    """``M_all, M_rigid (K,K)`` of fields ``J (K,B,H,W,3)`` on foregrounds ``fg (B,H,W)``."""
    K = J.shape[0]
    M_all = torch.zeros(K, K, dtype=torch.float64)
    M_rig = torch.zeros(K, K, dtype=torch.float64)
    for b in range(J.shape[1]):
        m = fg[b]
        if int(m.sum()) < 50:
            continue
        Q = affine_basis(m)  # (N,3)
        f = J[:, b][:, m]  # (K,N,3)
        r = torch.einsum("nq,mq,kmc->knc", Q, Q, f)  # per-channel projection onto 1, x, y
        F = f.reshape(K, -1)
        R = r.reshape(K, -1)
        M_all += F @ F.T
        M_rig += R @ R.T
    return M_all, M_rig


def rigid_directions(M_all, M_rig):
    """Generalised eigenvalues ``lam (K,)`` (ascending: the rigid share along each direction) and
    eigenvectors ``E (K,K)`` (columns, ``E^T M_all E = I``) of ``M_rig e = lam M_all e``."""
    import scipy.linalg

    return scipy.linalg.eigh(np.asarray(M_rig, np.float64), np.asarray(M_all, np.float64))


def projection(lam, E, threshold: float) -> np.ndarray:
    """``P = E diag(lam < threshold) E^-1 (K,K)``: keeps a vector's parts along the directions whose
    rigid share is below ``threshold`` and removes the rest (``P @ P = P``)."""
    return E @ np.diag((np.asarray(lam) < threshold).astype(np.float64)) @ np.linalg.inv(E)


def batches(data, split, n, size, batch, seed):
    """``n`` pairs spread over the worlds ``data``: ``(root, source (B,C,H,W), driving, change)``,
    ``change (B,)`` the pair's expression-code distance ``|c_D - c_S|`` (NaN: no ground truth)."""
    from vfa.data.datasets import PairDataset
    from vfa.synthetic.expressions import EXPRESSIONS

    per = max(1, n // len(data))
    for root in data:
        ds = PairDataset(root, size, split=split, pairs_per_clip=1, augment=False, seed=seed, motion_targets=True)
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(ds), min(per, len(ds)), replace=False)
        for s in range(0, len(pick), batch):
            items = [ds[int(i)] for i in pick[s:s + batch]]
            change = torch.tensor([float((it["motion"][1, :len(EXPRESSIONS)] - it["motion"][0, :len(EXPRESSIONS)]).norm())
                                   if bool(it["motion_valid"]) else float("nan") for it in items])
            yield (root, torch.stack([it["source"] for it in items]), torch.stack([it["driving"] for it in items]),
                   change)


def fold_projection(model, P: torch.Tensor):
    """A copy of ``model`` whose reader's output layer is followed by ``P (K,K)`` (folded in)."""
    import copy

    m = copy.deepcopy(model)
    lin = m.encoder.reader.out
    with torch.no_grad():
        P = P.to(lin.weight.dtype)
        lin.weight.copy_(P @ lin.weight)
        lin.bias.copy_(P @ lin.bias)
    return m


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("--data", nargs="+", required=True, help="vfa synth worlds (their training split)")
    ap.add_argument("--sources", type=int, default=48)
    ap.add_argument("--pairs", type=int, default=96)
    ap.add_argument("--eps", type=float, default=0.05, help="central-difference step of a magnitude")
    ap.add_argument("--threshold", type=float, nargs="*", default=[0.5])
    ap.add_argument("--out", help="write the projected models here")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)

    from vfa.animation.persist import load_pretrained, save_model
    from vfa.errors import InputError

    try:
        model = load_pretrained(a.model).eval()
    except (InputError, ValueError, OSError) as e:
        print(f"reader_rigid_subspace: {e}", file=sys.stderr)
        return 2
    if model.encoder.reader is None:
        print(f"reader_rigid_subspace: {a.model}: the model has no motion reader", file=sys.stderr)
        return 2
    size, K = model.config.size, model.config.motion_dim
    half_range_m = 0.15
    t0 = time.time()
    M_all = torch.zeros(K, K, dtype=torch.float64)
    M_rig = torch.zeros(K, K, dtype=torch.float64)
    n = 0
    with torch.no_grad():
        for root, src, _, _ in batches(a.data, "train", a.sources, size, 8, a.seed):
            z_s, feats = model.encoder(src)
            base = model.encoder.fc(z_s)  # the source's own magnitudes, its reading taken out
            J = output_fields(model, z_s, feats, base, a.eps, half_range_m)
            fg = src[:, 3] > -0.975
            m_all, m_rig = accumulate(J, fg)
            M_all += m_all
            M_rig += m_rig
            n += len(src)
            print(f"jacobians: {n} sources ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    lam, E = rigid_directions(M_all.numpy(), M_rig.numpy())
    E_inv = np.linalg.inv(E)
    print(f"{a.model}: {n} sources of {', '.join(a.data)} (train); generalised eigenvalues of "
          f"M_rigid vs M_all (rigid share of the output change along each direction):")
    print("  " + " ".join(f"{x:.2f}" for x in lam))
    per_dim = np.diag(M_rig.numpy()) / np.maximum(np.diag(M_all.numpy()), 1e-30)
    print("  rigid share per dictionary direction: " + " ".join(f"{x:.2f}" for x in per_dim))

    # how the reader's term and the encoder's change spread over the directions
    bands = [(0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 0.8), (0.8, 1.01)]
    with torch.no_grad():
        for root in a.data:
            rd, ed, ch = [], [], []
            for _, src, drv, change in batches([root], "train", a.pairs, size, 8, a.seed + 1):
                enc = model.encoder
                rd.append((enc.reader(drv) - enc.reader(src)).double().numpy())
                ed.append((enc.fc(enc(drv)[0]) - enc.fc(enc(src)[0])).double().numpy())
                ch.append(change.numpy())
            ms, ch = (np.concatenate(rd) ** 2).mean(1), np.concatenate(ch)
            still = ch < 0.05
            split = (f"; pairs whose expression codes differ by < 0.05 ({int(still.sum())}) {ms[still].mean():.4f}, "
                     f"the others ({int((ch >= 0.05).sum())}) {ms[ch >= 0.05].mean():.4f}"
                     if still.any() and (ch >= 0.05).any() else "")
            print(f"  {root}: reader r(D)-r(S): mean square per magnitude {ms.mean():.4f} over {len(ms)} pairs{split}")
            for name, d in (("reader r(D)-r(S)", np.concatenate(rd)), ("encoder fc(z_D)-fc(z_S)", np.concatenate(ed))):
                c2 = (d @ E_inv.T) ** 2  # (pairs, K): output energy along each direction
                tot = c2.sum(1).mean()
                shares = [c2[:, (lam >= lo) & (lam < hi)].sum(1).mean() / max(tot, 1e-30) for lo, hi in bands]
                rigid = (c2 * lam).sum(1).mean() / max(tot, 1e-30)
                print(f"  {root}: {name}: rigid share {100 * rigid:.0f} %; "
                      "by band " + ", ".join(f"lam {lo:.1f}-{min(hi, 1):.1f}: {100 * s:.0f} %"
                                             for (lo, hi), s in zip(bands, shares)))
    if a.out:
        from pathlib import Path

        for th in a.threshold:
            P = torch.from_numpy(projection(lam, E, th))
            out = Path(a.out) / f"rigid-free-{th:g}"
            save_model(fold_projection(model, P), out)
            print(f"  threshold {th:g}: keeps {int((lam < th).sum())} of {K} directions -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
