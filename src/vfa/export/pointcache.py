"""Point caches: ``.pc2`` (Blender's Mesh Cache modifier, 3ds Max) written frame by frame.

Layout (little-endian): ``char[12] "POINTCACHE2\\0"``, ``int32 version = 1``, ``int32 numPoints``,
``float32 startFrame``, ``float32 sampleRate``, ``int32 numSamples``, then ``numSamples x
numPoints x 3`` float32 positions, in the user's vertex order, units and axes (what the avatar
file holds: no axis conversion).

In Blender (checked with 3.4): import the avatar's **OBJ** with the default axes (``wm.obj_import``,
forward -Z, up Y) and add a Mesh Cache modifier with this file, **keeping the modifier's default
axes** (Forward +Y, Up +Z, i.e. no conversion): the OBJ importer turns Y-up into Z-up in the
object's rotation, not in the mesh data, so the cache and the mesh data share the file's axes
(they agree to 4e-9 m). Setting Forward -Z / Up +Y there turns the cache a second time (off by
0.14 m and 90 degrees on the demo avatar). Set the modifier's frame rate or the scene's fps to the
clip's (``summary.json``'s ``fps``; ``vfa blender-script`` does all of this). A glTF import converts
the mesh data itself: use the ``.glb``'s own shape keys there, not this cache.
"""

from __future__ import annotations

import struct

import numpy as np

from vfa.errors import atomic_path

__all__ = ["PC2Writer", "write_pc2", "read_pc2"]

_HEADER = struct.Struct("<12siiffi")


class PC2Writer:
    """Stream frames ``(V, 3)`` into a ``.pc2`` file; atomic (the file appears only on success).

    >>> with PC2Writer("anim.pc2", n_points=V) as w:
    ...     for frame in frames: w.write(frame)
    """

    def __init__(self, path, n_points: int, start_frame: float = 0.0, sample_rate: float = 1.0):
        self.path, self.n_points = path, int(n_points)
        self.start_frame, self.sample_rate = float(start_frame), float(sample_rate)
        self.n_samples = 0

    def __enter__(self):
        self._atomic = atomic_path(self.path)
        self._tmp = self._atomic.__enter__()
        self._f = open(self._tmp, "wb")
        self._f.write(_HEADER.pack(b"POINTCACHE2\0", 1, self.n_points, self.start_frame, self.sample_rate, 0))
        return self

    def write(self, positions) -> None:
        """One frame ``(V, 3)``."""
        p = np.asarray(positions, dtype="<f4")
        if p.shape != (self.n_points, 3):
            raise ValueError(f"frame should be ({self.n_points}, 3), got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("frame has NaN or infinite positions")
        self._f.write(np.ascontiguousarray(p).tobytes())
        self.n_samples += 1

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                self._f.seek(0)
                self._f.write(_HEADER.pack(b"POINTCACHE2\0", 1, self.n_points, self.start_frame,
                                           self.sample_rate, self.n_samples))
        finally:
            self._f.close()
        return self._atomic.__exit__(exc_type, exc, tb)


def write_pc2(path, frames, start_frame: float = 0.0, sample_rate: float = 1.0) -> None:
    """Write ``frames (T, V, 3)`` to ``path``."""
    frames = np.asarray(frames)
    if frames.ndim != 3 or frames.shape[2] != 3:
        raise ValueError(f"frames should be (T, V, 3), got {frames.shape}")
    with PC2Writer(path, frames.shape[1], start_frame, sample_rate) as w:
        for f in frames:
            w.write(f)


def read_pc2(path) -> tuple[np.ndarray, dict]:
    """``(T, V, 3) float32`` and the header fields."""
    with open(path, "rb") as f:
        raw = f.read()
    magic, version, n, start, rate, T = _HEADER.unpack_from(raw)
    if magic != b"POINTCACHE2\0":
        raise ValueError(f"{path}: not a .pc2 file")
    data = np.frombuffer(raw, dtype="<f4", offset=_HEADER.size)
    if data.size != T * n * 3:
        raise ValueError(f"{path}: expected {T} x {n} points, file holds {data.size // 3}")
    return data.reshape(T, n, 3).copy(), {"version": version, "start_frame": start, "sample_rate": rate}
