"""Driving RGBD videos: one streaming reader per capture format behind :func:`open_rgbd`.

Every reader yields :class:`RGBDFrame` (DESIGN "RGBD frame": color ``(H,W,3) uint8`` RGB, depth
``(H,W) float32`` metres, 0 = no measurement, ``K (3,3)`` of that image) one at a time;
memory does not grow with clip length. Formats:

- Azure Kinect ``.mkv`` (no SDK needed): tracks found by their ``K4A_*_TRACK`` tags, depth
  ``b16g`` (16-bit big-endian mm), ``calibration.json`` attachment, depth registered into an
  undistorted pinhole color camera (:mod:`vfa.data.readers.azure_kinect`).
- Record3D ``.r3d`` (zip of ``metadata`` + ``rgbd/<i>.jpg`` + ``rgbd/<i>.depth``)
  (:mod:`vfa.data.readers.record3d`).
- MMFace4D / our dataset clips: ``.../color/<clip>.mp4`` + ``.../depth/<clip>.nut``
  (:mod:`vfa.data.layout`).
- Image folders: ``rgb/`` or ``color/`` + ``depth/`` (16-bit PNG or float EXR)
  (:mod:`vfa.data.readers.folder`).

Bad input raises :class:`vfa.errors.InputError` with a one-line message naming the file. A
video that is corrupt or truncated part-way stops at the last good frame with a
``UserWarning``. A clip whose depth is zero everywhere (checked over the first
``MAX_LEADING_EMPTY`` frames, before anything is yielded) is an ``InputError``.
"""

from __future__ import annotations

from pathlib import Path

from vfa.errors import InputError

from vfa.data.readers.base import MAX_LEADING_EMPTY, RGBDFrame, RGBDStream, warn_stopped

__all__ = ["open_rgbd", "RGBDFrame", "RGBDStream", "MAX_LEADING_EMPTY", "warn_stopped", "SUPPORTED"]


SUPPORTED = ("Azure Kinect .mkv, Record3D .r3d, a color/<clip>.mp4 with depth/<clip>.nut "
             "(MMFace4D, vfa datasets), a folder with rgb/ (or color/) and depth/ images, or a "
             "plain RGB video (.mp4, .mov, ...; depth estimated)")


def open_rgbd(path, **options) -> RGBDStream:
    """Open a driving RGBD clip for streaming; the format is chosen from the path (a str,
    ``os.PathLike`` or a :class:`vfa.data.layout.ClipRef`).

    ``options`` go to the reader: Azure Kinect ``undistort=True``; Record3D
    ``min_confidence=1``; plain RGB videos (any ``.mp4`` without a depth clip beside it, ``.mov``,
    ``.avi``, ...: depth estimated, :mod:`vfa.data.readers.rgb_video`) ``K``, ``fps``; folders
    ``depth_scale_m=None`` (metres per depth unit; inferred:
    0.001 for 16-bit PNG, 1/5000 for a TUM folder, 1.0 for EXR), ``depth_units_per_m``
    (e.g. 5000 for TUM), ``fps``, ``K``; our clips and MMFace4D take none.

    >>> stream = open_rgbd("capture.mkv")
    >>> for frame in stream:     # RGBDFrame, one at a time
    ...     frame.color.shape, frame.depth.shape, frame.K
    """
    from vfa.data.layout import ClipRef

    if isinstance(path, ClipRef):
        from vfa.data.readers.clip import ClipStream

        return ClipStream(path, **options)
    path = Path(path)
    if not path.exists():
        raise InputError("no such file or directory", path)
    suffix = path.suffix.lower()
    if path.is_dir():
        from vfa.data.readers.folder import FolderStream, is_image_folder

        if is_image_folder(path):
            return FolderStream(path, **options)
        raise InputError(f"not an RGBD folder (expected rgb/ or color/ next to depth/); "
                         f"supported: {SUPPORTED}", path)
    if suffix == ".mkv":
        from vfa.data.readers.azure_kinect import AzureKinectStream

        return AzureKinectStream(path, **options)
    if suffix == ".r3d":
        from vfa.data.readers.record3d import Record3DStream

        return Record3DStream(path, **options)
    if suffix in (".mp4", ".nut", ".json"):
        from vfa.data.readers.clip import ClipStream, clip_ref_for

        ref = clip_ref_for(path)
        if ref is None:
            if suffix == ".mp4":  # no depth beside it: a plain RGB video
                from vfa.data.readers.rgb_video import RGBVideoStream

                return RGBVideoStream(path, **options)
            raise InputError(f"not part of a clip (expected color/<clip>.mp4 and "
                             f"depth/<clip>.nut); supported: {SUPPORTED}", path)
        return ClipStream(ref, **options)
    from vfa.data.readers.rgb_video import VIDEO_SUFFIXES, RGBVideoStream

    if suffix in VIDEO_SUFFIXES:
        return RGBVideoStream(path, **options)
    raise InputError(f"unsupported driving video type {suffix or '(no extension)'!r}; "
                     f"supported: {SUPPORTED}", path)
