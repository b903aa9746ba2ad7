"""Can the generator draw an expression at all? Its flow from the encoder's motion magnitudes against
the best flow any magnitudes (or any latent) give it.

    python benchmarks/fitted_motion.py MODEL --photos-json checkpoints/photos-r1/photos.json
        [--people 6] [--steps 150] [--threads 2]
    python benchmarks/fitted_motion.py MODEL --data runs/photos128x [--split test] [--pairs 4]

Pairs with an exact backward flow driving -> source: with ``--photos-json``, the held-out people of
``benchmarks/heldout_people.py`` (a photo world's test split), each rendered as that benchmark's
still-head clip at the network's size, the neutral first frame as the source and each expression's
peak (jaw, smile, pucker, brows, blink) and 3 talking frames as the driving frames, scored on the
pixels that move by more than 0.5 px; with ``--data``, pairs of a synthetic world's clips (with
head motion), scored on the pixels the expression alone moves by more than 1 px
(``PairDataset(flow_targets=True)``'s ``flow_expression``). The generator's final flow is scored
as the end-point error (px) of

* ``still``: the identity flow (nothing moves);
* ``encoder``: the network as it is, ``z_S + D(A_D)``;
* ``fitted A``: ``z_S + D(A)`` with the 20 magnitudes ``A`` fitted to the exact flow by Adam
  (``--steps``, from the encoder's ``A_D``): the best the motion dictionary lets the generator draw;
* ``fitted z``: ``z_S + D(A_D) + w`` with a free latent offset ``w`` (all ``latent_dim``
  entries): the best the generator draws from any latent.

and summarised per expression (``--data``: the pair's dominant change, the largest
``|code_D - code_S|`` among the expression entries of the motion code) as the share explained,
``1 - EPE / EPE_still`` (median over the pairs). If ``fitted A`` explains a smile the encoder misses, the encoder is what fails
(the generator can draw it from magnitudes in its dictionary); if only ``fitted z`` does, the
dictionary's 20 directions lack it; if neither, the generator cannot draw it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch


def epe_map(flow, gt, eps: float = 1e-12):
    """End-point error (px) of ``flow (B,H,W,2)`` against ``gt`` (``grid_sample`` coordinates) per
    pixel, ``(B,H,W)``; ``eps`` keeps the square root differentiable at 0."""
    d = (flow.float() - gt.float()) * (gt.shape[2] / 2)
    return torch.sqrt((d * d).sum(-1) + eps)


def epe_on(flow, gt, mask):
    """Mean end-point error (px) of ``flow (B,H,W,2)`` against ``gt`` on ``mask (B,H,W)``, per pair."""
    m = mask.float()
    return (epe_map(flow, gt) * m).sum((1, 2)) / m.sum((1, 2)).clamp_min(1.0)


def fit(model, feats, z_s, init_a, gt, weight, steps: int, free_latent: bool):
    """Fit the magnitudes ``A (B,K)`` (from ``init_a``), or with ``free_latent`` an offset of the
    latent ``z_s + D(init_a)`` ``(B,latent_dim)``, to the flow ``gt (B,H,W,2)``: Adam on the final
    level's end-point error weighted by ``weight (B,H,W)``, through the frozen generator on the
    source features ``feats``. Returns the fitted flow ``(B,H,W,2)`` (detached)."""
    a = init_a.clone().requires_grad_(not free_latent)
    w = torch.zeros_like(z_s, requires_grad=free_latent)
    opt = torch.optim.Adam([w if free_latent else a], lr=0.05 if not free_latent else 0.02)
    for _ in range(steps):
        latent = z_s + model.motion(a) + w
        flow = model.generator(latent, feats)["flows"][-1]
        loss = (epe_map(flow, gt, 1e-6) * weight).sum() / weight.sum().clamp_min(1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return model.generator(z_s + model.motion(a) + w, feats)["flows"][-1]


def heldout_batches(photos_json, people: int, size: int, tmp, split: str = "test", phase: float = 0.5,
                    look: str = "plain", seed: int = 0, identity: str = "template"):
    """Batches ``(source, driving, gt (B,H,W,2), mask (B,H,W), still (B,H,W), weight, names)`` of the
    held-out people's still-head clips: neutral source, each expression's peak and 3 talking frames;
    ``mask``: the pixels that move by more than 0.5 px, ``still``: the other valid ones.
    ``look="random"``: each clip rendered with a random look of a ``vfa synth --randomize`` world
    (framing, field of view, light, colour, sensor-like depth), drawn from ``seed``; ``"plain"``:
    as ``benchmarks/heldout_people.py`` renders it. ``identity="sampled"``: each person's head
    with a ``vfa synth`` world's identity variation (shape blended towards another photo of the
    split, bumps, skin tone, white balance; :func:`vfa.synthetic.identity.sample_identity`, world
    seed ``seed``) instead of the photo's own neutral head."""
    import json
    from pathlib import Path

    from vfa.animation.layers import identity_grid
    from vfa.data.correspondence import correspondence_flow
    from vfa.data.datasets import PairDataset
    from vfa.evaluation.heldout import heldout_people, heldout_sequence
    from vfa.evaluation.retarget_eval import driving_camera, write_driving_clip
    from vfa.synthetic.identity import sample_identity
    from vfa.synthetic.look import sample_look
    from vfa.synthetic.world import build_head, template_head

    expr, pose, segments = heldout_sequence(5, with_pose=False)
    picks = [(name, int(f[min(int(phase * len(f)), len(f) - 1)])) for name, f in segments.items() if name != "talk"]
    picks += [("talk", int(t)) for t in segments["talk"][[5, 15, 25]]]
    pool = tuple(sorted(json.loads(Path(photos_json).read_text())[split])) if identity == "sampled" else ()
    for k, photo in enumerate(heldout_people(photos_json, people, split)):
        if identity == "template":
            head = template_head(photo, 10000)
        else:
            head = build_head(sample_identity(seed, split, pool.index(photo), pool), 10000)
        root = Path(tmp) / f"p{k}"
        rng = np.random.default_rng(seed * 1000 + k) if look == "random" else None
        lk = sample_look(rng) if rng is not None else None
        write_driving_clip(root, head, expr, pose, size, f"person{k}", look=lk, rng=rng)
        cam = driving_camera(head, size, lk)
        frames = PairDataset(root, size, split="test", augment=False).frames(0, [0] + [t for _, t in picks])
        v0 = head.vertices(expr[0], pose[0])
        gts, valids = [], []
        for _, t in picks:
            f, v = correspondence_flow(v0, head.vertices(expr[t], pose[t]), head.faces, cam)
            gts.append(torch.from_numpy(f))
            valids.append(torch.from_numpy(v))
        gt, valid = torch.stack(gts), torch.stack(valids)
        moved = ((gt - identity_grid(size, size)) * (size / 2)).norm(dim=-1)
        mask = valid & (moved > 0.5)
        weight = valid.float() * (1 + 2 * moved)
        yield (frames[:1].expand(len(picks), -1, -1, -1), frames[1:], gt, mask, valid & (moved <= 0.5), weight,
               [n for n, _ in picks])


