"""animation.glb carries the avatar's look (UVs + texture or vertex colours, normals) with the
user's vertex order kept and vertices split only where a UV seam needs it; glTF-validator clean."""

import io
import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh

from vfa.export.gltf import glb_vertex_layout, source_faces, srgb_to_linear, write_glb
from vfa.geometry.camera import Camera
from vfa.geometry.mesh import Mesh, load_mesh
from vfa.geometry.render import render


def _seamed_sphere():
    """An icosphere with a spherical UV map: the faces across the u=0/1 seam get u+1, so the
    vertices on the seam (and the poles) carry several UVs. The user's file also has one stray
    vertex first and a duplicate of a seam vertex at the end (merged by cleaning)."""
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    V, F = s.vertices, s.faces
    u = np.arctan2(V[:, 0], V[:, 2]) / (2 * np.pi) + 0.5
    v = V[:, 1] / 0.2 + 0.5
    cu = u[F].copy()
    wrap = cu.max(1) - cu.min(1) > 0.5
    cu[wrap] = np.where(cu[wrap] < 0.5, cu[wrap] + 1.0, cu[wrap])
    corner_uv = np.stack([cu, v[F]], axis=-1)
    seam_vertex = int(F[wrap][0, 0])
    Vu = np.concatenate([[[1.0, 2.0, 3.0]], V, V[seam_vertex:seam_vertex + 1]])
    Fu = F + 1
    k = np.nonzero(wrap)[0][0]
    Fu[k, 0] = len(Vu) - 1  # one face uses the duplicate
    tex = np.random.default_rng(0).integers(0, 255, (32, 16, 3)).astype(np.uint8)
    mesh = Mesh.from_arrays(Vu, Fu, corner_uv=corner_uv, texture=tex)
    frames = (Vu[None] + 0.01 * np.random.default_rng(1).standard_normal((5,) + Vu.shape)).astype(np.float32)
    frames[:, len(Vu) - 1] = frames[:, seam_vertex + 1]  # the pipeline gives merged duplicates one position
    frames[:, 0] = Vu[0]
    return mesh, frames


def _layout_reference(mesh):
    """Obviously-right loop: corners in order, one glb vertex per (cleaned vertex, float32 uv)."""
    Vs = len(mesh.source_vertices)
    slots = {}
    for i, c in enumerate(mesh.source_index):
        if c >= 0:
            slots.setdefault(int(c), []).append(i)
    seen, used, extra, faces = {}, {}, [], np.zeros(mesh.faces.shape, np.int64)
    for f in range(len(mesh.faces)):
        for k in range(3):
            c = int(mesh.faces[f, k])
            uv = tuple(np.float32(mesh.corner_uv[f, k]).tolist())
            key = (c, uv)
            if key not in seen:
                n = used.get(c, 0)
                used[c] = n + 1
                if n < len(slots[c]):
                    seen[key] = slots[c][n]
                else:
                    seen[key] = Vs + len(extra)
                    extra.append(slots[c][0])
            faces[f, k] = seen[key]
    return np.concatenate([np.arange(Vs), extra]).astype(np.int64), faces


def _read_glb(path):
    raw = Path(path).read_bytes()
    (jlen,) = struct.unpack_from("<I", raw, 12)
    doc = json.loads(raw[20:20 + jlen])
    blob = raw[20 + jlen + 8:]

    def accessor(i):
        a = doc["accessors"][i]
        v = doc["bufferViews"][a["bufferView"]]
        dt = {5126: "<f4", 5125: "<u4", 5123: "<u2", 5121: "u1"}[a["componentType"]]
        w = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[a["type"]]
        x = np.frombuffer(blob, dtype=dt, count=a["count"] * w, offset=v["byteOffset"] + a.get("byteOffset", 0))
        return x.reshape(a["count"], w) if w > 1 else x

    return doc, blob, accessor


def test_layout_matches_the_slow_reference_and_keeps_the_user_order():
    mesh, _ = _seamed_sphere()
    L = glb_vertex_layout(mesh)
    vs_ref, faces_ref = _layout_reference(mesh)
    np.testing.assert_array_equal(L.vertex_source, vs_ref)
    np.testing.assert_array_equal(L.faces, faces_ref)
    Vs = len(mesh.source_vertices)
    assert L.n_source == Vs and len(L.vertex_source) > Vs  # the seam split some vertices
    np.testing.assert_array_equal(L.vertex_source[:Vs], np.arange(Vs))
    # the same triangles as the cleaned mesh's, through the map (a seam copy may be the user's
    # duplicate of a vertex rather than its first index, as source_faces has it)
    np.testing.assert_array_equal(mesh.source_index[L.vertex_source[L.faces]], mesh.faces)
    assert (L.vertex_source[L.faces] != source_faces(mesh)).any()
    # every corner sees its own uv (v flipped to glTF's convention)
    uv = L.uv[L.faces]
    np.testing.assert_array_equal(uv[..., 0], mesh.corner_uv[..., 0].astype(np.float32))
    np.testing.assert_allclose(uv[..., 1], 1 - mesh.corner_uv[..., 1].astype(np.float32), atol=1e-7)
    # the user's duplicate (last vertex) took a seam copy instead of appending one
    assert (L.faces == Vs - 1).any()


