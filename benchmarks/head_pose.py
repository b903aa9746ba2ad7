"""How well ``vfa animate --head depth`` measures the performer's rigid head motion (issue 13).

    python benchmarks/head_pose.py --photos-json WORLD/photos.json [--people 6] [--out runs/head_pose]

Each held-out person of a photo world (``vfa synth --photos``; its ``photos.json`` names the test
split) performs the held-out benchmark's clip (:func:`vfa.evaluation.heldout.heldout_sequence`:
neutral, jaw, smile, pucker, brows, blink, talking), once with a still head and once with a
seated performer's head motion, rendered as the face crops ``vfa animate`` sees. The driving-side
tracker (:class:`vfa.retarget.headpose.DrivingHeadTracker`) measures the head's rigid motion from
each frame's landmarks and depth, with and without the ICP refinement; the truth is the rigid
motion of the synthetic head (Kabsch over its vertices, expression off). Printed per setting:
rotation error (degrees) and the error of the moved skull centre (mm), mean and 95th percentile
over frames, median over people, and per expression. Writes ``head_pose.json`` and ``head_pose.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def person_errors(photo: str, out: Path, refine_modes, size: int = 128) -> dict:
    """``{clip: {mode: (T, 2) [rotation deg, centre mm]}}`` and the segments, for one person."""
    from scipy.spatial.transform import Rotation

    from vfa.data.layout import ClipRef
    from vfa.data.preprocess import ClipPreprocessor
    from vfa.data.rgbd_io import open_rgbd
    from vfa.evaluation.heldout import heldout_sequence
    from vfa.evaluation.retarget_eval import write_driving_clip
    from vfa.retarget.headpose import DrivingHeadTracker, LastDetection
    from vfa.retarget.rigid import kabsch
    from vfa.synthetic.world import template_head

    head = template_head(photo, 10000)
    cam = head.camera(size)
    R_cam, t_cam = np.asarray(cam.R, np.float64), np.asarray(cam.t, np.float64)
    name = Path(photo).stem[-40:]
    res = {}
    for with_pose in (False, True):
        clip = "pose" if with_pose else "still"
        expr, pose, segments = heldout_sequence(5, with_pose=with_pose)
        ref = ClipRef(out / "driving" / clip, "test", head.identity.name, name)
        if not ref.meta_path.exists():
            ref = write_driving_clip(out / "driving" / clip, head, expr, pose, size, name)
        stream = open_rgbd(ref)
        pre = ClipPreprocessor.for_stream(stream, size, None, None)
        frames = []
        for fr in stream:
            if not pre.fitted:
                pre.fit(fr.color, fr.depth)
            frames.append(pre(fr.color, fr.depth, fr.K))
        # the truth: the head's rigid motion in the driving camera (expression off)
        zero = np.zeros_like(expr[0])
        V0 = head.vertices(zero, pose[0]) @ R_cam.T + t_cam
        truth = [kabsch(V0, head.vertices(zero, p) @ R_cam.T + t_cam) for p in pose]
        detector = LastDetection()
        res[clip] = {"segments": {k: v.tolist() for k, v in segments.items()}}
        for mode in refine_modes:
            tracker = DrivingHeadTracker(detector, refine=None if mode == "landmarks" else "icp")
            errs = np.full((len(frames), 2), np.nan)
            centre = None
            for i, (color, depth, K) in enumerate(frames):
                m = tracker.observe(color, depth, K)
                if centre is None and tracker.reference is not None:
                    X, ok = tracker.reference
                    centre = X[ok].mean(0)
                if m is None or centre is None:
                    continue
                R, t = m
                R_t, t_t = truth[i]
                errs[i, 0] = np.degrees(Rotation.from_matrix(R @ R_t.T).magnitude())
                errs[i, 1] = 1e3 * np.linalg.norm((R @ centre + t) - (R_t @ centre + t_t))
            res[clip][mode] = {"errors": errs.tolist(), "stats": dict(tracker.stats)}
    return res


def summary(report: dict) -> str:
    """Markdown: per clip and mode, medians over people of the per-person mean / p95 errors, and
    the mean rotation error per expression."""
    lines = []
    people = report["people"]
    for clip in ("still", "pose"):
        lines += [f"\n{clip} head: median over {len(people)} held-out people", "",
                  "| tracker | rotation deg (mean) | rotation deg (p95) | skull centre mm (mean) | centre mm (p95) |",
                  "|---|---|---|---|---|"]
        per_expr = {}
        for mode in report["modes"]:
            E = [np.asarray(report["results"][p][clip][mode]["errors"]) for p in people]
            med = lambda f: float(np.median([f(e) for e in E]))  # noqa: E731
            lines.append(f"| {mode} | {med(lambda e: np.nanmean(e[:, 0])):.2f} | "
                         f"{med(lambda e: np.nanpercentile(e[:, 0], 95)):.2f} | "
                         f"{med(lambda e: np.nanmean(e[:, 1])):.2f} | {med(lambda e: np.nanpercentile(e[:, 1], 95)):.2f} |")
            segs = report["results"][people[0]][clip]["segments"]
            per_expr[mode] = {s: float(np.median([np.nanmean(e[idx, 0]) for e in E])) for s, idx in segs.items()}
        segs = list(next(iter(per_expr.values())))
        lines += ["", "rotation error per expression (deg, median over people):", "",
                  "| tracker | " + " | ".join(segs) + " |", "|---|" + "---|" * len(segs)]
        for mode, d in per_expr.items():
            lines.append(f"| {mode} | " + " | ".join(f"{d[s]:.2f}" for s in segs) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from tqdm import tqdm

    from vfa.errors import atomic_path
    from vfa.evaluation.heldout import heldout_people

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--photos-json", required=True, help="photos.json of a vfa synth --photos world")
    p.add_argument("--people", type=int, default=6)
    p.add_argument("--out", default="runs/head_pose")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    out = Path(a.out)
    people = heldout_people(a.photos_json, a.people)
    modes = ("landmarks", "landmarks+icp")
    report = {"photos_json": str(a.photos_json), "people": [Path(x).name for x in people], "modes": list(modes),
              "results": {}}
    for photo in tqdm(people, desc="head pose", unit="person"):
        report["results"][Path(photo).name] = person_errors(photo, out, modes)
    md = summary(report)
    print(md)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "head_pose.json") as tmp:
        tmp.write_text(json.dumps(report))
    with atomic_path(out / "head_pose.md") as tmp:
        tmp.write_text(md + "\n")
    print(f"\n{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
