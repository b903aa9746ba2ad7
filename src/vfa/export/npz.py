"""``.npz`` animation: ``positions (T, V, 3) float32`` (user's vertex order), ``faces (F, 3)``
(indices into that order), ``fps``, and optional extras (per-frame stats).

:func:`write_animation_npz` writes an array held in memory; :class:`FrameStore` +
:func:`write_npz_streaming` write one of any length with memory independent of ``T`` (what
``vfa animate`` does: frames go to a scratch file as they come, and are copied into the ``.npz``
chunk by chunk at the end).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vfa.errors import atomic_path

__all__ = ["write_animation_npz", "read_animation_npz", "FrameStore", "write_npz_streaming"]


def write_animation_npz(path, positions, faces, fps: float, **extra) -> None:
    positions = np.asarray(positions, dtype=np.float32)
    if positions.ndim != 3 or positions.shape[2] != 3:
        raise ValueError(f"positions should be (T, V, 3), got {positions.shape}")
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, positions=positions, faces=np.asarray(faces, dtype=np.int64),
                                fps=np.float64(fps), **extra)


def read_animation_npz(path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def write_npz_streaming(path, name: str, frames: "FrameStore", **small) -> None:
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


class FrameStore:
    """Append-only ``(T, *shape)`` float32 array in a scratch file; memory independent of T."""

    def __init__(self, path, shape: tuple[int, ...]):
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
        """Close and delete the scratch file."""
        self._fh.close()
        self.path.unlink(missing_ok=True)
