"""``vfa animate`` top-down: a driving RGBD video animates an avatar mesh.

1. the animation network from its checkpoint (``--motion vfa``; none for ``--motion landmarks``);
2. once per avatar, :func:`vfa.avatar.setup_avatar`: the mesh framed, rendered and rigged;
3. per driving frame, :class:`vfa.session.DrivingSession`: a stream of animated frames;
4. writers (:mod:`vfa.export.writers`): ``animation.pc2|npz|glb``, ``preview.mp4``; ``viewer.html``, ``summary.json``.

The outputs are written as one unit (:class:`vfa.outputs.OutputSet`): into a scratch folder, moved
into ``out_dir`` when every file is complete; on failure ``out_dir`` stays as it was.
"""

from __future__ import annotations

import contextlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

from vfa.avatar import PREVIEW_SIZE, setup_avatar
from vfa.errors import InputError, atomic_path

DEFAULT_CHECKPOINT = "default-small-128"
ANIMATE_OUTPUTS = ("animation.glb", "animation.pc2", "animation.npz", "preview.mp4", "summary.json")
_CHOICES = {"motion": ("vfa", "landmarks"), "eyes": ("landmarks", "network"), "head": ("depth", "depth-landmarks", "network"),
            "flow": ("dense", "generator"), "expression": ("landmarks", "network")}


@dataclass
class AnimateOptions:
    """Settings of one ``vfa animate`` run (CLI flags of the same names)."""

    checkpoint: str | None = None
    motion: str = "vfa"  # 'vfa' (network flow + depth) or 'landmarks' (baseline)
    eyes: str = "landmarks"  # --motion vfa: eyelids also from MediaPipe ('landmarks') or the flow alone ('network')
    head: str = "depth"  # rigid head motion from the depth ('depth': landmarks + ICP; 'depth-landmarks') or 'network'
    steady: bool = True  # --head depth: the network sees the driving face steadied onto the first frame (data.steady)
    flow: str = "dense"  # --motion vfa: the distilled dense flow ('dense', the paper's) or the generator's own
    expression: str = "landmarks"  # a checkpoint's landmark motion term on (not in the paper) or off ('network')
    weights: str = "geodesic"  # or 'euclidean' (the paper's ablation)
    controllers: str | None = None  # landmarks file instead of MediaPipe on the render
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    front: tuple[float, float, float] | None = None  # the face's direction, file coordinates
    up: tuple[float, float, float] | None = None  # the avatar's up, file coordinates
    units: str | None = None  # 'm', 'cm', 'mm', 'in' (None: detected)
    max_frames: int | None = None
    glb_max_frames: int = 600
    glb_normals: bool = False  # per-frame normals in the glb (twice the size)
    batch_size: int = 4
    device: str | None = None
    preview: bool = True
    rebase: bool = True  # motion relative to the network's own rendering of the reference frame
    threads: int | None = None  # torch CPU threads for this run (None: torch's default)
    crop_face: bool | None = None  # None: off for dataset-layout clips (already crops), else on
    crop_scale: float | None = None  # crop side / face landmark box (None: preprocess.CROP_SCALE, as training)
    smooth_frames: float = 1.0  # --motion vfa: sigma (frames) of a centred Gaussian over time on the vertices (0 = off)
    rig: dict | None = None  # MeshRetargeter keywords over the defaults (benchmarks' ablations; no CLI flag)


def bundled_checkpoint() -> Path | None:
    """The checkpoint shipped inside the package, or None when this install has none."""
    from importlib import resources

    path = Path(str(resources.files("vfa") / "assets" / "checkpoints" / DEFAULT_CHECKPOINT))
    return path if path.exists() else None


