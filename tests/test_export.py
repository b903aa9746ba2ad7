"""Exporters: .pc2, .glb (morph targets + weights animation), .npz, preview .mp4."""

import struct

import numpy as np
import pytest
import trimesh

from vfa.export.gltf import source_faces, write_glb
from vfa.export.npz import read_animation_npz, write_animation_npz
from vfa.export.pointcache import PC2Writer, read_pc2, write_pc2
from vfa.export.video import from_source_order, write_preview
from vfa.geometry.camera import frame_mesh
from vfa.geometry.mesh import Mesh


@pytest.fixture()
def mesh_and_frames():
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    V, F = s.vertices, s.faces
    # user's file: a duplicate of vertex 3 appended (welded by cleaning) and one stray vertex first
    Vu = np.concatenate([[[1.0, 2.0, 3.0]], V, V[3:4]])
    Fu = F + 1
    Fu[0] = [len(Vu) - 1, Fu[0, 1], Fu[0, 2]]  # a face using the duplicate
    mesh = Mesh.from_arrays(Vu, Fu)
    rng = np.random.default_rng(0)
    T = 4
    frames = (Vu[None] + 0.01 * rng.standard_normal((T,) + Vu.shape)).astype(np.float32)
    return mesh, frames


def test_pc2_layout_and_round_trip(tmp_path, mesh_and_frames):
    _, frames = mesh_and_frames
    path = tmp_path / "a.pc2"
    write_pc2(path, frames, start_frame=1, sample_rate=1)
    raw = path.read_bytes()
    magic, ver, n, start, rate, T = struct.unpack_from("<12siiffi", raw)
    assert (magic, ver, n, start, rate, T) == (b"POINTCACHE2\0", 1, frames.shape[1], 1.0, 1.0, 4)
    assert len(raw) == 32 + frames.size * 4
    back, hdr = read_pc2(path)
    assert np.array_equal(back, frames)


def test_pc2_is_atomic_on_error(tmp_path, mesh_and_frames):
    _, frames = mesh_and_frames
    path = tmp_path / "b.pc2"
    with pytest.raises(ValueError):
        with PC2Writer(path, frames.shape[1]) as w:
            w.write(frames[0])
            w.write(frames[1][:-1])  # wrong shape
    assert not path.exists() and list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="NaN"):
        with PC2Writer(path, frames.shape[1]) as w:
            w.write(np.full(frames[0].shape, np.nan))
    assert not path.exists()


def test_glb_is_valid_gltf_with_one_morph_target_per_frame(tmp_path, mesh_and_frames):
    pygltflib = pytest.importorskip("pygltflib")
    mesh, frames = mesh_and_frames
    path = tmp_path / "a.glb"
    write_glb(path, mesh, frames, fps=25)
    g = pygltflib.GLTF2().load(str(path))
    prim = g.meshes[0].primitives[0]
    assert len(prim.targets) == len(frames)
    anim = g.animations[0]
    assert anim.channels[0].target.path == "weights" and anim.channels[0].target.node == 0
    blob = g.binary_blob()

    def read(acc_i, dtype, width):
        acc = g.accessors[acc_i]
        view = g.bufferViews[acc.bufferView]
        a = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=view.byteOffset + (acc.byteOffset or 0))
        return a.reshape(acc.count, width) if width > 1 else a

    base = read(prim.attributes.POSITION, "<f4", 3)
    assert np.allclose(base, mesh.source_vertices)  # user's order, including stray and duplicate
    for t, tgt in enumerate(prim.targets):
        d = read(tgt["POSITION"] if isinstance(tgt, dict) else tgt.POSITION, "<f4", 3)
        assert np.allclose(base + d, frames[t], atol=1e-6)
        acc = g.accessors[tgt["POSITION"] if isinstance(tgt, dict) else tgt.POSITION]
        assert np.allclose(acc.min, d.min(0)) and np.allclose(acc.max, d.max(0))
    times = read(anim.samplers[0].input, "<f4", 1)
    assert np.allclose(times, np.arange(4) / 25)
    w = read(anim.samplers[0].output, "<f4", 1).reshape(4, 4)
    assert np.array_equal(w, np.eye(4))
    idx = read(prim.indices, "<u4", 1).reshape(-1, 3)
    assert np.array_equal(idx, source_faces(mesh))
    # same triangles as the cleaned mesh, through the user's indices
    assert np.allclose(mesh.source_vertices[idx], mesh.vertices[mesh.faces])
    # trimesh reads it too
    scene = trimesh.load(str(path))
    geom = list(scene.geometry.values())[0]
    assert len(geom.faces) == len(mesh.faces)


def test_glb_rejects_bad_frames(tmp_path, mesh_and_frames):
    mesh, frames = mesh_and_frames
    with pytest.raises(ValueError, match="frames should be"):
        write_glb(tmp_path / "x.glb", mesh, frames[:, :-1], fps=25)
    bad = frames.copy()
    bad[2, 5, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        write_glb(tmp_path / "x.glb", mesh, bad, fps=25)
    assert not (tmp_path / "x.glb").exists()


def test_npz_round_trip(tmp_path, mesh_and_frames):
    mesh, frames = mesh_and_frames
    write_animation_npz(tmp_path / "a.npz", frames, source_faces(mesh), fps=30, fallback_frames=np.array([0]))
    z = read_animation_npz(tmp_path / "a.npz")
    assert np.array_equal(z["positions"], frames) and float(z["fps"]) == 30


def test_preview_video(tmp_path, mesh_and_frames):
    av = pytest.importorskip("av")
    mesh, frames = mesh_and_frames
    cam = frame_mesh(mesh.vertices, 64, 48, front=(0, 0, 1))
    path = tmp_path / "p.mp4"
    write_preview(path, mesh, frames, cam, fps=10)
    with av.open(str(path)) as c:
        got = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(got) == len(frames) and got[0].shape == (48, 64, 3)
    assert got[0].max() > 100  # the avatar is visible


def test_preview_has_moov_before_mdat(tmp_path, mesh_and_frames):
    """faststart: a browser over a plain HTTP server can seek it (the index comes first)."""
    from vfa.export.video import mp4_top_level_atoms

    mesh, frames = mesh_and_frames
    path = tmp_path / "p.mp4"
    write_preview(path, mesh, frames, frame_mesh(mesh.vertices, 32, 32, front=(0, 0, 1)), fps=10)
    atoms = mp4_top_level_atoms(path)
    assert "moov" in atoms and "mdat" in atoms, atoms
    assert atoms.index("moov") < atoms.index("mdat"), atoms


def test_from_source_order_inverts_to_source_order(mesh_and_frames):
    mesh, _ = mesh_and_frames
    X = np.random.default_rng(1).standard_normal((mesh.n_vertices, 3))
    assert np.allclose(from_source_order(mesh, mesh.to_source_order(X)), X)
