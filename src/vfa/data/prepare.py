"""Real captures as training clips: any driving video :func:`vfa.data.rgbd_io.open_rgbd` reads
(Azure Kinect, Record3D, RGBD folders, a plain RGB video with its depth estimated from
MediaPipe's face mesh) becomes a clip of the dataset layout (:mod:`vfa.data.layout`).

Each frame goes through the same preprocessing ``vfa animate`` applies to that capture
(:meth:`vfa.data.preprocess.ClipPreprocessor.for_stream`: the face crop fixed on the first
frame, background removal by depth), so a network trained on the clip sees exactly what it
sees at use. The clip stores its depth map (``depth_norm``) and says where its depth came from
(``depth_source``: ``measured`` or ``estimated``). It has no ground truth, so the motion term
skips it; it keeps MediaPipe's face mesh of every frame (``landmarks/<clip>.npz``), from which
the optional flow term takes a correspondence between two of its frames
(:class:`vfa.data.correspondence.LandmarkFlows`). Frames where MediaPipe finds no face are left out (and counted): an
estimated depth is empty there, and a crop without the face teaches nothing.

Training on photo-world clips and prepared clips together: prepare into the world's folder
(``--out WORLD --split train``), or give ``vfa train`` several ``--data`` folders.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from vfa.errors import InputError

__all__ = ["prepare_clip"]


def prepare_clip(path, out_root, person: str, clip: str, size: int = 128, split: str = "train",
                 max_frames: int | None = None, stride: int = 1, progress: bool = False) -> dict:
    """Write ``path`` as ``out_root/split/person/{color,depth,meta}/clip.*``.

    Args:
        path: a driving capture (any format of :func:`vfa.data.rgbd_io.open_rgbd`).
        out_root: the dataset root (created).
        person, clip: the clip's names in the layout.
        size: side of the face crops in pixels (the network's size).
        max_frames: keep at most this many frames (after ``stride``).
        stride: keep every ``stride``-th frame of the capture.

    Returns:
        ``{"frames": written, "frames_without_face": dropped, "depth": "measured"|"estimated",
        "fps": fps of the clip}``.

    Raises:
        InputError: an unreadable capture, no face in the first frame, or no frame left.
    """
    from tqdm import tqdm

    from vfa.data.layout import ClipWriter
    from vfa.data.preprocess import ClipPreprocessor, detect_face_landmarks
    from vfa.data.rgbd_io import open_rgbd

    if stride < 1:
        raise ValueError(f"stride should be >= 1, got {stride}")
    stream = open_rgbd(path)
    pre = ClipPreprocessor.for_stream(stream, size)
    fps = float(stream.fps) / stride
    depth_source = "estimated" if stream.depth_estimated else "measured"
    written = dropped = 0
    total = None if stream.n_frames is None else -(-stream.n_frames // stride)
    if max_frames is not None and total is not None:
        total = min(total, max_frames)
    with contextlib.ExitStack() as stack:  # the clip appears whole, or not at all
        bar = stack.enter_context(tqdm(total=total, unit="frame", desc=f"prepare {Path(path).name}",
                                       disable=not progress))
        writer = None
        marks = []
        for k, frame in enumerate(stream):
            if k % stride or (max_frames is not None and written >= max_frames):
                continue
            if not pre.fitted:
                try:
                    pre.fit(frame.color, frame.depth)
                except ValueError as err:
                    raise InputError(f"first frame: {err}", path) from None
            color, depth, K = pre(frame.color, frame.depth, frame.K)
            lm = detect_face_landmarks(color, with_z=True)
            if lm is None:
                dropped += 1
                continue
            if writer is None:
                writer = stack.enter_context(ClipWriter(
                    out_root, split, person, clip, fps=fps, K=K, depth_norm=pre.depth_norm,
                    extra_meta={"depth_source": depth_source, "prepared_from": str(path)}))
            writer.write(color, depth)
            marks.append(lm)
            written += 1
            bar.update(1)
        if writer is None:
            raise InputError("no frame with a face to write", path)
        writer.write_landmarks(np.stack(marks))
    return {"frames": written, "frames_without_face": dropped, "depth": depth_source, "fps": fps}