def test_glb_is_exact_textured_and_carries_fps(tmp_path):
    mesh, frames = _seamed_sphere()
    path = tmp_path / "a.glb"
    write_glb(path, mesh, frames, fps=25, frames_total=9)
    doc, blob, acc = _read_glb(path)
    prim = doc["meshes"][0]["primitives"][0]
    L = glb_vertex_layout(mesh)
    Vs = len(mesh.source_vertices)
    assert doc["extras"] == doc["scenes"][0]["extras"]
    assert doc["extras"]["fps"] == 25.0 and doc["extras"]["frames"] == 5 and doc["extras"]["frames_total"] == 9
    assert doc["meshes"][0]["extras"]["source_vertices"] == Vs
    np.testing.assert_array_equal(doc["meshes"][0]["extras"]["vertex_source"], L.vertex_source[Vs:])
    base = acc(prim["attributes"]["POSITION"])
    np.testing.assert_array_equal(base, mesh.source_vertices.astype(np.float32)[L.vertex_source])
    for t, tgt in enumerate(prim["targets"]):
        got = base + acc(tgt["POSITION"])
        # every glb vertex, seam copies included, is at its user vertex's frame position
        np.testing.assert_allclose(got, frames[t][L.vertex_source], atol=1e-7, rtol=0)
    np.testing.assert_array_equal(acc(prim["indices"]).reshape(-1, 3), L.faces)
    np.testing.assert_array_equal(acc(prim["attributes"]["TEXCOORD_0"]), L.uv)
    n = acc(prim["attributes"]["NORMAL"])
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-6)
    # seam copies share their vertex's (welded) normal: no crease along the seam
    np.testing.assert_array_equal(n[Vs:], n[L.vertex_source[Vs:]])
    # welded normals point outwards on the sphere
    used = np.unique(L.faces)
    p = base[used] - base[used].mean(0)
    assert (np.sum(n[used] * p, axis=1) > 0.9 * np.linalg.norm(p, axis=1)).all()
    # the embedded image is the texture, losslessly
    from PIL import Image

    iv = doc["bufferViews"][doc["images"][0]["bufferView"]]
    img = np.asarray(Image.open(io.BytesIO(blob[iv["byteOffset"]:iv["byteOffset"] + iv["byteLength"]])))
    np.testing.assert_array_equal(img, mesh.texture)
    mat = doc["materials"][0]["pbrMetallicRoughness"]
    assert mat["baseColorTexture"]["index"] == 0


def test_glb_renders_like_the_avatar_when_loaded_back(tmp_path):
    """Read back by trimesh (through load_mesh), the glb renders as the textured avatar does."""
    mesh, frames = _seamed_sphere()
    write_glb(tmp_path / "a.glb", mesh, frames[:1], fps=10)
    back = load_mesh(tmp_path / "a.glb")
    assert back.texture is not None and back.corner_uv is not None
    cam = Camera.from_fov(30, 64, 64, t=[0, 0, 0.5])
    a, b = render(mesh, cam), render(back, cam)
    assert a.mask.sum() > 1000
    np.testing.assert_array_equal(a.mask, b.mask)
    diff = np.abs(a.color.astype(int) - b.color.astype(int))[a.mask]
    assert diff.max() <= 2, diff.max()


def test_vertex_colours_and_morph_normals(tmp_path):
    s = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    vc = np.random.default_rng(2).integers(0, 255, (len(s.vertices), 3)).astype(np.uint8)
    mesh = Mesh.from_arrays(s.vertices, s.faces, vertex_colors=vc)
    frames = (s.vertices[None] * np.array([1.0, 1.5, 1.0])[None, None] * np.ones((2, 1, 1))).astype(np.float32)
    write_glb(tmp_path / "c.glb", mesh, frames, fps=30, morph_normals=True)
    doc, _, acc = _read_glb(tmp_path / "c.glb")
    prim = doc["meshes"][0]["primitives"][0]
    col = acc(prim["attributes"]["COLOR_0"]) / 65535.0
    # linear colours (glTF), which a client shows as the file's sRGB values again
    lin = col[:, :3]
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055) * 255
    np.testing.assert_allclose(srgb, vc, atol=0.02)
    assert srgb_to_linear(np.array([0, 255]))[0] == 0 and srgb_to_linear(np.array([255]))[0] == 1
    np.testing.assert_allclose(srgb_to_linear(np.array([128])), 0.2158605, atol=1e-6)  # the sRGB curve
    assert "TEXCOORD_0" not in prim["attributes"] and "images" not in doc
    n0 = acc(prim["attributes"]["NORMAL"])
    n1 = n0 + acc(prim["targets"][1]["NORMAL"])
    ref = mesh.vertex_normals(frames[1].astype(np.float64))
    np.testing.assert_allclose(n1, ref, atol=1e-6)


