"""Mesh loading and cleaning: formats, order map, cleaning steps, and every bad-input message."""

import subprocess
import sys

import numpy as np
import pytest
import trimesh
from PIL import Image

from vfa.errors import InputError
from vfa.geometry.mesh import Mesh, load_mesh


def _textured_sphere(tmp_path):
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    uv = np.c_[0.5 + np.arctan2(s.vertices[:, 0], s.vertices[:, 2]) / (2 * np.pi),
               0.5 + np.arcsin(np.clip(s.vertices[:, 1] / 0.1, -1, 1)) / np.pi]
    img = Image.fromarray((np.random.default_rng(0).uniform(0, 255, (32, 32, 3))).astype(np.uint8))
    s.visual = trimesh.visual.TextureVisuals(uv=uv, image=img)
    return s


@pytest.mark.parametrize("fmt", ["obj", "ply", "glb", "stl", "off"])
def test_formats_load_same_surface(tmp_path, fmt):
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    path = tmp_path / f"m.{fmt}"
    s.export(path)
    m = load_mesh(path)
    assert m.n_vertices == len(s.vertices) and len(m.faces) == len(s.faces)
    assert m.n_components == 1
    # same surface: every cleaned vertex is a sphere vertex
    d, _ = trimesh.proximity.ProximityQuery(s).vertex(m.vertices)
    assert d.max() < 1e-6
    # source order round trip: positions in the user's order reproduce the file's vertices
    np.testing.assert_allclose(m.to_source_order(m.vertices), m.source_vertices, atol=1e-6)


def test_textured_obj_keeps_file_vertex_order_and_uvs(tmp_path):
    s = _textured_sphere(tmp_path)
    s.export(tmp_path / "s.obj")
    m = load_mesh(tmp_path / "s.obj")
    assert m.texture is not None and m.texture.shape == (32, 32, 3)
    assert m.corner_uv.shape == (len(m.faces), 3, 2)
    v_lines = [l.split()[1:4] for l in (tmp_path / "s.obj").read_text().splitlines() if l.startswith("v ")]
    src = np.array(v_lines, dtype=float)
    np.testing.assert_array_equal(m.source_vertices, src)
    np.testing.assert_allclose(m.to_source_order(m.vertices), src, atol=1e-12)
    # moving cleaned vertex k moves exactly the source vertices mapped to it
    moved = m.vertices.copy()
    moved[5] += 1.0
    out = m.to_source_order(moved)
    changed = np.nonzero(np.abs(out - src).max(axis=1) > 0.5)[0]
    np.testing.assert_array_equal(changed, np.nonzero(m.source_index == 5)[0])


