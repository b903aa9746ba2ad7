"""Same-identity reconstruction (the paper's Sec. 4.3.1, Table 1), for any model with the
animation network's forward contract.

For each clip of the held-out data, the source is the clip's first frame and the driving frames
are the remaining frames (the paper: "the first frame as the source image and the remaining frames
as driving frames"), optionally every ``frame_step``-th and at most ``max_frames`` of them. The
model reconstructs each driving frame from the source and the driving frame itself:
``out = model(source (1,4,S,S), driving (B,4,S,S))``, ``out["rgbd"] (B,4,S,S)``, and every metric
compares ``out["rgbd"]`` with the driving frame (:mod:`vfa.evaluation.metrics`). Frames are
preprocessed as the trainer does (:class:`vfa.data.preprocess.ClipPreprocessor`, fitted on the
clip's first frame; dataset-layout clips use their stored depth map).

Averages are over all driving frames of all clips (each frame counts once). AKD, AED and CSIM
average over the frames where dlib finds a face in both the driving and the reconstructed frame;
the frames where it does not are counted and reported (``no_face_driving``,
``no_face_reconstruction``), never silently dropped. Depth metrics use the clips with depth only.

With ground truth (synthetic dataset-layout clips with ``gt/<clip>.npz``, not face-cropped) and an
``out["flow"]`` (the generator's final backward flow), also ``flow_epe_px``: the mean end-point
error in pixels of that flow against the exact flow of the ground-truth meshes
(:class:`vfa.data.correspondence.ClipFlows`) on the pixels where it is defined, and
``flow_explained``: ``1 - EPE(model) / EPE(identity flow)``, DESIGN's "explained motion" for the
flow (1 perfect, 0 no better than no motion).

LPIPS and FID are measured only when their networks are given (:mod:`vfa.evaluation.lpips`,
:mod:`vfa.evaluation.fid`); otherwise they are ``None`` with the reason in ``not_measured``.
FID compares the set of reconstructed frames with the set of driving frames (InceptionV3 pool3,
image FID; the paper's Table 2 is a video FID on cross-identity retargeting, with ResNeXt-101 3D).
"""

from __future__ import annotations

import math
import sys
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from vfa.errors import InputError

#: Table 1's columns (paper order), then ours
PAPER_COLUMNS = ("l1", "lpips", "akd", "aed", "csim", "depth_l1", "l_sm")
EXTRA_COLUMNS = ("depth_l1_mm", "fid", "flow_epe_px", "flow_explained")
LABELS = {"l1": "L1", "lpips": "LPIPS", "akd": "AKD", "aed": "AED", "csim": "CSIM",
          "depth_l1": "Depth L1", "l_sm": "L_sm", "depth_l1_mm": "Depth L1 (mm)", "fid": "FID",
          "flow_epe_px": "flow EPE (px)", "flow_explained": "flow explained"}


@dataclass
class EvalOptions:
    """What to evaluate. ``split``: the dataset layout's split (other data formats have none);
    ``max_clips`` / ``max_frames``: caps (clips in sorted order; driving frames per clip);
    ``faces``: AKD/AED/CSIM with dlib (off: reported as not measured); ``akd_landmarks``:
    ``"dlib"`` (68 points) or ``"mediapipe"`` (468 FaceMesh points) for AKD."""

    split: str = "test"
    max_clips: int | None = None
    max_frames: int | None = None
    frame_step: int = 1
    batch_size: int = 8
    depth_scale_m: float | None = None  # RGBD folders: metres per depth unit (None: as the folder says)
    faces: bool = True
    akd_landmarks: str = "dlib"
    device: str = "cpu"


class StillModel(torch.nn.Module):
    """The no-motion floor in the forward contract: the reconstruction is the source frame itself,
    the flow the identity. ``StillModel(size)(source (1|B,C,S,S), driving (B,C,S,S))``."""

    def __init__(self, size: int):
        super().__init__()
        self.config = type("StillConfig", (), {"size": int(size)})()

    def forward(self, source: torch.Tensor, driving: torch.Tensor) -> dict:
        from vfa.animation.layers import identity_grid

        B, _, H, W = driving.shape
        flow = identity_grid(H, W, driving.device, driving.dtype).expand(B, -1, -1, -1)
        return {"rgbd": source.expand_as(driving).clone(), "flow": flow}


