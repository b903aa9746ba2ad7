"""``.glb`` export: the avatar with one morph target per frame and a ``weights`` animation.

glTF 2.0 has no point-cache animation, so frame ``t`` becomes morph target ``t`` (its POSITION
deltas from the rest mesh) and one animation channel drives the node's ``weights`` with a
one-hot keyframe per frame (LINEAR interpolation between neighbouring frames). Blender imports
the targets as shape keys with the animation; three.js plays it with an ``AnimationMixer``.

Vertices are written in the user's order (the mesh's ``source_index``), so vertex ``i`` of the
file is vertex ``i`` of the user's input; vertices that cleaning dropped or merged are kept (merged
duplicates are not referenced by any triangle). The binary chunk is streamed frame by frame.
"""

from __future__ import annotations

import json
import struct

import numpy as np

from vfa.errors import atomic_path

__all__ = ["write_glb", "source_faces"]

_FLOAT, _UINT = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


def source_faces(mesh) -> np.ndarray:
    """The mesh's triangles ``(F, 3)`` as indices into the user's vertex order."""
    idx = mesh.source_index
    rep = np.full(mesh.n_vertices, -1, dtype=np.int64)
    valid = np.nonzero(idx >= 0)[0]
    # first user vertex of each cleaned vertex
    rep[idx[valid][::-1]] = valid[::-1]
    return rep[mesh.faces]


def _pad4(b: bytes, fill: bytes) -> bytes:
    return b + fill * ((4 - len(b) % 4) % 4)


def write_glb(path, mesh, frames, fps: float, rest=None, name: str = "vfa_avatar") -> None:
    """Write ``frames (T, V_src, 3)`` (user's order, e.g. :meth:`MeshRetargeter.deform` outputs)
    of ``mesh`` to ``path`` as a binary glTF 2.0 with T morph targets and a weights animation.

    ``rest``: ``(V_src, 3)`` base positions (default: the user's loaded vertices).
    """
    frames = np.asarray(frames)
    T = len(frames)
    rest = mesh.source_vertices if rest is None else np.asarray(rest)
    rest = np.ascontiguousarray(rest, dtype="<f4")
    Vs = len(rest)
    if frames.ndim != 3 or frames.shape[1:] != (Vs, 3):
        raise ValueError(f"frames should be (T, {Vs}, 3), got {frames.shape}")
    if T == 0:
        raise ValueError("no frames to export")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    faces = source_faces(mesh).astype("<u4")
    times = (np.arange(T) / float(fps)).astype("<f4")
    weights = np.eye(T, dtype="<f4")

    views, accessors = [], []
    offset = 0

    def add_view(nbytes, target=None):
        nonlocal offset
        v = {"buffer": 0, "byteOffset": offset, "byteLength": nbytes}
        if target:
            v["target"] = target
        views.append(v)
        offset += nbytes + (-nbytes) % 4
        return len(views) - 1

    def add_accessor(view, ctype, count, typ, mn=None, mx=None):
        a = {"bufferView": view, "componentType": ctype, "count": int(count), "type": typ}
        if mn is not None:
            a["min"], a["max"] = [float(x) for x in mn], [float(x) for x in mx]
        accessors.append(a)
        return len(accessors) - 1

    a_idx = add_accessor(add_view(faces.nbytes, _ELEMENT_ARRAY_BUFFER), _UINT, faces.size, "SCALAR")
    a_pos = add_accessor(add_view(rest.nbytes, _ARRAY_BUFFER), _FLOAT, Vs, "VEC3", rest.min(0), rest.max(0))
    targets = []
    deltas_minmax = []
    for t in range(T):
        d = np.asarray(frames[t], dtype=np.float32) - rest
        if not np.all(np.isfinite(d)):
            raise ValueError(f"frame {t} has NaN or infinite positions")
        deltas_minmax.append((d.min(0), d.max(0)))
        targets.append({"POSITION": add_accessor(add_view(rest.nbytes, _ARRAY_BUFFER), _FLOAT, Vs, "VEC3",
                                                 *deltas_minmax[-1])})
    a_time = add_accessor(add_view(times.nbytes), _FLOAT, T, "SCALAR", [times.min()], [times.max()])
    a_w = add_accessor(add_view(weights.nbytes), _FLOAT, T * T, "SCALAR")
    total = offset

    colors = None
    if getattr(mesh, "vertex_colors", None) is not None:
        colors = mesh.vertex_colors[np.maximum(mesh.source_index, 0)].astype(np.uint8)
        cbytes = np.concatenate([colors, np.full((Vs, 1), 255, np.uint8)], axis=1)
        a_col = len(accessors)
        accessors.append({"bufferView": len(views), "componentType": 5121, "normalized": True,
                          "count": Vs, "type": "VEC4"})
        views.append({"buffer": 0, "byteOffset": total, "byteLength": cbytes.nbytes, "target": _ARRAY_BUFFER})
        total += cbytes.nbytes + (-cbytes.nbytes) % 4

    attributes = {"POSITION": a_pos}
    if colors is not None:
        attributes["COLOR_0"] = a_col
    doc = {
        "asset": {"version": "2.0", "generator": "vfa (Versatile Face Animator)"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": name}],
        "meshes": [{
            "name": name,
            "primitives": [{"attributes": attributes, "indices": a_idx, "material": 0, "mode": 4,
                            "targets": targets}],
            "weights": [0.0] * T,
            "extras": {"targetNames": [f"frame_{t:05d}" for t in range(T)]},
        }],
        "materials": [{"name": "skin", "doubleSided": True,
                       "pbrMetallicRoughness": {"baseColorFactor": [0.8, 0.8, 0.8, 1.0],
                                                "metallicFactor": 0.0, "roughnessFactor": 0.8}}],
        "animations": [{
            "name": "retarget",
            "samplers": [{"input": a_time, "output": a_w, "interpolation": "LINEAR" if T > 1 else "STEP"}],
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
        }],
        "buffers": [{"byteLength": total}],
        "bufferViews": views,
        "accessors": accessors,
    }
    js = _pad4(json.dumps(doc, separators=(",", ":")).encode(), b" ")
    length = 12 + 8 + len(js) + 8 + total
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(struct.pack("<III", 0x46546C67, 2, length))
            f.write(struct.pack("<II", len(js), 0x4E4F534A))
            f.write(js)
            f.write(struct.pack("<II", total, 0x004E4942))
            f.write(_pad4(faces.tobytes(), b"\0"))
            f.write(_pad4(rest.tobytes(), b"\0"))
            for t in range(T):
                f.write((np.asarray(frames[t], dtype=np.float32) - rest).astype("<f4").tobytes())
            f.write(_pad4(times.tobytes(), b"\0"))
            f.write(weights.tobytes())
            if colors is not None:
                f.write(_pad4(cbytes.tobytes(), b"\0"))
