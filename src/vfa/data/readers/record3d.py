"""Record3D ``.r3d`` exports (iPhone/iPad LiDAR or TrueDepth).

The file is a zip archive: ``metadata`` (JSON: color ``w, h``, depth ``dw, dh``, ``K`` as 9
numbers column-major for the color image, ``fps``, optional ``frameTimestamps``,
``perFrameIntrinsicCoeffs`` ``[fx, fy, cx, cy]``, ``cameraType``), and per frame
``rgbd/<i>.jpg`` (color), ``rgbd/<i>.depth`` (float32 metres, ``dh x dw``, LZFSE-compressed)
and optionally ``rgbd/<i>.conf`` (uint8 confidence 0..2, LZFSE-compressed).

LZFSE needs the ``lzfse`` package from PyPI (``pip install lzfse``; ``pyliblzfse``'s
``liblzfse`` module works too). Without it, depth maps stored uncompressed (exactly
``dw*dh*4`` bytes) are still read, and compressed ones raise an :class:`InputError` saying
what to install. Depth is upsampled to the color size (nearest neighbour), so ``K`` is the
color camera's.
"""

from __future__ import annotations

import json
import re
import zipfile
from pathlib import Path

import numpy as np

from vfa.data.readers.base import RGBDStream, warn_stopped
from vfa.errors import InputError


def _lzfse():
    try:
        import lzfse

        return lzfse.decompress
    except ImportError:
        pass
    try:
        import liblzfse

        return liblzfse.decompress
    except ImportError:
        return None


def decode_plane(blob: bytes, width: int, height: int, dtype, what: str, path) -> np.ndarray:
    """A Record3D depth (float32) or confidence (uint8) plane, raw or LZFSE -> ``(H,W)``."""
    dtype = np.dtype(dtype)
    n = width * height * dtype.itemsize
    if len(blob) != n:
        decompress = _lzfse()
        if decompress is None:
            raise InputError(f"Record3D {what} is LZFSE-compressed; install the 'lzfse' package "
                             f"(pip install lzfse) to read it", path)
        try:
            blob = decompress(blob)
        except Exception as err:  # the bindings raise their own error types
            raise ValueError(f"{what} does not decompress ({err})") from None
        if len(blob) != n:
            raise ValueError(f"{what} is {len(blob)} bytes, expected {width}x{height}x"
                             f"{dtype.itemsize}")
    return np.frombuffer(blob, dtype=dtype.newbyteorder("<")).reshape(height, width)


class Record3DStream(RGBDStream):
    """A ``.r3d`` file as RGBD frames at the color resolution. ``min_confidence``: depth with a
    lower confidence (when ``.conf`` planes exist) becomes 0; 0 keeps everything."""

    format_name = "record3d"

    def __init__(self, path, min_confidence: int = 1):
        self.path = Path(path)
        self.min_confidence = int(min_confidence)
        try:
            with zipfile.ZipFile(self.path) as zf:
                names = zf.namelist()
                meta_name = next((n for n in ("metadata", "metadata.json") if n in names), None)
                if meta_name is None:
                    raise InputError("not a Record3D file: no 'metadata' entry", self.path)
                meta = json.loads(zf.read(meta_name))
        except (zipfile.BadZipFile, OSError) as err:
            raise InputError(f"not a readable Record3D file (not a zip archive or truncated: "
                             f"{err})", self.path) from None
        except ValueError as err:
            raise InputError(f"unreadable Record3D metadata ({err})", self.path) from None
        try:
            self.size = (int(meta["w"]), int(meta["h"]))
            self.depth_size = (int(meta["dw"]), int(meta["dh"]))
            self.K = np.asarray(meta["K"], np.float64).reshape(3, 3).T
            self.fps = float(meta.get("fps") or 30.0)
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"Record3D metadata lacks w/h/dw/dh/K ({err})", self.path) from None
        if self.K[2, 2] != 1 or self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise InputError("Record3D metadata K is not an intrinsics matrix", self.path)
        frames = {}
        for n in names:
            m = re.fullmatch(r"rgbd/(\d+)\.(jpg|depth|conf)", n)
            if m:
                frames.setdefault(int(m.group(1)), {})[m.group(2)] = n
        color_ids = sorted(i for i, f in frames.items() if "jpg" in f)
        depth_ids = sorted(i for i, f in frames.items() if "depth" in f)
        if not color_ids:
            raise InputError("Record3D file has no rgbd/<i>.jpg frames", self.path)
        if color_ids != depth_ids:
            raise InputError(f"Record3D file has {len(color_ids)} color images but "
                             f"{len(depth_ids)} depth maps", self.path)
        self._frames = [frames[i] for i in color_ids]
        self.n_frames = len(color_ids)
        stamps = meta.get("frameTimestamps")
        self._times = ([float(t) - float(stamps[0]) for t in stamps]
                       if isinstance(stamps, list) and len(stamps) == self.n_frames else None)
        per = meta.get("perFrameIntrinsicCoeffs")
        self._per_frame_K = per if isinstance(per, list) and len(per) == self.n_frames else None
        w, h = self.size
        dw, dh = self.depth_size
        self._rows = np.minimum(((np.arange(h) + 0.5) * dh / h).astype(np.int64), dh - 1)
        self._cols = np.minimum(((np.arange(w) + 0.5) * dw / w).astype(np.int64), dw - 1)

    def _raw(self):
        from PIL import Image

        dw, dh = self.depth_size
        with zipfile.ZipFile(self.path) as zf:
            for i, entry in enumerate(self._frames):
                try:
                    with zf.open(entry["jpg"]) as fh:
                        color = np.asarray(Image.open(fh).convert("RGB"))
                    depth = decode_plane(zf.read(entry["depth"]), dw, dh, np.float32,
                                         "depth", self.path)
                    conf = None
                    if "conf" in entry and self.min_confidence > 0:
                        conf = decode_plane(zf.read(entry["conf"]), dw, dh, np.uint8,
                                            "confidence", self.path)
                except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
                    warn_stopped(self.path, i, f"{entry['jpg']}: {err}")
                    return
                if color.shape[:2] != (self.size[1], self.size[0]):
                    raise InputError(f"frame {i}: color is {color.shape[1]}x{color.shape[0]}, "
                                     f"metadata says {self.size[0]}x{self.size[1]}", self.path)
                depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
                if conf is not None:
                    depth[conf < self.min_confidence] = 0
                depth = depth[self._rows[:, None], self._cols[None, :]]
                t = self._times[i] if self._times else None
                if self._per_frame_K is not None:
                    fx, fy, cx, cy = (float(v) for v in self._per_frame_K[i])
                    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
                    yield color, depth, t, K
                else:
                    yield color, depth, t
