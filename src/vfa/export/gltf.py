"""``.glb`` export: the avatar, with its look, and one morph target per frame driven by a
``weights`` animation.

glTF 2.0 has no point-cache animation, so frame ``t`` becomes morph target ``t`` (its POSITION
deltas from the rest mesh) and one animation channel drives the node's ``weights`` with a
one-hot keyframe per frame (LINEAR interpolation between neighbouring frames; a client playing at
another frame rate than ``extras.fps`` blends neighbouring frames). Blender imports the targets
as shape keys with the animation; three.js plays it with an ``AnimationMixer``.

**The look**: the avatar's texture (PNG in the binary chunk, ``TEXCOORD_0``) or its vertex
colours (``COLOR_0``, converted from the file's sRGB to glTF's linear colours, 16 bits), and rest ``NORMAL`` s computed on the cleaned, welded mesh (area-weighted),
so UV seams do not show as creases. No per-frame normals: they would double the morph data
(``benchmarks/bench_glb_size.py``); Blender recomputes normals from the deformed shape and
``vfa view`` recomputes them every frame, while a plain three.js player lights every frame with
the rest normals.

**Vertex order**: glTF attributes are per vertex, while the avatar's UVs are per face corner. The
file's vertex ``i < V_src`` is the user's vertex ``i`` (the OBJ ``v`` lines, the PLY vertex list,
...; vertices that cleaning dropped or merged are kept, unreferenced), so the first ``V_src``
positions of every frame are ``animation.npz``'s ``positions[t]`` in order. A vertex whose corners
carry more than one UV (a seam) is **split**: the extra copies take, where the user's file has them,
the user's own duplicates of that vertex (the vertices that cleaning merged into it, which a glTF
input already has along its seams), else they are appended after ``V_src``. Copies sit at exactly
the same position as their vertex in every frame. The map is in the mesh's ``extras``:
``vertex_source`` = the user's vertex of each appended vertex ``V_src + k`` (see
:func:`glb_vertex_layout`). The file's top-level and scene ``extras`` carry ``fps``, ``frames``
(morph targets) and ``source_vertices`` (``V_src``).

The binary chunk is streamed frame by frame (memory: one frame at a time beyond the input).
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass

import numpy as np

from vfa.errors import atomic_path

__all__ = ["write_glb", "source_faces", "glb_vertex_layout", "GlbLayout", "srgb_to_linear"]

_FLOAT, _UINT, _USHORT = 5126, 5125, 5123
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


def source_faces(mesh) -> np.ndarray:
    """The mesh's triangles ``(F, 3)`` as indices into the user's vertex order."""
    return _first_source(mesh)[mesh.faces]


def _first_source(mesh) -> np.ndarray:
    """``(V,)`` the first user vertex of each cleaned vertex."""
    idx = mesh.source_index
    rep = np.full(mesh.n_vertices, -1, dtype=np.int64)
    valid = np.nonzero(idx >= 0)[0]
    rep[idx[valid][::-1]] = valid[::-1]
    return rep


@dataclass
class GlbLayout:
    """How the glb's vertices relate to the user's.

    Attributes:
        vertex_source: ``(N,)`` int64, the user's vertex at each glb vertex; ``vertex_source[i] == i``
            for ``i < V_src`` and ``N >= V_src``.
        faces: ``(F, 3)`` int64 triangles as glb vertex indices.
        uv: ``(N, 2)`` float32 texture coordinates (glTF convention: v down), or None.
        n_source: ``V_src``.
    """

    vertex_source: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None
    n_source: int


def glb_vertex_layout(mesh) -> GlbLayout:
    """Per-vertex attributes for a mesh whose UVs are per face corner (see the module doc).

    Every (cleaned vertex, float32 UV) pair of the face corners becomes one glb vertex: the
    first pair of each cleaned vertex (in corner order) keeps the vertex's first user index, the
    next ones take the user's other vertices merged into it (in order), and the rest are appended.
    """
    Vs = len(mesh.source_vertices)
    rep = _first_source(mesh)
    if mesh.corner_uv is None or mesh.texture is None:
        return GlbLayout(np.arange(Vs, dtype=np.int64), rep[mesh.faces], None, Vs)
    F = mesh.faces
    c = F.reshape(-1)
    uv32 = np.ascontiguousarray(mesh.corner_uv.reshape(-1, 2), dtype=np.float32)
    # key each corner by (cleaned vertex, exact float32 uv bits)
    bits = uv32.view(np.uint32).astype(np.int64)
    keys = np.stack([c, bits[:, 0], bits[:, 1]], axis=1)
    uniq, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    # rank of each unique key among its vertex's keys, by first appearance in the corners
    order = np.lexsort((first, uniq[:, 0]))
    kv = uniq[order, 0]
    start = np.searchsorted(kv, kv, side="left")
    rank = np.empty(len(uniq), dtype=np.int64)
    rank[order] = np.arange(len(uniq)) - start
    # the user's vertices merged into each cleaned vertex, in order: slot k of vertex c
    src = np.nonzero(mesh.source_index >= 0)[0]
    src = src[np.argsort(mesh.source_index[src], kind="stable")]
    sv = mesh.source_index[src]
    n_slots = np.bincount(sv, minlength=mesh.n_vertices)
    slot_start = np.concatenate([[0], np.cumsum(n_slots)[:-1]])
    kc = uniq[:, 0]
    has_slot = rank < n_slots[kc]
    glb_index = np.empty(len(uniq), dtype=np.int64)
    glb_index[has_slot] = src[slot_start[kc[has_slot]] + rank[has_slot]]
    extra = np.nonzero(~has_slot)[0]
    extra = extra[np.argsort(first[extra], kind="stable")]  # appended in corner order
    glb_index[extra] = Vs + np.arange(len(extra))
    vertex_source = np.concatenate([np.arange(Vs, dtype=np.int64), rep[kc[extra]]])
    uv = np.zeros((len(vertex_source), 2), dtype=np.float32)
    uv[glb_index] = uv32[first]
    uv[:, 1] = 1.0 - uv[:, 1]  # ours (and OBJ's) v points up, glTF's down
    return GlbLayout(vertex_source, glb_index[inverse].reshape(F.shape), uv, Vs)


def srgb_to_linear(rgb) -> np.ndarray:
    """8-bit sRGB colours (what a PLY/OBJ holds and a screen shows) -> linear [0, 1] (glTF's
    ``COLOR_0``; a glTF client converts back to sRGB for display)."""
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _pad4(b: bytes, fill: bytes) -> bytes:
    return b + fill * ((4 - len(b) % 4) % 4)


def png_bytes(texture: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(texture, dtype=np.uint8)).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def _rest_normals(mesh, layout: GlbLayout, rest: np.ndarray) -> np.ndarray:
    """``(N, 3)`` unit normals: the welded mesh's area-weighted vertex normals at the rest pose."""
    clean_rest = rest[_first_source(mesh)].astype(np.float64)
    vn = mesh.vertex_normals(clean_rest)
    ok = np.linalg.norm(vn, axis=1) > 0.5
    vn[~ok] = (0.0, 0.0, 1.0)
    ci = mesh.source_index[layout.vertex_source]
    n = np.tile(np.array([0.0, 0.0, 1.0]), (len(ci), 1))
    n[ci >= 0] = vn[ci[ci >= 0]]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return n.astype("<f4")