def find_eval_clips(data, split: str, depth_scale_m: float | None = None):
    """``(clips, skipped)`` of ``data`` (:func:`vfa.data.datasets.find_clips`), one-line errors for a
    missing path, a dataset layout without ``split``, or no usable clip."""
    from vfa.data.datasets import find_clips

    data = Path(data)
    if not data.exists():
        raise InputError("no such file or directory", data)
    good, bad = find_clips(data, "auto", split, depth_scale_m)
    if any(c.kind == "layout" for c in good) and not (data / split).is_dir():
        have = sorted(p.name for p in data.iterdir() if p.is_dir() and not p.name.startswith("."))
        raise InputError(f"dataset has no split {split!r} (it has {', '.join(have)}); pass "
                         f"--split", data)
    if not good:
        why = f"; {len(bad)} skipped, first: {bad[0][1]} ({bad[0][0][0]})" if bad else ""
        raise InputError("no clip to evaluate: expected the dataset layout <root>/<split>/<person>/"
                         "color/<clip>.mp4 + depth/<clip>.nut, RGBD folders or RGB videos" + why, data)
    return good, bad


def source_and_preprocessor(clip, size: int):
    """``(preprocessor, color, depth)``: the clip's preprocessing as training and ``vfa animate``
    do it (:func:`vfa.data.datasets.clip_preprocessor`) and its frame 0, the source."""
    from vfa.data.datasets import clip_preprocessor, read_clip_frames

    (color, depth), = read_clip_frames(clip, [0])
    return clip_preprocessor(clip, size, first=(color, depth)), color, depth


def prepare_models(models: dict, device) -> tuple[dict, dict]:
    """Move every model to ``device`` in eval mode; returns ``({size: [names]}, {name: dtype})``:
    the models grouped by their ``config.size`` (frames are prepared once per size) and the dtype
    of each one's saved weights (a model is fed that). A model without ``config.size`` is refused."""
    sizes: dict[int, list[str]] = {}
    for name, model in models.items():
        size = getattr(getattr(model, "config", None), "size", None)
        if not isinstance(size, int):
            raise ValueError(f"model {name!r} has no config.size")
        sizes.setdefault(size, []).append(name)
        model.to(device).eval()
    dtypes = {name: next((p.dtype for p in m.parameters() if p.is_floating_point()), torch.float32)
              for name, m in models.items()}
    return sizes, dtypes


def _clip_flows(clip, size: int):
    """:class:`~vfa.data.correspondence.ClipFlows` of a synthetic layout clip, else None."""
    if clip.kind != "layout" or not clip.ref.gt_path.is_file():
        return None
    from vfa.data import layout
    from vfa.data.correspondence import ClipFlows

    meta = layout.read_meta(clip.ref)
    try:
        return ClipFlows(clip.ref.gt_path, (int(meta["width"]), int(meta["height"])), size)
    except (KeyError, ValueError) as err:
        warnings.warn(f"{clip.ref.gt_path}: ground truth not usable ({err})", stacklevel=2)
        return None


class _Scores:
    """Per-frame values of one model, pooled over clips, with per-clip means."""

    def __init__(self, fid_dim: int | None):
        from vfa.evaluation.metrics import FeatureMoments

        self.values: dict[str, list[float]] = {k: [] for k in PAPER_COLUMNS + EXTRA_COLUMNS}
        self.flow = [0.0, 0.0, 0]  # sum EPE model, sum EPE identity, valid pixels
        self.no_face_driving = 0
        self.no_face_reconstruction = 0
        self.frames = 0
        self.depth_frames = 0
        self.fid = FeatureMoments(fid_dim) if fid_dim else None
        self.per_clip: dict[str, dict] = {}

    def mean(self, key: str):
        v = [x for x in self.values[key] if not math.isnan(x)]
        return float(np.mean(v)) if v else None


