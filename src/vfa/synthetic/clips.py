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

from vfa.synthetic.expressions import EXPRESSIONS, POSE_NAMES, TrajectoryConfig, check_style, talking_trajectory
from vfa.synthetic.identity import sample_identity, stream_seed
from vfa.synthetic.world import DEFAULT_VERTICES, build_head

WORLD_VERSION = 1


@dataclass(frozen=True)
class ClipSpec:
    """One clip to make: where it goes and the seeds that define it."""

    split: str
    person: str
    clip: str
    identity_index: int
    trajectory_seed: int


def plan_clips(seed: int, people: int, clips_per_person: int, test_people: int,
               pools: dict | None = None) -> list[ClipSpec]:
    """The clips of a world: ``people - test_people`` train identities, ``test_people`` held out.
    ``pools``: ``{split: photo paths}`` (:meth:`vfa.synthetic.photos.PhotoSplit.pool`), or
    None for the bundled photos."""
    if not 0 <= test_people <= people:
        raise ValueError(f"test_people must be in [0, people={people}], got {test_people}")
    specs = []
    for split, count in (("train", people - test_people), ("test", test_people)):
        for i in range(count):
            ident = sample_identity(seed, split, i, (pools or {}).get(split))
            for c in range(clips_per_person):
                specs.append(ClipSpec(split, ident.name, f"c{c:03d}", i,
                                      stream_seed("trajectory", seed, split, i, c)))
    return specs


def render_frames(head, expr: np.ndarray, pose: np.ndarray, camera, look=None, rng=None):
    """Yield ``(color (H,W,3) uint8, depth (H,W) float32 m, vertices (V,3) float64)`` per frame.
    ``look``: a :class:`vfa.synthetic.look.ClipLook` (light, colour and sensor depth; its
    framing is the caller's ``camera``) drawn with ``rng``; None renders exactly."""
    from vfa.synthetic.look import look_color, sensor_depth
    from vfa.geometry.render import Light

    light = None if look is None else Light(direction=look.light_direction, ambient=look.ambient,
                                            diffuse=look.diffuse)
    for e, p in zip(expr, pose):
        v = head.vertices(e, p)
        res = head.render(camera, vertices=v, light=light)
        if look is None:
            yield res.color, res.depth, v
        else:
            yield (look_color(res.color, look, res.depth > 0, rng),
                   sensor_depth(res.depth, camera.K, look, rng), v)


#: the trajectory ranges of a randomised world: a seated performer's head turns and moves further,
#: and expressive events add wide combinations (see :class:`TrajectoryConfig`)
RANDOM_TRAJECTORY = dict(yaw_deg=24.0, pitch_deg=12.0, roll_deg=8.0, txy_m=0.015, tz_m=0.05,
                         expressive_per_s=0.5)


