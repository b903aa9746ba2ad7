"""Cross-identity motion retargeting (the paper's Sec. 4.3.2, Table 2), for any model with the
animation network's forward contract.

**Pairs.** The clips of the held-out data (as :func:`vfa.evaluation.reconstruction.find_eval_clips`
finds them) each belong to one identity: the person folder of the dataset layout
(``<root>/<split>/<person>/...``; ``vfa prepare`` writes one person per prepared video), or, for RGBD
folders and RGB videos, which say nothing about who is in them, the clip itself. Each source clip
(sorted order, at most ``max_sources``) is paired with ``pairs_per_source`` driving clips of *other*
identities, drawn without replacement by ``numpy.random.default_rng(seed)`` (deterministic; all of
them when there are fewer). Data with fewer than two identities is an error.

**Outputs.** The source is the source clip's frame 0, preprocessed as that clip is for training and
``vfa animate`` (:func:`vfa.data.datasets.clip_preprocessor`); the driving frames are the driving
clip's frames 1.. (every ``frame_step``-th, at most ``max_frames``), preprocessed as the driving clip
is. ``out = model(source (1,4,S,S), driving (B,4,S,S))``, ``out["rgbd"] (B,4,S,S)``.

**Metrics** (one row per model; frames pooled over pairs unless said):

- ``video_fid`` (the paper's measure, only with the ResNeXt-101 weights,
  :mod:`vfa.evaluation.video_fid`): each pair's output video and each real video is cut to its
  middle ``video_frames`` frames (the paper: 32; a shorter video is used whole, one shorter than 16
  frames, the network's clip, is left out and counted); the real set is every clip of the data (its
  driving frames, cut the same way: the paper's "real data distribution sampled from the source
  dataset"); Fréchet distance of the 2048-d features (:class:`~vfa.evaluation.metrics.FeatureMoments`).
  ``frame_step`` > 1 subsamples the real and the generated videos alike;
- ``csim_source`` (identity kept): the cosine similarity of dlib's 128-d face embedding of each
  output frame with that of the source frame (as Table 1's CSIM, :class:`~vfa.evaluation.metrics.DlibFaces`);
- ``pose_err``, ``expr_err``, ``pose_corr``, ``expr_corr`` (motion transferred): the agreement of the
  output's head pose and expression with the driving frame's, from dlib's 68 landmarks
  (:mod:`vfa.evaluation.motion_transfer`), per pair over the frames where dlib finds a face in both,
  then averaged over pairs.

Faces dlib does not find are counted (``no_face_source`` pairs, ``no_face_driving`` and
``no_face_output`` frames), never silently dropped. The ``still`` row (:class:`StillModel`: the source
frame as every output) keeps the identity perfectly and transfers no motion; the ``driving copy`` row
(:class:`DrivingCopy`: the driving frame itself) transfers all motion and keeps none of the source's
identity: the two ends every model lies between.
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass

import numpy as np
import torch

from vfa.errors import InputError
from vfa.evaluation.reconstruction import (StillModel, find_eval_clips, not_measured_lines, prepare_models,
                                          rows_csv)

__all__ = ["CrossOptions", "DrivingCopy", "StillModel", "clip_identity", "make_pairs", "evaluate_cross",
           "table", "csv_text", "COLUMNS", "MIN_VIDEO_FRAMES"]

MIN_VIDEO_FRAMES = 16
COLUMNS = ("video_fid", "csim_source", "pose_err", "pose_corr", "expr_err", "expr_corr")
LABELS = {"video_fid": "video FID", "csim_source": "CSIM (source)", "pose_err": "pose err",
          "pose_corr": "pose corr", "expr_err": "expr err", "expr_corr": "expr corr"}
_FORMATS = {"video_fid": "{:.2f}", "csim_source": "{:.3f}", "pose_err": "{:.3f}", "pose_corr": "{:.2f}",
            "expr_err": "{:.3f}", "expr_corr": "{:.2f}"}


@dataclass
class CrossOptions:
    """What to evaluate (module docstring). ``max_sources``: the first N clips as sources (every
    clip stays a candidate driver); ``faces``: the dlib metrics (off: not measured)."""

    split: str = "test"
    pairs_per_source: int = 1
    seed: int = 0
    max_sources: int | None = None
    max_frames: int | None = None
    frame_step: int = 1
    batch_size: int = 8
    video_frames: int = 32
    depth_scale_m: float | None = None
    faces: bool = True
    device: str = "cpu"


class DrivingCopy(torch.nn.Module):
    """The all-motion, no-identity end in the forward contract: the output is the driving frame.
    ``DrivingCopy(size)(source (1|B,C,S,S), driving (B,C,S,S))``."""

    def __init__(self, size: int):
        super().__init__()
        self.config = type("CopyConfig", (), {"size": int(size)})()

    def forward(self, source: torch.Tensor, driving: torch.Tensor) -> dict:
        return {"rgbd": driving.clone()}


def clip_identity(clip) -> str:
    """Who is in ``clip`` (a :class:`vfa.data.datasets.Clip`): the person folder of a dataset-layout
    clip, else the clip itself (its name)."""
    if clip.kind == "layout" and clip.ref is not None:
        return f"{clip.ref.split}/{clip.ref.person}"
    return clip.name


def make_pairs(identities: list[str], pairs_per_source: int = 1, seed: int = 0,
               max_sources: int | None = None, path=None) -> list[tuple[int, int]]:
    """``[(source index, driving index)]`` into ``identities`` (one per clip): each of the first
    ``max_sources`` clips with ``pairs_per_source`` clips of other identities, drawn without
    replacement by ``default_rng(seed)`` in source order. One identity only is an
    :class:`InputError` (on ``path``)."""
    kinds = sorted(set(identities))
    if len(kinds) < 2:
        who = f" ({kinds[0]})" if kinds else ""
        raise InputError(f"cross-identity evaluation needs clips of at least 2 identities (person "
                         f"folders of the dataset layout, or separate clips), found {len(kinds)}{who}",
                         path)
    if pairs_per_source < 1:
        raise ValueError("pairs_per_source should be >= 1")
    rng = np.random.default_rng(seed)
    n = len(identities) if max_sources is None else min(max_sources, len(identities))
    pairs = []
    for i in range(n):
        others = np.array([j for j, o in enumerate(identities) if o != identities[i]])
        pick = rng.permutation(others)[:pairs_per_source]
        pairs += [(i, int(j)) for j in pick]
    return pairs


def _middle(n: int, length: int) -> slice:
    """The middle ``length`` of ``n`` items (all of them when there are fewer), as G3AN cuts."""
    if n <= length:
        return slice(0, n)
    start = n // 2 - length // 2
    return slice(start, start + length)


def models_size(model) -> int:
    """The frame size ``S`` a model works at (``model.config.size``)."""
    return int(model.config.size)


class _Row:
    def __init__(self, fid_dim: int | None):
        from vfa.evaluation.metrics import FeatureMoments

        self.csim: list[float] = []
        self.motion: list[dict] = []
        self.frames = 0
        self.pairs = 0
        self.no_face_output = 0
        self.no_face_driving = 0
        self.no_face_source = 0
        self.face_frames = 0
        self.fid = FeatureMoments(fid_dim) if fid_dim else None
        self.short_videos = 0
        self.per_pair: list[dict] = []


def evaluate_cross(models: dict, data, opts: CrossOptions = CrossOptions(), video_fid=None,
                   progress: bool = True, log=None, preview: dict | None = None) -> dict:
    """Score every model of ``models`` (``{name: nn.Module}``, each with ``config.size``) on
    cross-identity pairs of ``data``; returns the report (``rows``: one per model, in order;
    ``pairs``; ``skipped``; ``not_measured``; ``options``). ``video_fid``: a
    :class:`~vfa.evaluation.video_fid.VideoFIDNet` or None. ``preview``: receives, for the first
    pair, ``"source"``, ``"driving"`` and each model's name -> ``(B,4,S,S)`` CPU tensors
    (:func:`vfa.evaluation.reconstruction.preview_image`)."""
    from tqdm import tqdm

    from vfa.data.datasets import read_clip_frames
    from vfa.evaluation import metrics as M
    from vfa.evaluation.metrics import FeatureMoments
    from vfa.evaluation.motion_transfer import face_features, track_agreement
    from vfa.evaluation.reconstruction import source_and_preprocessor

    log = log or (lambda msg: print(msg, file=sys.stderr))
    if opts.frame_step < 1 or opts.batch_size < 1 or opts.video_frames < 1:
        raise ValueError("frame_step, batch_size and video_frames should be >= 1")
    clips, skipped = find_eval_clips(data, opts.split, opts.depth_scale_m)
    for files, why in skipped:
        log(f"vfa: warning: skipping clip ({why}): {', '.join(files)}")
    identities = [clip_identity(c) for c in clips]
    pairs = make_pairs(identities, opts.pairs_per_source, opts.seed, opts.max_sources, data)
    device = torch.device(opts.device)
    faces = M.DlibFaces(landmarks="dlib") if opts.faces else None
    if video_fid is not None:
        video_fid = video_fid.to(device)
    sizes, dtypes = prepare_models(models, device)
    dim = video_fid.feature_dim if video_fid is not None else None
    rows = {name: _Row(dim) for name in models}

    def driving_indices(n: int) -> list[int]:
        idx = list(range(1, n, opts.frame_step))
        return idx[: opts.max_frames] if opts.max_frames else idx

    bad: dict[int, str] = {}
    total = sum(len(driving_indices(clips[j].n_frames)) for _, j in pairs) * len(models)
    real_fid = {}
    with tqdm(total=total, unit="frame", desc="vfa evaluate --cross", disable=not progress,
              file=sys.stderr) as bar, torch.no_grad():
        for size, names in sizes.items():
            cache: dict[int, dict] = {}

            def load(k: int):
                """Clip ``k`` at this size: its source tensor, driving tensors, faces (cached)."""
                if k in cache or k in bad:
                    return cache.get(k)
                clip = clips[k]
                try:
                    prep, c0, d0 = source_and_preprocessor(clip, size)
                    idx = driving_indices(clip.n_frames)
                    frames = read_clip_frames(clip, idx)
                except (InputError, ValueError, OSError) as err:
                    bad[k] = str(getattr(err, "problem", err))
                    log(f"vfa: warning: skipping clip ({bad[k]}): {clip.name}")
                    return None
                src = prep.tensor(c0, d0)[None]
                drv = torch.stack([prep.tensor(c, d) for c, d in frames])
                if src.shape[1] != drv.shape[1]:
                    raise InputError("source and driving frames differ in channels", clip.name)
                entry = {"source": src, "driving": drv, "src_face": None, "drv_feat": None}
                if faces is not None:
                    f = faces(M.to_uint8(src)[0])
                    entry["src_face"] = f
                    feats = []
                    for im in M.to_uint8(drv):
                        g = faces(im)
                        feats.append(None if g is None else face_features(g.landmarks))
                    entry["drv_feat"] = feats
                cache[k] = entry
                return entry

            if video_fid is not None:  # the real videos: every clip of the data
                real = real_fid[size] = FeatureMoments(video_fid.feature_dim)
                for k in range(len(clips)):
                    e = load(k)
                    if e is not None and len(e["driving"]) >= MIN_VIDEO_FRAMES:
                        v = e["driving"][_middle(len(e["driving"]), opts.video_frames)]
                        real.add(video_fid(v[None].to(device)))
            for pi, (i, j) in enumerate(pairs):
                S, D = load(i), load(j)
                n = len(driving_indices(clips[j].n_frames))
                if S is None or D is None:
                    bar.update(n * len(names))
                    continue
                if S["source"].shape[1] != D["driving"].shape[1]:
                    log(f"vfa: warning: skipping pair (one clip has depth, the other not): "
                        f"{clips[i].name} -> {clips[j].name}")
                    bar.update(n * len(names))
                    continue
                source = S["source"].to(device)
                driving = D["driving"]
                if preview is not None and not preview:
                    preview["source"] = S["source"].expand(len(driving), -1, -1, -1).clone()
                    preview["driving"] = driving.clone()
                    preview["_take"] = set(names)
                for name in names:
                    r = rows[name]
                    dt = dtypes[name]
                    outs = []
                    for start in range(0, len(driving), opts.batch_size):
                        chunk = driving[start:start + opts.batch_size].to(device)
                        outs.append(models[name](source.to(dt), chunk.to(dt))["rgbd"].float().cpu())
                        bar.update(len(chunk))
                    out = torch.cat(outs)
                    if preview is not None and name in preview.get("_take", ()):
                        preview[name if name not in ("source", "driving") else f"{name} (model)"] = out.clone()
                        preview["_take"].discard(name)
                    r.pairs += 1
                    r.frames += len(out)
                    pair = {"source": clips[i].name, "driving": clips[j].name, "frames": len(out)}
                    if faces is not None:
                        sf = S["src_face"]
                        if sf is None:
                            r.no_face_source += 1
                        fo, fd, csim = [], [], []
                        for df, im in zip(D["drv_feat"], M.to_uint8(out)):
                            g = faces(im)
                            if g is None:
                                r.no_face_output += 1
                                continue
                            if sf is not None:
                                csim.append(M.identity_cosine(g.embedding, sf.embedding))
                            if df is None:
                                r.no_face_driving += 1
                                continue
                            fo.append(face_features(g.landmarks))
                            fd.append(df)
                        r.csim += csim
                        r.face_frames += len(fo)
                        agree = track_agreement(np.array(fo).reshape(-1, 7), np.array(fd).reshape(-1, 7))
                        if fo:
                            r.motion.append(agree)
                        pair.update(csim_source=float(np.mean(csim)) if csim else None,
                                    face_frames=len(fo),
                                    **{k: agree[k] for k in ("pose_err", "expr_err", "pose_corr", "expr_corr")})
                    if r.fid is not None:
                        if len(out) >= MIN_VIDEO_FRAMES:
                            r.fid.add(video_fid(out[_middle(len(out), opts.video_frames)][None].to(device)))
                        else:
                            r.short_videos += 1
                    r.per_pair.append(pair)

    not_measured = {}
    if video_fid is None:
        not_measured["video_fid"] = ("no video-FID ResNeXt-101 weights given (--video-fid-weights: "
                                     "kenshohara's resnext-101-kinetics.pth)")
    if faces is None:
        for k in COLUMNS[1:]:
            not_measured[k] = "face metrics turned off (--no-faces)"
    out_rows = []
    for name, r in rows.items():
        row = {"model": name, "pairs": r.pairs, "frames": r.frames, "face_frames": r.face_frames,
               "no_face_source": r.no_face_source, "no_face_driving": r.no_face_driving,
               "no_face_output": r.no_face_output}
        row["csim_source"] = float(np.mean(r.csim)) if r.csim and faces is not None else None
        for k in ("pose_err", "expr_err", "pose_corr", "expr_corr"):
            v = [m[k] for m in r.motion if m[k] is not None]
            row[k] = float(np.mean(v)) if v else None
        row["video_fid"] = None
        row["video_fid_videos"] = r.fid.n if r.fid is not None else 0
        row["video_fid_real_videos"] = real_fid[models_size(models[name])].n if r.fid is not None else 0
        row["short_videos"] = r.short_videos
        if r.fid is not None and r.fid.n >= 2 and row["video_fid_real_videos"] >= 2:
            row["video_fid"] = r.fid.fid(real_fid[models_size(models[name])])
        row["per_pair"] = r.per_pair
        out_rows.append(row)
    if video_fid is not None and all(r["video_fid"] is None for r in out_rows):
        not_measured["video_fid"] = (f"fewer than 2 videos of at least {MIN_VIDEO_FRAMES} frames "
                                     f"(generated or real); use longer clips or a smaller --frame-step")
    return {"data": str(data), "options": asdict(opts), "rows": out_rows,
            "pairs": [{"source": clips[i].name, "source_identity": identities[i],
                       "driving": clips[j].name, "driving_identity": identities[j]} for i, j in pairs],
            "identities": len(set(identities)), "clips": len(clips),
            "skipped": [{"files": f, "reason": w} for f, w in skipped] +
                       [{"files": [clips[k].name], "reason": w} for k, w in bad.items()],
            "not_measured": not_measured,
            "networks": {"faces": "dlib 68-point shape predictor (pose/expression features) + dlib "
                                  "ResNet 128-d face embedding (face_recognition_models)",
                         "video_fid": ("3D ResNeXt-101 (kenshohara/3D-ResNets-PyTorch layout), "
                                       f"112x112, middle {opts.video_frames} frames, global average "
                                       "pool, 2048-d") if video_fid is not None else None}}


def _cell(key: str, value) -> str:
    return "n/m" if value is None else _FORMATS[key].format(value)


def table(report: dict) -> str:
    """The report as a markdown table (the paper's Table 2 column first, then the measures that
    need no downloaded weights), a line per metric not measured and the face counts."""
    lines = ["| model | " + " | ".join(LABELS[c] for c in COLUMNS) + " | pairs | frames |",
             "|---|" + "---|" * (len(COLUMNS) + 2)]
    for r in report["rows"]:
        lines.append(f"| {r['model']} | " + " | ".join(_cell(c, r[c]) for c in COLUMNS) +
                     f" | {r['pairs']} | {r['frames']} |")
    lines += not_measured_lines(report["not_measured"], LABELS)
    lines.append(f"\n{len(report['pairs'])} pairs of {report['clips']} clips, {report['identities']} "
                 f"identities (source frame 0 of one identity, driving frames of another)")
    if "csim_source" not in report["not_measured"]:
        for r in report["rows"]:
            lines.append(f"\n{r['model']}: pose/expression over {r['face_frames']} of {r['frames']} "
                         f"frames (no face found by dlib: {r['no_face_output']} output, "
                         f"{r['no_face_driving']} driving, {r['no_face_source']} source pairs)")
    return "\n".join(lines)


def csv_text(report: dict) -> str:
    """One CSV row per model: the table's columns and the counts (empty = not measured)."""
    cols = ("model",) + COLUMNS + ("pairs", "frames", "face_frames", "no_face_source", "no_face_driving",
                                   "no_face_output", "video_fid_videos", "video_fid_real_videos",
                                   "short_videos")
    return rows_csv(report["rows"], cols)
