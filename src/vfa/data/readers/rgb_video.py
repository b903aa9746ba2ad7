"""A plain RGB video (webcam, phone) as a driving clip, its depth estimated per frame from
MediaPipe's face mesh (:mod:`vfa.data.pseudo_depth`).

The stream says so: ``depth_estimated`` is True and ``format_name`` names the estimate, and
``vfa animate`` repeats it in its progress line and ``summary.json``. ``K``: the ``K`` argument,
else a nominal 60-degree vertical field of view (phones and webcams are 55-75). Frames where
MediaPipe finds no face get no depth (0 everywhere); ``vfa animate`` holds the previous pose
there, as for any frame without a face.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vfa.data.readers.base import RGBDStream, warn_stopped
from vfa.errors import InputError

VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".webm", ".mpg", ".mpeg")


class RGBVideoStream(RGBDStream):
    """An RGB-only video with estimated face depth (module docstring)."""

    format_name = "rgb video, depth estimated from MediaPipe's face mesh"
    depth_estimated = True

    def __init__(self, path, K=None, fps: float | None = None):
        import av

        self.path = Path(path)
        try:
            with av.open(str(self.path)) as c:
                if not c.streams.video:
                    raise InputError("no video track", self.path)
                s = c.streams.video[0]
                w, h = s.codec_context.width, s.codec_context.height
                rate = s.average_rate or s.guessed_rate
                self.n_frames = int(s.frames) or None
        except av.error.FFmpegError as err:
            raise InputError(f"not a readable video ({err})", self.path) from None
        if not (w and h):
            raise InputError("video has no frame size", self.path)
        self.size = (int(w), int(h))
        self.fps = float(fps) if fps else (float(rate) if rate else 30.0)
        if K is None:  # the image folders' nominal camera
            from vfa.data.layout import nominal_K
            from vfa.data.readers.folder import NOMINAL_FOV_DEG

            K = nominal_K(w, h, NOMINAL_FOV_DEG)
        self.K = np.asarray(K, dtype=np.float64)

    def estimated_depth(self, color: np.ndarray, detector) -> np.ndarray:
        """The depth ``(H,W)`` float32 metres estimated for ``color (H,W,3)`` uint8 from
        ``detector``'s (a MediaPipe ``FaceMesh``) face mesh; 0 everywhere without a face."""
        from vfa.data.preprocess import mesh_landmarks
        from vfa.data.pseudo_depth import face_depth

        W, H = self.size
        lm = mesh_landmarks(detector.process(color), W, H)
        if lm is None:
            return np.zeros((H, W), dtype=np.float32)
        return face_depth(lm, self.K, self.size)

    def _raw(self):
        import av
        from mediapipe.python.solutions import face_mesh as fm

        n_good = 0
        with fm.FaceMesh(static_image_mode=False, refine_landmarks=True, max_num_faces=1) as det, \
                av.open(str(self.path)) as c:
            try:
                for frame in c.decode(video=0):
                    color = frame.to_ndarray(format="rgb24")
                    depth = self.estimated_depth(color, det)
                    n_good += 1
                    yield color, depth, None if frame.time is None else float(frame.time)
            except av.error.FFmpegError as err:
                if n_good == 0:
                    raise InputError(f"not a readable video ({err})", self.path) from None
                warn_stopped(self.path, n_good, err)
