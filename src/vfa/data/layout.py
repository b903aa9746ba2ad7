"""The dataset on disk (DESIGN "Dataset on disk"): MMFace4D's layout plus our metadata.

::

    <root>/<split>/<person>/color/<clip>.mp4   H.264, background black
    <root>/<split>/<person>/depth/<clip>.nut   FFV1 gray16le, millimetres, 0 = background
    <root>/<split>/<person>/meta/<clip>.json   K, fps, depth scale, normalisation, n_frames...
    <root>/<split>/<person>/gt/<clip>.npz      synthetic clips only: ground truth arrays
    <root>/<split>/<person>/landmarks/<clip>.npz  prepared captures: MediaPipe's face mesh per frame

Color encoding: libx264, ``crf=10``, ``preset=medium``, ``pix_fmt=yuv444p`` (no chroma
subsampling, so the sharp face/black-background edge of a crop keeps its colour), a keyframe
every 8 frames so :func:`read_frames` can seek. Decoded colour is within a few levels of the
input (checked in ``tests/test_layout.py`` on a textured crop with hard edges: mean abs
error < 1.5 levels, 99.9th percentile <= 20, max <= 48 right at the face/background edge;
background more than 4 px from the face stays within 12 levels of black (usually 6; one run
of the full test suite gave 10 on the same input, cause not found); nearer the edge
H.264 ringing is visible, so use ``depth == 0`` as the background mask, not ``color == 0``).
Depth is lossless (FFV1 level 3, slice CRCs): ``round(depth_m * 1000)`` as uint16, so depth
read back equals ``mm / 1000`` bit for bit.

Writing is atomic per clip: every file goes to a hidden temporary name next to its final
name and is renamed only when the writer exits without an exception; ``color/<clip>.mp4`` is
renamed last, so a clip whose color, depth and meta files all exist is complete
(:meth:`ClipRef.exists`) and an interrupted ``vfa synth`` can skip it and resume.
"""

from __future__ import annotations

import json
import math
import os
import uuid
import warnings
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from vfa.data.depthnorm import DepthNorm
from vfa.data.readers.base import RGBDFrame
from vfa.errors import InputError

FORMAT_NAME = "vfa-clip"
FORMAT_VERSION = 1
DEPTH_SCALE_M = 0.001  # metres per stored depth unit (millimetres)
DEPTH_MAX_M = 65.535
COLOR_CRF = 10
COLOR_PIX_FMT = "yuv444p"
COLOR_PRESET = "medium"
GOP = 8
NOMINAL_FOV_DEG = 20.0  # K assumed for clips without meta (MMFace4D crops): see read_meta
_RESERVED = {
    "format", "version", "split", "person", "clip", "fps", "n_frames", "width", "height", "K",
    "depth_scale_m", "depth_unit", "depth_norm", "color_codec", "has_gt",
}


@dataclass(frozen=True)
class ClipRef:
    """Where one clip lives: ``<root>/<split>/<person>/{color,depth,meta,gt}/<clip>.*``."""

    root: Path
    split: str
    person: str
    clip: str

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    @property
    def person_dir(self) -> Path:
        return self.root / self.split / self.person

    @property
    def color_path(self) -> Path:
        return self.person_dir / "color" / f"{self.clip}.mp4"

    @property
    def depth_path(self) -> Path:
        return self.person_dir / "depth" / f"{self.clip}.nut"

    @property
    def meta_path(self) -> Path:
        return self.person_dir / "meta" / f"{self.clip}.json"

    @property
    def gt_path(self) -> Path:
        return self.person_dir / "gt" / f"{self.clip}.npz"

    @property
    def landmarks_path(self) -> Path:
        return self.person_dir / "landmarks" / f"{self.clip}.npz"

    def exists(self) -> bool:
        """True when the clip was written completely (color, depth and meta all present)."""
        return self.color_path.is_file() and self.depth_path.is_file() and self.meta_path.is_file()

    @property
    def name(self) -> str:
        return f"{self.split}/{self.person}/{self.clip}"


# --------------------------------------------------------------------------------------------
# writing


def _tmp_name(final: Path) -> Path:
    return final.parent / f".{final.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"