def _validator():
    """A command validating a glb with the Khronos glTF-Validator (npm ``gltf-validator``), or None."""
    node = shutil.which("node")
    nodepath = os.environ.get("VFA_NODE_PATH")  # a node_modules folder holding gltf-validator
    if node is None or not nodepath:
        return None
    if subprocess.run([node, "-e", "require('gltf-validator')"], env={**os.environ, "NODE_PATH": nodepath},
                      capture_output=True).returncode:
        return None
    return node, nodepath


_VALIDATE_JS = """
const fs = require('fs'); const v = require('gltf-validator');
v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])), {maxIssues: 100}).then((r) => {
  console.log(JSON.stringify(r.issues)); }).catch((e) => { console.error(e); process.exit(1); });
"""


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["texture", "colors", "plain", "normals"])
def test_khronos_validator_reports_no_errors_or_warnings(tmp_path, kind):
    found = _validator()
    if found is None:
        pytest.skip("set VFA_NODE_PATH to a node_modules folder with gltf-validator (npm i gltf-validator)")
    node, nodepath = found
    mesh, frames = _seamed_sphere()
    if kind in ("colors", "plain"):
        mesh = mesh.untextured()
    if kind == "colors":
        mesh.vertex_colors = np.full((mesh.n_vertices, 3), 200, np.uint8)
    write_glb(tmp_path / "a.glb", mesh, frames, fps=30, morph_normals=kind == "normals")
    out = subprocess.run([node, "-e", _VALIDATE_JS, str(tmp_path / "a.glb")], capture_output=True, text=True,
                         env={**os.environ, "NODE_PATH": nodepath}, check=True)
    issues = json.loads(out.stdout)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]


def test_animate_writes_a_textured_exact_glb_the_viewer_and_the_rate(tmp_path):
    """`vfa animate` end to end on the bundled textured OBJ: the glb carries the texture and
    UVs, its first V_src vertices are animation.npz's positions at every frame, fps and frame
    counts are in its extras and in summary.json, and viewer.html sits beside them."""
    import torch

    from vfa.animation.model import RGBDAnimator
    from vfa.animation.persist import save_model
    from vfa.synthetic.clips import synthesize
    from vfa.pipeline import AnimateOptions, animate

    synthesize(tmp_path / "clips", people=1, clips_per_person=1, frames=5, size=128, seed=3,
               test_people=0, n_vertices=2000, progress=False)
    clip = next((tmp_path / "clips").glob("train/*/color/*.mp4"))
    torch.manual_seed(0)
    ckpt = save_model(RGBDAnimator("tiny-64"), tmp_path / "tiny.vfa")
    avatar = Path(__file__).resolve().parents[1] / "src" / "vfa" / "assets" / "demo" / "avatar.obj"
    out = tmp_path / "out"
    summary = animate(avatar, clip, out, AnimateOptions(checkpoint=str(ckpt), preview=False, glb_max_frames=3),
                      progress=False)
    assert summary["fps"] == pytest.approx(30.0) and summary["frames"] == 5 and summary["glb_frames"] == 3
    assert "viewer.html" in summary["outputs"] and (out / "viewer.html").is_file()
    doc, blob, acc = _read_glb(out / "animation.glb")
    assert doc["extras"]["fps"] == pytest.approx(30.0)
    assert doc["extras"]["frames"] == 3 and doc["extras"]["frames_total"] == 5
    prim = doc["meshes"][0]["primitives"][0]
    assert {"POSITION", "NORMAL", "TEXCOORD_0"} <= set(prim["attributes"]) and doc["images"]
    assert set(prim["targets"][0]) == {"POSITION"}  # rest normals only, unless --glb-normals
    npz = np.load(out / "animation.npz")
    Vs = npz["positions"].shape[1]
    base = acc(prim["attributes"]["POSITION"])
    vs = np.concatenate([np.arange(Vs), doc["meshes"][0]["extras"]["vertex_source"]])
    for t in range(3):
        got = base + acc(prim["targets"][t]["POSITION"])
        np.testing.assert_allclose(got[:Vs], npz["positions"][t], atol=1e-7, rtol=0)
        np.testing.assert_allclose(got, npz["positions"][t][vs], atol=1e-7, rtol=0)


def test_glb_normals_flag_reaches_the_options():
    from vfa.cli import build_parser
    from vfa.commands.animate import options_from

    base = ["animate", "--avatar", "a.obj", "--driving", "b.mkv", "--out", "c"]
    assert options_from(build_parser().parse_args(base)).glb_normals is False
    assert options_from(build_parser().parse_args(base + ["--glb-normals"])).glb_normals is True
