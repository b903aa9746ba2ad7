"""Preview ``.mp4`` of a deformed avatar: each frame rendered with the CPU renderer, encoded
H.264 (``libx264``, yuv420p) with PyAV, written atomically, with the ``moov`` atom before the
media data (``faststart``) so that a browser can seek it over a plain HTTP server."""

from __future__ import annotations

import numpy as np

from vfa.errors import atomic_path

__all__ = ["VideoWriter", "write_preview", "from_source_order", "mp4_top_level_atoms"]


def mp4_top_level_atoms(path) -> list[str]:
    """The four-letter types of an MP4's top-level boxes, in file order."""
    import struct

    atoms = []
    with open(path, "rb") as f:
        f.seek(0, 2)
        end = f.tell()
        pos = 0
        while pos + 8 <= end:
            f.seek(pos)
            size, kind = struct.unpack(">I4s", f.read(8))
            if size == 1:  # 64-bit size follows
                (size,) = struct.unpack(">Q", f.read(8))
            elif size == 0:  # to the end of the file
                size = end - pos
            if size < 8:
                raise ValueError(f"{path}: broken MP4 box at byte {pos}")
            atoms.append(kind.decode("latin-1"))
            pos += size
    return atoms


def from_source_order(mesh, positions_src: np.ndarray) -> np.ndarray:
    """User-order positions ``(..., V_src, 3)`` -> the cleaned mesh's order ``(..., V, 3)``."""
    idx = mesh.source_index
    rep = np.full(mesh.n_vertices, -1, dtype=np.int64)
    valid = np.nonzero(idx >= 0)[0]
    rep[idx[valid][::-1]] = valid[::-1]
    return np.asarray(positions_src)[..., rep, :]


class VideoWriter:
    """Stream ``(H, W, 3) uint8`` RGB frames into an H.264 ``.mp4``; the file appears on success."""

    def __init__(self, path, fps: float, codec: str = "libx264", crf: int = 20):
        self.path, self.fps, self.codec, self.crf = path, fps, codec, crf
        self.n_frames = 0

    def __enter__(self):
        import av

        self._atomic = atomic_path(self.path)
        self._tmp = self._atomic.__enter__()
        self._container = av.open(str(self._tmp), mode="w", format="mp4", options={"movflags": "faststart"})
        self._stream = None
        return self

    def write(self, rgb: np.ndarray) -> None:
        import av
        from fractions import Fraction

        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"frame should be (H, W, 3) uint8, got {rgb.shape}")
        if self._stream is None:
            H, W = rgb.shape[:2]
            self._stream = self._container.add_stream(self.codec, rate=Fraction(self.fps).limit_denominator(1001))
            self._stream.width, self._stream.height = W + W % 2, H + H % 2
            self._stream.pix_fmt = "yuv420p"
            self._stream.options = {"crf": str(self.crf)}
        if rgb.shape[0] % 2 or rgb.shape[1] % 2:
            rgb = np.pad(rgb, ((0, rgb.shape[0] % 2), (0, rgb.shape[1] % 2), (0, 0)))
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self.n_frames += 1

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None and self._stream is not None:
                for packet in self._stream.encode():
                    self._container.mux(packet)
        finally:
            self._container.close()
        if exc_type is None and self.n_frames == 0:
            exc_type, exc = ValueError, ValueError("no frames written to the preview video")
            self._atomic.__exit__(exc_type, exc, None)
            raise exc
        return self._atomic.__exit__(exc_type, exc, tb)


def write_preview(path, mesh, frames_src, camera, fps: float, light=None) -> None:
    """Render ``frames_src (T, V_src, 3)`` (user's order) of ``mesh`` with ``camera`` into ``path``."""
    from vfa.geometry.render import Renderer

    with VideoWriter(path, fps) as w:
        for f in frames_src:
            m = mesh.with_vertices(from_source_order(mesh, f).astype(np.float64))
            w.write(Renderer(m).render(camera, light=light).color)