def animate(avatar, driving, out_dir, opts: AnimateOptions | None = None, progress: bool = True,
            observers=()) -> dict:
    """Animate the mesh file ``avatar`` with the RGBD video ``driving``; write into ``out_dir``.

    ``observers``: more writers (e.g. :class:`vfa.export.writers.FrameCollector`) that see every
    :class:`vfa.session.AnimatedFrame`. Returns the summary dict (also ``summary.json``)."""
    from vfa.animation.inference import torch_threads
    from vfa.data.rgbd_io import open_rgbd
    from vfa.geometry.kernel_cache import announce_compile
    from vfa.outputs import OutputSet

    opts = AnimateOptions() if opts is None else opts
    for name, allowed in _CHOICES.items():
        if getattr(opts, name) not in allowed:
            raise InputError(f"--{name} must be {' or '.join(map(repr, allowed))}, got {getattr(opts, name)!r}")
    with OutputSet(out_dir, ANIMATE_OUTPUTS) as out, torch_threads(opts.threads):
        if progress:
            announce_compile()
        stream = open_rgbd(driving)
        animator = load_animator(opts)
        setup = setup_avatar(avatar, PREVIEW_SIZE if animator is None else animator.config.size, opts)
        summary = _write(avatar, driving, stream, animator, setup, out.dir, Path(out_dir), opts, progress, observers)
        out.commit()
    return summary


def load_animator(opts: AnimateOptions):
    """The network of ``--checkpoint`` (default: the bundled one), or None for ``--motion landmarks``."""
    if opts.motion != "vfa":
        return None
    from vfa.animation.inference import Animator

    ckpt = opts.checkpoint or bundled_checkpoint()
    if ckpt is None:
        raise InputError("no --checkpoint given and this install has no bundled checkpoint "
                         "(train one with `vfa train`, or use --motion landmarks)")
    if not Path(ckpt).exists():
        raise InputError("no such checkpoint", ckpt)
    try:  # a save_model file/directory, a trainer checkpoint step-*.pt, or LIA's vox.pt
        return Animator.from_pretrained(ckpt, opts.device, opts.batch_size, opts.flow, opts.expression == "landmarks")
    except InputError:
        raise
    except Exception as err:  # a broken or foreign file
        detail = " ".join(str(err).split())  # every line of it, on one line
        raise InputError(f"not a VFA checkpoint ({type(err).__name__}: {detail[:600]})", ckpt) from None


def _write(avatar, driving, stream, animator, setup, out_dir: Path, shown_dir: Path, opts, progress, observers):
    """Run the session into the writers; then the viewer page and the summary."""
    from tqdm import tqdm

    from vfa.export.viewer import write_avatar_viewer
    from vfa.export.writers import PointCacheWriter, PositionsWriter, PreviewWriter
    from vfa.session import DrivingSession

    session = DrivingSession(setup, stream, animator, opts, avatar, driving)
    out_dir.mkdir(parents=True, exist_ok=True)
    fps = float(stream.fps)
    t_start = time.perf_counter()
    positions = PositionsWriter(out_dir, setup, fps, opts.glb_max_frames, opts.glb_normals)
    preview = PreviewWriter(out_dir / "preview.mp4", setup, fps, PREVIEW_SIZE) if opts.preview else None
    writers = [PointCacheWriter(out_dir / "animation.pc2", len(setup.mesh.source_vertices)), positions,
               *([preview] if preview else []), *observers]
    desc = "animate (depth estimated)" if stream.depth_estimated else "animate"
    with contextlib.ExitStack() as stack:
        for w in writers:
            stack.enter_context(w)
        bar = stack.enter_context(tqdm(total=session.frame_cap(), unit="frame", desc=desc,
                                       disable=not progress, dynamic_ncols=True))
        for frame in session.frames():
            for w in writers:
                w.write(frame)
            bar.update(1)
    write_avatar_viewer(out_dir, setup, fps, positions.n_glb, session.counts["frames"], opts.preview, shown_dir)
    timings = {"preview_s": preview.seconds if preview else 0.0}
    checkpoint = None if animator is None else opts.checkpoint or bundled_checkpoint()
    summary = session.summary(time.perf_counter() - t_start, timings, positions.n_glb, checkpoint)
    summary["outputs"] = sorted(p.name for p in out_dir.iterdir() if not p.name.startswith(".")) + ["summary.json"]
    with atomic_path(out_dir / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
    return summary
