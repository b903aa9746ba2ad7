"""Minimal EBML/Matroska reading: the attached files of a ``.mkv`` (Azure Kinect keeps its
``calibration.json`` there).

PyAV >= 12 exposes attachments as ``AttachmentStream.data``; this parser is the fallback for
older PyAV and walks only the top-level elements of the Segment, skipping Clusters by their
size, so it reads a few kilobytes of a file of any length.
"""

from __future__ import annotations

import os
from typing import BinaryIO

from vfa.errors import InputError

EBML_HEADER = 0x1A45DFA3
SEGMENT = 0x18538067
ATTACHMENTS = 0x1941A469
ATTACHED_FILE = 0x61A7
FILE_NAME = 0x466E
FILE_DATA = 0x465C
CLUSTER = 0x1F43B675
UNKNOWN = -1


def _read_vint(fh: BinaryIO, keep_marker: bool) -> tuple[int, int]:
    """Read an EBML variable-length integer; returns ``(value, n_bytes)``; value ``UNKNOWN`` for
    an all-ones size. Raises EOFError at end of file."""
    first = fh.read(1)
    if not first:
        raise EOFError
    b0 = first[0]
    length = 1
    mask = 0x80
    while length <= 8 and not (b0 & mask):
        mask >>= 1
        length += 1
    if length > 8:
        raise ValueError("invalid EBML variable-length integer")
    rest = fh.read(length - 1)
    if len(rest) != length - 1:
        raise EOFError
    value = b0 if keep_marker else (b0 & (mask - 1))
    all_ones = (b0 & (mask - 1)) == mask - 1
    for byte in rest:
        value = (value << 8) | byte
        all_ones = all_ones and byte == 0xFF
    if not keep_marker and all_ones:
        return UNKNOWN, length
    return value, length


def _element(fh: BinaryIO) -> tuple[int, int]:
    """Read an element header: ``(id, size)``; size ``UNKNOWN`` when not stated."""
    eid, _ = _read_vint(fh, keep_marker=True)
    size, _ = _read_vint(fh, keep_marker=False)
    return eid, size


def read_attachments(path: str | os.PathLike) -> dict[str, bytes]:
    """All attached files of a Matroska file, ``{file name: bytes}``.

    Raises :class:`InputError` when the file is not EBML/Matroska or is cut inside an
    attachment.
    """
    out: dict[str, bytes] = {}
    try:
        with open(path, "rb") as fh:
            end_of_file = os.fstat(fh.fileno()).st_size
            eid, size = _element(fh)
            if eid != EBML_HEADER:
                raise InputError("not a Matroska/EBML file", path)
            fh.seek(size, os.SEEK_CUR)
            eid, size = _element(fh)
            while eid != SEGMENT:  # skip Void/other top-level elements before the Segment
                if size == UNKNOWN:
                    return out
                fh.seek(size, os.SEEK_CUR)
                eid, size = _element(fh)
            seg_end = end_of_file if size == UNKNOWN else min(end_of_file, fh.tell() + size)
            while fh.tell() < seg_end:
                eid, size = _element(fh)
                if size == UNKNOWN:
                    if eid == CLUSTER:  # live-written file: clusters to the end, nothing after
                        return out
                    raise InputError("Matroska element of unknown size", path)
                if eid == ATTACHMENTS:
                    _parse_attachments(fh, fh.tell() + size, out, path)
                else:
                    fh.seek(size, os.SEEK_CUR)
    except EOFError:
        pass  # a truncated file: return what was complete
    except ValueError as err:
        raise InputError(f"corrupt Matroska file ({err})", path) from None
    return out


def _parse_attachments(fh: BinaryIO, end: int, out: dict, path) -> None:
    while fh.tell() < end:
        eid, size = _element(fh)
        if eid != ATTACHED_FILE:
            fh.seek(size, os.SEEK_CUR)
            continue
        stop = fh.tell() + size
        name, data = None, None
        while fh.tell() < stop:
            cid, csize = _element(fh)
            if cid in (FILE_NAME, FILE_DATA):
                blob = fh.read(csize)
                if len(blob) != csize:
                    raise InputError("Matroska attachment is truncated", path)
                if cid == FILE_NAME:
                    name = blob.decode("utf-8", "replace").rstrip("\0")
                else:
                    data = blob
            else:
                fh.seek(csize, os.SEEK_CUR)
        if name is not None and data is not None:
            out[name] = data
