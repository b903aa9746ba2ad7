"""Surface quality over a long synthetic clip with head motion (figures, not asserts).

    python benchmarks/surface_quality.py [--frames 300] [--kind remeshed] [--methods oracle landmarks network]
        [--checkpoint src/vfa/assets/checkpoints/default-small-128] [--out runs/surface_quality]

A held-out (test-split) identity of world 0 performs a neutral first frame and then a seeded
talking trajectory with head motion (``talking_trajectory``: yaw/pitch/roll, up to ~5 cm along the
camera axis); the clip is written like ``vfa synth`` at the network's size. The avatar
(``retarget_eval.eval_avatar``) is driven through ``vfa animate`` itself (``network``: the
checkpoint, ``landmarks``: the baseline) and through the exact flow of its own ground truth fed to
the same rig (``oracle``: a perfect network). Per frame, on the avatar's face vertices (mm):
mean error, roughness ``|L(P_t) - L(T_t)|`` (umbrella Laplacian) and jitter ``|P_{t+1} - 2 P_t +
P_{t-1}|`` next to the truth's own (:mod:`vfa.evaluation.surface`); each over all frames and the
first / last ``--window`` frames. Writes ``report.json`` and ``curves.png``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np


def clip_trajectory(n_frames: int, seed: int):
    """``expr (T, E)``, ``pose (T, 6)``: a neutral, pose-free first frame, then talking with head
    motion, eased in over the first ``ramp`` frames (no jump after the reference frame)."""
    from vfa.synthetic.expressions import talking_trajectory

    expr, pose = talking_trajectory(n_frames, seed=seed)
    ramp = min(15, n_frames - 1)
    w = np.ones(n_frames)
    x = np.arange(ramp) / ramp
    w[:ramp] = x * x * (3 - 2 * x)
    return expr * w[:, None], pose * w[:, None]


def run(frames: int, kind: str, methods, checkpoint, out: Path, seed: int = 11, window: int = 50,
        animate_options: dict | None = None, retarget_options: dict | None = None, save_positions: bool = False,
        log=print) -> dict:
    from vfa.synthetic.identity import sample_identity
    from vfa.synthetic.world import build_head
    from vfa.evaluation.retarget_eval import oracle_through_setup, eval_avatar, checkpoint_info, write_driving_clip
    from vfa.evaluation.surface import frame_errors, rigidity_errors, surface_report, umbrella_operator
    from vfa.avatar import setup_avatar
    from vfa.pipeline import AnimateOptions, animate

    out.mkdir(parents=True, exist_ok=True)
    info = checkpoint_info(checkpoint)
    size = info["size"]
    expr, pose = clip_trajectory(frames, seed)
    driver = build_head(sample_identity(0, "test", 0))
    t0 = time.perf_counter()
    clip = write_driving_clip(out / "driving", driver, expr, pose, size, f"surface{frames}")
    log(f"driving clip: {driver.identity.name}, {frames} frames at {size} px ({time.perf_counter() - t0:.0f} s)")
    av = eval_avatar(kind)
    gt = av.animate(expr, pose).astype(np.float64)
    if save_positions:
        np.save(out / "positions_truth.npy", gt.astype(np.float32))
    face = np.arange(av.head.n_face_vertices)
    L = umbrella_operator(av.head.faces, av.n_vertices)
    parts = rigid_parts(av.head)
    report = {"frames": frames, "kind": kind, "vertices": int(av.n_vertices), "face_vertices": int(len(face)),
              "checkpoint": info, "driver": driver.identity.name, "trajectory_seed": seed,
              "animate_options": animate_options or {}, "methods": {}}
    extra = dict(animate_options or {})
    report["retarget_options"] = retarget_options or {}
    with tempfile.TemporaryDirectory(prefix="vfa-surface-") as tmp:
        obj = Path(tmp) / "avatar.obj"
        av.export(obj)
        for method in methods:
            t = time.perf_counter()
            if method == "oracle":
                setup = setup_avatar(obj, size, AnimateOptions(rig=retarget_options, **{
                    k: v for k, v in extra.items() if k in ("weights",)}))
                P = oracle_through_setup(setup, gt)
            else:
                opts = AnimateOptions(checkpoint=str(checkpoint), motion="vfa" if method == "network" else "landmarks",
                                      preview=False, rig=retarget_options,
                                      **{k: v for k, v in extra.items() if k in AnimateOptions.__dataclass_fields__})
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    animate(obj, clip, Path(tmp) / method, opts, progress=False)
                with np.load(Path(tmp) / method / "animation.npz") as z:
                    P = np.asarray(z["positions"], dtype=np.float64)
            if save_positions:
                np.save(out / f"positions_{method}.npy", P.astype(np.float32))
            rep = surface_report(P, gt, av.head.faces, face, window=window, L=L)
            rep["rigid_parts"] = {name: {"vertices": int(len(v)),
                                         "rigidity_mm": _stats(rigidity_errors(P, gt[0], v) * 1e3),
                                         "error_mm": _stats(frame_errors(P, gt, v) * 1e3)}
                                  for name, v in parts.items()}
            rep["seconds"] = time.perf_counter() - t
            report["methods"][method] = rep
            log(_line(method, rep))
    with open(out / "report.json", "w") as fh:
        json.dump(report, fh)
    _plot(report, out / "curves.png")
    return report


def rigid_parts(head) -> dict:
    """The synthetic head's rigid interior parts: ``{'upper_teeth', 'lower_teeth', 'eyeball_*'}`` ->
    vertex indices (connected components other than the face: the teeth are the two 50-vertex
    strips, upper one higher; eyeballs the two largest closed spheres)."""
    from vfa.geometry.mesh import connected_components

    lab = connected_components(head.n_vertices, head.faces)
    comps = [np.flatnonzero(lab == i) for i in np.unique(lab)]
    comps = [c for c in comps if c.min() >= head.n_face_vertices]  # not connected to the face
    V = head.vertices()
    teeth = sorted([c for c in comps if len(c) == 50], key=lambda c: -V[c, 1].mean())
    out = {}
    if len(teeth) == 2:
        out["upper_teeth"], out["lower_teeth"] = teeth
    balls = sorted([c for c in comps if len(c) != 50], key=lambda c: -len(c))[:2]
    for c in sorted(balls, key=lambda c: V[c, 0].mean()):
        out[f"eyeball_{'right' if not any(k.startswith('eyeball') for k in out) else 'left'}"] = c
    return out


def _stats(x: np.ndarray) -> dict:
    return {"mean": float(np.mean(x)), "max": float(np.max(x))}


def _line(method: str, rep: dict) -> str:
    s = f"{method:10s}"
    for k in ("error", "error_aligned", "roughness", "jitter", "jitter_truth"):
        r = rep[k]
        s += f" | {k} {r['mean']:.3f} (first {r['first']:.3f}, last {r['last']:.3f})"
    s += f" | {rep['seconds']:.0f} s"
    for name, r in rep.get("rigid_parts", {}).items():
        s += (f"\n    {name:12s} rigidity mean {r['rigidity_mm']['mean']:.4f} max {r['rigidity_mm']['max']:.4f} mm,"
              f" error mean {r['error_mm']['mean']:.3f} mm")
    return s


def _plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(20, 4))
    for ax, key in zip(axes, ("error", "error_aligned", "roughness", "jitter")):
        for m, rep in report["methods"].items():
            ax.plot(rep[key]["per_frame"], label=m, lw=1)
        if key == "jitter":
            first = next(iter(report["methods"].values()))
            ax.plot(first["jitter_truth"]["per_frame"], label="truth", lw=1, color="k")
        ax.set_title(f"{key} (mm), {report['kind']} avatar")
        ax.set_xlabel("frame")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main() -> None:
    from vfa.commands._args import key_value

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--kind", default="remeshed")
    ap.add_argument("--methods", nargs="+", default=["oracle", "landmarks", "network"])
    ap.add_argument("--checkpoint", default="src/vfa/assets/checkpoints/default-small-128")
    ap.add_argument("--out", default="runs/surface_quality")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--window", type=int, default=50)
    ap.add_argument("--set", action="append", default=[], type=key_value, metavar="KEY=VALUE",
                    help="an AnimateOptions field for the animate runs (e.g. head=network)")
    ap.add_argument("--save-positions", action="store_true", help="also write positions_<method>.npy (T, V, 3)")
    ap.add_argument("--rt", action="append", default=[], type=key_value, metavar="KEY=VALUE",
                    help="a MeshRetargeter keyword (JSON value) for every rig, e.g. smooth_vertices=[0.6,5]")
    a = ap.parse_args()

    run(a.frames, a.kind, a.methods, a.checkpoint, Path(a.out), a.seed, a.window, dict(a.set), dict(a.rt),
        a.save_positions)
    print(f"wrote {a.out}/report.json, {a.out}/curves.png")


if __name__ == "__main__":
    main()
