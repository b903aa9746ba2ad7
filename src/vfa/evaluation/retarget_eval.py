"""Ground-truth evaluation of the mesh retarget module, before any network exists.

:func:`oracle_flow` builds the flow and depth a perfect animation network would output: render
the ground-truth deformed avatar; each foreground pixel hits a triangle at barycentrics ``b``; the
same surface point on the rest avatar, projected into the source camera, is where that pixel
samples the source (backward flow, ``grid_sample`` coordinates, ``align_corners=False``).
Background pixels sample themselves.

:func:`evaluate_sequence` runs a :class:`~vfa.retarget.retarget.MeshRetargeter` on those frames
and compares with the ground-truth vertices: mean and 95th-percentile vertex error in mm and in %
of the face width, and the same on a vertex subset (for example the upper lip).

``python -m vfa.evaluation.retarget_eval`` runs the synthetic-world evaluation (per avatar type,
geodesic vs Euclidean weights, landmark baseline) and writes a JSON report and a figure.

With ``--checkpoint`` (:func:`evaluate_network`) it also scores the trained network end to end:
a held-out identity's synthetic clip drives each avatar through :func:`vfa.pipeline.animate`
(network, and the landmark baseline on the same clip) against the avatar performing the same
trajectory; ``network_vs_landmarks.png`` shows a few frames.
"""

from __future__ import annotations

import numpy as np

__all__ = ["oracle_flow", "evaluate_sequence", "vertex_errors"]


def oracle_flow(rest_vertices: np.ndarray, deformed_mesh, camera, renderer=None):
    """Exact backward flow and depth for the frame showing ``deformed_mesh``.

    Args:
        rest_vertices: ``(V, 3)`` the avatar at rest (same faces as ``deformed_mesh``).
        deformed_mesh: :class:`vfa.geometry.mesh.Mesh` of the ground-truth frame.
        camera: the source camera (the animated frame is rendered with it too).
    Returns ``flow (H, W, 2) float32`` grid coordinates and ``depth (H, W) float32`` metres.
    """
    from vfa.geometry.camera import pixel_to_grid
    from vfa.geometry.render import Renderer

    r = (renderer or Renderer(deformed_mesh)).render(camera, shading="none")
    H, W = camera.height, camera.width
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    src = np.stack([u, v], axis=-1)
    m = r.mask
    tri = deformed_mesh.faces[r.tri_id[m]]
    X_rest = np.einsum("nk,nkd->nd", r.bary[m].astype(np.float64), rest_vertices[tri])
    src[m] = camera.project(X_rest)[:, :2]
    return pixel_to_grid(src, W, H).astype(np.float32), r.depth


def vertex_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``(..., V, 3)`` -> ``(..., V)`` Euclidean errors."""
    return np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(gt, np.float64), axis=-1)


def summarize(err_m: np.ndarray, face_width_m: float) -> dict:
    """Mean / p95 of errors (metres) in mm and % of the face width."""
    e = np.asarray(err_m, dtype=np.float64).ravel()
    return {
        "mean_mm": float(e.mean() * 1e3),
        "p95_mm": float(np.percentile(e, 95) * 1e3),
        "mean_pct_face": float(100 * e.mean() / face_width_m),
        "p95_pct_face": float(100 * np.percentile(e, 95) / face_width_m),
    }


def evaluate_sequence(retargeter, rest_vertices, gt_meshes, face_width_m: float, subsets: dict | None = None,
                      eval_vertices: np.ndarray | None = None, deform_fn=None):
    """Deform through oracle flows of ``gt_meshes`` (list of Mesh) and score against them.

    ``subsets``: name -> vertex indices scored separately (e.g. 'upper_lip').
    ``eval_vertices``: the vertices scored overall (default all).
    ``deform_fn(frame_index, gt_mesh) -> (V,3)`` replaces the flow path (landmark baseline).
    Returns a dict of summaries and the per-frame predictions ``(T, V, 3)``.
    """
    preds, errs = [], []
    retargeter.reset()
    for t, gm in enumerate(gt_meshes):
        if deform_fn is None:
            flow, depth = oracle_flow(rest_vertices, gm, retargeter.camera)
            p = retargeter.deform_cleaned(flow, depth)
        else:
            p = deform_fn(t, gm)
        preds.append(p)
        errs.append(vertex_errors(p, gm.vertices))
    errs = np.stack(errs)
    sel = slice(None) if eval_vertices is None else eval_vertices
    out = {"all": summarize(errs[:, sel], face_width_m)}
    for name, idx in (subsets or {}).items():
        out[name] = summarize(errs[:, idx], face_width_m)
    out["stats"] = dict(getattr(retargeter, "stats", {}))
    return out, np.stack(preds)


# ---------------------------------------------------------------------- synthetic-world evaluation
def _lip_labels(ref_head) -> np.ndarray:
    """``(V_face,)`` label of the reference head's face vertices: 1 = upper lip, 2 = lower lip,
    0 = elsewhere: within 6 mm (geodesic) of a lip landmark, labelled by the nearest one."""
    from vfa.geometry.geodesic import GeodesicSolver
    from vfa.retarget.controllers import LOWER_LIP, UPPER_LIP

    V, F = ref_head.rest_face, ref_head.face_faces
    upper = [i for i in UPPER_LIP if i not in (61, 291, 78, 308)]  # corners belong to neither
    lower = list(LOWER_LIP)
    ids = np.array(upper + lower)
    # a surface point at each landmark vertex: a triangle using it, barycentric one-hot
    tri = np.array([np.nonzero((F == i).any(1))[0][0] for i in ids])
    bary = (F[tri] == ids[:, None]).astype(np.float64)
    knn = GeodesicSolver(V, F).knn(tri, bary, k=1)
    lab = np.where(knn.index[:, 0] < len(upper), 1, 2)
    return np.where(knn.dist[:, 0] < 0.006, lab, 0)


def _avatar_lips(avatar) -> np.ndarray:
    """Upper/lower lip labels of an avatar's face vertices through its reference points."""
    ref = avatar.reference
    lab = _lip_labels(ref)
    corner = ref.face_faces[avatar.ref_tri, np.argmax(avatar.ref_bary, axis=1)]
    return lab[corner]


