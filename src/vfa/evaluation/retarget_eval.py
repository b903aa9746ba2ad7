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
    from vfa.retarget.controllers import _LOWER_LIP, _UPPER_LIP

    V, F = ref_head.rest_face, ref_head.face_faces
    upper = [i for i in _UPPER_LIP if i not in (61, 291, 78, 308)]  # corners belong to neither
    lower = list(_LOWER_LIP)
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
    from vfa.data.synthetic.expressions import EXPRESSIONS, talking_trajectory

    E = len(EXPRESSIONS)
    expr, pose = talking_trajectory(n_frames, seed=seed)
    jaw = EXPRESSIONS.index("jaw_open")
    opening = np.zeros((5, E))
    opening[:, jaw] = [0.2, 0.4, 0.6, 0.8, 1.0]
    expr = np.concatenate([np.zeros((1, E)), expr, opening])
    pose = np.concatenate([np.zeros((1, 6)), pose, np.zeros((5, 6))])
    return expr, pose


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


def evaluate_world(kinds=("same_topology", "remeshed", "dense", "stylised"), n_frames: int = 40, seed: int = 3,
                   figure_path=None, log=print) -> dict:
    """The issue's ground-truth evaluation: per avatar kind, geodesic vs Euclidean weights (oracle
    flow; 'geodesic'/'euclidean' blend translations as the paper, '*_rigid' the per-controller
    rigid transforms, the retargeter's default), temporal smoothing (alpha 0.5), and the
    MediaPipe landmark baseline; errors over the face surface and on the upper lip in the frames
    where the mouth is open (jaw_open >= 0.3)."""
    import time
    import warnings

    from vfa.data.synthetic.avatars import make_avatar
    from vfa.data.synthetic.expressions import EXPRESSIONS
    from vfa.data.synthetic.world import template_head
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
        if kind == "same_topology":
            head = template_head("astronaut", 10000)

            class _Same:  # the reference itself: every vertex its own reference point
                pass

            av = _Same()
            av.head, av.reference = head, head
            ff = head.face_faces
            av.ref_tri = np.array([np.nonzero((ff == i).any(1))[0][0] for i in range(head.n_face_vertices)])
            av.ref_bary = (ff[av.ref_tri] == np.arange(head.n_face_vertices)[:, None]).astype(float)
        else:
            av = make_avatar(kind)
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


def main(argv=None) -> int:
    import argparse
    import json
    from pathlib import Path

    p = argparse.ArgumentParser(description="Ground-truth evaluation of the mesh retarget module")
    p.add_argument("--out", default="runs/retarget_eval", help="output folder (report.json, wave_lip.png)")
    p.add_argument("--kinds", nargs="+", default=["same_topology", "remeshed", "dense", "stylised"])
    p.add_argument("--frames", type=int, default=40, help="talking frames (plus 1 neutral + 5 mouth-opening)")
    p.add_argument("--seed", type=int, default=3)
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rep = evaluate_world(a.kinds, a.frames, a.seed, figure_path=out / "wave_lip.png")
    from vfa.errors import atomic_path

    with atomic_path(out / "report.json") as tmp:
        tmp.write_text(json.dumps(rep, indent=2))
    print(f"wrote {out / 'report.json'} and {out / 'wave_lip.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
