"""Synthetic RGBD clips with ground truth, written in the dataset layout (DESIGN "Dataset on disk").

Each clip: one identity, a seeded talking trajectory (expressions + head pose), rendered by a
fixed face-crop camera (``size`` x ``size``, face filling ~80 % of it at rest, background black
with depth 0) like the paper's preprocessing of MMFace4D. ``gt/<clip>.npz`` holds:

- ``vertices (T, V, 3) float32``: every vertex of the rendered mesh per frame, world = head frame
  at rest, metres (the camera's ``R``, ``t`` map it to camera space);
- ``faces (F, 3) int32``; ``n_face_vertices`` (the face surface, then the interior);
  ``landmark_vertex_ids (468,)``: the vertex of each MediaPipe landmark;
- ``expression (T, E) float32`` with ``expression_names (E,)``; ``pose (T, 6) float32`` with
  ``pose_names``; ``camera_K``, ``camera_R``, ``camera_t``; ``rest_vertices (V, 3)``.

Identities are split: train and test persons are different identities (separate seed streams).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vfa.data.synthetic.expressions import EXPRESSIONS, POSE_NAMES, TrajectoryConfig, talking_trajectory
from vfa.data.synthetic.identity import sample_identity, stream_seed
from vfa.data.synthetic.world import DEFAULT_VERTICES, build_head

WORLD_VERSION = 1


@dataclass(frozen=True)
class ClipSpec:
    """One clip to make: where it goes and the seeds that define it."""

    split: str
    person: str
    clip: str
    identity_index: int
    trajectory_seed: int


def plan_clips(seed: int, people: int, clips_per_person: int, test_people: int) -> list[ClipSpec]:
    """The clips of a world: ``people - test_people`` train identities, ``test_people`` held out."""
    if not 0 <= test_people <= people:
        raise ValueError(f"test_people must be in [0, people={people}], got {test_people}")
    specs = []
    for split, count in (("train", people - test_people), ("test", test_people)):
        for i in range(count):
            ident = sample_identity(seed, split, i)
            for c in range(clips_per_person):
                specs.append(ClipSpec(split, ident.name, f"c{c:03d}", i,
                                      stream_seed("trajectory", seed, split, i, c)))
    return specs


def render_frames(head, expr: np.ndarray, pose: np.ndarray, camera):
    """Yield ``(color (H,W,3) uint8, depth (H,W) float32 m, vertices (V,3) float64)`` per frame."""
    for e, p in zip(expr, pose):
        v = head.vertices(e, p)
        res = head.render(camera, vertices=v)
        yield res.color, res.depth, v


def write_clip(root, spec: ClipSpec, seed: int, n_frames: int, size: int = 256, fps: float = 30.0,
               n_vertices: int = DEFAULT_VERTICES, config: TrajectoryConfig | None = None):
    """Render and write one clip atomically; returns its :class:`vfa.data.layout.ClipRef`."""
    from vfa.data.layout import ClipWriter

    ident = sample_identity(seed, spec.split, spec.identity_index)
    head = build_head(ident, n_vertices)
    cfg = TrajectoryConfig(fps=fps) if config is None else config
    expr, pose = talking_trajectory(n_frames, spec.trajectory_seed, cfg)
    cam = head.camera(size)
    verts = np.empty((n_frames, head.n_vertices, 3), dtype=np.float32)
    extra = {"synthetic": {
        "world_version": WORLD_VERSION, "seed": int(seed), "trajectory_seed": int(spec.trajectory_seed),
        "trajectory": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "identity": ident.to_dict(), "n_face_vertices": int(head.n_face_vertices),
        "n_vertices": int(head.n_vertices), "camera": cam.to_dict(),
        "expression_names": list(EXPRESSIONS), "pose_names": list(POSE_NAMES),
    }}
    with ClipWriter(root, spec.split, spec.person, spec.clip, fps=fps, K=cam.K, extra_meta=extra) as w:
        for t, (color, depth, v) in enumerate(render_frames(head, expr, pose, cam)):
            w.write(color, depth)
            verts[t] = v
        w.write_gt(
            vertices=verts, faces=head.faces.astype(np.int32),
            n_face_vertices=np.int64(head.n_face_vertices),
            landmark_vertex_ids=head.landmark_vertex_ids.astype(np.int32),
            expression=expr.astype(np.float32), expression_names=np.array(EXPRESSIONS),
            pose=pose.astype(np.float32), pose_names=np.array(POSE_NAMES),
            camera_K=cam.K, camera_R=cam.R, camera_t=cam.t,
            rest_vertices=head.vertices().astype(np.float32),
        )
    return w.ref


def synthesize(out, people: int, clips_per_person: int, frames: int, size: int = 256, seed: int = 0,
               test_people: int | None = None, fps: float = 30.0, n_vertices: int = DEFAULT_VERTICES,
               progress: bool = True, blink_interval_s: tuple | None = None) -> dict:
    """Write a whole synthetic world under ``out``; clips already complete are skipped (resume).

    ``blink_interval_s``: ``(min, max)`` seconds between blinks (default: the world's 2-6 s).

    Returns counts ``{"written": n, "skipped": n, "clips": n}``.
    """
    from tqdm import tqdm

    from vfa.data.layout import ClipRef

    if test_people is None:
        test_people = default_test_people(people)
    specs = plan_clips(seed, people, clips_per_person, test_people)
    written = skipped = 0
    bar = tqdm(specs, desc="vfa synth", unit="clip", disable=not progress)
    for spec in bar:
        bar.set_postfix_str(f"{spec.split}/{spec.person}/{spec.clip}")
        if ClipRef(Path(out), spec.split, spec.person, spec.clip).exists():
            skipped += 1
            continue
        cfg = TrajectoryConfig(fps=fps) if blink_interval_s is None else TrajectoryConfig(
            fps=fps, blink_interval_s=tuple(float(b) for b in blink_interval_s))
        write_clip(out, spec, seed, frames, size=size, fps=fps, n_vertices=n_vertices, config=cfg)
        written += 1
    return {"written": written, "skipped": skipped, "clips": len(specs)}


def default_test_people(people: int) -> int:
    """Held-out identities when not given: a fifth of the people, at least one when people >= 2."""
    return 0 if people < 2 else max(1, people // 5)
