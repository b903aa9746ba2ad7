"""Writers of an animation session's frames (:class:`vfa.session.AnimatedFrame`) into files.

Each writer is a context manager with ``write(frame)``; its file appears complete when the
``with`` block ends without an error, and not at all otherwise:

* :class:`PointCacheWriter` - ``animation.pc2`` (Blender Mesh Cache), streamed;
* :class:`PositionsWriter` - ``animation.npz`` and ``animation.glb`` from every frame's positions,
  kept in a scratch file (memory independent of clip length) and written at the end; the ``.glb``
  holds the first ``glb_max_frames`` (one morph target per frame grows quadratically in its
  weights animation);
* :class:`PreviewWriter` - ``preview.mp4``: driving | animated colour | animated depth | avatar;
* :class:`FrameCollector` - keeps chosen fields in memory (evaluations, tests).

All positions are the file's units, axes and vertex order (``AnimatedFrame.file_positions``).
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np

from vfa.errors import atomic_path

__all__ = ["PointCacheWriter", "PositionsWriter", "PreviewWriter", "FrameCollector", "depth_to_rgb"]


class PointCacheWriter:
    """``path`` (``.pc2``) of ``n_points`` vertices, one sample per frame."""

    def __init__(self, path, n_points: int):
        from vfa.export.pointcache import PC2Writer

        self._pc2 = PC2Writer(path, n_points, sample_rate=1.0)

    def __enter__(self):
        self._pc2.__enter__()
        return self

    def write(self, frame) -> None:
        self._pc2.write(frame.file_positions)

    def __exit__(self, *exc):
        return self._pc2.__exit__(*exc)


class PositionsWriter:
    """``animation.npz`` (``positions (T,V_src,3)``, ``faces``, ``fps``, ``rest``) and
    ``animation.glb`` in ``out_dir`` for ``setup``'s avatar (:class:`vfa.avatar.AvatarSetup`)."""

    def __init__(self, out_dir, setup, fps: float, glb_max_frames: int = 600, glb_normals: bool = False):
        self.out_dir, self.setup, self.fps = Path(out_dir), setup, float(fps)
        self.glb_max_frames, self.glb_normals = int(glb_max_frames), bool(glb_normals)
        self.n_glb = 0

    def __enter__(self):
        from vfa.export.npz import FrameStore

        self.store = FrameStore(self.out_dir / ".positions.scratch", (len(self.setup.mesh.source_vertices), 3))
        return self

    def write(self, frame) -> None:
        self.store.append(frame.file_positions)

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                self._finish()
        finally:
            self.store.close()
        return False

    def _finish(self) -> None:
        from vfa.export.gltf import source_faces, write_glb
        from vfa.export.npz import write_npz_streaming

        T = self.store.n
        self.n_glb = min(T, self.glb_max_frames)
        if T > self.n_glb:
            warnings.warn(f"animation.glb holds the first {self.n_glb} of {T} frames (one morph target per "
                          "frame); animation.pc2 and animation.npz hold all of them", UserWarning)
        s = self.setup
        write_glb(self.out_dir / "animation.glb", s.file_mesh, self.store.mapped(self.n_glb), fps=self.fps,
                  frames_total=T, morph_normals=self.glb_normals)
        with atomic_path(self.out_dir / "animation.npz") as tmp:
            write_npz_streaming(tmp, "positions", self.store, faces=source_faces(s.mesh), fps=np.float64(self.fps),
                                rest=s.file_mesh.source_vertices.astype(np.float32))


class PreviewWriter:
    """``preview.mp4``: four ``panel`` px panels per frame (driving crop | animated colour |
    animated depth | the deformed avatar rendered by ``setup``'s camera). ``seconds``: time spent."""

    def __init__(self, path, setup, fps: float, panel: int):
        from vfa.export.video import VideoWriter

        self.setup, self.panel = setup, int(panel)
        self._video = VideoWriter(path, fps=fps)
        self.seconds = 0.0

    def __enter__(self):
        self._video.__enter__()
        return self

    def write(self, frame) -> None:
        from vfa.geometry.render import Renderer

        t = time.perf_counter()
        s = self.setup
        avatar = Renderer(s.mesh.with_vertices(frame.positions)).render(s.camera).color
        row = [frame.driving, frame.animated_color, depth_to_rgb(frame.animated_depth), avatar]
        self._video.write(np.concatenate([_resize(img, self.panel) for img in row], axis=1))
        self.seconds += time.perf_counter() - t

    def __exit__(self, *exc):
        return self._video.__exit__(*exc)


class FrameCollector:
    """Keeps ``fields`` of every frame (``frames[name]``: a list), e.g. ``("animated_color",)``."""

    def __init__(self, fields=("animated_color",)):
        self.frames = {name: [] for name in fields}

    def __enter__(self):
        return self

    def write(self, frame) -> None:
        for name, items in self.frames.items():
            items.append(getattr(frame, name))

    def __exit__(self, *exc):
        return False


def depth_to_rgb(d: np.ndarray) -> np.ndarray:
    """Normalised depth ``(H,W)`` in [-1,1] (background -1) -> a grey-scale picture ``(H,W,3)`` uint8."""
    g = np.clip((d + 1.0) * 127.5, 0, 255).astype(np.uint8)
    return np.repeat(g[..., None], 3, axis=2)


def _resize(img: np.ndarray, size: int) -> np.ndarray:
    import cv2

    if img.shape[0] == size and img.shape[1] == size:
        return img
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_LINEAR)