def world_batches(data, split: str, pairs: int, size: int, batch: int, seed: int):
    """The same from a synthetic world's pairs; names: the dominant expression change; ``still``: the
    pixels the expression moves by at most 0.25 px (the head's pose may move them)."""
    from vfa.data.datasets import PairDataset
    from vfa.synthetic.expressions import EXPRESSIONS

    ds = PairDataset(data, size, split=split, pairs_per_clip=pairs, augment=False, flow_targets=True,
                     motion_targets=True, seed=seed)
    for s in range(0, len(ds), batch):
        items = [ds[i] for i in range(s, min(s + batch, len(ds)))]
        b = {k: torch.stack([it[k] for it in items]) for k in ("source", "driving", "flow", "flow_valid",
                                                             "flow_expression", "motion")}
        mask = b["flow_valid"] & (b["flow_expression"] > 1.0)
        keep = mask.flatten(1).sum(1) >= 10
        if not bool(keep.any()):
            continue
        b = {k: v[keep] for k, v in b.items()}
        change = (b["motion"][:, 1, :len(EXPRESSIONS)] - b["motion"][:, 0, :len(EXPRESSIONS)]).abs()
        weight = b["flow_valid"].float() * (1 + 2 * b["flow_expression"])
        still = b["flow_valid"] & (b["flow_expression"] <= 0.25)
        yield (b["source"], b["driving"], b["flow"], mask[keep], still, weight,
               [EXPRESSIONS[int(j)] for j in change.argmax(1)])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--photos-json", help="photos.json of a vfa synth --photos world: its held-out people")
    src.add_argument("--data", help="a vfa synth world")
    ap.add_argument("--people", type=int, default=6)
    ap.add_argument("--split", default="test", choices=("test", "train"),
                    help="test: people never in training; train: the training people (with --photos-json, "
                         "their photos rendered as the held-out clips)")
    ap.add_argument("--pairs", type=int, default=4, help="--data: pairs per clip")
    ap.add_argument("--phase", type=float, default=0.5,
                    help="--photos-json: where in each expression's rise and fall the driving frame is "
                         "(0.5: the peak; 0.1: a third of the way up)")
    ap.add_argument("--look", choices=("plain", "random"), default="plain",
                    help="--photos-json: render the clips as heldout_people.py does (plain) or with a "
                         "random look of a vfa synth --randomize world")
    ap.add_argument("--identity", choices=("template", "sampled"), default="template",
                    help="--photos-json: each person's own neutral head (template, as heldout_people.py) or "
                         "with a vfa synth world's identity variation (sampled)")
    ap.add_argument("--steps", type=int, default=150, help="Adam steps of each fit; 0: the encoder alone (fast)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)

    import tempfile

    from vfa.animation.layers import identity_grid
    from vfa.animation.persist import load_pretrained
    from vfa.errors import InputError

    if a.photos_json and not os.path.isfile(a.photos_json):
        print(f"fitted_motion: {a.photos_json}: no such file", file=sys.stderr)
        return 2
    try:
        model = load_pretrained(a.model).eval()
    except (InputError, ValueError, OSError) as e:
        print(f"fitted_motion: {e}", file=sys.stderr)
        return 2
    for p in model.parameters():
        p.requires_grad_(False)
    size = model.config.size
    rows = {k: [] for k in ("still", "encoder", "dense flow", "fitted A", "fitted z")}
    still_rows = {k: [] for k in ("encoder", "dense flow")}
    groups = []
    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="vfa-fitted-") as tmp:
        batches = (heldout_batches(a.photos_json, a.people, size, tmp, a.split, a.phase, a.look, a.seed,
                                   a.identity) if a.photos_json
                   else world_batches(a.data, a.split, a.pairs, size, a.batch, a.seed))
        for source, driving, gt, mask, still_mask, weight, names in batches:
            with torch.no_grad():
                z_s, feats, _ = model.encode(source)
                _, _, a_d = model.encode(driving)
                # a relative reader's reading of the source and a landmark motion term (MediaPipe here)
                reading, term = model.source_reading(source), model.landmark_term(source, driving)
                latent = model.compose_latent(z_s, a_d, source_reading=reading, landmark_term=term)
                if reading is not None:  # the fits start from the magnitudes the latent was drawn from
                    a_d = a_d - reading
                if term is not None:
                    a_d = a_d + term
                gen = model.generator(latent, feats)
                enc_flow = gen["flows"][-1]
                # what vfa animate retargets: the distilled dense flow generator on the same latent
                dense = model.flow_generator(source, gen["flow_logits"], latent)["flow"]
            ident = identity_grid(*gt.shape[1:3], dtype=gt.dtype).expand_as(gt)
            flows = {"still": ident, "encoder": enc_flow, "dense flow": dense}
            if a.steps:
                flows["fitted A"] = fit(model, feats, z_s, a_d, gt, weight, a.steps, False)
                flows["fitted z"] = fit(model, feats, z_s, a_d, gt, weight, a.steps, True)
            for name, f in flows.items():
                rows[name].append(epe_on(f, gt, mask))
            for name in still_rows:
                still_rows[name].append(epe_on(flows[name], gt, still_mask))
            groups += names
            print(f"{len(groups)} pairs ({time.time() - t0:.0f} s)", file=sys.stderr, flush=True)
    epe = {k: torch.cat(v).numpy() for k, v in rows.items() if v}
    still_epe = {k: torch.cat(v).numpy() for k, v in still_rows.items()}
    columns = [k for k in ("encoder", "dense flow", "fitted A", "fitted z") if k in epe]
    groups = np.array(groups)
    who = "held-out" if a.split == "test" else "training"
    where = f"the {who} people of {a.photos_json}, still head" if a.photos_json else f"{a.data} ({a.split})"
    print(f"{a.model} on {where}: {len(groups)} pairs; EPE px (mean) / explained, 1 - EPE/EPE_still "
          f"(median over pairs)" + (f", fits of {a.steps} Adam steps" if a.steps else "")
          + "; last columns: EPE px (mean) on the pixels the expression leaves still")
    print("| expression | pairs | still EPE | " + " | ".join(columns) + " | still pixels: "
          + " | ".join(still_rows) + " |")
    print("|---|---|---|" + "---|" * (len(columns) + len(still_rows)))
    for g in ["all"] + list(dict.fromkeys(groups)):
        sel = np.ones(len(groups), bool) if g == "all" else groups == g
        still = epe["still"][sel]
        cells = []
        for k in columns:
            expl = 1 - epe[k][sel] / np.maximum(still, 1e-6)
            cells.append(f"{epe[k][sel].mean():.2f} / {100 * np.median(expl):.0f} %")
        cells += [f"{still_epe[k][sel].mean():.3f}" for k in still_rows]
        print(f"| {g} | {int(sel.sum())} | {still.mean():.2f} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