def write_glb(path, mesh, frames, fps: float, rest=None, name: str = "vfa_avatar",
              morph_normals: bool = False, frames_total: int | None = None) -> None:
    """Write ``frames (T, V_src, 3)`` (user's order, e.g. :meth:`MeshRetargeter.deform` outputs)
    of ``mesh`` to ``path`` as a binary glTF 2.0 with T morph targets and a weights animation.

    ``rest``: ``(V_src, 3)`` base positions (default: the user's loaded vertices).
    ``morph_normals``: also write per-frame NORMAL deltas (twice the morph data; off by default).
    ``frames_total``: the clip's frame count when the glb holds only its first T frames.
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
    layout = glb_vertex_layout(mesh)
    vs = layout.vertex_source
    N = len(vs)
    base = np.ascontiguousarray(rest[vs])
    faces = layout.faces.astype("<u4")
    normals = _rest_normals(mesh, layout, rest)
    times = (np.arange(T) / float(fps)).astype("<f4")
    weights = np.eye(T, dtype="<f4")
    clean_of = mesh.source_index  # user vertex -> cleaned vertex (-1: dropped)
    first = _first_source(mesh)

    def frame_delta(t):
        d = np.asarray(frames[t], dtype=np.float32)[vs] - base
        if not np.all(np.isfinite(d)):
            raise ValueError(f"frame {t} has NaN or infinite positions")
        return d

    def frame_normal_delta(t):
        p = np.asarray(frames[t], dtype=np.float64)
        vn = mesh.vertex_normals(p[first])
        ci = clean_of[vs]
        n = normals.astype(np.float64).copy()
        good = ci >= 0
        nv = vn[ci[good]]
        ok = np.linalg.norm(nv, axis=1) > 0.5
        n[np.nonzero(good)[0][ok]] = nv[ok]
        return (n.astype(np.float32) - normals).astype("<f4")

    views, accessors, blobs = [], [], []
    offset = 0

    def add_view(nbytes, target=None, writer=None):
        nonlocal offset
        v = {"buffer": 0, "byteOffset": offset, "byteLength": int(nbytes)}
        if target:
            v["target"] = target
        views.append(v)
        blobs.append((nbytes, writer))
        offset += nbytes + (-nbytes) % 4
        return len(views) - 1

    def add_accessor(view, ctype, count, typ, mn=None, mx=None, normalized=False):
        a = {"bufferView": view, "componentType": ctype, "count": int(count), "type": typ}
        if normalized:
            a["normalized"] = True
        if mn is not None:
            a["min"], a["max"] = [float(x) for x in mn], [float(x) for x in mx]
        accessors.append(a)
        return len(accessors) - 1

    def const(b):
        return lambda: b

    a_idx = add_accessor(add_view(faces.nbytes, _ELEMENT_ARRAY_BUFFER, const(faces.tobytes())), _UINT,
                         faces.size, "SCALAR")
    attributes = {
        "POSITION": add_accessor(add_view(base.nbytes, _ARRAY_BUFFER, const(base.tobytes())), _FLOAT, N, "VEC3",
                                 base.min(0), base.max(0)),
        "NORMAL": add_accessor(add_view(normals.nbytes, _ARRAY_BUFFER, const(normals.tobytes())), _FLOAT, N, "VEC3"),
    }
    images = textures = samplers = None
    material = {"name": "skin", "doubleSided": True,
                "pbrMetallicRoughness": {"baseColorFactor": [0.8, 0.8, 0.8, 1.0],
                                         "metallicFactor": 0.0, "roughnessFactor": 0.8}}
    if layout.uv is not None:
        uv = np.ascontiguousarray(layout.uv, dtype="<f4")
        attributes["TEXCOORD_0"] = add_accessor(add_view(uv.nbytes, _ARRAY_BUFFER, const(uv.tobytes())),
                                                _FLOAT, N, "VEC2")
        png = png_bytes(mesh.texture)
        images = [{"bufferView": add_view(len(png), None, const(png)), "mimeType": "image/png", "name": "texture"}]
        samplers = [{"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497}]
        textures = [{"source": 0, "sampler": 0}]
        material["pbrMetallicRoughness"]["baseColorFactor"] = [1.0, 1.0, 1.0, 1.0]
        material["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0, "texCoord": 0}
    elif getattr(mesh, "vertex_colors", None) is not None:
        ci = clean_of[vs]
        rgb = np.full((N, 3), 255, np.uint8)
        rgb[ci >= 0] = mesh.vertex_colors[ci[ci >= 0]]
        lin = np.round(srgb_to_linear(rgb) * 65535).astype("<u2")  # glTF's COLOR_0 is linear
        cbytes = np.ascontiguousarray(np.concatenate([lin, np.full((N, 1), 65535, "<u2")], axis=1))
        attributes["COLOR_0"] = add_accessor(add_view(cbytes.nbytes, _ARRAY_BUFFER, const(cbytes.tobytes())),
                                             _USHORT, N, "VEC4", normalized=True)
        material["pbrMetallicRoughness"]["baseColorFactor"] = [1.0, 1.0, 1.0, 1.0]

    # morph targets: min/max need the data, so a first pass computes them (one frame at a time)
    targets = []
    for t in range(T):
        d = frame_delta(t)
        tgt = {"POSITION": add_accessor(add_view(base.nbytes, _ARRAY_BUFFER, lambda t=t: frame_delta(t).tobytes()),
                                        _FLOAT, N, "VEC3", d.min(0), d.max(0))}
        if morph_normals:
            tgt["NORMAL"] = add_accessor(add_view(normals.nbytes, _ARRAY_BUFFER,
                                                  lambda t=t: frame_normal_delta(t).tobytes()), _FLOAT, N, "VEC3")
        targets.append(tgt)
    a_time = add_accessor(add_view(times.nbytes, None, const(times.tobytes())), _FLOAT, T, "SCALAR",
                          [times.min()], [times.max()])
    a_w = add_accessor(add_view(weights.nbytes, None, const(weights.tobytes())), _FLOAT, T * T, "SCALAR")
    total = offset

    info = {"fps": float(fps), "frames": T, "frames_total": int(frames_total or T), "source_vertices": Vs,
            "vertices": N, "duration_s": float(T / fps)}
    doc = {
        "asset": {"version": "2.0", "generator": "vfa (Versatile Face Animator)"},
        "extras": info,
        "scene": 0,
        "scenes": [{"nodes": [0], "extras": info}],
        "nodes": [{"mesh": 0, "name": name}],
        "meshes": [{
            "name": name,
            "primitives": [{"attributes": attributes, "indices": a_idx, "material": 0, "mode": 4,
                            "targets": targets}],
            "weights": [0.0] * T,
            "extras": {"targetNames": [f"frame_{t:05d}" for t in range(T)],
                       "source_vertices": Vs,
                       "vertex_source": [int(x) for x in vs[Vs:]]},
        }],
        "materials": [material],
        "animations": [{
            "name": "retarget",
            "samplers": [{"input": a_time, "output": a_w, "interpolation": "LINEAR" if T > 1 else "STEP"}],
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
        }],
        "buffers": [{"byteLength": total}],
        "bufferViews": views,
        "accessors": accessors,
    }
    if images:
        doc.update(images=images, samplers=samplers, textures=textures)
    js = _pad4(json.dumps(doc, separators=(",", ":")).encode(), b" ")
    length = 12 + 8 + len(js) + 8 + total
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(struct.pack("<III", 0x46546C67, 2, length))
            f.write(struct.pack("<II", len(js), 0x4E4F534A))
            f.write(js)
            f.write(struct.pack("<II", total, 0x004E4942))
            for nbytes, writer in blobs:
                b = writer()
                if len(b) != nbytes:  # pragma: no cover - a bug, not bad input
                    raise AssertionError("buffer view size changed while writing")
                f.write(_pad4(b, b"\0"))
