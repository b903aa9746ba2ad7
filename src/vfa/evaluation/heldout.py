"""Held-out people: the network against the landmark baseline on faces it has never seen.

For each held-out photo (the test split of a photo world's ``photos.json``, one photo per person),
the performer is that photo's face (:func:`~vfa.synthetic.world.template_head`) rendered as
an RGBD clip, and the avatar is the same face remeshed to another topology
(:func:`~vfa.synthetic.avatars.make_avatar`, ``"remeshed"``) whose ground truth is the
same expression rig. The clip (:func:`heldout_sequence`) is a neutral frame, one segment per
expression (jaw, smile, pucker, brows, blink, each rising and falling) and talking; ``with_pose``
adds a seated performer's head motion (turns and up to a few cm along the camera axis).

Every method runs through :func:`vfa.pipeline.animate` itself (``network``: ``--motion vfa
--eyes network``, the paper's path; ``landmarks``: ``--motion landmarks``) except ``oracle``,
the exact flow through the same rig (the ceiling), and ``rest`` (no motion, the floor, 0 by
definition). Scores: :mod:`vfa.evaluation.motion_scores`, overall and per expression segment.

``view``: ``"crop"`` writes the driving clip in the dataset layout (face crops like training
clips, no detection at run time); ``"wide"`` writes an RGBD image folder seen like a real
capture (the face filling :data:`WIDE_FILL` of a 256-pixel frame), which ``vfa animate`` crops
with MediaPipe as it does any folder or video; ``"rgb"`` writes the same frames as a plain RGB
``.mp4`` with no depth, which ``vfa animate`` reads with depth estimated from MediaPipe's face
mesh (:mod:`vfa.data.pseudo_depth`): against ``"wide"``, the cost of estimating the depth.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

SEGMENTS = ("jaw", "smile", "pucker", "brows", "blink")
_SEGMENT_EXPR = {"jaw": ("jaw_open", 0.8), "smile": ("smile", 1.0), "pucker": ("pucker", 1.0),
                 "brows": ("brow", 1.0), "blink": (("blink_right", "blink_left"), 1.0)}
SEGMENT_FRAMES = 9
WIDE_FILL = 0.45
METHODS = ("network", "landmarks", "oracle")


def heldout_sequence(seed: int = 5, talk_frames: int = 30, with_pose: bool = False):
    """``expr (T, E)``, ``pose (T, 6)`` and ``segments {name: frame indices}``: frame 0 neutral,
    then :data:`SEGMENTS` one after another (each :data:`SEGMENT_FRAMES` frames rising to its peak
    and back), then ``talk_frames`` of talking (segment ``"talk"``). ``with_pose``: the talking
    trajectory's head pose over the whole clip, relative to its first frame (frame 0 stays the
    rest pose); else the pose is zero."""
    from vfa.synthetic.expressions import EXPRESSIONS, TrajectoryConfig, talking_trajectory

    E = len(EXPRESSIONS)
    rise = np.sin(np.linspace(0, np.pi, SEGMENT_FRAMES + 2)[1:-1])
    parts, segments, t = [np.zeros((1, E))], {}, 1
    for name in SEGMENTS:
        keys, peak = _SEGMENT_EXPR[name]
        block = np.zeros((SEGMENT_FRAMES, E))
        for k in (keys if isinstance(keys, tuple) else (keys,)):
            block[:, EXPRESSIONS.index(k)] = peak * rise
        parts.append(block)
        segments[name] = np.arange(t, t + SEGMENT_FRAMES)
        t += SEGMENT_FRAMES
    talk_expr, _ = talking_trajectory(talk_frames, seed)
    parts.append(talk_expr)
    segments["talk"] = np.arange(t, t + talk_frames)
    expr = np.concatenate(parts)
    pose = np.zeros((len(expr), 6))
    if with_pose:
        cfg = TrajectoryConfig(yaw_deg=20.0, pitch_deg=10.0, roll_deg=6.0, txy_m=0.012, tz_m=0.04)
        _, p = talking_trajectory(len(expr), seed + 1, cfg)
        pose = p - p[:1]
    return expr, pose, segments


def write_wide_folder(root, head, expr: np.ndarray, pose: np.ndarray, size: int = 256,
                      fps: float = 30.0) -> Path:
    """Render ``head`` through ``expr``/``pose`` as an RGBD image folder (``rgb/``, ``depth/`` 16-bit
    PNG millimetres, ``meta.json`` with ``K`` and ``fps``), the face filling :data:`WIDE_FILL`."""
    from PIL import Image

    from vfa.synthetic.clips import render_frames
    from vfa.errors import atomic_path

    root = Path(root)
    cam = head.camera(size, fill=WIDE_FILL)
    with atomic_path(root) as tmp:
        (tmp / "rgb").mkdir(parents=True)
        (tmp / "depth").mkdir()
        for i, (color, depth, _) in enumerate(render_frames(head, expr, pose, cam)):
            Image.fromarray(color).save(tmp / "rgb" / f"{i:05d}.png")
            mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
            Image.fromarray(mm).save(tmp / "depth" / f"{i:05d}.png")
        (tmp / "meta.json").write_text(json.dumps({"K": cam.K.tolist(), "fps": fps,
                                                   "depth_scale_m": 0.001}))
    return root


def write_rgb_video(path, head, expr: np.ndarray, pose: np.ndarray, size: int = 256,
                    fps: float = 30.0) -> Path:
    """The frames of :func:`write_wide_folder` as a plain RGB video (H.264, no depth)."""
    import av

    from vfa.synthetic.clips import render_frames
    from vfa.errors import atomic_path

    path = Path(path)
    cam = head.camera(size, fill=WIDE_FILL)
    with atomic_path(path) as tmp:
        with av.open(str(tmp), "w", format="mp4") as c:
            s = c.add_stream("libx264", rate=int(round(fps)), options={"crf": "14"})
            s.width, s.height, s.pix_fmt = size, size, "yuv420p"
            for color, _, _ in render_frames(head, expr, pose, cam):
                for pkt in s.encode(av.VideoFrame.from_ndarray(color, format="rgb24")):
                    c.mux(pkt)
            for pkt in s.encode():
                c.mux(pkt)
    return path


def heldout_people(photos_json, max_people: int | None = None, split: str = "test") -> list[str]:
    """One photo per held-out person of a photo world's ``photos.json`` (the first by name);
    ``split="train"``: one per training person instead (people the network has seen)."""
    d = json.loads(Path(photos_json).read_text())
    people = d.get("people", {})
    seen, out = set(), []
    for p in sorted(d[split]):
        key = people.get(p, p)
        if key in seen:
            continue
        seen.add(key)
        out.append(p)
    return out[:max_people] if max_people else out


def _write_json(path, obj, indent=None) -> None:
    """``obj`` as JSON at ``path``, written whole or not at all."""
    from vfa.errors import atomic_path

    with atomic_path(path) as tmp:
        Path(tmp).write_text(json.dumps(obj, indent=indent))


def _score_all(P: np.ndarray, gt: np.ndarray, face: np.ndarray, segments: dict) -> dict:
    from vfa.evaluation.motion_scores import motion_scores

    P, gt = P[:, face], gt[:, face]
    out = {"all": motion_scores(P, gt)}
    for name, f in segments.items():
        out[name] = motion_scores(P, gt, np.concatenate([[0], f]))
    return out


def animate_options(method: str, checkpoint, network_options: dict | None = None, **fields):
    """The :class:`~vfa.pipeline.AnimateOptions` of one method's ``vfa animate`` run: ``"network"``
    (``--motion vfa``) with ``network_options`` over ``fields``, or the landmark baseline with
    ``fields`` alone (its results are cached without the network's options); ``--eyes network``,
    no preview."""
    from vfa.pipeline import AnimateOptions

    base = dict(checkpoint=str(checkpoint), motion="vfa" if method == "network" else "landmarks", eyes="network",
                preview=False, **fields)
    return AnimateOptions(**{**base, **((network_options or {}) if method == "network" else {})})


def evaluate_person(photo: str, checkpoint, out_dir, size: int, with_pose: bool, view: str = "crop",
                    seed: int = 5, methods=METHODS, batch_size: int = 4, crop_scale: float | None = None,
                    flow: str = "dense", head: str = "depth", network_options: dict | None = None) -> dict:
    """Scores of every method for one held-out ``photo`` (see the module docstring); ``flow``: the
    network's flow for the retarget (``vfa animate --flow``: ``"dense"`` the paper's distilled one,
    ``"generator"`` the generator's own); ``head``: ``vfa animate --head``; ``network_options``: more
    :class:`~vfa.pipeline.AnimateOptions` fields for the network alone (``rig``, ``smooth_frames``;
    the baselines are cached without them)."""
    import tempfile
    import warnings

    from vfa.synthetic.avatars import make_avatar
    from vfa.synthetic.world import template_head
    from vfa.evaluation.retarget_eval import oracle_through_setup, write_driving_clip
    from vfa.avatar import setup_avatar
    from vfa.pipeline import AnimateOptions, animate

    driver = template_head(photo, 10000)
    av = make_avatar("remeshed", photo=photo)
    expr, pose, segments = heldout_sequence(seed, with_pose=with_pose)
    gt = av.animate(expr, pose if with_pose else None).astype(np.float64)
    face = np.arange(av.head.n_face_vertices)
    name = Path(photo).stem[-40:]
    out_dir = Path(out_dir)
    variant = f"{'pose' if with_pose else 'expr'}-{view}"
    if view == "crop":
        driving = write_driving_clip(out_dir / "driving" / variant, driver, expr, pose, size, name)
    elif view == "wide":
        driving = out_dir / "driving" / variant / name
        if not driving.exists():
            write_wide_folder(driving, driver, expr, pose)
    elif view == "rgb":
        driving = out_dir / "driving" / variant / f"{name}.mp4"
        if not driving.exists():
            write_rgb_video(driving, driver, expr, pose)
    else:
        raise ValueError(f"view must be 'crop', 'wide' or 'rgb', got {view!r}")
    res = {"rest": _score_all(np.broadcast_to(gt[0], gt.shape), gt, face, segments)}
    # the methods without a network do not change with the checkpoint: cached per person
    from vfa.data.preprocess import CROP_SCALE

    scale = CROP_SCALE if crop_scale is None else crop_scale
    cache = out_dir / "baselines" / variant / f"{name}-{size}-crop{scale:g}-0.json"
    cached = json.loads(cache.read_text()) if cache.exists() else {}
    with tempfile.TemporaryDirectory(prefix="vfa-heldout-") as tmp:
        obj = Path(tmp) / "avatar.obj"
        av.export(obj)
        if "oracle" in methods:
            if "oracle" not in cached:
                setup = setup_avatar(obj, size, AnimateOptions())
                cached["oracle"] = _score_all(oracle_through_setup(setup, gt), gt, face, segments)
            res["oracle"] = cached["oracle"]
        for method in methods:
            if method == "oracle":
                continue
            if method != "network" and method in cached:
                res[method] = cached[method]
                continue
            opts = animate_options(method, checkpoint, batch_size=batch_size, crop_scale=crop_scale, flow=flow,
                                   head=head, network_options=network_options)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                summary = animate(obj, driving, Path(tmp) / method, opts, progress=False)
            with np.load(Path(tmp) / method / "animation.npz") as z:
                P = np.asarray(z["positions"], dtype=np.float64)
            res[method] = _score_all(P, gt, face, segments)
            res[method]["frames_without_face"] = summary["frames_without_face"]
            if method != "network":
                cached[method] = res[method]
    _write_json(cache, cached)
    return res


def evaluate_heldout(checkpoint, photos_json, out_dir="runs/heldout", max_people: int | None = 6,
                     views=("crop",), poses=(False, True), methods=METHODS, crop_scale: float | None = None,
                     flow: str = "dense", head: str = "depth", network_options: dict | None = None,
                     log=print) -> dict:
    """:func:`evaluate_person` for every held-out person, view and pose setting; writes
    ``out_dir/heldout.json`` and returns the report."""
    from vfa.evaluation.retarget_eval import checkpoint_info

    out_dir = Path(out_dir)
    info = checkpoint_info(checkpoint)
    people = heldout_people(photos_json, max_people)
    report = {"checkpoint": info, "photos_json": str(photos_json), "people": people, "crop_scale": crop_scale,
              "flow": flow, "head": head, "network_options": network_options or {},
              "methods": list(methods), "results": {}}
    log(f"held-out people ({len(people)}): {', '.join(Path(p).name for p in people)}")
    for view in views:
        for with_pose in poses:
            key = f"{'with_pose' if with_pose else 'expr_only'}/{view}"
            report["results"][key] = {}
            for p in people:
                r = evaluate_person(p, checkpoint, out_dir, info["size"], with_pose, view, methods=methods,
                                    crop_scale=crop_scale, flow=flow, head=head,
                                    network_options=network_options)
                report["results"][key][Path(p).name] = r
                log(f"{key} {Path(p).name[:40]:40s} " + " | ".join(
                    f"{m} {100 * r[m]['all']['with_pose']:.0f}/{100 * r[m]['all']['expression']:.0f}/"
                    f"{100 * r[m]['all']['deforming']:.0f}%" for m in methods if m in r))
    _write_json(out_dir / "heldout.json", report, indent=1)
    return report


def table(report: dict) -> str:
    """Median over people of each score, per setting and method, as markdown; then per expression
    segment (deforming vertices) and per person."""
    lines = []
    for key, per in report["results"].items():
        lines += [f"\n{key}: median over {len(per)} held-out people (explained motion, %)", "",
                  "| method | with pose | expression | deforming | mean error mm |", "|---|---|---|---|---|"]
        methods = [m for m in report["methods"] + ["rest"] if all(m in r for r in per.values())]
        for m in methods:
            vals = {s: np.median([r[m]["all"][s] for r in per.values()])
                    for s in ("with_pose", "expression", "deforming", "mean_mm")}
            lines.append(f"| {m} | {100 * vals['with_pose']:.0f} | {100 * vals['expression']:.0f} | "
                         f"{100 * vals['deforming']:.0f} | {vals['mean_mm']:.2f} |")
        lines += ["", "deforming vertices explained per expression (median, %):", "",
                  "| method | " + " | ".join(SEGMENTS + ("talk",)) + " |",
                  "|---|" + "---|" * (len(SEGMENTS) + 1)]
        for m in methods:
            if m == "rest":
                continue
            cells = [f"{100 * np.nanmedian([r[m][s]['deforming'] for r in per.values()]):.0f}"
                     for s in SEGMENTS + ("talk",)]
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        lines += ["", "per person (with pose / deforming, %):", "",
                  "| person | " + " | ".join(m for m in methods if m != "rest") + " |",
                  "|---|" + "---|" * len([m for m in methods if m != "rest"])]
        for name, r in per.items():
            cells = [f"{100 * r[m]['all']['with_pose']:.0f} / {100 * r[m]['all']['deforming']:.0f}"
                     for m in methods if m != "rest"]
            lines.append(f"| {name[:48]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
