"""OBJ writer with shared vertices: load_mesh gives back the same vertices, order, UVs, texture."""

import numpy as np
import trimesh

from vfa.export.obj import write_obj
from vfa.geometry.camera import Camera
from vfa.geometry.mesh import Mesh, load_mesh
from vfa.geometry.render import render


def test_round_trip_keeps_vertex_order_and_texture(tmp_path):
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    rng = np.random.default_rng(0)
    V = s.vertices[rng.permutation(len(s.vertices))]  # an arbitrary user order
    F = np.array([[np.nonzero((V == s.vertices[i]).all(1))[0][0] for i in f] for f in s.faces])
    corner_uv = rng.uniform(0.1, 0.9, (len(F), 3, 2))  # per-corner: every corner its own uv
    tex = rng.integers(0, 255, (16, 16, 3)).astype(np.uint8)
    write_obj(tmp_path / "m.obj", V, F, corner_uv, tex)
    m = load_mesh(tmp_path / "m.obj")
    assert m.n_vertices == len(V) and len(m.source_vertices) == len(V)
    np.testing.assert_allclose(m.source_vertices, V, atol=1e-8)
    np.testing.assert_array_equal(m.source_index, np.arange(len(V)))
    np.testing.assert_array_equal(m.texture, tex)
    np.testing.assert_allclose(m.corner_uv, corner_uv, atol=1e-6)
    cam = Camera.from_fov(30, 48, 48, t=[0, 0, 0.5])
    a = render(Mesh.from_arrays(V, F, corner_uv=corner_uv, texture=tex), cam).color
    np.testing.assert_array_equal(render(m, cam).color, a)


def test_untextured(tmp_path):
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    write_obj(tmp_path / "t.obj", V, [[0, 1, 2]])
    m = load_mesh(tmp_path / "t.obj")
    np.testing.assert_allclose(m.vertices, V)
    assert not (tmp_path / "t.mtl").exists()


def test_streaming_npz_reads_back(tmp_path):
    from vfa.export.npz import FrameStore, write_npz_streaming

    store = FrameStore(tmp_path / "scratch", (5, 3))
    frames = np.random.default_rng(1).normal(size=(130, 5, 3)).astype(np.float32)
    for f in frames:
        store.append(f)
    write_npz_streaming(tmp_path / "a.npz", "positions", store, faces=np.arange(6).reshape(2, 3))
    np.testing.assert_array_equal(store.read(10, 20), frames[10:20])
    m = store.mapped(200)
    assert m.shape == frames.shape and not m.flags.writeable
    np.testing.assert_array_equal(m, frames)
    del m
    store.close()
    data = np.load(tmp_path / "a.npz")
    np.testing.assert_array_equal(data["positions"], frames)
    np.testing.assert_array_equal(data["faces"], np.arange(6).reshape(2, 3))
    assert not (tmp_path / "scratch").exists()