def _flow_sums(flow: torch.Tensor, gt: np.ndarray, valid: np.ndarray) -> tuple[float, float, int]:
    """``flow (H,W,2)`` grid coords vs ground truth: (sum EPE px, sum identity EPE px, n valid)."""
    from vfa.animation.layers import identity_grid

    H, W = valid.shape
    g = torch.from_numpy(gt).to(torch.float64)
    m = torch.from_numpy(valid)
    f = flow.detach().to("cpu", torch.float64)
    ident = identity_grid(H, W, dtype=torch.float64)[0]
    scale = torch.tensor([W / 2, H / 2], dtype=torch.float64)
    e = ((f - g) * scale).norm(dim=-1)[m]
    e0 = ((ident - g) * scale).norm(dim=-1)[m]
    return float(e.sum()), float(e0.sum()), int(m.sum())


def evaluate_models(models: dict, data, opts: EvalOptions = EvalOptions(), lpips=None, fid=None,
                    progress: bool = True, log=None, preview: dict | None = None) -> dict:
    """Score every model of ``models`` (``{name: nn.Module}``, each with ``config.size``) on the
    clips of ``data``; returns the report (``rows``: one per model, in order; ``clips``;
    ``skipped``; ``not_measured``; ``options``). ``lpips``: an :class:`~vfa.evaluation.lpips.LPIPS`
    or None; ``fid``: a :class:`~vfa.evaluation.fid.FIDInception` or None. ``preview``: a dict
    that receives, for the first batch of the first clip, ``"driving"`` and each model's name ->
    ``(B,4,S,S)`` tensors on the CPU (for :func:`preview_image`)."""
    from tqdm import tqdm

    from vfa.data.datasets import read_clip_frames
    from vfa.evaluation import metrics as M
    from vfa.evaluation.metrics import FeatureMoments

    log = log or (lambda msg: print(msg, file=sys.stderr))
    if opts.frame_step < 1 or opts.batch_size < 1:
        raise ValueError("frame_step and batch_size should be >= 1")
    clips, skipped = find_eval_clips(data, opts.split, opts.depth_scale_m)
    for files, why in skipped:
        log(f"vfa: warning: skipping clip ({why}): {', '.join(files)}")
    if opts.max_clips:
        clips = clips[: opts.max_clips]
    device = torch.device(opts.device)
    faces = M.DlibFaces(landmarks=opts.akd_landmarks) if opts.faces else None
    if lpips is not None:
        lpips = lpips.to(device)
    if fid is not None:
        fid = fid.to(device)
    sizes, dtypes = prepare_models(models, device)
    scores = {name: _Scores(2048 if fid is not None else None) for name in models}
    real_fid = {size: FeatureMoments(2048) for size in sizes} if fid is not None else {}

    def driving_indices(n: int) -> list[int]:
        idx = list(range(1, n, opts.frame_step))
        return idx[: opts.max_frames] if opts.max_frames else idx

    total = sum(len(driving_indices(c.n_frames)) for c in clips) * len(models)
    clip_info = []
    bad_clips = []
    with tqdm(total=total, unit="frame", desc="vfa evaluate", disable=not progress,
              file=sys.stderr) as bar, torch.no_grad():
        for size, names in sizes.items():
            for clip in clips:
                idx = driving_indices(clip.n_frames)
                try:
                    prep, c0, d0 = source_and_preprocessor(clip, size)
                except (InputError, ValueError, OSError) as err:
                    why = str(getattr(err, "problem", err))
                    bad_clips.append(([str(f) for f in clip.files], why))
                    log(f"vfa: warning: skipping clip ({why}): {clip.name}")
                    bar.update(len(idx) * len(names))
                    continue
                has_depth = d0 is not None
                source = prep.tensor(c0, d0)[None].to(device)
                flows = _clip_flows(clip, size) if has_depth else None
                half = prep.depth_norm.half_range_m if prep.depth_norm is not None else None
                dn = prep.depth_norm
                per_clip = {name: {k: [] for k in PAPER_COLUMNS + ("depth_l1_mm",)} for name in names}
                for start in range(0, len(idx), opts.batch_size):
                    chunk = idx[start:start + opts.batch_size]
                    frames = read_clip_frames(clip, chunk)
                    driving = torch.stack([prep.tensor(c, d) for c, d in frames]).to(device)
                    drv_img = M.to_uint8(driving)
                    drv_faces = [faces(im) for im in drv_img] if faces else None
                    gt = [flows(0, j) for j in chunk] if flows is not None else None
                    if fid is not None:
                        real_fid[size].add(fid(driving[:, :3]))
                    if preview is not None and not preview:
                        preview["driving"] = driving.cpu()
                        preview["_take"] = set(names)
                    for name in names:
                        s = scores[name]
                        dt = dtypes[name]
                        out = models[name](source.to(dt), driving.to(dt))
                        pred = out["rgbd"].to(driving.dtype)
                        if preview is not None and name in preview.get("_take", ()):
                            preview[name] = pred.detach().cpu()
                            preview["_take"].discard(name)
                        vals = {"l1": M.rgb_l1(pred, driving)}
                        if lpips is not None:
                            vals["lpips"] = lpips(pred[:, :3].clamp(-1, 1), driving[:, :3])
                        if has_depth:
                            vals["depth_l1"] = M.depth_l1(pred, driving)
                            vals["l_sm"] = M.smooth_metric(pred, driving)
                            vals["depth_l1_mm"] = M.depth_l1_mm(pred, driving, half, dn.background, dn.margin)
                            s.depth_frames += len(chunk)
                        for k, v in vals.items():
                            v = v.detach().cpu().double().tolist()
                            s.values[k] += v
                            per_clip[name][k] += v
                        if fid is not None:
                            s.fid.add(fid(pred[:, :3].clamp(-1, 1)))
                        if faces is not None:
                            for df, im in zip(drv_faces, M.to_uint8(pred)):
                                if df is None:
                                    s.no_face_driving += 1
                                    continue
                                gf = faces(im)
                                if gf is None:
                                    s.no_face_reconstruction += 1
                                    continue
                                row = {"akd": M.keypoint_distance(gf.landmarks, df.landmarks),
                                       "aed": M.identity_distance(gf.embedding, df.embedding),
                                       "csim": M.identity_cosine(gf.embedding, df.embedding)}
                                for k, v in row.items():
                                    s.values[k].append(v)
                                    per_clip[name][k].append(v)
                        if gt is not None and isinstance(out.get("flow"), torch.Tensor):
                            for f, (g, valid) in zip(out["flow"], gt):
                                a, b, n = _flow_sums(f, g, valid)
                                s.flow[0] += a
                                s.flow[1] += b
                                s.flow[2] += n
                        s.frames += len(chunk)
                        bar.update(len(chunk))
                for name in names:
                    scores[name].per_clip[clip.name] = {
                        "frames": len(idx),
                        **{k: (float(np.nanmean(v)) if v else None) for k, v in per_clip[name].items()}}
                if size == next(iter(sizes)):
                    clip_info.append({"clip": clip.name, "kind": clip.kind, "has_depth": has_depth,
                                      "ground_truth_flow": flows is not None,
                                      "driving_frames": len(idx)})

    not_measured = {}
    if lpips is None:
        not_measured["lpips"] = "no LPIPS weights given (--lpips-weights and --lpips-backbone)"
    if fid is None:
        not_measured["fid"] = "no FID Inception weights given (--fid-weights)"
    if faces is None:
        for k in ("akd", "aed", "csim"):
            not_measured[k] = "face metrics turned off (--no-faces)"
    rows = []
    for name, s in scores.items():
        row = {"model": name, "frames": s.frames, "depth_frames": s.depth_frames,
               "face_frames": len(s.values["akd"]), "no_face_driving": s.no_face_driving,
               "no_face_reconstruction": s.no_face_reconstruction}
        for k in PAPER_COLUMNS + ("depth_l1_mm",):
            row[k] = None if k in not_measured else s.mean(k)
        row["fid"] = None
        row["fid_frames"] = s.fid.n if s.fid is not None else 0
        if s.fid is not None:
            size = getattr(models[name].config, "size")
            if s.fid.n >= 2 and real_fid[size].n >= 2:
                row["fid"] = s.fid.fid(real_fid[size])
        row["flow_epe_px"] = s.flow[0] / s.flow[2] if s.flow[2] else None
        row["flow_explained"] = 1 - s.flow[0] / s.flow[1] if s.flow[1] > 0 else None
        row["flow_pixels"] = s.flow[2]
        row["per_clip"] = s.per_clip
        rows.append(row)
    if all(r["flow_epe_px"] is None for r in rows):
        not_measured["flow_epe_px"] = not_measured["flow_explained"] = (
            "no clip with ground-truth geometry (synthetic dataset-layout clips), or no out['flow']")
    if all(r["depth_frames"] == 0 for r in rows):
        for k in ("depth_l1", "l_sm", "depth_l1_mm"):
            not_measured[k] = "no clip with depth"
    return {"data": str(data), "options": asdict(opts), "rows": rows, "clips": clip_info,
            "skipped": [{"files": f, "reason": r} for f, r in skipped + bad_clips],
            "not_measured": not_measured,
            "networks": {"faces": ("dlib 68-point shape predictor" if opts.akd_landmarks == "dlib"
                                   else "MediaPipe FaceMesh 468 points") +
                                  " + dlib ResNet 128-d face embedding (face_recognition_models); "
                                  "the paper used FAN and ArcFace",
                         "lpips": getattr(lpips, "backbone", None),
                         "fid": "InceptionV3 pool3 (pytorch-fid layout), image FID" if fid is not None else None}}


