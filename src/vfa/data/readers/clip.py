"""MMFace4D clips and our dataset clips (``color/<clip>.mp4`` + ``depth/<clip>.nut``) as
driving videos: a thin :class:`~vfa.data.rgbd_io.RGBDStream` over
:func:`vfa.data.layout.iter_clip`."""

from __future__ import annotations

from pathlib import Path

from vfa.data.readers.base import RGBDStream
from vfa.errors import InputError


def clip_ref_for(path):
    """The clip a ``color/<clip>.mp4``, ``depth/<clip>.nut`` or ``meta/<clip>.json`` path belongs
    to, when the color and depth files both exist; else None."""
    from vfa.data.layout import ClipRef

    path = Path(path)
    kind = path.parent.name
    if kind not in ("color", "depth", "meta"):
        return None
    person_dir = path.parent.parent
    ref = ClipRef(person_dir.parent.parent, person_dir.parent.name, person_dir.name, path.stem)
    if ref.color_path.is_file() and ref.depth_path.is_file():
        return ref
    return None


class ClipStream(RGBDStream):
    """A clip of the dataset layout: K, fps and frame count from ``meta/<clip>.json`` when
    present (else the containers, and a nominal K; see :func:`vfa.data.layout.read_meta`)."""

    format_name = "clip"

    def __init__(self, ref):
        from vfa.data.layout import read_meta

        self.ref = ref
        self.path = ref.color_path
        meta = read_meta(ref)
        self.layout_meta = meta
        self.fps = float(meta["fps"])
        self.K = meta["K"]
        self.size = (int(meta["width"]), int(meta["height"]))
        self.n_frames = meta.get("n_frames")
        self._check_depth_header()

    def _check_depth_header(self) -> None:
        import av

        try:
            with av.open(str(self.ref.depth_path)) as c:
                s = c.streams.video[0]
                w, h = s.codec_context.width, s.codec_context.height
                fmt = s.codec_context.pix_fmt
        except (av.error.FFmpegError, IndexError) as err:
            raise InputError(f"not a readable depth video ({err})", self.ref.depth_path) from None
        if fmt not in ("gray16le", "gray16be"):
            raise InputError(f"depth video is {fmt}, expected 16-bit gray (gray16le)",
                             self.ref.depth_path)
        if (w, h) != self.size:
            raise InputError(f"color is {self.size[0]}x{self.size[1]} but depth is {w}x{h}",
                             self.ref.depth_path)

    def _raw(self):
        from vfa.data.layout import iter_clip

        for f in iter_clip(self.ref):
            yield f.color, f.depth, f.time_s