def _remove_stale_temporaries(final: Path) -> None:
    """Delete temporaries left by a killed writer of the same clip (hidden ``.<name>.*.tmp``)."""
    if final.parent.is_dir():
        for p in final.parent.glob(f".{final.name}.*.tmp"):
            try:
                p.unlink()
            except OSError:
                pass


def _rate(fps: float) -> Fraction:
    return Fraction(fps).limit_denominator(1001)


class ClipWriter:
    """Write one clip frame by frame; files appear only when the ``with`` block succeeds.

    ``ClipWriter(root, split, person, clip, fps, K, depth_norm=None, extra_meta=None)``:
    ``K (3,3)`` intrinsics of the crop in pixels, ``fps > 0``. ``depth_norm`` (a
    :class:`DepthNorm` or its dict) is stored in the meta; when None it is fixed from the first
    frame with foreground (``DepthNorm.from_reference``), or stored as null if no frame has any.
    ``extra_meta`` keys are merged into the top level of ``meta/<clip>.json`` (they may not
    shadow the standard keys). An existing clip of the same name is replaced, atomically.

    >>> with ClipWriter(root, "train", "p000", "c000", fps=30, K=K) as w:
    ...     for color, depth in frames:      # (H,W,3) uint8, (H,W) float32 metres
    ...         w.write(color, depth)
    ...     w.write_gt(vertices=V_seq, faces=F)
    """

    def __init__(self, root, split: str, person: str, clip: str, fps: float, K,
                 depth_norm=None, extra_meta: dict | None = None):
        for label, v in (("split", split), ("person", person), ("clip", clip)):
            if not isinstance(v, str) or not v or "/" in v or "\\" in v or v.startswith("."):
                raise ValueError(f"{label} should be a non-empty name without '/' or a leading "
                                 f"'.', got {v!r}")
        fps = float(fps)
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps should be a positive number, got {fps}")
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"K should be a finite (3, 3) intrinsics matrix, got shape {K.shape}")
        if isinstance(depth_norm, DepthNorm):
            depth_norm = depth_norm.to_dict()
        elif depth_norm is not None:
            depth_norm = DepthNorm.from_dict(dict(depth_norm)).to_dict()
        extra_meta = dict(extra_meta or {})
        clash = sorted(_RESERVED & set(extra_meta))
        if clash:
            raise ValueError(f"extra_meta may not use the standard meta keys {clash}")
        json.dumps(extra_meta)  # fail now, not after encoding the clip
        self.ref = ClipRef(Path(root), split, person, clip)
        self.fps = fps
        self.K = K
        self.depth_norm = depth_norm
        self.extra_meta = extra_meta
        self.n_frames = 0
        self.size: tuple[int, int] | None = None  # (W, H)
        self._open = False
        self._tmp: dict[str, Path] = {}
        self._color = self._depth = None

    # context manager -------------------------------------------------------------------
    def __enter__(self) -> "ClipWriter":
        ref = self.ref
        for final in (ref.color_path, ref.depth_path, ref.meta_path, ref.gt_path):
            final.parent.mkdir(parents=True, exist_ok=True)
            _remove_stale_temporaries(final)
        _remove_stale_temporaries(ref.landmarks_path)
        self._tmp = {"color": _tmp_name(ref.color_path), "depth": _tmp_name(ref.depth_path)}
        self._open = True
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                self._finish()
        finally:
            self._open = False
            self._close_containers()
            for p in self._tmp.values():
                if p.exists():
                    p.unlink()
            self._tmp = {}
        return False

    # writing -------------------------------------------------------------------------------
    def _start(self, width: int, height: int) -> None:
        import av

        if COLOR_PIX_FMT == "yuv420p" and (width % 2 or height % 2):
            raise ValueError(f"color size should be even for yuv420p, got {width}x{height}")
        rate = _rate(self.fps)
        self._color = av.open(str(self._tmp["color"]), "w", format="mp4")
        cs = self._color.add_stream("libx264", rate=rate)
        cs.width, cs.height, cs.pix_fmt = width, height, COLOR_PIX_FMT
        cs.options = {"crf": str(COLOR_CRF), "preset": COLOR_PRESET}
        cs.codec_context.gop_size = GOP
        self._depth = av.open(str(self._tmp["depth"]), "w", format="nut")
        ds = self._depth.add_stream("ffv1", rate=rate)
        ds.width, ds.height, ds.pix_fmt = width, height, "gray16le"
        ds.options = {"level": "3", "slicecrc": "1", "slices": "4"}
        ds.codec_context.gop_size = GOP
        self.size = (width, height)

    def write(self, color, depth) -> None:
        """Append a frame: ``color (H,W,3) uint8`` RGB, ``depth (H,W)`` metres, 0 = background.

        Depth is stored in whole millimetres; non-finite values are stored as 0 (no depth).
        """
        import av

        if not self._open:
            raise RuntimeError("ClipWriter.write outside its `with` block")
        color = np.asarray(color)
        depth = np.asarray(depth)
        if color.dtype != np.uint8 or color.ndim != 3 or color.shape[2] != 3:
            raise ValueError(f"color should be an (H, W, 3) uint8 array, got {color.dtype} "
                             f"{color.shape}")
        if depth.ndim != 2 or depth.shape != color.shape[:2] or not np.issubdtype(
                depth.dtype, np.floating):
            raise ValueError(f"depth should be an (H, W) float array in metres matching color "
                             f"{color.shape[:2]}, got {depth.dtype} {depth.shape}")
        h, w = depth.shape
        if self.size is None:
            self._start(w, h)
        elif self.size != (w, h):
            raise ValueError(f"frame {self.n_frames} is {w}x{h}, earlier frames were "
                             f"{self.size[0]}x{self.size[1]}")
        depth = np.where(np.isfinite(depth), depth, 0.0)
        if depth.min(initial=0.0) < 0 or depth.max(initial=0.0) > DEPTH_MAX_M:
            raise ValueError(f"depth should be in [0, {DEPTH_MAX_M}] metres, got "
                             f"[{depth.min()}, {depth.max()}]")
        mm = depth_to_mm(depth)
        if self.depth_norm is None and mm.any():
            self.depth_norm = DepthNorm.from_reference(mm_to_depth(mm)).to_dict()

        cs = self._color.streams.video[0]
        f = av.VideoFrame.from_ndarray(np.ascontiguousarray(color), format="rgb24")
        f.pts = self.n_frames
        for packet in cs.encode(f):
            self._color.mux(packet)
        ds = self._depth.streams.video[0]
        f = av.VideoFrame.from_ndarray(mm, format="gray16le")
        f.pts = self.n_frames
        for packet in ds.encode(f):
            self._depth.mux(packet)
        self.n_frames += 1

    def write_gt(self, **arrays) -> None:
        """Store ground-truth arrays (e.g. ``vertices (T,V,3)``, ``faces (F,3)``) as
        ``gt/<clip>.npz``; renamed into place with the rest of the clip (last call wins)."""
        if not self._open:
            raise RuntimeError("ClipWriter.write_gt outside its `with` block")
        if not arrays:
            raise ValueError("write_gt needs at least one array")
        tmp = self._tmp.get("gt") or _tmp_name(self.ref.gt_path)
        self._tmp["gt"] = tmp
        with open(tmp, "wb") as fh:
            np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()})

    def write_landmarks(self, landmarks) -> None:
        """Store MediaPipe's face mesh of every written frame, ``(T, 468, 3)`` (pixels of the
        clip's frames; z in pixels of the width, :func:`vfa.data.preprocess.detect_face_landmarks`),
        as ``landmarks/<clip>.npz``; renamed into place with the rest of the clip. Call it after
        the last frame: ``T`` must be the number of frames written."""
        if not self._open:
            raise RuntimeError("ClipWriter.write_landmarks outside its `with` block")
        lm = np.asarray(landmarks, dtype=np.float32)
        if lm.ndim != 3 or lm.shape[1:] != (468, 3) or len(lm) != self.n_frames:
            raise ValueError(f"landmarks should be ({self.n_frames}, 468, 3), one per frame written, "
                             f"got {lm.shape}")
        self.ref.landmarks_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self._tmp.get("landmarks") or _tmp_name(self.ref.landmarks_path)
        self._tmp["landmarks"] = tmp
        with open(tmp, "wb") as fh:
            np.savez(fh, landmarks=lm)

    def _close_containers(self) -> None:
        for c in (self._color, self._depth):
            if c is not None:
                try:
                    c.close()
                except Exception:  # already failing; the temporaries are removed next
                    pass
        self._color = self._depth = None

    def _finish(self) -> None:
        if self.n_frames == 0:
            raise ValueError(f"no frames written for clip {self.ref.name}")
        for c in (self._color, self._depth):
            s = c.streams.video[0]
            for packet in s.encode():
                c.mux(packet)
            c.close()
        self._color = self._depth = None
        ref = self.ref
        meta = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "split": ref.split,
            "person": ref.person,
            "clip": ref.clip,
            "fps": self.fps,
            "n_frames": self.n_frames,
            "width": self.size[0],
            "height": self.size[1],
            "K": self.K.tolist(),
            "depth_scale_m": DEPTH_SCALE_M,
            "depth_unit": "mm",
            "depth_norm": self.depth_norm,
            "color_codec": {"codec": "h264", "pix_fmt": COLOR_PIX_FMT, "crf": COLOR_CRF},
            "has_gt": "gt" in self._tmp,
            **self.extra_meta,
        }
        self._tmp["meta"] = _tmp_name(ref.meta_path)
        self._tmp["meta"].write_text(json.dumps(meta, indent=1))
        # Invalidate an older clip of the same name first (color marks completeness), then
        # rename everything, color last: at every instant the clip is either absent or whole.
        for old in (ref.color_path, ref.meta_path, ref.gt_path, ref.landmarks_path):
            if old.exists():
                old.unlink()
        os.replace(self._tmp.pop("depth"), ref.depth_path)
        for key, final in (("gt", ref.gt_path), ("landmarks", ref.landmarks_path)):
            if key in self._tmp:
                os.replace(self._tmp.pop(key), final)
        os.replace(self._tmp.pop("meta"), ref.meta_path)
        os.replace(self._tmp.pop("color"), ref.color_path)


