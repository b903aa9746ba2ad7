"""How much of a real performer's expression does the network's frame show? Real videos have no 3D
ground truth, so MediaPipe's face mesh is the judge.

    python benchmarks/real_video_motion.py --data runs/real128t CKPT [CKPT ...] [--every 4]
        [--labels A B ...] [--target] [--steady] [--split train] [--threads 2]

Each clip of ``--data`` (prepared captures, ``vfa prepare``: a real video with its pseudo-depth,
as ``vfa train`` reads them, without augmentation) is reconstructed from its first frame: source =
frame 0, driving = every ``--every``-th frame, the same person (the paper's same-identity task;
relative mode with the first frame as the reference gives the same latent). MediaPipe's landmarks
are found on the source and on each driving frame at the network's size
(:func:`vfa.animation.landmark_motion.frame_landmarks`). The network's answer is read two ways:

* ``flow``: the source's landmarks carried by the distilled dense flow, as the retargeter carries
  the avatar's controllers (:func:`carried`): what moves the avatar;
* ``gen``: MediaPipe's landmarks on the generator's frame (what the second column of
  ``preview.mp4`` shows). A warp cannot draw an open mouth's cavity from a closed one, and at 128 px
  the frame is blurred, so MediaPipe often reads its lips as closed where the flow opened them.

Every set of landmarks is mapped onto the source's by the 2D similarity of the skull landmarks (the
head's pose taken out, :func:`posefree`; units: the source face's size), and scored:

* ``explained``: ``1 - sum |g - d|^2 / sum |d|^2`` over the image-plane change ``d`` of the
  driving frame's mouth, eyelid and brow landmarks and ``g`` of the network's (1: they move as the
  performer's did; 0: no better than not moving), pooled over the frames of a clip where the
  performer's expression moved (RMS change above ``--min-motion``);
* ``gain`` per measure, the least-squares slope through 0 of the network's change against the
  performer's over all frames of all clips: ``jaw`` (the outer lips' span: the flow cannot part
  the inner lips of a closed source mouth, which sit on one line), ``width`` (mouth corners: a
  smile widens, a pucker narrows), ``lids`` (eyelid gap), ``brows`` (brow height above the eyes).
  1: the same change, 0: none.

``--target`` adds the clips' own flow target (:meth:`vfa.data.datasets.PairDataset.target_flow`,
carried only where it is measured): on a synthetic world's clips the exact flow, which calibrates
the judge (on the photo world's held-out clips with head motion it reaches gains of 0.64 / 1.10 /
0.55 / 0.79, not 1: head turns that a 2D similarity does not take out, MediaPipe's own noise); on
prepared captures MediaPipe's mesh flow, which is not measured inside an opening mouth.

No motion scores 0 on both; the driving frame itself 1. MediaPipe on a blurred 128 px frame is not
perfect, so compare checkpoints with each other on the same clips rather than with 1.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

from vfa.retarget.controllers import LOWER_LIDS, UPPER_LIDS

#: MediaPipe face mesh ids (refined, 478): lips, eyelids and brows, the landmarks an expression moves.
LIPS = (61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291, 185, 40, 39, 37, 0, 267, 269, 270, 409,
        78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308, 191, 80, 81, 82, 13, 312, 311, 310, 415)
LIDS = ((159, 145), (386, 374))  # upper, lower lid midpoints: right, left eye
EYE_CORNERS = ((33, 133), (362, 263))
BROWS = ((70, 63, 105, 66, 107), (300, 293, 334, 296, 336))
EXPRESSIVE = np.unique(np.r_[LIPS, UPPER_LIDS, LOWER_LIDS, np.ravel(BROWS)])
MEASURES = ("jaw", "width", "lids", "brows")


def posefree(ref: np.ndarray, cur: np.ndarray) -> np.ndarray | None:
    """Image positions ``(478,2)`` of ``cur (478,>=2)`` mapped onto ``ref`` by the 2D similarity
    (:func:`vfa.animation.landmark_motion.similarity`) of their skull landmarks (:data:`vfa.retarget.rigid.STABLE_LANDMARKS`), in units of the reference
    face's size (RMS spread of those landmarks). The fit uses the skull landmarks ``cur`` has
    (NaN: not found); None where ``ref`` has no face or ``cur`` lacks more than a fifth of them.
    Other NaN landmarks stay NaN."""
    from vfa.animation.landmark_motion import similarity
    from vfa.retarget.rigid import STABLE_LANDMARKS

    ref = np.asarray(ref, dtype=np.float64)[:, :2]
    cur = np.asarray(cur, dtype=np.float64)[:, :2]
    sk = np.asarray(STABLE_LANDMARKS)
    if not np.isfinite(ref).all():
        return None
    sk = sk[np.isfinite(cur[sk]).all(1)]
    if len(sk) < 0.8 * len(STABLE_LANDMARKS):  # a frame without a face, or a flow that lost the skull
        return None
    s, R, t = similarity(cur[sk], ref[sk])
    full = list(STABLE_LANDMARKS)
    spread = float(np.sqrt(((ref[full] - ref[full].mean(0)) ** 2).sum(1).mean()))
    return (s * cur @ R.T + t) / spread


def carried(ref: np.ndarray, flow: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """The source landmarks ``ref (478,>=2)`` (pixels) carried by a backward flow ``flow (H,W,2)``
    (animated frame -> source, ``grid_sample`` coordinates) to the animated frame ``(478,2)``, as
    the retargeter carries its controllers (:func:`vfa.retarget.track.invert_flow_at`); NaN where
    the inversion does not converge, or lands on a pixel where ``valid (H,W)`` (a flow target's
    mask: elsewhere it is filled, not measured) is False."""
    from vfa.retarget.track import invert_flow_at

    p, res = invert_flow_at(np.asarray(flow, dtype=np.float64), np.asarray(ref)[:, :2], grid=True)
    p[res > 0.5] = np.nan
    if valid is not None:
        H, W = valid.shape
        ok = np.isfinite(p).all(1)
        u = np.clip(np.rint(np.nan_to_num(p[:, 0])).astype(int), 0, W - 1)
        v = np.clip(np.rint(np.nan_to_num(p[:, 1])).astype(int), 0, H - 1)
        p[ok & ~np.asarray(valid, bool)[v, u]] = np.nan
    return p


def carried_all(ref: np.ndarray, flows, valids=None) -> np.ndarray:
    """:func:`carried` for each flow of ``flows (T,H,W,2)`` (with ``valids (T,H,W)`` masks):
    ``(T,478,2)``, all NaN where ``ref`` has no face."""
    if not np.isfinite(ref).all():
        return np.full((len(flows), len(ref), 2), np.nan)
    valids = [None] * len(flows) if valids is None else valids
    return np.stack([carried(ref, f, v) for f, v in zip(flows, valids)])


def measures(uv: np.ndarray) -> np.ndarray:
    """The four scalar measures ``(4,)`` of pose-free landmarks ``uv (478,2)`` (image ``u, v``):
    the outer lips' span (upper lip top to lower lip bottom), mouth-corner distance, mean eyelid
    gap, mean brow height above the eye corners."""
    jaw = np.linalg.norm(uv[0] - uv[17])
    width = np.linalg.norm(uv[61] - uv[291])
    lids = np.mean([np.linalg.norm(uv[a] - uv[b]) for a, b in LIDS])
    brows = np.mean([uv[list(e)].mean(0)[1] - uv[list(b)].mean(0)[1] for b, e in zip(BROWS, EYE_CORNERS)])
    return np.array([jaw, width, lids, brows])


def score(ref, drv, net, min_motion: float):
    """Scores of one clip: ``ref (478,3)`` source landmarks, ``drv``/``net`` ``(T,478,3)`` (NaN: no
    face). Returns ``(explained | nan, d_measures (T',4), n_measures (T',4))`` over the frames where
    both have a face."""
    r = posefree(ref, ref)
    num = den = 0.0
    dm, nm = [], []
    if r is None:
        return np.nan, np.zeros((0, 4)), np.zeros((0, 4))
    mr = measures(r)
    for d, n in zip(drv, net):
        pd, pn = posefree(ref, d), posefree(ref, n)
        if pd is None or pn is None:
            continue
        dd = (pd - r)[EXPRESSIVE]
        dn = (pn - r)[EXPRESSIVE]
        ok = np.isfinite(dn).all(1)  # a landmark the flow did not carry: left out of both
        dd, dn = dd[ok], dn[ok]
        if ok.any() and np.sqrt((dd ** 2).sum(1).mean()) >= min_motion:
            num += ((dn - dd) ** 2).sum()
            den += (dd ** 2).sum()
        dm.append(measures(pd) - mr)
        nm.append(measures(pn) - mr)
    return (1 - num / den if den > 0 else np.nan), np.reshape(dm, (-1, 4)), np.reshape(nm, (-1, 4))


def gains(dm: np.ndarray, nm: np.ndarray) -> np.ndarray:
    """Least-squares slope through 0 of ``nm`` against ``dm`` per column ``(4,)`` over the rows
    where both are finite; NaN where the performer's measure did not change (sum of squares below
    1e-12 face sizes^2)."""
    ok = np.isfinite(dm) & np.isfinite(nm)
    dm, nm = np.where(ok, dm, 0.0), np.where(ok, nm, 0.0)
    den = (dm ** 2).sum(0)
    return np.where(den > 1e-12, (dm * nm).sum(0) / np.maximum(den, 1e-12), np.nan)


def steadied(x: torch.Tensor, K: np.ndarray, depth_norm, tracker=None) -> torch.Tensor:
    """A clip's network frames ``x (T,4,S,S)`` steadied as ``vfa animate --head depth`` steadies its
    crops (:class:`vfa.data.steady.DrivingSteadier`): the head's motion since the first frame,
    measured by ``tracker`` (default :class:`vfa.retarget.headpose.DrivingHeadTracker`, landmarks
    and ICP on the clip's metric depth, intrinsics ``K (3,3)`` of the ``S`` px frames), undone on
    each frame; a frame the tracker cannot measure keeps the last motion, as in ``vfa animate``."""
    from vfa.data.preprocess import to_tensor
    from vfa.data.steady import DrivingSteadier
    from vfa.retarget.headpose import DrivingHeadTracker

    tracker = DrivingHeadTracker() if tracker is None else tracker
    steady = DrivingSteadier()
    motion, out = (np.eye(3), np.zeros(3)), []
    for f in x:
        color = ((f[:3].permute(1, 2, 0).cpu().numpy() + 1) * 127.5).round().clip(0, 255).astype(np.uint8)
        depth = depth_norm.denormalize(f[3].cpu().numpy()).astype(np.float32)
        m = tracker.observe(color, depth, K)
        motion = motion if m is None else m
        c, d = steady(color, depth, K, motion, tracker.reference_points)
        out.append(to_tensor(c, d, depth_norm))
    return torch.stack(out).to(x.dtype)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoints", nargs="+")
    ap.add_argument("--data", required=True, help="prepared real captures (vfa prepare)")
    ap.add_argument("--split", default="train")
    ap.add_argument("--labels", nargs="*")
    ap.add_argument("--every", type=int, default=4, help="every n-th frame drives")
    ap.add_argument("--min-motion", type=float, default=0.02,
                    help="RMS change of the expressive landmarks (face sizes) for a frame to count in 'explained'")
    ap.add_argument("--target", action="store_true",
                    help="also score the clips' flow target (PairDataset.target_flow): the exact flow of a "
                         "synthetic clip, MediaPipe's mesh flow of a prepared capture (landmark_flows)")
    ap.add_argument("--steady", action="store_true",
                    help="the network sees the frames steadied, as vfa animate --head depth shows them "
                         "(the head's motion measured from the clip's depth undone; the judge reads the frames "
                         "as they came)")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    labels = a.labels or [os.path.basename(os.path.normpath(c)) for c in a.checkpoints]
    if len(labels) != len(a.checkpoints):
        print("real_video_motion: --labels should name each checkpoint", file=sys.stderr)
        return 2

    from tqdm import tqdm

    from vfa.animation.landmark_motion import frame_landmarks
    from vfa.animation.persist import load_pretrained
    from vfa.data.datasets import PairDataset
    from vfa.errors import InputError

    try:
        models = [load_pretrained(c).eval() for c in a.checkpoints]
    except (InputError, ValueError, OSError) as e:
        print(f"real_video_motion: {e}", file=sys.stderr)
        return 2
    size = models[0].config.size
    if any(m.config.size != size for m in models):
        print("real_video_motion: the checkpoints should share one frame size", file=sys.stderr)
        return 2
    try:
        ds = PairDataset(a.data, size, split=a.split, augment=False, flow_targets=a.target,
                         landmark_flows=a.target)
    except (InputError, ValueError, OSError) as e:
        print(f"real_video_motion: {e}", file=sys.stderr)
        return 2
    t0 = time.time()
    # (checkpoint, frame) -> one (explained, performer's measures, network's measures) per clip
    results = {(lab, kind): [] for lab in labels for kind in ("gen", "flow")}
    if a.target:
        results["target flow", "flow"] = []
    names = []
    for k, clip in enumerate(tqdm(ds.clips, desc="real_video_motion", unit="clip")):
        idx = list(range(0, clip.n_frames, a.every))
        x = ds.frames(k, idx)  # (T,4,S,S)
        lm = frame_landmarks(x)
        names.append(clip.name)
        src, drv = x[:1], x[1:]
        if a.steady:
            from vfa.data import layout
            from vfa.data.depthnorm import DepthNorm
            from vfa.data.preprocess import crop_K

            meta = layout.read_meta(clip.ref)
            K = crop_K(meta["K"], None, size, meta["width"], meta["height"])  # to the S px frames
            drv = steadied(x, K, DepthNorm.from_dict(meta["depth_norm"]))[1:]
        if a.target:
            targets = [ds.target_flow(k, idx[0], j) for j in idx[1:]]
            if all(t[1].any() for t in targets):
                net = carried_all(lm[0], [t[0] for t in targets], [t[1] for t in targets])
                results["target flow", "flow"].append(score(lm[0], lm[1:], net, a.min_motion))
            else:  # no target for this clip
                results["target flow", "flow"].append((np.nan, np.zeros((0, 4)), np.zeros((0, 4))))
        for lab, model in zip(labels, models):
            with torch.no_grad():
                out = model.dense_flow(src, drv, landmarks=None)
            read = {"gen": frame_landmarks(out["rgbd"].clamp(-1, 1)),
                    "flow": carried_all(lm[0], out["flow"].float().cpu().numpy())}
            for kind, net in read.items():
                results[lab, kind].append(score(lm[0], lm[1:], net, a.min_motion))
    print(f"{len(ds.clips)} clips of {a.data}, source = frame 0, every {a.every}th frame drives "
          f"({time.time() - t0:.0f} s)\n")
    print("| checkpoint | frame | explained (median over clips) | " + " | ".join(f"gain {m}" for m in MEASURES)
          + " | explained per clip |")
    print("|---|---|---|" + "---|" * len(MEASURES) + "---|")
    for (lab, kind), per_clip in results.items():
        ex = np.array([c[0] for c in per_clip], dtype=float)
        g = gains(np.concatenate([c[1] for c in per_clip]), np.concatenate([c[2] for c in per_clip]))
        print(f"| {lab} | {kind} | {100 * np.nanmedian(ex):.0f} % | "
              + " | ".join(f"{v:.2f}" for v in g) + " | " + " ".join(f"{100 * v:.0f}" for v in ex) + " |")
    print("\nclips: " + ", ".join(names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
