"""What every driving-video reader shares: :class:`RGBDFrame`, the :class:`RGBDStream` base
(validated, re-iterable frames; clips without any depth refused) and :func:`warn_stopped`.

The readers (:mod:`vfa.data.readers`) build on this module alone; :func:`vfa.data.rgbd_io.open_rgbd`
picks one of them for a path.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from vfa.errors import InputError

__all__ = ["MAX_LEADING_EMPTY", "RGBDFrame", "RGBDStream", "warn_stopped"]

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