def preview_image(preview: dict, frames: int = 4) -> np.ndarray:
    """A contact sheet ``(H,W,3) uint8``: one row per entry of ``preview`` (driving first, then each
    model), each row ``frames`` frames of color beside their depth (gray, near = bright)."""
    from vfa.evaluation.metrics import to_uint8

    rows = []
    for name, x in preview.items():
        if name.startswith("_"):
            continue
        x = x[:frames].float().clamp(-1, 1)
        rgb = to_uint8(x)
        d = ((x[:, 3] + 1) * 127.5).round().to(torch.uint8).numpy()
        cells = [np.concatenate([c, np.repeat(g[..., None], 3, -1)], 1) for c, g in zip(rgb, d)]
        rows.append(np.concatenate(cells, 1))
    return np.concatenate(rows, 0)


_FORMATS = {"l1": "{:.2f}", "lpips": "{:.3f}", "akd": "{:.3f}", "aed": "{:.3f}", "csim": "{:.3f}",
            "depth_l1": "{:.3f}", "l_sm": "{:.3f}", "depth_l1_mm": "{:.2f}", "fid": "{:.2f}",
            "flow_epe_px": "{:.2f}", "flow_explained": "{:.0%}"}


def _cell(key: str, value) -> str:
    return "n/m" if value is None else _FORMATS[key].format(value)