def test_cleaning_quads_duplicates_degenerates_unreferenced():
    # two quads sharing an edge, with the shared edge duplicated; one degenerate triangle as a quad
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],  # quad A
                  [1, 0, 0], [2, 0, 0], [2, 1, 0], [1, 1, 0],  # quad B (dups of 1 and 2)
                  [9, 9, 9]], dtype=float)  # unreferenced
    F = np.array([[0, 1, 2, 3], [4, 5, 6, 7], [0, 0, 1, 1]])
    m = Mesh.from_arrays(V, F)
    assert m.n_vertices == 6
    assert len(m.faces) == 4  # 2 quads -> 4 triangles; the degenerate quad's triangles dropped
    np.testing.assert_array_equal(m.source_index, [0, 1, 2, 3, 1, 4, 5, 2, -1])
    out = m.to_source_order(m.vertices + 1)
    np.testing.assert_allclose(out[:8], V[:8] + 1)
    np.testing.assert_allclose(out[8], V[8])  # dropped vertex keeps its position
    # the kept faces are the right ones (area 2 in total, all facing +z)
    tri = m.vertices[m.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert n[:, 2].min() > 0 and 0.5 * n[:, 2].sum() == pytest.approx(2.0)


def test_zero_area_faces_dropped_and_components_counted():
    a = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    b = trimesh.creation.icosphere(subdivisions=1, radius=0.05)
    V = np.concatenate([a.vertices, b.vertices + [0.5, 0, 0], [[0, 0, 0], [1, 0, 0], [2, 0, 0]]])
    F = np.concatenate([a.faces, b.faces + len(a.vertices), [[len(V) - 3, len(V) - 2, len(V) - 1]]])
    m = Mesh.from_arrays(V, F)
    assert len(m.faces) == len(a.faces) + len(b.faces)
    assert m.n_components == 2
    labels = m.component_labels
    assert (labels == 0).sum() == len(a.vertices)  # label 0 = the largest component


def test_vertex_colors_kept(tmp_path):
    s = trimesh.creation.icosphere(subdivisions=1)
    s.visual.vertex_colors = np.c_[np.arange(len(s.vertices)) % 256, np.full(len(s.vertices), 7),
                                   np.full(len(s.vertices), 200), np.full(len(s.vertices), 255)]
    s.export(tmp_path / "c.ply")
    m = load_mesh(tmp_path / "c.ply")
    np.testing.assert_array_equal(m.vertex_colors[:, 1], 7)
    np.testing.assert_array_equal(m.to_source_order(m.vertex_colors.astype(float))[:, 0],
                                  np.arange(len(s.vertices)) % 256)


def test_glb_scene_with_transforms(tmp_path):
    a = trimesh.creation.box()
    scene = trimesh.Scene()
    scene.add_geometry(a, transform=trimesh.transformations.translation_matrix([5, 0, 0]))
    scene.add_geometry(a, transform=trimesh.transformations.translation_matrix([-5, 0, 0]))
    scene.export(tmp_path / "s.glb")
    m = load_mesh(tmp_path / "s.glb")
    assert m.n_components == 2
    np.testing.assert_allclose(sorted({round(x) for x in m.vertices[:, 0]}), [-6, -4, 4, 6], atol=1e-6)


BAD_FILES = {
    "missing.obj": (None, "no such file"),
    "empty.obj": (b"", "the file is empty"),
    "garbage.obj": (b"hello world\x00\x01 not a mesh", "no mesh geometry"),
    "garbage.glb": (b"garbage", "not a readable GLB"),
    "nan.obj": (b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", "NaN or infinite"),
    "inf.ply": (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                b"0 0 0\n1 0 inf\n0 1 0\n3 0 1 2\n", "NaN or infinite"),
    "range.obj": (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n", "out of range"),
    "range.off": (b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n", "outside the range"),
    "cloud.ply": (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                  b"property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n", "point cloud"),
    "flat.obj": (b"v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "degenerate"),
    "mesh.xyz": (b"0 0 0\n", "unsupported mesh format"),
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_input_raises_named_error(tmp_path, name):
    content, expected = BAD_FILES[name]
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(InputError) as info:
        load_mesh(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and expected in msg and "\n" not in msg


@pytest.mark.parametrize("name", ["missing.obj", "nan.obj", "cloud.ply", "range.obj"])
def test_bad_input_cli_exit_2_one_line_no_output(tmp_path, name):
    content, expected = BAD_FILES[name]
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "vfa.cli", "render", str(path), "--out", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vfa: error: ") and expected in lines[0]
    assert "Traceback" not in proc.stderr
    assert not out.exists() or not any(out.iterdir())


def test_from_arrays_validation_messages():
    with pytest.raises(InputError, match="vertices should be"):
        Mesh.from_arrays(np.zeros((3, 2)), [[0, 1, 2]])
    with pytest.raises(InputError, match="faces should be"):
        Mesh.from_arrays(np.eye(3), [[0, 1]])
    with pytest.raises(InputError, match="out of range"):
        Mesh.from_arrays(np.eye(3), [[0, 1, -1]])
    with pytest.raises(InputError, match="no faces"):
        Mesh.from_arrays(np.eye(3), np.zeros((0, 3), int))


@pytest.fixture
def no_charset_normalizer(monkeypatch):
    """As on a fresh install: charset_normalizer is no dependency of ours (trimesh falls back to it)."""
    monkeypatch.setitem(sys.modules, "charset_normalizer", None)
    with pytest.raises(ImportError):
        import charset_normalizer  # noqa: F401


@pytest.mark.parametrize("encoding", ["latin-1", "cp1252", "utf-8-sig", "utf-16"])
def test_text_meshes_in_any_common_encoding(tmp_path, encoding, no_charset_normalizer):
    """A valid OBJ/OFF with a non-UTF-8 comment loads (trimesh alone would need charset_normalizer)."""
    s = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    for fmt in ("obj", "off"):
        text = s.export(file_type=fmt)
        comment = "# Modellé par José, café ° ± £\n" if encoding != "cp1252" else "# Bjørn’s “head” – 3 €\n"
        data = (comment + text).encode(encoding)
        if encoding in ("latin-1", "cp1252"):
            with pytest.raises(UnicodeDecodeError):
                data.decode("utf-8")
        path = tmp_path / f"m-{encoding}.{fmt}"
        path.write_bytes(data)
        m = load_mesh(path)
        assert m.n_vertices == len(s.vertices) and len(m.faces) == len(s.faces)
        np.testing.assert_allclose(m.to_source_order(m.vertices), m.source_vertices, atol=1e-9)
        d, _ = trimesh.proximity.ProximityQuery(s).vertex(m.vertices)
        assert d.max() < 1e-6


def test_textured_obj_with_latin1_material_loads_its_texture(tmp_path, no_charset_normalizer):
    s = _textured_sphere(tmp_path)
    s.export(tmp_path / "s.obj")
    obj, mtl = tmp_path / "s.obj", next(tmp_path.glob("*.mtl"))
    obj.write_bytes("# tête\n".encode("latin-1") + obj.read_bytes())
    mtl.write_bytes("# matériau\n".encode("latin-1") + mtl.read_bytes())
    m = load_mesh(obj)
    assert m.texture is not None and m.texture.shape == (32, 32, 3)
    assert m.corner_uv.shape == (len(m.faces), 3, 2)


def test_text_as_utf8():
    from vfa.geometry.mesh import text_as_utf8

    assert text_as_utf8(b"v 1 2 3\n") == (b"v 1 2 3\n", "utf-8")
    assert text_as_utf8("é".encode("latin-1")) == ("é".encode(), "cp1252")
    assert text_as_utf8(b"\x81\x8d") == ("\x81\x8d".encode(), "latin-1")  # undefined in cp1252
    assert text_as_utf8("v é".encode("utf-16")) == ("v é".encode(), "utf-16")
