"""``.npz`` animation: ``positions (T, V, 3) float32`` (user's vertex order), ``faces (F, 3)``
(indices into that order), ``fps``, and optional extras (per-frame stats)."""

from __future__ import annotations

import numpy as np

from vfa.errors import atomic_path

__all__ = ["write_animation_npz", "read_animation_npz"]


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
