"""The whole job: a driving RGBD video animates an avatar mesh (``vfa animate``, ``vfa demo``).

Per avatar, once: load and clean the mesh, frame it like a face crop, render the source RGBD
frame ``S`` (the network's input), place the controllers and bind every vertex to its 10 nearest
(geodesic) controllers (:class:`~vfa.retarget.retarget.MeshRetargeter`).

Per driving frame, streaming: the clip's preprocessing (fixed face crop, background removal by
depth, per-clip depth normalisation, exactly as at training) turns the frame into a network
tensor; the animation network gives the animated RGBD frame and the dense flow ``Phi``
(``--motion vfa``), or MediaPipe landmarks relative to the first frame stand in for them
(``--motion landmarks``, the baseline); the retargeter deforms the mesh.

Outputs (each written to a temporary name and renamed when complete):
``animation.glb`` (textured; one morph target per frame + weights animation), ``animation.pc2``
(Blender Mesh Cache), ``animation.npz`` (``positions (T,V,3)`` in the user's vertex order,
``faces``, ``fps``), ``preview.mp4`` (driving | animated color | animated depth | avatar),
``viewer.html`` (the glb in the browser with the preview, :mod:`vfa.export.viewer`) and
``summary.json`` (counts, fps, timings, settings). Memory does not grow with clip length: positions
go to a scratch file on disk, read back in chunks, and the ``.glb`` is limited to ``glb_max_frames`` frames
(every frame stays in the ``.pc2``/``.npz``) because one morph target per frame grows
quadratically in its weights animation.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from vfa.errors import InputError, atomic_path

PREVIEW_SIZE = 256
DEFAULT_CHECKPOINT = "default-small-128"


@dataclass
class AnimateOptions:
    """Settings of one ``vfa animate`` run (CLI flags of the same names)."""

    checkpoint: str | None = None
    motion: str = "vfa"  # 'vfa' (network flow + depth) or 'landmarks' (baseline)
    eyes: str = "landmarks"  # --motion vfa: eyelids also from MediaPipe ('landmarks') or the flow alone ('network')
    head: str = "depth"  # --motion vfa: rigid head motion from the driving depth ('depth') or the network's ('network')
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
    threads: int | None = None  # torch CPU threads (None: torch's default)
    crop_face: bool | None = None  # None: off for dataset-layout clips (already crops), else on
    crop_scale: float | None = None  # crop side / face landmark box (None: preprocess.CROP_SCALE, as training)


def bundled_checkpoint() -> Path | None:
    """The checkpoint shipped inside the package, or None when this install has none."""
    from importlib import resources

    root = resources.files("vfa") / "assets" / "checkpoints" / DEFAULT_CHECKPOINT
    path = Path(str(root))
    return path if path.exists() else None


def _front_with_view(front: np.ndarray, up: np.ndarray, yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """Rotate the viewing direction by yaw (about ``up``) and pitch (about the side axis)."""
    side = np.cross(up, front)
    side /= np.linalg.norm(side)

    def rot(axis, deg):
        a = math.radians(deg)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K

    f = rot(side, -pitch_deg) @ rot(up, yaw_deg) @ front
    return f / np.linalg.norm(f)


@dataclass
class AvatarSetup:
    """What is computed once per avatar."""

    mesh: object
    camera: object  # retarget camera (PREVIEW_SIZE or the network size, whichever is larger)
    net_camera: object  # the camera of the network's source frame
    source_color: np.ndarray
    source_depth: np.ndarray
    depth_norm: object
    retargeter: object
    timings: dict = field(default_factory=dict)
    frame: object = None  # vfa.geometry.orientation.AvatarFrame: file -> internal (metres, Y-up, +Z)
    file_mesh: object = None  # the mesh as loaded, in the file's units and axes


def setup_avatar(mesh_path, net_size: int, opts: AnimateOptions) -> AvatarSetup:
    """Load, frame, render and rig the avatar at ``mesh_path`` for a network of ``net_size`` px."""
    from vfa.data.depthnorm import DepthNorm
    from vfa.geometry.camera import frame_mesh
    from vfa.geometry.mesh import load_mesh
    from vfa.geometry.render import Renderer
    from vfa.retarget.controllers import controllers_from_file
    from vfa.retarget.retarget import MeshRetargeter

    t0 = time.perf_counter()
    file_mesh = load_mesh(mesh_path)
    frame, mesh = _internal_frame(file_mesh, opts, mesh_path)
    up = np.array([0.0, 1.0, 0.0])
    front = _internal_front(mesh, opts)
    front = _front_with_view(front, up, opts.yaw_deg, opts.pitch_deg)
    size = max(PREVIEW_SIZE, net_size)
    camera = frame_mesh(mesh.vertices, size, size, front=front, up=up, faces=mesh.faces)
    net_camera = camera.resized(net_size, net_size)
    renderer = Renderer(mesh)
    src = renderer.render(net_camera)
    if not src.mask.any():
        raise InputError("the avatar render is empty (is --front pointing away from the mesh?)", mesh_path)
    depth_norm = DepthNorm.from_reference(src.depth)
    t1 = time.perf_counter()
    controllers = None
    if opts.controllers is not None:  # points in the file's frame
        from vfa.retarget.controllers import Controllers

        c = controllers_from_file(opts.controllers, file_mesh)
        controllers = Controllers(c.tri, c.bary, frame.to_internal(c.points), c.landmark)
    from vfa.retarget.retarget import NETWORK_FILTERS

    retargeter = MeshRetargeter(mesh, camera, controllers=controllers, weights=opts.weights,
                                depth_norm=depth_norm, **(NETWORK_FILTERS if opts.motion == "vfa" else {}))
    t2 = time.perf_counter()
    return AvatarSetup(mesh, camera, net_camera, src.color, src.depth, depth_norm, retargeter,
                       {"load_render_s": t1 - t0, "rig_s": t2 - t1}, frame, file_mesh)


def _internal_frame(file_mesh, opts: AnimateOptions, mesh_path):
    """The avatar's units and orientation (:mod:`vfa.geometry.orientation`) and the mesh in the
    internal frame (metres, up +Y, face towards +Z); ``--up/--front/--units`` override."""
    from vfa.geometry.orientation import detect_avatar_frame, to_internal_mesh

    try:
        frame = detect_avatar_frame(file_mesh, up=opts.up, front=opts.front, units=opts.units)
    except ValueError as err:  # --up parallel to --front, a bad unit name
        raise InputError(str(err), mesh_path) from None
    return frame, to_internal_mesh(file_mesh, frame)


def _internal_front(mesh, opts: AnimateOptions) -> np.ndarray:
    from vfa.geometry.orientation import internal_front

    return internal_front(mesh, front_given=opts.front is not None)


def _preprocessor_for(stream, size: int, crop_face: bool | None, crop_scale: float | None = None):
    """The clip's preprocessing, as the training datasets do it (:mod:`vfa.data.datasets`):
    dataset-layout clips are face crops already and carry their depth map in the meta."""
    from vfa.data.depthnorm import DepthNorm
    from vfa.data.preprocess import ClipPreprocessor
    from vfa.data.readers.clip import ClipStream

    is_clip = isinstance(stream, ClipStream)
    norm = None
    if is_clip and stream.meta.get("depth_norm"):
        norm = DepthNorm.from_dict(stream.meta["depth_norm"])
    crop = (not is_clip) if crop_face is None else crop_face
    scale = {} if crop_scale is None else {"crop_scale": float(crop_scale)}
    return ClipPreprocessor(size=size, crop_face=crop, remove_bg=not is_clip, depth_norm=norm, **scale)


def _depth_to_rgb(d: np.ndarray) -> np.ndarray:
    """Normalised depth ``(H,W)`` in [-1,1] (background -1) -> a grey-scale picture."""
    g = np.clip((d + 1.0) * 127.5, 0, 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


def _resize(img: np.ndarray, size: int) -> np.ndarray:
    import cv2

    if img.shape[0] == size and img.shape[1] == size:
        return img
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_LINEAR)


ANIMATE_OUTPUTS = ("animation.glb", "animation.pc2", "animation.npz", "preview.mp4", "summary.json")


def animate(avatar, driving, out_dir, opts: AnimateOptions | None = None, progress: bool = True) -> dict:
    """Animate the mesh file ``avatar`` with the RGBD video ``driving``; write into ``out_dir``.

    Returns the summary dict (also written as ``summary.json``). The outputs are written as one
    unit (:class:`vfa.outputs.OutputSet`): into a temporary folder beside ``out_dir``, moved in
    only when all are complete; on failure ``out_dir`` is left as it was.
    """
    from vfa.outputs import OutputSet

    with OutputSet(out_dir, ANIMATE_OUTPUTS) as out:
        summary = _animate(avatar, driving, out.dir, opts, progress, shown_dir=out_dir)
        out.commit()
    return summary


def _animate(avatar, driving, out_dir: Path, opts: AnimateOptions | None, progress: bool, shown_dir=None) -> dict:
    import torch
    from tqdm import tqdm

    from vfa.data.preprocess import detect_face_landmarks, to_tensor
    from vfa.data.rgbd_io import open_rgbd
    from vfa.export.gltf import write_glb
    from vfa.export.pointcache import PC2Writer
    from vfa.export.video import VideoWriter
    from vfa.geometry.render import Renderer

    opts = AnimateOptions() if opts is None else opts
    if opts.motion not in ("vfa", "landmarks"):
        raise InputError(f"--motion must be 'vfa' or 'landmarks', got {opts.motion!r}")
    if opts.eyes not in ("landmarks", "network"):
        raise InputError(f"--eyes must be 'landmarks' or 'network', got {opts.eyes!r}")
    if opts.head not in ("depth", "network"):
        raise InputError(f"--head must be 'depth' or 'network', got {opts.head!r}")
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError("exists and is not a directory", out_dir)
    stream = open_rgbd(driving)

    if opts.threads is not None:
        torch.set_num_threads(opts.threads)
    animator = None
    if opts.motion == "vfa":
        from vfa.animation.inference import Animator

        ckpt = opts.checkpoint or bundled_checkpoint()
        if ckpt is None:
            raise InputError("no --checkpoint given and this install has no bundled checkpoint "
                             "(train one with `vfa train`, or use --motion landmarks)")
        if not Path(ckpt).exists():
            raise InputError("no such checkpoint", ckpt)
        try:  # a save_model file/directory, a trainer checkpoint step-*.pt, or LIA's vox.pt
            animator = Animator.from_pretrained(ckpt, device=opts.device, batch_size=opts.batch_size)
        except InputError:
            raise
        except Exception as err:  # a broken or foreign file
            detail = " ".join(str(err).split())  # every line of it, on one line
            raise InputError(f"not a VFA checkpoint ({type(err).__name__}: {detail[:600]})", ckpt) from None
        net_size = animator.config.size
    else:
        net_size = PREVIEW_SIZE
    setup = setup_avatar(avatar, net_size, opts)
    mesh, retargeter = setup.mesh, setup.retargeter
    V_src = len(mesh.source_vertices)
    fps = float(stream.fps)

    baseline = None
    if opts.motion == "landmarks":
        from vfa.retarget.landmarks import LandmarkDriver

        try:
            baseline = LandmarkDriver(retargeter)
        except ValueError as err:
            raise InputError(f"--motion landmarks: {err}", avatar) from None

    retargeter.fps = fps
    head = detector = None
    if animator is not None and opts.head == "depth":
        from vfa.retarget.headpose import DepthHeadPose, LastDetection

        detector = LastDetection()
        try:
            head = DepthHeadPose(retargeter, detector)
        except ValueError as err:  # controllers from a file, or too few on the skull
            warnings.warn(f"--head depth is off for this avatar ({err}); the network's head motion", UserWarning)

    eyes = None
    if animator is not None and opts.eyes == "landmarks" and (retargeter.controllers.landmark >= 0).any():
        from vfa.retarget.landmarks import EyelidDriver

        try:
            eyes = EyelidDriver(retargeter, detector)
        except ValueError as err:  # no face on the avatar's render for its scale: the flow alone
            warnings.warn(f"--eyes landmarks is off for this avatar ({err})", UserWarning)
        else:
            if not eyes.mask.any():
                eyes = None

    source_t = None
    if animator is not None:
        source_t = to_tensor(setup.source_color, setup.source_depth, setup.depth_norm)[None]

    out_dir.mkdir(parents=True, exist_ok=True)
    scratch = out_dir / ".positions.scratch"
    cap = stream.n_frames if stream.n_frames is not None else None
    if opts.max_frames is not None:
        cap = opts.max_frames if cap is None else min(cap, opts.max_frames)
    counts = {"frames": 0, "no_face": 0, "network_frames": 0}
    timings = {"network_s": 0.0, "retarget_s": 0.0, "preview_s": 0.0, "read_s": 0.0}
    positions = _FrameStore(scratch, (V_src, 3))
    try:
        pre = _preprocessor_for(stream, net_size, opts.crop_face, opts.crop_scale)
        preview_path = out_dir / "preview.mp4"
        pc2_path = out_dir / "animation.pc2"
        to_file = setup.frame.to_file  # outputs in the file's units and axes
        last = to_file(mesh.to_source_order(mesh.vertices)).astype(np.float32)
        last_clean = mesh.vertices
        last_anim = (setup.source_color, _depth_to_rgb(setup.depth_norm.normalize(setup.source_depth)))
        ref_t = None

        def panels(drv_color, anim_color, anim_depth, avatar_img):
            row = [_resize(drv_color, PREVIEW_SIZE), _resize(anim_color, PREVIEW_SIZE),
                   _resize(anim_depth, PREVIEW_SIZE), _resize(avatar_img, PREVIEW_SIZE)]
            return np.concatenate(row, axis=1)

        t_start = time.perf_counter()
        with contextlib.ExitStack() as stack:
            pc2 = stack.enter_context(PC2Writer(pc2_path, V_src, sample_rate=1.0))
            video = stack.enter_context(VideoWriter(preview_path, fps=fps)) if opts.preview else None
            desc = "animate (depth estimated)" if stream.depth_estimated else "animate"
            bar = stack.enter_context(tqdm(total=cap, unit="frame", desc=desc, disable=not progress,
                                           dynamic_ncols=True))
            pending: list = []  # (frame tensor, color, depth, K) of the crop, waiting for a network batch

            def emit(clean_positions, drv_color, anim_color, anim_depth):
                nonlocal last, last_clean
                last_clean = clean_positions
                last = to_file(mesh.to_source_order(clean_positions)).astype(np.float32)
                pc2.write(last)
                positions.append(last)
                counts["frames"] += 1
                if video is not None:
                    t = time.perf_counter()
                    img = Renderer(mesh.with_vertices(clean_positions)).render(setup.camera).color
                    video.write(panels(drv_color, anim_color, anim_depth, img))
                    timings["preview_s"] += time.perf_counter() - t
                bar.update(1)

            session = None

            def flush():
                nonlocal session
                if not pending:
                    return
                t = time.perf_counter()
                drv = torch.stack([p[0] for p in pending])
                if session is None:  # the source and the first driving frame, encoded once
                    session = animator.session(source_t, ref_t)
                rgbd, flow = session.animate(drv)
                if net_size != setup.camera.width:  # retarget at the preview resolution
                    rgbd = torch.nn.functional.interpolate(rgbd, size=setup.camera.height, mode="bilinear",
                                                           align_corners=False)
                    flow = torch.nn.functional.interpolate(flow.permute(0, 3, 1, 2), size=setup.camera.height,
                                                           mode="bilinear", align_corners=False).permute(0, 2, 3, 1)
                timings["network_s"] += time.perf_counter() - t
                counts["network_frames"] += len(pending)
                rgbd_np, flow_np = rgbd.float().cpu().numpy(), flow.float().cpu().numpy()
                if opts.rebase and counts["network_frames"] == len(pending):
                    # pending[0] is the reference frame: move the avatar by the change from it
                    counts["controllers_after_rebase"] = retargeter.rebase(flow_np[0], rgbd_np[0, 3])
                for i, (_, drv_color, drv_depth, drv_K) in enumerate(pending):
                    t = time.perf_counter()
                    off = None if eyes is None else eyes.offsets(drv_color, drv_depth, drv_K)
                    pose = None if head is None else head.observe(drv_color, drv_depth, drv_K)
                    clean = retargeter.deform_cleaned(flow_np[i], rgbd_np[i, 3], offsets=off, head_pose=pose)
                    timings["retarget_s"] += time.perf_counter() - t
                    color = ((rgbd_np[i, :3].transpose(1, 2, 0) + 1) * 127.5).clip(0, 255).astype(np.uint8)
                    emit(clean, drv_color, color, _depth_to_rgb(rgbd_np[i, 3]))
                pending.clear()

            t_read = time.perf_counter()
            for frame in stream:
                timings["read_s"] += time.perf_counter() - t_read
                if cap is not None and counts["frames"] + len(pending) >= cap:
                    break
                if not pre.fitted:
                    try:
                        pre.fit(frame.color, frame.depth)
                    except ValueError as err:
                        raise InputError(f"first frame: {err} (the performer's face must be visible in the "
                                         "first frame, which is the reference pose)", driving) from None
                color, depth, K_crop = pre(frame.color, frame.depth, frame.K)
                has_face = detect_face_landmarks(color) is not None
                if not has_face and counts["frames"] == 0 and not pending:
                    raise InputError("first frame: no face found (the performer's face must be visible "
                                     "in the first frame, which is the reference pose)", driving)
                if not has_face:
                    counts["no_face"] += 1
                    flush()  # keep the order of frames
                    emit(last_clean, color, *last_anim)  # hold the last pose
                elif baseline is not None:
                    t = time.perf_counter()
                    clean = baseline.deform_cleaned(color, depth, K_crop)
                    timings["retarget_s"] += time.perf_counter() - t
                    emit(clean, color, color, _depth_to_rgb(pre.depth_norm.normalize(depth)))
                else:
                    x = to_tensor(color, depth, pre.depth_norm)
                    if ref_t is None:
                        ref_t = x[None]
                    pending.append((x, color, depth, K_crop))
                    if len(pending) >= opts.batch_size:
                        flush()
                t_read = time.perf_counter()
            if animator is not None:
                flush()
            if counts["frames"] == 0:
                raise InputError("no frames could be animated", driving)

        # the glb and npz from the scratch positions (read back in chunks)
        T = positions.n
        n_glb = min(T, opts.glb_max_frames)
        if T > n_glb:
            warnings.warn(f"animation.glb holds the first {n_glb} of {T} frames (one morph target per "
                          "frame); animation.pc2 and animation.npz hold all of them", UserWarning)
        write_glb(out_dir / "animation.glb", setup.file_mesh, positions.mapped(n_glb), fps=fps, frames_total=T,
                  morph_normals=opts.glb_normals)
        from vfa.export.viewer import write_viewer

        # the viewer shows the file's frame: the render camera and centre mapped into it
        fr = setup.frame
        file_camera = dataclasses.replace(setup.camera, R=setup.camera.R @ fr.R, t=setup.camera.t / fr.scale)
        centre = fr.to_file(0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0)))
        write_viewer(out_dir, file_camera, centre, fps, n_glb, T, preview=opts.preview, shown_dir=shown_dir)
        with atomic_path(out_dir / "animation.npz") as tmp:
            write_npz_streaming(tmp, "positions", positions,
                                faces=_source_faces(mesh), fps=np.float64(fps),
                                rest=setup.file_mesh.source_vertices.astype(np.float32))
    finally:
        positions.close()
    total_s = time.perf_counter() - t_start
    summary = {
        "avatar": str(avatar),
        "driving": str(driving),
        "driving_format": stream.format_name,
        "driving_depth": "estimated" if stream.depth_estimated else "measured",
        "frames": counts["frames"],
        "frames_without_face": counts["no_face"],
        "frames_network": counts["network_frames"],
        "controllers_after_rebase": counts.get("controllers_after_rebase"),
        "glb_frames": n_glb,
        "fps": fps,
        "fps_video": fps,
        "seconds": round(total_s, 3),
        "frames_per_second": round(counts["frames"] / max(total_s, 1e-9), 3),
        "timings_s": {k: round(v, 3) for k, v in {**setup.timings, **timings}.items()},
        "retarget": {k: int(v) for k, v in retargeter.stats.items()},
        "eyes": None if eyes is None else eyes.stats,
        "head": None if head is None else head.stats,
        "controllers": len(retargeter.controllers),
        "avatar_frame": setup.frame.to_dict(),
        "vertices": V_src,
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(opts).items()},
        "checkpoint": None if animator is None else str(opts.checkpoint or bundled_checkpoint()),
        "outputs": sorted(p.name for p in out_dir.iterdir() if not p.name.startswith(".")) + ["summary.json"],
    }
    with atomic_path(out_dir / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=2))
    return summary


def _source_faces(mesh) -> np.ndarray:
    from vfa.export.gltf import source_faces

    return source_faces(mesh)


def write_npz_streaming(path, name: str, frames: "_FrameStore", **small) -> None:
    """An ``.npz`` (readable by ``np.load``) whose array ``name`` ``(T, *shape)`` float32 is copied
    from ``frames`` chunk by chunk, plus the small arrays ``small``; memory independent of T."""
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        with zf.open(f"{name}.npy", "w", force_zip64=True) as fh:
            header = {"descr": np.lib.format.dtype_to_descr(np.dtype("<f4")), "fortran_order": False,
                      "shape": (frames.n,) + frames.shape}
            np.lib.format.write_array_header_2_0(fh, header)
            for chunk in frames.chunks():
                fh.write(np.ascontiguousarray(chunk, dtype="<f4").tobytes())
        for key, value in small.items():
            with zf.open(f"{key}.npy", "w") as fh:
                np.lib.format.write_array(fh, np.asarray(value), allow_pickle=False)


class _FrameStore:
    """Append-only ``(T, *shape)`` float32 array in a scratch file; memory independent of T."""

    def __init__(self, path: Path, shape: tuple[int, ...]):
        self.path, self.shape = Path(path), tuple(shape)
        self.frame_bytes = int(np.prod(shape)) * 4
        self._fh = open(self.path, "wb")
        self.n = 0

    def append(self, frame: np.ndarray) -> None:
        self._fh.write(np.ascontiguousarray(frame, dtype=np.float32).tobytes())
        self.n += 1

    def read(self, start: int, stop: int) -> np.ndarray:
        """Frames ``[start, stop)`` as an in-memory array."""
        self._fh.flush()
        n = max(0, min(stop, self.n) - start)
        with open(self.path, "rb") as fh:
            fh.seek(start * self.frame_bytes)
            return np.fromfile(fh, dtype=np.float32, count=n * self.frame_bytes // 4).reshape((n,) + self.shape)

    def mapped(self, n: int) -> np.ndarray:
        """The first ``n`` frames as a read-only memory map (pages in as they are read)."""
        self._fh.flush()
        n = min(n, self.n)
        return np.memmap(self.path, dtype=np.float32, mode="r", shape=(n,) + self.shape)

    def chunks(self, frames_per_chunk: int = 64):
        """Yield the frames in order, ``frames_per_chunk`` at a time (bounded memory)."""
        for start in range(0, self.n, frames_per_chunk):
            yield self.read(start, start + frames_per_chunk)

    def close(self) -> None:
        self._fh.close()
        self.path.unlink(missing_ok=True)
