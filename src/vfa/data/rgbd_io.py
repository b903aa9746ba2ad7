"""Driving RGBD videos: one streaming reader per capture format behind :func:`open_rgbd`.

Every reader yields :class:`RGBDFrame` (DESIGN "RGBD frame": color ``(H,W,3) uint8`` RGB, depth
``(H,W) float32`` metres, 0 = no measurement, ``K (3,3)`` of that image) one at a time;
memory does not grow with clip length. Formats:

- Azure Kinect ``.mkv`` (no SDK needed): tracks found by their ``K4A_*_TRACK`` tags, depth
  ``b16g`` (16-bit big-endian mm), ``calibration.json`` attachment, depth registered into an
  undistorted pinhole color camera (:mod:`vfa.data.readers.azure_kinect`).
- Record3D ``.r3d`` (zip of ``metadata`` + ``rgbd/<i>.jpg`` + ``rgbd/<i>.depth``)
  (:mod:`vfa.data.readers.record3d`).
- MMFace4D / our dataset clips: ``.../color/<clip>.mp4`` + ``.../depth/<clip>.nut``
  (:mod:`vfa.data.layout`).
- Image folders: ``rgb/`` or ``color/`` + ``depth/`` (16-bit PNG or float EXR)
  (:mod:`vfa.data.readers.folder`).

Bad input raises :class:`vfa.errors.InputError` with a one-line message naming the file. A
video that is corrupt or truncated part-way stops at the last good frame with a
``UserWarning``. A clip whose depth is zero everywhere (checked over the first
``MAX_LEADING_EMPTY`` frames, before anything is yielded) is an ``InputError``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from vfa.errors import InputError

MAX_LEADING_EMPTY = 15  # frames of all-zero depth tolerated at the start of a clip


@dataclass
class RGBDFrame:
    """One RGBD frame: ``color (H,W,3) uint8`` RGB, ``depth (H,W) float32`` metres (0 = none),
    ``K (3,3) float64`` intrinsics in pixels of this image, ``index`` in the clip, ``time_s``."""

    color: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    index: int
    time_s: float


class RGBDStream:
    """A driving clip: ``.fps``, ``.size (W, H)``, ``.K (3,3)``, ``.path``, ``.n_frames`` (None
    when the container does not say); iterating yields :class:`RGBDFrame` (re-iterable, each
    pass reopens the files). ``len(stream)`` works when ``n_frames`` is known.

    Subclasses set the attributes in ``__init__`` (validating what they can without decoding)
    and implement ``_raw()`` yielding ``(color, depth_m, time_s)`` or ``(..., K)`` when the
    intrinsics change per frame (``time_s`` None: ``index / fps``).
    """

    path: Path
    fps: float
    size: tuple[int, int]
    K: np.ndarray
    n_frames: int | None = None
    format_name: str = "rgbd"
    depth_estimated: bool = False  # True: depth is an estimate, not a measurement (plain RGB video)
    layout_meta: dict | None = None  # a dataset-layout clip's meta/<clip>.json (None: any other format)

    def _raw(self) -> Iterator[tuple[np.ndarray, np.ndarray, float]]:  # pragma: no cover
        raise NotImplementedError

    def __len__(self) -> int:
        if self.n_frames is None:
            raise TypeError(f"{self.path}: frame count unknown until the clip is read")
        return self.n_frames

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({str(self.path)!r}, fps={self.fps:g}, "
                f"size={self.size}, n_frames={self.n_frames})")

    def __iter__(self) -> Iterator[RGBDFrame]:
        return self._checked()

    def _checked(self) -> Iterator[RGBDFrame]:
        w, h = self.size
        pending: list[RGBDFrame] = []  # leading frames without depth, held back (bounded)
        seen_depth = False
        index = 0
        for item in self._raw():
            color, depth, time_s = item[:3]
            K = item[3] if len(item) > 3 else self.K
            if color.dtype != np.uint8 or color.shape != (h, w, 3):
                raise InputError(f"frame {index}: color is {color.shape[1]}x{color.shape[0]}, "
                                 f"expected {w}x{h}", self.path)
            if depth.shape != (h, w):
                raise InputError(f"frame {index}: color is {w}x{h} but depth is "
                                 f"{depth.shape[1]}x{depth.shape[0]}", self.path)
            depth = np.ascontiguousarray(depth, dtype=np.float32)
            frame = RGBDFrame(color, depth, np.array(K, np.float64), index,
                              float(index / self.fps if time_s is None else time_s))
            index += 1
            if seen_depth:
                yield frame
                continue
            pending.append(frame)
            if np.any(depth > 0):
                seen_depth = True
                yield from pending
                pending = []
            elif len(pending) >= MAX_LEADING_EMPTY:
                raise InputError(f"depth is zero everywhere in the first {len(pending)} "
                                 f"frames (no depth recorded?)", self.path)
        if index == 0:
            raise InputError("no readable frames (empty, truncated or corrupt)", self.path)
        if not seen_depth:
            raise InputError(f"depth is zero everywhere ({index} frames; no depth recorded?)",
                             self.path)


def warn_stopped(path, n_good: int, err) -> None:
    """The warning for a video that is corrupt or truncated after ``n_good`` frames."""
    warnings.warn(f"{path}: corrupt or truncated after {n_good} frames ({err}); stopping at "
                  f"the last good frame", UserWarning, stacklevel=3)


SUPPORTED = ("Azure Kinect .mkv, Record3D .r3d, a color/<clip>.mp4 with depth/<clip>.nut "
             "(MMFace4D, vfa datasets), a folder with rgb/ (or color/) and depth/ images, or a "
             "plain RGB video (.mp4, .mov, ...; depth estimated)")


def open_rgbd(path, **options) -> RGBDStream:
    """Open a driving RGBD clip for streaming; the format is chosen from the path (a str,
    ``os.PathLike`` or a :class:`vfa.data.layout.ClipRef`).

    ``options`` go to the reader: Azure Kinect ``undistort=True``; Record3D
    ``min_confidence=1``; plain RGB videos (any ``.mp4`` without a depth clip beside it, ``.mov``,
    ``.avi``, ...: depth estimated, :mod:`vfa.data.readers.rgb_video`) ``K``, ``fps``; folders
    ``depth_scale_m=None`` (metres per depth unit; inferred:
    0.001 for 16-bit PNG, 1/5000 for a TUM folder, 1.0 for EXR), ``depth_units_per_m``
    (e.g. 5000 for TUM), ``fps``, ``K``; our clips and MMFace4D take none.

    >>> stream = open_rgbd("capture.mkv")
    >>> for frame in stream:     # RGBDFrame, one at a time
    ...     frame.color.shape, frame.depth.shape, frame.K
    """
    from vfa.data.layout import ClipRef

    if isinstance(path, ClipRef):
        from vfa.data.readers.clip import ClipStream

        return ClipStream(path, **options)
    path = Path(path)
    if not path.exists():
        raise InputError("no such file or directory", path)
    suffix = path.suffix.lower()
    if path.is_dir():
        from vfa.data.readers.folder import FolderStream, is_image_folder

        if is_image_folder(path):
            return FolderStream(path, **options)
        raise InputError(f"not an RGBD folder (expected rgb/ or color/ next to depth/); "
                         f"supported: {SUPPORTED}", path)
    if suffix == ".mkv":
        from vfa.data.readers.azure_kinect import AzureKinectStream

        return AzureKinectStream(path, **options)
    if suffix == ".r3d":
        from vfa.data.readers.record3d import Record3DStream

        return Record3DStream(path, **options)
    if suffix in (".mp4", ".nut", ".json"):
        from vfa.data.readers.clip import ClipStream, clip_ref_for

        ref = clip_ref_for(path)
        if ref is None:
            if suffix == ".mp4":  # no depth beside it: a plain RGB video
                from vfa.data.readers.rgb_video import RGBVideoStream

                return RGBVideoStream(path, **options)
            raise InputError(f"not part of a clip (expected color/<clip>.mp4 and "
                             f"depth/<clip>.nut); supported: {SUPPORTED}", path)
        return ClipStream(ref, **options)
    from vfa.data.readers.rgb_video import VIDEO_SUFFIXES, RGBVideoStream

    if suffix in VIDEO_SUFFIXES:
        return RGBVideoStream(path, **options)
    raise InputError(f"unsupported driving video type {suffix or '(no extension)'!r}; "
                     f"supported: {SUPPORTED}", path)
