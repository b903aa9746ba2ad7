"""Image-folder RGBD clips: ``<dir>/rgb/`` (or ``color/``) + ``<dir>/depth/``.

- Color: PNG/JPEG, 8-bit. Depth: 16-bit PNG (or TIFF) in integer units, or float EXR/TIFF
  in metres. Depth 0 (or non-finite) = no measurement.
- Depth scale (metres per unit), first that applies: the ``depth_scale_m`` /
  ``depth_units_per_m`` argument; ``depth_scale_m`` / ``depth_units_per_m`` in
  ``<dir>/meta.json`` (or ``camera.json``, ``intrinsics.json``); a TUM RGB-D folder
  (``rgb.txt`` and ``depth.txt`` beside the folders) -> 1/5000; else 0.001 (millimetres)
  for integer depth and 1.0 for float depth.
- Pairing: by equal file stems; else, when all stems are timestamps like TUM's
  ``1305031102.175304``, closest color/depth timestamps within ``max_dt_s`` (greedy, as TUM's
  ``associate.py``; unpaired images dropped; ``time_s`` from the names); else by sorted
  order when the counts agree; otherwise an :class:`InputError`.
- ``K``: the argument, else ``K`` (3x3) or ``fx, fy, cx, cy`` in the meta file, else a
  nominal 60 deg vertical field of view (with a warning). ``fps``: argument, meta, else 30.
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from pathlib import Path

import numpy as np

from vfa.data.readers.base import RGBDStream, warn_stopped
from vfa.errors import InputError

COLOR_DIRS = ("rgb", "color")
COLOR_EXT = {".png", ".jpg", ".jpeg"}
DEPTH_EXT = {".png", ".exr", ".tif", ".tiff"}
META_FILES = ("meta.json", "camera.json", "intrinsics.json")
TUM_UNITS_PER_M = 5000.0
NOMINAL_FOV_DEG = 60.0


def _natural(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.stem)]


def _color_dir(path: Path) -> Path | None:
    for name in COLOR_DIRS:
        if (path / name).is_dir():
            return path / name
    return None


def is_image_folder(path) -> bool:
    path = Path(path)
    return _color_dir(path) is not None and (path / "depth").is_dir()


class _BadImage(ValueError):
    def __init__(self, path: Path):
        super().__init__(f"{path.name}: not a readable image")
        self.path = path


def _imread(path: Path, depth: bool):
    if path.suffix.lower() == ".exr":
        os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED if depth else cv2.IMREAD_COLOR)
    if img is None:
        raise _BadImage(path)
    if depth:
        if img.ndim == 3:  # EXR/TIFF saved with channels: take the first
            img = img[..., 0]
        return img
    return img[..., ::-1]  # BGR -> RGB


def _timestamp(p: Path):
    """A TUM-style timestamp name (``1305031102.175304``) -> seconds, else None."""
    if not re.fullmatch(r"\d+\.\d+", p.stem):
        return None
    return float(p.stem)


class FolderStream(RGBDStream):
    """An ``rgb/`` + ``depth/`` image folder as RGBD frames (see module docstring)."""

    format_name = "folder"

    def __init__(self, path, depth_scale_m: float | None = None,
                 depth_units_per_m: float | None = None, fps: float | None = None, K=None,
                 max_dt_s: float = 0.02):
        self.path = Path(path)
        cdir = _color_dir(self.path)
        ddir = self.path / "depth"
        if cdir is None or not ddir.is_dir():
            raise InputError("expected rgb/ (or color/) and depth/ folders", self.path)
        colors = sorted((p for p in cdir.iterdir() if p.suffix.lower() in COLOR_EXT), key=_natural)
        depths = sorted((p for p in ddir.iterdir() if p.suffix.lower() in DEPTH_EXT), key=_natural)
        if not colors:
            raise InputError("no color images (.png/.jpg)", cdir)
        if not depths:
            raise InputError("no depth images (.png/.exr/.tif)", ddir)
        meta = self._read_meta()
        self.pairs = self._pair(colors, depths, max_dt_s)
        self.n_frames = len(self.pairs)

        scale = None
        if depth_scale_m is not None and depth_units_per_m is not None:
            raise ValueError("give depth_scale_m or depth_units_per_m, not both")
        if depth_scale_m is not None:
            scale = float(depth_scale_m)
        elif depth_units_per_m is not None:
            scale = 1.0 / float(depth_units_per_m)
        elif "depth_scale_m" in meta:
            scale = float(meta["depth_scale_m"])
        elif "depth_units_per_m" in meta:
            scale = 1.0 / float(meta["depth_units_per_m"])
        elif (self.path / "rgb.txt").is_file() and (self.path / "depth.txt").is_file():
            scale = 1.0 / TUM_UNITS_PER_M
        if scale is not None and not (math.isfinite(scale) and scale > 0):
            raise InputError(f"depth scale should be a positive number, got {scale}", self.path)

        c0, d0 = self.pairs[0]
        try:
            color = _imread(c0, depth=False)
            depth = _imread(d0, depth=True)
        except _BadImage as err:
            raise InputError("not a readable image", err.path) from None
        h, w = color.shape[:2]
        if depth.shape != (h, w):
            raise InputError(f"depth is {depth.shape[1]}x{depth.shape[0]} but color {c0.name} "
                             f"is {w}x{h}", d0)
        if depth.dtype == np.uint8:
            raise InputError("8-bit depth image: expected 16-bit integer or float depth", d0)
        self.depth_is_float = np.issubdtype(depth.dtype, np.floating)
        self.depth_scale_m = scale if scale is not None else (
            1.0 if self.depth_is_float else 0.001)
        self.size = (w, h)
        self.fps = float(fps or meta.get("fps") or 30.0)
        if K is None and "K" in meta:
            K = meta["K"]
        elif K is None and all(k in meta for k in ("fx", "fy", "cx", "cy")):
            K = [[meta["fx"], 0, meta["cx"]], [0, meta["fy"], meta["cy"]], [0, 0, 1]]
        if K is None:
            warnings.warn(f"{self.path}: no intrinsics (meta.json 'K' or fx/fy/cx/cy); assuming "
                          f"a {NOMINAL_FOV_DEG:g} deg vertical field of view", UserWarning,
                          stacklevel=3)
            f = 0.5 * h / math.tan(math.radians(NOMINAL_FOV_DEG) / 2)
            K = [[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]]
        K = np.asarray(K, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise InputError("K should be a 3x3 matrix", self.path)
        self.K = K

    def _read_meta(self) -> dict:
        for name in META_FILES:
            p = self.path / name
            if p.is_file():
                try:
                    meta = json.loads(p.read_text())
                except ValueError as err:
                    raise InputError(f"unreadable JSON ({err})", p) from None
                if not isinstance(meta, dict):
                    raise InputError("expected a JSON object", p)
                return meta
        return {}

    def _pair(self, colors, depths, max_dt_s):
        self._times = None
        by_stem = {p.stem: p for p in depths}
        if len(colors) == len(depths) and all(c.stem in by_stem for c in colors):
            return [(c, by_stem[c.stem]) for c in colors]
        tc = [_timestamp(c) for c in colors]
        td = [_timestamp(d) for d in depths]
        if None not in tc and None not in td:
            return self._associate(colors, depths, tc, td, max_dt_s)
        if len(colors) != len(depths):
            raise InputError(f"{len(colors)} color images but {len(depths)} depth images",
                             self.path)
        return list(zip(colors, depths))

    def _associate(self, colors, depths, tc, td, max_dt_s):
        """TUM-style: greedily pair the closest (color, depth) timestamps within max_dt_s."""
        tc, td = np.asarray(tc), np.asarray(td)
        order = np.argsort(td)
        tds = td[order]
        cand = []
        for i, t in enumerate(tc):
            j = int(np.searchsorted(tds, t))
            for k in (j - 1, j):
                if 0 <= k < len(tds) and abs(tds[k] - t) <= max_dt_s:
                    cand.append((abs(tds[k] - t), i, int(order[k])))
        cand.sort()
        used_c, used_d, pairs = set(), set(), {}
        for _, i, k in cand:
            if i not in used_c and k not in used_d:
                used_c.add(i)
                used_d.add(k)
                pairs[i] = k
        if not pairs:
            raise InputError(f"no color image has a depth image within {max_dt_s} s", self.path)
        keep = sorted(pairs)
        self._times = [float(tc[i] - tc[keep[0]]) for i in keep]
        return [(colors[i], depths[pairs[i]]) for i in keep]

    def _read_pair(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        w, h = self.size
        cp, dp = self.pairs[i]
        color = _imread(cp, depth=False)
        raw = _imread(dp, depth=True)
        if color.shape[:2] != (h, w):
            raise InputError(f"color is {color.shape[1]}x{color.shape[0]}, earlier frames "
                             f"are {w}x{h}", cp)
        if raw.shape != (h, w):
            raise InputError(f"depth is {raw.shape[1]}x{raw.shape[0]} but color is {w}x{h}",
                             dp)
        depth = raw.astype(np.float32) * np.float32(self.depth_scale_m)
        depth[~np.isfinite(depth) | (depth < 0)] = 0
        return np.ascontiguousarray(color), depth

    def read(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``i`` alone: ``(color (H,W,3) uint8, depth (H,W) float32 metres)`` (random access,
        as training reads pairs); an unreadable image is an :class:`InputError`."""
        try:
            return self._read_pair(i)
        except _BadImage as err:
            raise InputError("not a readable image", err.path) from None

    def _raw(self):
        for i in range(len(self.pairs)):
            try:
                color, depth = self._read_pair(i)
            except _BadImage as err:
                warn_stopped(self.path, i, err)
                return
            yield color, depth, self._times[i] if self._times else None