def _sequence(n_frames: int, seed: int):
    """A neutral first frame, a talking trajectory, then the mouth opening wide (head still)."""
    from vfa.synthetic.expressions import EXPRESSIONS, talking_trajectory

    E = len(EXPRESSIONS)
    expr, pose = talking_trajectory(n_frames, seed=seed)
    jaw = EXPRESSIONS.index("jaw_open")
    opening = np.zeros((5, E))
    opening[:, jaw] = [0.2, 0.4, 0.6, 0.8, 1.0]
    expr = np.concatenate([np.zeros((1, E)), expr, opening])
    pose = np.concatenate([np.zeros((1, 6)), pose, np.zeros((5, 6))])
    return expr, pose


#: blink frames appended to the network evaluation's clip (both eyes, head still, mouth closed)
BLINK_FRAMES = (0.5, 1.0, 0.5)


def _with_blink(expr: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(expr, pose)`` followed by a blink (:data:`BLINK_FRAMES`); returns them and the blink's frames."""
    from vfa.synthetic.expressions import EXPRESSIONS

    blink = np.zeros((len(BLINK_FRAMES), expr.shape[1]))
    for name in ("blink_right", "blink_left"):
        blink[:, EXPRESSIONS.index(name)] = BLINK_FRAMES
    frames = np.arange(len(expr), len(expr) + len(blink))
    return (np.concatenate([expr, blink]), np.concatenate([pose, np.zeros((len(blink), pose.shape[1]))]),
            frames)


def eyelid_scores(P: np.ndarray, gt: np.ndarray, lids: np.ndarray, frames: np.ndarray) -> dict:
    """How much of a blink a prediction carries, on the eyelid vertices ``lids`` in ``frames``.

    ``P``, ``gt``: ``(T, V, 3)`` with a neutral frame 0 and the blink frames at the same pose.
    Returns ``mean_mm`` (vertex error), ``transfer`` = sum of ``(P_t - P_0) . (g_t - g_0)`` over
    sum of ``|g_t - g_0|^2`` (1: the whole eyelid motion, 0: none, along the true direction) and
    ``true_motion_mm`` (mean ``|g_t - g_0|``).
    """
    g = gt[frames][:, lids] - gt[:1, lids]
    m = P[frames][:, lids] - P[:1, lids]
    return {"mean_mm": float(np.linalg.norm(P[frames][:, lids] - gt[frames][:, lids], axis=-1).mean() * 1e3),
            "transfer": float((m * g).sum() / max((g * g).sum(), 1e-18)),
            "true_motion_mm": float(np.linalg.norm(g, axis=-1).mean() * 1e3)}


def _heat_colors(err_m: np.ndarray, vmax_m: float = 0.003) -> np.ndarray:
    import matplotlib

    cmap = matplotlib.colormaps["inferno"]
    return (255 * cmap(np.clip(err_m / vmax_m, 0, 1))[:, :3]).astype(np.uint8)


def _figure(path, head, camera, gt_v, preds: dict, jaw_value: float):
    """Mouth close-ups: ground truth, then each method coloured by vertex error (0..3 mm)."""
    from PIL import Image, ImageDraw

    from vfa.geometry.mesh import Mesh
    from vfa.geometry.render import Renderer

    cam = camera.resized(512, 512)
    mouth = np.asarray(head.rest_face)[[61, 291, 13, 14]] if head.n_face_vertices > 300 else None
    panels = []
    names = ["ground truth"] + list(preds)
    for name in names:
        v = gt_v if name == "ground truth" else preds[name]
        err = np.zeros(len(v)) if name == "ground truth" else np.linalg.norm(v - gt_v, axis=1)
        col = np.full((len(v), 3), 200, np.uint8) if name == "ground truth" else _heat_colors(err)
        m = Mesh(vertices=np.asarray(v, np.float64), faces=head.faces, vertex_colors=col)
        img = Renderer(m).render(cam).color
        if mouth is not None:
            uv = cam.project(mouth)[:, :2]
            c = uv.mean(0)
            half = max(60, 0.9 * np.abs(uv[1, 0] - uv[0, 0]))
            x0, y0 = int(max(0, c[0] - half)), int(max(0, c[1] - 0.7 * half))
            img = img[y0:int(c[1] + 0.9 * half), x0:int(c[0] + half)]
        pil = Image.fromarray(np.ascontiguousarray(img)).resize((320, 260))
        ImageDraw.Draw(pil).text((6, 6), name, fill=(255, 255, 255))
        panels.append(pil)
    out = Image.new("RGB", (320 * len(panels), 280), (0, 0, 0))
    for i, p in enumerate(panels):
        out.paste(p, (320 * i, 0))
    ImageDraw.Draw(out).text((6, 264), f"jaw_open {jaw_value:.1f}; colour = vertex error, black 0 .. white 3 mm",
                             fill=(255, 255, 255))
    from vfa.errors import atomic_path

    with atomic_path(path) as tmp:
        out.save(tmp, format="PNG")


def eval_avatar(kind: str, n_vertices: int | None = None):
    """The evaluation's avatar of ``kind``: ``"same_topology"`` is the astronaut template head itself
    (every face vertex its own reference point), the others :func:`make_avatar` (``n_vertices``
    overrides their default size; the template head keeps its 10k)."""
    from vfa.synthetic.avatars import Avatar, make_avatar
    from vfa.synthetic.world import template_head

    if kind != "same_topology":
        return make_avatar(kind) if n_vertices is None else make_avatar(kind, n_vertices)
    head = template_head("astronaut", 10000)
    ff = head.face_faces
    ref_tri = np.array([np.nonzero((ff == i).any(1))[0][0] for i in range(head.n_face_vertices)])
    ref_bary = (ff[ref_tri] == np.arange(head.n_face_vertices)[:, None]).astype(float)
    return Avatar(kind="same_topology", head=head, reference=head, ref_tri=ref_tri, ref_bary=ref_bary)


def evaluate_world(kinds=("same_topology", "remeshed", "dense", "stylised"), n_frames: int = 40, seed: int = 3,
                   figure_path=None, log=print, avatar_vertices: int | None = None) -> dict:
    """The issue's ground-truth evaluation: per avatar kind, geodesic vs Euclidean weights (oracle
    flow; 'geodesic'/'euclidean' blend translations as the paper, '*_rigid' the per-controller
    rigid transforms, the retargeter's default), temporal smoothing (alpha 0.5), and the
    MediaPipe landmark baseline; errors over the face surface and on the upper lip in the frames
    where the mouth is open (jaw_open >= 0.3)."""
    import time
    import warnings

    from vfa.synthetic.expressions import EXPRESSIONS
    from vfa.errors import InputError
    from vfa.retarget.controllers import find_controllers
    from vfa.retarget.landmarks import LandmarkRetargeter
    from vfa.retarget.retarget import MeshRetargeter

    expr, pose = _sequence(n_frames, seed)
    jaw = expr[:, EXPRESSIONS.index("jaw_open")]
    open_frames = np.nonzero(jaw >= 0.3)[0]
    report = {"frames": int(len(expr)), "open_frames": int(len(open_frames)), "avatars": {}}
    for kind in kinds:
        t0 = time.perf_counter()
        av = eval_avatar(kind, avatar_vertices)
        head = av.head
        lips = _avatar_lips(av)
        upper = np.nonzero(lips == 1)[0]
        face = np.arange(head.n_face_vertices)
        mesh = head.mesh()
        cam = head.camera(256)
        fw = float(head.rig.face_width) if hasattr(head.rig, "face_width") else 0.14
        gts = [head.mesh(expr[t], pose[t]) for t in range(len(expr))]
        entry = {"vertices": int(mesh.n_vertices), "face_vertices": int(head.n_face_vertices),
                 "upper_lip_vertices": int(len(upper)), "face_width_m": fw}
        try:
            ctrl, rep = find_controllers(mesh, cam, return_report=True)
        except InputError as e:
            entry["error"] = str(e)
            report["avatars"][kind] = entry
            log(f"{kind}: {e}")
            continue
        entry["controllers"] = rep
        preds = {}
        tr = {"blend_mode": "translation"}
        methods = {"geodesic": tr, "euclidean": {"weights": "euclidean", **tr},
                   "geodesic_rigid": {"blend_mode": "rigid"},
                   "euclidean_rigid": {"weights": "euclidean", "blend_mode": "rigid"},
                   "geodesic_ema0.5": {"temporal_alpha": 0.5, **tr}}
        for weights, opts in methods.items():
            tb = time.perf_counter()
            rt = MeshRetargeter(mesh, cam, controllers=ctrl, cache_dir=None, **opts)
            build = time.perf_counter() - tb
            res, P = evaluate_sequence(rt, mesh.vertices, gts, fw, eval_vertices=face)
            err_up = vertex_errors(P[open_frames][:, upper], np.stack([gts[t].vertices[upper] for t in open_frames]))
            res["upper_lip_open"] = summarize(err_up, fw)
            res["build_s"] = build
            entry[weights] = res
            preds[weights] = P
            if weights == "geodesic":
                rt_geo = rt
        # landmark baseline: MediaPipe on renders of the ground truth, relative to frame 0 (neutral)
        try:
            lr = LandmarkRetargeter(rt_geo)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                def drive(t, g):
                    r = head.render(cam, expr[t], pose[t])
                    return lr.deform_cleaned(r.color, r.depth, cam.K)

                res, P = evaluate_sequence(lr, mesh.vertices, gts, fw, eval_vertices=face, deform_fn=drive)
            err_up = vertex_errors(P[open_frames][:, upper], np.stack([gts[t].vertices[upper] for t in open_frames]))
            res["upper_lip_open"] = summarize(err_up, fw)
            res["stats"] = dict(lr.stats)
            entry["landmarks"] = res
            preds["landmarks"] = P
        except ValueError as e:
            entry["landmarks"] = {"error": str(e)}
        entry["seconds"] = time.perf_counter() - t0
        report["avatars"][kind] = entry
        line = f"{kind:14s} V={mesh.n_vertices:6d} K={len(ctrl):3d}"
        for m in ("geodesic", "euclidean", "geodesic_rigid", "euclidean_rigid", "geodesic_ema0.5", "landmarks"):
            r = entry.get(m, {})
            if "all" in r:
                line += (f" | {m}: mean {r['all']['mean_mm']:.2f} mm ({r['all']['mean_pct_face']:.2f}%) "
                         f"p95 {r['all']['p95_mm']:.2f} mm, upper lip {r['upper_lip_open']['mean_mm']:.2f} mm")
        log(line)
        if figure_path is not None and kind == "same_topology":
            t = int(np.argmax(jaw))
            _figure(figure_path, head, cam, gts[t].vertices,
                    {k: v[t] for k, v in preds.items() if k in ("geodesic", "euclidean")}, float(jaw[t]))
    return report


# ---------------------------------------------------------------------- the trained network, end to end
def checkpoint_info(path) -> dict:
    """What a checkpoint is, for reports: ``path``, training ``step`` and ``stage`` (None when the
    file does not say), network ``size``. Any checkpoint
    :func:`vfa.animation.persist.load_pretrained` reads (a model file/directory or a trainer
    ``step-*.pt``); a trainer checkpoint is opened once, weights-only."""
    from pathlib import Path

    from vfa.animation.config import ModelConfig
    from vfa.animation.persist import read_checkpoint
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import load_checkpoint

    path = Path(path)
    if path.is_file() and path.suffix == ".pt":
        ckpt = load_checkpoint(path)
        step, stage = ckpt.get("step"), TrainConfig.stage_of(ckpt.get("train_config") or {})
        size = ModelConfig.from_dict(ckpt["model_config"]).size
    else:
        config, _, meta = read_checkpoint(path)
        step, stage, size = meta.get("step"), meta.get("stage"), config.size
    step = int(step) if step not in (None, "None") else None
    return {"path": str(path), "step": step, "stage": None if stage in (None, "None") else str(stage),
            "size": int(size)}


def write_driving_clip(root, head, expr: np.ndarray, pose: np.ndarray, size: int, clip: str, fps: float = 30.0,
                       look=None, rng=None):
    """Render ``head`` through ``expr``/``pose`` with its face-crop camera like ``vfa synth``
    (:func:`vfa.synthetic.clips.render_frames`) and write a dataset-layout clip; returns its
    :class:`~vfa.data.layout.ClipRef`. ``look``: a :class:`vfa.synthetic.look.ClipLook` (its
    framing, light, colour and sensor depth, drawn with ``rng``) as a ``vfa synth --randomize``
    clip has; the camera is then :func:`driving_camera`'s."""
    from vfa.data.layout import ClipWriter
    from vfa.synthetic.clips import render_frames

    cam = driving_camera(head, size, look)
    extra = {"synthetic": {"identity": head.identity.to_dict(), "camera": cam.to_dict(),
                           "purpose": "retarget_eval driving clip"}}
    if look is not None:
        extra["synthetic"]["look"] = look.to_dict()
    with ClipWriter(root, "test", head.identity.name, clip, fps=fps, K=cam.K, extra_meta=extra) as w:
        for color, depth, _ in render_frames(head, expr, pose, cam, look, rng):
            w.write(color, depth)
    return w.ref


def driving_camera(head, size: int, look=None):
    """The camera :func:`write_driving_clip` renders ``head`` with: its face-crop camera, framed
    by ``look`` when given."""
    return head.camera(size) if look is None else head.camera(size, fill=look.fill, fov_deg=look.fov_deg)


def _score(P: np.ndarray, gt: np.ndarray, face: np.ndarray, upper: np.ndarray, open_frames: np.ndarray,
           fw: float, blink: tuple | None = None) -> dict:
    """Summaries of predicted ``(T, V, 3)`` against ``gt``: all face vertices, upper lip in the
    open-mouth frames, the neutral first frame, and the per-frame mean (mm). ``blink = (lids,
    frames)``: those frames are scored only by :func:`eyelid_scores` (key ``eyelids_blink``)."""
    eyelids = None
    if blink is not None:
        lids, frames = blink
        eyelids = eyelid_scores(P, gt, lids, frames)
        keep = np.setdiff1d(np.arange(len(P)), frames)
        P, gt = P[keep], gt[keep]
    err = vertex_errors(P[:, face], gt[:, face])
    out = {"all": summarize(err, fw),
           "upper_lip_open": summarize(vertex_errors(P[open_frames][:, upper], gt[open_frames][:, upper]), fw)
           if len(open_frames) and len(upper) else None,
           "neutral_frame_mm": float(err[0].mean() * 1e3),
           "depth_axis_mean_mm": float(np.abs(P[:, face, 2] - gt[:, face, 2]).mean() * 1e3),
           # the face's motion along z (towards the avatar's camera) since the first frame, at the
           # frame where the truth's is largest: truth and prediction
           "peak_depth_motion_mm": _peak_z(P[:, face], gt[:, face]),
           "per_frame_mean_mm": [round(float(x) * 1e3, 3) for x in err.mean(1)]}
    # the motion alone: the prediction's own first (neutral) frame taken as the rest pose
    Pm = P - P[:1] + gt[:1]
    out["offset_removed"] = {"all": summarize(vertex_errors(Pm[:, face], gt[:, face]), fw)}
    if len(open_frames) and len(upper):
        out["offset_removed"]["upper_lip_open"] = summarize(
            vertex_errors(Pm[open_frames][:, upper], gt[open_frames][:, upper]), fw)
    if eyelids is not None:
        out["eyelids_blink"] = eyelids
    return out


def _peak_z(P: np.ndarray, gt: np.ndarray) -> dict:
    """Mean z-displacement of ``(T, V, 3)`` since frame 0 at the frame where the truth's is largest.
    (The avatar's truth moves by the performer's metric translation; ``vfa animate --head depth``
    scales it by the ratio of the two skulls' sizes: :func:`evaluate_network` adds the truth so
    scaled as ``truth_size_scaled``, the head's rotation scaled with it, a few degrees here.)"""
    gz = (gt[:, :, 2] - gt[:1, :, 2]).mean(1)
    t = int(np.argmax(np.abs(gz)))
    pz = (P[t, :, 2] - P[0, :, 2]).mean()
    return {"frame": t, "truth": float(gz[t] * 1e3), "pred": float(pz * 1e3)}


def _panel(img: np.ndarray, label: str, size: int = 256):
    from PIL import Image, ImageDraw

    pil = Image.fromarray(np.ascontiguousarray(img)).resize((size, size))
    ImageDraw.Draw(pil).text((6, 6), label, fill=(255, 255, 255))
    return pil


def _network_figure(path, driver, drv_expr, drv_pose, av, gt, preds: dict, frames, vmax_m: float, title: str,
                    net_frames: list | None = None):
    """Rows = frames: driving | the network's animated frame (when ``net_frames``) | ground-truth
    avatar | each method's avatar coloured by vertex error (``_heat_colors``, black 0 .. white
    ``vmax_m``)."""
    from PIL import Image, ImageDraw

    from vfa.errors import atomic_path
    from vfa.geometry.mesh import Mesh
    from vfa.geometry.render import Renderer

    S = 256
    dcam, acam = driver.camera(S), av.head.camera(S)
    rows = []
    for t in frames:
        row = [_panel(driver.render(dcam, drv_expr[t], drv_pose[t]).color, f"driving t={t}")]
        if net_frames is not None and t < len(net_frames):
            row.append(_panel(net_frames[t], "network frame (RGB)"))
        row.append(_panel(av.head.render(acam, vertices=gt[t]).color, "ground truth"))
        for name, P in preds.items():
            err = np.linalg.norm(P[t] - gt[t], axis=1)
            nf = av.head.n_face_vertices
            m = Mesh(vertices=np.asarray(P[t], np.float64), faces=av.head.faces,
                     vertex_colors=_heat_colors(err, vmax_m))
            row.append(_panel(Renderer(m).render(acam).color,
                              f"{name}: {1e3 * err[:nf].mean():.1f} mm"))
        rows.append(row)
    W, H = S * len(rows[0]), S * len(rows) + 20
    out = Image.new("RGB", (W, H), (0, 0, 0))
    for i, row in enumerate(rows):
        for j, p in enumerate(row):
            out.paste(p, (S * j, S * i))
    ImageDraw.Draw(out).text((6, H - 16), f"{title}; colour = vertex error, black 0 .. white "
                             f"{vmax_m * 1e3:.0f} mm; label = mean face error", fill=(255, 255, 255))
    with atomic_path(path) as tmp:
        out.save(tmp, format="PNG")


def oracle_through_setup(setup, gt: np.ndarray) -> np.ndarray:
    """The exact flow and depth of each ground-truth frame ``gt (T, V_src, 3)`` fed to the retargeter
    ``vfa animate`` builds (:func:`vfa.pipeline.setup_avatar`: its camera, controllers and depth
    normalisation; its spatial smoothing, not its temporal filters): what a perfect network would
    give through the same path. ``(T, V_src, 3)``."""
    mesh, rt = setup.mesh, setup.retargeter
    idx = mesh.source_index
    keep = idx >= 0
    filters = rt.one_euro, rt.head_one_euro
    rt.one_euro = rt.head_one_euro = None  # temporal filters are for noisy input: exact flow needs none
    rt.reset()
    out = []
    for v in gt:
        cleaned = mesh.vertices.copy()
        cleaned[idx[keep]] = v[keep]
        flow, depth = oracle_flow(mesh.vertices, mesh.with_vertices(cleaned), rt.camera)
        out.append(mesh.to_source_order(rt.deform_cleaned(flow, setup.depth_norm.normalize(depth))))
    rt.one_euro, rt.head_one_euro = filters
    rt.reset()
    return np.stack(out).astype(np.float64)


def evaluate_network(checkpoint, kinds=("same_topology", "remeshed", "dense", "stylised"), n_frames: int = 40,
                     seed: int = 3, out_dir="runs/retarget_eval", world_seed: int = 0, test_identity: int = 0,
                     with_pose: bool = True, avatar_vertices: int | None = None, device: str | None = None,
                     batch_size: int = 4, figure: bool = True, vmax_m: float = 0.01, log=print) -> dict:
    """The trained network against the landmark baseline, end to end, on the synthetic world.

    A held-out (``test`` split) identity of world ``world_seed`` performs :func:`_sequence`
    (neutral first frame, talking, mouth opening wide) and then a blink (:data:`BLINK_FRAMES`,
    scored on its own by :func:`eyelid_scores`), rendered at the network's size with its
    face-crop camera and written as a dataset-layout clip (``out_dir/driving``). Each avatar
    (:func:`eval_avatar`, exported as ``.obj`` in its own vertex order) is animated by that clip
    through :func:`vfa.pipeline.animate` itself -- ``--motion vfa`` with ``checkpoint`` (relative
    driving, the first frame as ``D_0``) as ``network`` (the default ``--eyes landmarks``) and
    ``network_flow_only`` (``--eyes network``), and ``--motion landmarks`` -- and scored against the
    avatar performing the same trajectory (:meth:`Avatar.animate`): expression only (pose zero,
    the main figure) and, with ``with_pose``, expression and head pose. ``rest`` is the avatar not
    moving at all (what a method must beat to help).

    Returns ``{"checkpoint", "driving", "variants", "avatars": {kind: {variant: {method: ...}}}}``.
    """
    import tempfile
    import time
    import warnings
    from pathlib import Path

    from vfa.synthetic.expressions import EXPRESSIONS
    from vfa.synthetic.identity import sample_identity
    from vfa.synthetic.world import build_head
    from vfa.errors import InputError
    from vfa.avatar import setup_avatar
    from vfa.export.writers import FrameCollector
    from vfa.pipeline import AnimateOptions, animate

    out_dir = Path(out_dir)
    info = checkpoint_info(checkpoint)
    size = info["size"]
    expr, pose = _sequence(n_frames, seed)
    jaw = expr[:, EXPRESSIONS.index("jaw_open")]
    open_frames = np.nonzero(jaw >= 0.3)[0]
    expr, pose, blink_frames = _with_blink(expr, pose)
    driver = build_head(sample_identity(world_seed, "test", test_identity))
    variants = {"expr_only": np.zeros_like(pose)}
    if with_pose:
        variants["with_pose"] = pose
    clips = {v: write_driving_clip(out_dir / "driving", driver, expr, p, size, v) for v, p in variants.items()}
    report = {"checkpoint": info,
              "driving": {"identity": driver.identity.name, "photo": driver.identity.photo,
                          "world_seed": int(world_seed), "split": "test", "size": int(size),
                          "frames": int(len(expr)), "open_frames": int(len(open_frames)),
                          "blink_frames": blink_frames.tolist(),
                          "trajectory_seed": int(seed), "clips": {v: str(c.root) for v, c in clips.items()}},
              "variants": list(variants), "avatars": {}}
    log(f"network: {info['path']} (step {info['step']}, {size} px); driving {driver.identity.name} "
        f"({driver.identity.photo}), {len(expr)} frames, variants {list(variants)}")
    for kind in kinds:
        t0 = time.perf_counter()
        av = eval_avatar(kind, avatar_vertices)
        head = av.head
        upper = np.nonzero(_avatar_lips(av) == 1)[0]
        face = np.arange(head.n_face_vertices)
        fw = float(head.rig.face_width) if hasattr(head.rig, "face_width") else 0.14
        entry = {"vertices": int(head.n_vertices), "face_vertices": int(head.n_face_vertices),
                 "upper_lip_vertices": int(len(upper)), "face_width_m": fw}
        preds_fig, net_frames = {}, None
        with tempfile.TemporaryDirectory(prefix=f"vfa-eval-{kind}-") as tmp:
            obj = Path(tmp) / "avatar.obj"
            av.export(obj)
            setup = setup_avatar(obj, size, AnimateOptions())  # as vfa animate rigs it, for the oracle
            for variant, vpose in variants.items():
                gt = av.animate(expr, vpose if variant == "with_pose" else None)
                # eyelids: the face vertices the closed blink moves by more than 1 mm
                closed = blink_frames[int(np.argmax(BLINK_FRAMES))]
                lids = face[np.linalg.norm(gt[closed, face] - gt[0, face], axis=-1) > 1e-3]
                blink = (lids, blink_frames)
                entry["eyelid_vertices"] = int(len(lids))
                res = {"rest": _score(np.broadcast_to(gt[0], gt.shape), gt, face, upper, open_frames, fw, blink),
                       "oracle_clip": _score(oracle_through_setup(setup, gt), gt, face, upper, open_frames, fw,
                                             blink)}
                for method, motion, eyes, head_mode in (("network", "vfa", "landmarks", "depth"),
                                                        ("network_head_network", "vfa", "landmarks", "network"),
                                                        ("network_flow_only", "vfa", "network", "depth"),
                                                        ("landmarks_clip", "landmarks", "network", "depth")):
                    want_frames = figure and kind == kinds[0] and variant == "expr_only" and method == "network"
                    opts = AnimateOptions(checkpoint=str(checkpoint), motion=motion, eyes=eyes, head=head_mode,
                                          preview=False, device=device, batch_size=batch_size)
                    run_dir = Path(tmp) / f"{variant}-{method}"
                    collector = FrameCollector(("animated_color",))
                    try:
                        with warnings.catch_warnings():
                            warnings.simplefilter("ignore", RuntimeWarning)
                            summary = animate(obj, clips[variant], run_dir, opts, progress=False,
                                              observers=[collector] if want_frames else [])
                    except InputError as e:
                        res[method] = {"error": str(e)}
                        log(f"{kind} {variant} {method}: {e}")
                        continue
                    with np.load(run_dir / "animation.npz") as z:
                        P = np.asarray(z["positions"], dtype=np.float64)
                    if P.shape != gt.shape:
                        raise RuntimeError(f"{kind}: animate wrote {P.shape}, ground truth is {gt.shape}")
                    r = _score(P, gt, face, upper, open_frames, fw, blink)
                    r["frames_without_face"] = summary["frames_without_face"]
                    ratio = (summary.get("head") or {}).get("size_ratio")
                    if ratio is not None:  # --head depth scales the head's translation by the skulls' sizes
                        r["head_size_ratio"] = ratio
                        r["peak_depth_motion_mm"]["truth_size_scaled"] = r["peak_depth_motion_mm"]["truth"] * ratio
                    r["timings_s"] = summary["timings_s"]
                    r["retarget_stats"] = summary["retarget"]
                    r["controllers"] = summary["controllers"]
                    r["animate_options"] = {k: v for k, v in summary["options"].items()
                                            if k not in ("checkpoint", "device", "preview")}
                    if "controllers_after_rebase" in summary:
                        r["controllers_after_rebase"] = summary["controllers_after_rebase"]
                    res[method] = r
                    if variant == "expr_only" and method in ("network", "landmarks_clip"):
                        preds_fig[method] = P
                    if want_frames:  # the network's animated frames, as the session made them
                        net_frames = collector.frames["animated_color"]
                entry[variant] = res
                if variant == "expr_only":
                    gt_fig = gt
        entry["seconds"] = time.perf_counter() - t0
        report["avatars"][kind] = entry
        ex = entry["expr_only"]
        line = f"{kind:14s} V={head.n_vertices:6d}"
        for m in ("network", "network_head_network", "network_flow_only", "landmarks_clip", "rest"):
            if "all" in ex.get(m, {}):
                line += f" | {m}: mean {ex[m]['all']['mean_mm']:.2f} p95 {ex[m]['all']['p95_mm']:.2f} mm"
        log(line)
        if figure and preds_fig:
            T = int(blink_frames[0])  # the frames before the blink: talking, then the mouth opening
            talk = 1 + int(np.argmax(np.linalg.norm(gt_fig[1:T - 5, face] - gt_fig[0, face], axis=-1).mean(1)))
            frames = sorted({talk, (1 + T - 5) // 2, T - 3, T - 1, int(blink_frames[np.argmax(BLINK_FRAMES)])})
            name = "network_vs_landmarks.png" if kind == kinds[0] else f"network_vs_landmarks_{kind}.png"
            _network_figure(out_dir / name, driver, expr, variants["expr_only"], av, gt_fig,
                            {k.replace("landmarks_clip", "landmarks"): v for k, v in preds_fig.items()},
                            frames, vmax_m, f"{kind}, {info['stage'] or ''} step {info['step']}, expression only",
                            net_frames=net_frames)
            entry["figure"] = name
    return report


def _table(report: dict) -> str:
    """Compact table: per avatar kind, mean / p95 over the face and the upper lip (open mouth), mm;
    ``blink``: the fraction of the eyelids' blink motion carried (:func:`eyelid_scores`)."""
    lines = [f"{'avatar':14s} {'variant':10s} {'method':26s} {'mean':>7s} {'p95':>7s} {'lip-open':>8s} "
             f"{'neutral':>7s} {'-offset':>7s} {'blink':>6s}"]

    def row(kind, variant, name, r):
        if not r or "all" not in r:
            lines.append(f"{kind:14s} {variant:10s} {name:26s} {'error: ' + str((r or {}).get('error', '-'))[:40]}")
            return
        lip = r.get("upper_lip_open") or {}
        neutral = r.get("neutral_frame_mm")
        lines.append(f"{kind:14s} {variant:10s} {name:26s} {r['all']['mean_mm']:7.2f} {r['all']['p95_mm']:7.2f} "
                     f"{lip.get('mean_mm', float('nan')):8.2f} "
                     + (f"{neutral:7.2f}" if neutral is not None else f"{'':7s}")
                     + (f" {r['offset_removed']['all']['mean_mm']:7.2f}" if "offset_removed" in r else f" {'':7s}")
                     + (f" {r['eyelids_blink']['transfer']:6.2f}" if "eyelids_blink" in r else ""))

    for kind, e in report["avatars"].items():
        for m, label in (("geodesic", "oracle flow (geodesic)"), ("geodesic_rigid", "oracle flow (rigid)"),
                         ("landmarks", "landmarks (own render)")):
            if m in e:
                row(kind, "own+pose", label, e[m])
        for variant, r in (("expr_only", e), ("with_pose", e.get("with_pose", {}))):
            for m, label in (("network", "network (eyes: landmarks)"), ("network_head_network", "network (--head network)"),
                             ("network_flow_only", "network (flow only)"),
                             ("landmarks_clip", "landmarks (clip)"),
                             ("oracle_clip", "oracle flow (animate rig)"), ("rest", "rest (no motion)")):
                if m in r:
                    row(kind, variant, label, r[m])
    return "\n".join(lines)


def main(argv=None) -> int:
    import argparse
    import json
    from pathlib import Path

    p = argparse.ArgumentParser(description="Ground-truth evaluation of the mesh retarget module")
    p.add_argument("--out", default="runs/retarget_eval", help="output folder (report.json, wave_lip.png)")
    p.add_argument("--kinds", nargs="+", default=["same_topology", "remeshed", "dense", "stylised"])
    p.add_argument("--frames", type=int, default=40, help="talking frames (plus 1 neutral + 5 mouth-opening)")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--checkpoint", default=None,
                   help="a trained network (model.safetensors / save_model output, or a trainer step-*.pt): "
                        "adds the network and the landmark baseline driven by a held-out identity's clip")
    p.add_argument("--world-seed", type=int, default=0, help="synthetic world of the driving identity (--checkpoint)")
    p.add_argument("--test-identity", type=int, default=0, help="index of the test-split driving identity")
    p.add_argument("--no-pose", action="store_true", help="--checkpoint: skip the with-head-pose variant")
    p.add_argument("--skip-oracle", action="store_true", help="only the --checkpoint evaluation")
    p.add_argument("--avatar-vertices", type=int, default=None, help="size of the remeshed/dense/stylised avatars")
    p.add_argument("--device", default=None, help="torch device for the network (default CPU)")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if a.skip_oracle and a.checkpoint is None:
        p.error("--skip-oracle needs --checkpoint")
    rep = {"avatars": {}} if a.skip_oracle else evaluate_world(
        a.kinds, a.frames, a.seed, figure_path=out / "wave_lip.png", avatar_vertices=a.avatar_vertices)
    written = [out / "report.json"] + ([] if a.skip_oracle else [out / "wave_lip.png"])
    if a.checkpoint is not None:
        net = evaluate_network(a.checkpoint, a.kinds, a.frames, a.seed, out_dir=out, world_seed=a.world_seed,
                               test_identity=a.test_identity, with_pose=not a.no_pose,
                               avatar_vertices=a.avatar_vertices, device=a.device)
        rep["network"] = {k: net[k] for k in ("checkpoint", "driving", "variants")}
        for kind, e in net["avatars"].items():
            dst = rep["avatars"].setdefault(kind, {})
            for key, val in e.items():
                if key == "expr_only":  # the main figure, next to the oracle rows and 'landmarks'
                    dst.update(val)
                elif key in ("seconds", "figure"):
                    dst[f"network_{key}"] = val
                else:
                    dst.setdefault(key, val)
        written += [out / "network_vs_landmarks.png"]
    from vfa.errors import atomic_path

    with atomic_path(out / "report.json") as tmp:
        tmp.write_text(json.dumps(rep, indent=2))
    if a.checkpoint is not None or not a.skip_oracle:
        print(_table(rep))
    print("wrote " + ", ".join(str(w) for w in written))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