def not_measured_lines(not_measured: dict, labels: dict) -> list[str]:
    """One line per reason a metric was not measured (``{metric: reason}``), naming its metrics by
    ``labels``; shared by the reconstruction and cross-identity tables."""
    reasons: dict[str, list[str]] = {}
    for k, why in not_measured.items():
        reasons.setdefault(why, []).append(labels[k])
    return [f"\nn/m (not measured): {', '.join(keys)}: {why}" for why, keys in reasons.items()]


def table(report: dict) -> str:
    """The report as a markdown table laid out like the paper's Table 1 (then our extra columns),
    with a line per metric that was not measured and the face-detection counts."""
    cols = PAPER_COLUMNS + EXTRA_COLUMNS
    lines = ["| model | " + " | ".join(LABELS[c] for c in cols) + " | frames |",
             "|---|" + "---|" * (len(cols) + 1)]
    for r in report["rows"]:
        lines.append(f"| {r['model']} | " + " | ".join(_cell(c, r[c]) for c in cols) +
                     f" | {r['frames']} |")
    lines += not_measured_lines(report["not_measured"], LABELS)
    for r in report["rows"]:
        if "akd" not in report["not_measured"]:
            lines.append(f"\n{r['model']}: AKD/AED/CSIM over {r['face_frames']} of {r['frames']} frames "
                         f"(no face found by dlib: {r['no_face_driving']} driving, "
                         f"{r['no_face_reconstruction']} reconstructed)")
    return "\n".join(lines)


def csv_text(report: dict) -> str:
    """One CSV row per model: the table's columns and the frame counts (empty = not measured)."""
    cols = ("model",) + PAPER_COLUMNS + EXTRA_COLUMNS + (
        "frames", "depth_frames", "face_frames", "no_face_driving", "no_face_reconstruction")
    return rows_csv(report["rows"], cols)


def rows_csv(rows: list[dict], cols: tuple) -> str:
    """``rows`` as CSV with the header ``cols``: floats to 6 significant digits, None empty."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow(["" if r[c] is None else (f"{r[c]:.6g}" if isinstance(r[c], float) else r[c])
                    for c in cols])
    return buf.getvalue()