def write_clip(root, spec: ClipSpec, seed: int, n_frames: int, size: int = 256, fps: float = 30.0,
               n_vertices: int = DEFAULT_VERTICES, config: TrajectoryConfig | None = None,
               pools: dict | None = None, randomize: bool = False):
    """Render and write one clip atomically; returns its :class:`vfa.data.layout.ClipRef`.

    ``pools``: the world's photo pools (see :func:`plan_clips`); ``randomize``: draw the clip's
    :class:`~vfa.synthetic.look.ClipLook` (framing, light, colour, sensor depth) from its
    own seed stream."""
    from vfa.data.layout import ClipWriter
    from vfa.synthetic.look import sample_look

    ident = sample_identity(seed, spec.split, spec.identity_index, (pools or {}).get(spec.split))
    head = build_head(ident, n_vertices)
    cfg = TrajectoryConfig(fps=fps) if config is None else config
    expr, pose = talking_trajectory(n_frames, spec.trajectory_seed, cfg)
    look = rng = None
    if randomize:
        rng = np.random.default_rng(stream_seed("look", seed, spec.split, spec.person, spec.clip))
        look = sample_look(rng)
        cam = head.camera(size, fill=look.fill, fov_deg=look.fov_deg)
    else:
        cam = head.camera(size)
    verts = np.empty((n_frames, head.n_vertices, 3), dtype=np.float32)
    extra = {"synthetic": {
        "world_version": WORLD_VERSION, "seed": int(seed), "trajectory_seed": int(spec.trajectory_seed),
        "trajectory": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
        "identity": ident.to_dict(), "n_face_vertices": int(head.n_face_vertices),
        "n_vertices": int(head.n_vertices), "camera": cam.to_dict(),
        "expression_names": list(EXPRESSIONS), "pose_names": list(POSE_NAMES),
    }}
    if look is not None:
        extra["synthetic"]["look"] = look.to_dict()
    with ClipWriter(root, spec.split, spec.person, spec.clip, fps=fps, K=cam.K, extra_meta=extra) as w:
        for t, (color, depth, v) in enumerate(render_frames(head, expr, pose, cam, look, rng)):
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
               progress: bool = True, blink_interval_s: tuple | None = None, photos=None,
               randomize: bool = False, shard: tuple[int, int] = (0, 1),
               expressive_per_s: float | None = None, head_motion: float | None = None,
               style: str | None = None) -> dict:
    """Write a whole synthetic world under ``out``; clips already complete are skipped (resume).

    ``blink_interval_s``: ``(min, max)`` seconds between blinks (default: the world's 2-6 s).
    ``photos``: a :class:`~vfa.synthetic.photos.PhotoSplit` whose photos give the identities
    (its split is written to ``out/photos.json`` unless one is there; train identities cycle through the train
    photos, test identities through the test photos); None: the two bundled photos.
    ``randomize``: a random look per clip (:mod:`vfa.synthetic.look`) and the wider
    trajectories of :data:`RANDOM_TRAJECTORY`.
    ``expressive_per_s``: :attr:`TrajectoryConfig.expressive_per_s` of the clips written now
    (default: 0, or :data:`RANDOM_TRAJECTORY`'s with ``randomize``).
    ``head_motion``: a factor on the head's pose ranges (yaw, pitch, roll, translations) of the
    clips written now (default 1; 0 keeps the head still, so that the expression alone moves).
    ``style``: :attr:`TrajectoryConfig.style` of the clips written now (default ``"talking"``;
    ``"single"``: one expression at a time from a neutral face).
    ``shard``: ``(i, n)`` writes only the clips whose index in the world's plan is ``i`` mod ``n``
    (n processes with i = 0..n-1 write the whole world between them, each clip once).

    Returns counts ``{"written": n, "skipped": n, "clips": n}``.
    """
    from tqdm import tqdm

    from vfa.data.layout import ClipRef

    if test_people is None:
        test_people = default_test_people(people)
    pools = None
    if photos is not None:
        pools = {split: photos.pool(split) for split in ("train", "test")}
        for split, n in (("train", people - test_people), ("test", test_people)):
            if n and not pools[split]:
                raise ValueError(f"no usable photo for the {split} split")
        if not (Path(out) / "photos.json").exists():  # a resumed world keeps its record
            photos.write(Path(out) / "photos.json")
    i_shard, n_shard = shard
    if not 0 <= i_shard < n_shard:
        raise ValueError(f"shard must be (i, n) with 0 <= i < n, got {shard}")
    specs = plan_clips(seed, people, clips_per_person, test_people, pools)[i_shard::n_shard]
    extra_traj = dict(RANDOM_TRAJECTORY) if randomize else {}
    if expressive_per_s is not None:
        if not expressive_per_s >= 0:
            raise ValueError(f"expressive_per_s must be >= 0, got {expressive_per_s}")
        extra_traj["expressive_per_s"] = float(expressive_per_s)
    if head_motion is not None:
        if not head_motion >= 0:
            raise ValueError(f"head_motion must be >= 0, got {head_motion}")
        default = TrajectoryConfig()
        for k in ("yaw_deg", "pitch_deg", "roll_deg", "txy_m", "tz_m"):
            extra_traj[k] = extra_traj.get(k, getattr(default, k)) * float(head_motion)
    if style is not None:
        check_style(style)  # before any clip is written
        extra_traj["style"] = style
    written = skipped = 0
    bar = tqdm(specs, desc="vfa synth", unit="clip", disable=not progress)
    for spec in bar:
        bar.set_postfix_str(f"{spec.split}/{spec.person}/{spec.clip}")
        if ClipRef(Path(out), spec.split, spec.person, spec.clip).exists():
            skipped += 1
            continue
        blinks = {} if blink_interval_s is None else {
            "blink_interval_s": tuple(float(b) for b in blink_interval_s)}
        cfg = TrajectoryConfig(fps=fps, **extra_traj, **blinks)
        write_clip(out, spec, seed, frames, size=size, fps=fps, n_vertices=n_vertices, config=cfg,
                   pools=pools, randomize=randomize)
        written += 1
    return {"written": written, "skipped": skipped, "clips": len(specs)}


def default_test_people(people: int) -> int:
    """Held-out identities when not given: a fifth of the people, at least one when people >= 2."""
    return 0 if people < 2 else max(1, people // 5)