def depth_to_mm(depth_m) -> np.ndarray:
    """Metres ``(H,W)`` -> stored uint16 millimetres ``(H,W)`` (rounded, clipped to 0..65535)."""
    d = np.asarray(depth_m, dtype=np.float64)
    return np.clip(np.rint(d / DEPTH_SCALE_M), 0, 65535).astype(np.uint16)


def mm_to_depth(mm, scale_m: float = DEPTH_SCALE_M) -> np.ndarray:
    """Stored uint16 ``(H,W)`` -> metres ``(H,W) float32`` (0 stays 0)."""
    return (np.asarray(mm).astype(np.float32) * np.float32(scale_m)).astype(np.float32)


# --------------------------------------------------------------------------------------------
# reading


def list_clips(root, split: str | None = None) -> list[ClipRef]:
    """All clips under ``root`` (sorted), optionally of one split.

    A clip is listed when its color and depth files both exist: our clips (meta present) and
    MMFace4D's (no meta). Clips of ours still being written are not listed (color comes last).
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError("dataset root is not a directory", root)
    splits = [split] if split is not None else sorted(
        p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    refs = []
    for s in splits:
        sdir = root / s
        if not sdir.is_dir():
            raise InputError(f"no split {s!r} in the dataset", root)
        for pdir in sorted(p for p in sdir.iterdir() if p.is_dir() and not p.name.startswith(".")):
            cdir = pdir / "color"
            if not cdir.is_dir():
                continue
            for c in sorted(cdir.glob("*.mp4")):
                if c.name.startswith("."):
                    continue
                ref = ClipRef(root, s, pdir.name, c.stem)
                if ref.depth_path.is_file():
                    refs.append(ref)
    return refs


def nominal_K(width: int, height: int, fov_deg: float = NOMINAL_FOV_DEG) -> np.ndarray:
    """Pinhole ``K (3,3)`` with the given vertical FOV, principal point at the image centre."""
    f = 0.5 * height / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)


def read_meta(ref: ClipRef) -> dict:
    """The clip's metadata dict (``meta/<clip>.json``), with ``K`` as a ``(3,3)`` float64 array.

    For clips without a meta file (MMFace4D) it is built from the containers: fps, size and
    frame count from the streams, ``depth_scale_m = 0.001``, ``depth_norm = None``, and a
    nominal ``K`` (vertical FOV 20 deg), marked by ``"K_source": "nominal"``.
    """
    if ref.meta_path.is_file():
        try:
            meta = json.loads(ref.meta_path.read_text())
            meta["K"] = np.asarray(meta["K"], dtype=np.float64).reshape(3, 3)
            float(meta["fps"]), int(meta["n_frames"])
        except (ValueError, KeyError, TypeError) as err:
            raise InputError(f"unreadable clip metadata ({err})", ref.meta_path) from None
        meta.setdefault("depth_scale_m", DEPTH_SCALE_M)
        meta.setdefault("K_source", "meta")
        return meta
    import av

    if not ref.color_path.is_file():
        raise InputError("clip color video not found", ref.color_path)
    try:
        with av.open(str(ref.color_path)) as c:
            s = c.streams.video[0]
            fps = float(s.average_rate or s.guessed_rate or 30)
            w, h, n = s.codec_context.width, s.codec_context.height, int(s.frames or 0)
    except (av.error.FFmpegError, IndexError) as err:
        raise InputError(f"not a readable video ({err})", ref.color_path) from None
    return {
        "format": "mmface4d", "split": ref.split, "person": ref.person, "clip": ref.clip,
        "fps": fps, "n_frames": n or None, "width": w, "height": h, "K": nominal_K(w, h),
        "K_source": "nominal", "depth_scale_m": DEPTH_SCALE_M, "depth_unit": "mm",
        "depth_norm": None, "has_gt": ref.gt_path.is_file(),
    }


class _VideoCursor:
    """Frames of one video stream by index, decoding forward and seeking back only when needed.

    Frame ``i`` is the one whose pts is ``i / fps`` seconds after the stream's start
    (constant frame rate, as our writer and MMFace4D produce).
    """

    def __init__(self, path: Path, fps: float, fmt: str | None):
        import av

        self.path = path
        try:
            self.container = av.open(str(path))
            self.stream = self.container.streams.video[0]
        except (av.error.FFmpegError, IndexError, FileNotFoundError) as err:
            raise InputError(f"not a readable video ({err})", path) from None
        self.stream.thread_type = "SLICE"  # frame threads add latency to short random reads
        self.fps = fps
        self.fmt = fmt
        self.tb = self.stream.time_base
        self.pts0 = self.stream.start_time or 0
        self._iter = None
        self._pos = -1  # index of the last decoded frame

    def _index(self, frame) -> int:
        if frame.pts is None:
            return self._pos + 1
        return int(round(float((frame.pts - self.pts0) * self.tb) * self.fps))

    def _decode(self):
        import av

        try:
            yield from self.container.decode(self.stream)
        except av.error.FFmpegError as err:
            raise InputError(f"corrupt video data ({err})", self.path) from None

    def _restart(self, index: int) -> None:
        target = self.pts0 + max(0, math.floor(index / self.fps / self.tb + 1e-3))
        self.container.seek(target if index > 0 else self.pts0, stream=self.stream,
                            backward=True)
        self._iter = self._decode()
        self._pos = -1

    def _scan(self, index: int):
        for frame in self._iter:
            i = self._index(frame)
            first = self._pos == -1
            self._pos = i
            if i == index:
                return frame
            if i > index:
                return None if not first else False
        return None

    def get(self, index: int) -> np.ndarray:
        if self._iter is None or index <= self._pos or index > self._pos + 2 * GOP:
            self._restart(index)
        frame = self._scan(index)
        if frame is False:  # the seek overshot: decode from the start instead
            self._restart(0)
            frame = self._scan(index)
        if frame is None or frame is False:
            raise InputError(f"frame {index} could not be decoded", self.path)
        return frame.to_ndarray(format=self.fmt) if self.fmt else frame.to_ndarray()

    def close(self):
        self.container.close()


def _depth_array(frame, path) -> np.ndarray:
    a = frame.to_ndarray()
    if a.dtype != np.uint16 or a.ndim != 2:
        raise InputError(f"depth video should be 16-bit gray, got {frame.format.name}", path)
    return a


def iter_clip(ref: ClipRef) -> Iterator[RGBDFrame]:
    """Stream the clip's frames in order (constant memory). A video that ends early or is
    corrupt stops the stream at the last good frame with a warning."""
    import av

    meta = read_meta(ref)
    fps, K, scale = float(meta["fps"]), meta["K"], float(meta["depth_scale_m"])
    n_expected = meta.get("n_frames")
    containers = []
    try:
        for p in (ref.color_path, ref.depth_path):
            try:
                containers.append(av.open(str(p)))
                containers[-1].streams.video[0].thread_type = "AUTO"
            except (av.error.FFmpegError, IndexError, FileNotFoundError) as err:
                raise InputError(f"not a readable video ({err})", p) from None
        cgen = containers[0].decode(video=0)
        dgen = containers[1].decode(video=0)
        i = 0
        while True:
            try:
                cf = next(cgen, None)
                df = next(dgen, None) if cf is not None else None
            except av.error.FFmpegError as err:
                warnings.warn(f"{ref.color_path.parent.parent}: clip {ref.clip}: corrupt video "
                              f"data after frame {i} ({err}); stopping at the last good frame",
                              stacklevel=2)
                return
            if cf is None or df is None:
                try:
                    extra = "color" if cf is not None else (
                        "depth" if next(dgen, None) is not None else None)
                except av.error.FFmpegError:
                    extra = None
                if extra:
                    other = "depth" if extra == "color" else "color"
                    ended = ref.depth_path if other == "depth" else ref.color_path
                    warnings.warn(f"{ended}: the {other} video ends after {i} frames but "
                                  f"the {extra} video goes on (truncated, or the two do not "
                                  f"match); stopping at the last good frame", stacklevel=2)
                    return
                break
            color = cf.to_ndarray(format="rgb24")
            mm = _depth_array(df, ref.depth_path)
            if color.shape[:2] != mm.shape:
                raise InputError(f"color is {color.shape[1]}x{color.shape[0]} but depth is "
                                 f"{mm.shape[1]}x{mm.shape[0]}", ref.depth_path)
            yield RGBDFrame(color, mm_to_depth(mm, scale), K.copy(), i, i / fps)
            i += 1
        if n_expected and i < n_expected:
            warnings.warn(f"{ref.color_path.parent.parent}: clip {ref.clip}: only {i} of "
                          f"{n_expected} frames could be read; the videos are truncated",
                          stacklevel=2)
    finally:
        for c in containers:
            c.close()


def read_frames(ref: ClipRef, indices: Sequence[int]) -> list[RGBDFrame]:
    """Frames at ``indices`` (any order, repeats allowed), for training pairs.

    Random access: the requested frames are decoded in sorted order; the decoder seeks to the
    keyframe before a frame (one every 8 frames in our clips) instead of decoding from the
    start, so a pair costs at most ~2 GOPs of decoding per stream, whatever the clip length.
    """
    meta = read_meta(ref)
    fps, K, scale = float(meta["fps"]), meta["K"], float(meta["depth_scale_m"])
    n = meta.get("n_frames")
    idx = [int(i) for i in indices]
    for i in idx:
        if i < 0 or (n and i >= n):
            raise IndexError(f"frame {i} out of range for clip {ref.name} with {n} frames")
    color = _VideoCursor(ref.color_path, fps, "rgb24")
    try:
        depth = _VideoCursor(ref.depth_path, fps, None)
    except InputError:
        color.close()
        raise
    try:
        got = {}
        for i in sorted(set(idx)):
            c = color.get(i)
            d = depth.get(i)
            if d.dtype != np.uint16 or d.ndim != 2:
                raise InputError("depth video should be 16-bit gray", ref.depth_path)
            got[i] = (c, mm_to_depth(d, scale))
    finally:
        color.close()
        depth.close()
    return [RGBDFrame(got[i][0].copy(), got[i][1].copy(), K.copy(), i, i / fps) for i in idx]
