"""Units and orientation of an avatar, detected not assumed (vfa.geometry.orientation), and the
pipeline writing the animation back in the file's own frame."""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import trimesh

from vfa.geometry.orientation import (AvatarFrame, detect_avatar_frame, detect_units, frame_rotation,
                                      to_internal_mesh)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_orientation import ORIENTATIONS, SCALES, measure, write_variant  # noqa: E402

DEMO = Path(__file__).resolve().parents[1] / "src" / "vfa" / "assets" / "demo" / "avatar.obj"


@pytest.fixture(scope="module")
def demo_mesh():
    from vfa.geometry.mesh import load_mesh

    if not DEMO.exists():
        pytest.skip("no bundled demo avatar")
    return load_mesh(DEMO)


def _moved(mesh, M, k=1.0):
    return replace(mesh, vertices=k * mesh.vertices @ M.T, source_vertices=k * mesh.source_vertices @ M.T)


def test_detect_units_one_rule():
    box = lambda s: np.array([[0, 0, 0], [s, 0.6 * s, 0.8 * s]])  # noqa: E731
    assert detect_units(box(0.22)) == ("m", 1.0)
    assert detect_units(box(0.06)) == ("m", 1.0) and detect_units(box(0.9)) == ("m", 1.0)
    assert detect_units(box(22.0)) == ("cm", 0.01)
    assert detect_units(box(220.0)) == ("mm", 0.001)
    assert detect_units(box(9.0)) == ("in", 0.0254)  # 9 in = 23 cm (9 cm would be a small face)
    assert detect_units(box(16.0)) == ("cm", 0.01)  # 16 cm, not 41 cm: the nearer to a head's 22 cm
    unit, s = detect_units(box(2.0))  # a normalised mesh: no unit makes it a head
    assert unit == "unknown" and s == pytest.approx(0.11)
    assert detect_units(box(220.0), units="cm") == ("cm", 0.01)
    with pytest.raises(ValueError, match="units must be one of"):
        detect_units(box(1.0), units="furlong")


def test_frame_rotation_and_round_trip():
    R = frame_rotation((0, -1, 0), (0, 0, 1))  # Blender: face -Y, up +Z
    np.testing.assert_allclose(R @ [0, -1, 0], [0, 0, 1])
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 1, 0])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # up is made perpendicular to front
    np.testing.assert_allclose(frame_rotation((0, 0, 1), (0, 1, 0.3)), np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match="parallel"):
        frame_rotation((0, 0, 1), (0, 0, 2))
    f = AvatarFrame(R=R, scale=0.001, units="mm")
    X = np.random.default_rng(0).normal(size=(50, 3)) * 100
    np.testing.assert_allclose(f.to_file(f.to_internal(X)), X, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(f.to_internal(X), (X @ R.T) * 0.001)  # against the definition
    ident = AvatarFrame()
    assert ident.is_identity and ident.to_file(X) is X


@pytest.mark.parametrize("name", list(ORIENTATIONS))
def test_orientation_detected_for_each_frame(demo_mesh, name):
    M = ORIENTATIONS[name]
    fr = detect_avatar_frame(_moved(demo_mesh, M, 1000.0))
    assert fr.orientation == "detected" and fr.units == "mm" and fr.scale == 0.001
    np.testing.assert_allclose(fr.R, M.T, atol=1e-9)  # internal = M^T @ file: the file's own frame undone
    assert fr.score > 0.8 and fr.candidates[0]["score"] == fr.score
    d = fr.to_dict()
    assert d["up_axis"] == {"y-up": "+Y", "z-up": "+Z", "camera": "-Y", "facing+x": "+Y", "roll90": "-X",
                            "roll180": "-Y"}[name]
    assert d["front_axis"] == {"y-up": "+Z", "z-up": "-Y", "camera": "-Z", "facing+x": "+X", "roll90": "+Z",
                               "roll180": "+Z"}[name]


def test_overrides(demo_mesh):
    zup = _moved(demo_mesh, ORIENTATIONS["z-up"])
    fr = detect_avatar_frame(zup, up=(0, 0, 1), front=(0, -1, 0))
    assert fr.orientation == "given" and fr.score is None
    np.testing.assert_allclose(fr.R, ORIENTATIONS["z-up"].T, atol=1e-12)
    fr = detect_avatar_frame(zup, front=(0, -1, 0))  # the issue's `--front 0,-1,0`: up detected
    np.testing.assert_allclose(fr.R, ORIENTATIONS["z-up"].T, atol=1e-9)
    fr = detect_avatar_frame(zup, up=(0, 0, 1))  # front detected
    np.testing.assert_allclose(fr.R, ORIENTATIONS["z-up"].T, atol=1e-9)
    # a wrong override is obeyed (the user's word), not second-guessed
    fr = detect_avatar_frame(zup, up=(0, 1, 0), front=(0, 0, 1))
    np.testing.assert_allclose(fr.R, np.eye(3))


def test_no_face_anywhere_assumes_the_convention():
    from vfa.geometry.mesh import Mesh

    s = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    fr = detect_avatar_frame(Mesh.from_arrays(s.vertices, s.faces))
    assert fr.orientation == "assumed" and fr.is_identity and fr.candidates == []
    assert "no face found" in fr.describe()


def test_to_internal_mesh_keeps_topology(demo_mesh):
    M = ORIENTATIONS["camera"]
    m = _moved(demo_mesh, M, 100.0)
    fr = detect_avatar_frame(m)
    inner = to_internal_mesh(m, fr)
    np.testing.assert_allclose(inner.vertices, demo_mesh.vertices, atol=1e-12)
    np.testing.assert_allclose(inner.source_vertices, demo_mesh.source_vertices, atol=1e-12)
    assert inner.faces is m.faces and np.array_equal(inner.source_index, m.source_index)


def test_animate_z_up_millimetre_avatar_in_its_own_frame(tmp_path):
    """The issue's reproductions 2 and 4 (Z-up crashed; millimetres animated worse): same motion,
    same retarget statistics, written in the file's units and axes, reported in the summary."""
    from vfa.cli import main

    if not DEMO.exists():
        pytest.skip("no bundled demo avatar")
    from vfa.commands.demo import demo_paths

    _, driving = demo_paths()
    runs = {}
    for name, M, k, extra in (("ref", np.eye(3), 1.0, []), ("zup-mm", ORIENTATIONS["z-up"], 1000.0, []),
                              ("zup-front", ORIENTATIONS["z-up"], 1.0, ["--front", "0,-1,0"])):
        d = tmp_path / name
        d.mkdir()
        write_variant(DEMO, d / "avatar.obj", M, k)
        rc = main(["animate", "--avatar", str(d / "avatar.obj"), "--driving", str(driving), "--out", str(d / "out"),
                   "--motion", "landmarks", "--max-frames", "5", "--no-preview", "--threads", "1", *extra])
        assert rc == 0
        summary = json.loads((d / "out" / "summary.json").read_text())
        P = np.load(d / "out" / "animation.npz")["positions"].astype(np.float64)
        rest = np.load(d / "out" / "animation.npz")["rest"].astype(np.float64)
        np.testing.assert_allclose(rest, k * np.loadtxt(
            [l for l in DEMO.read_text().splitlines() if l.startswith("v ")], usecols=(1, 2, 3)) @ M.T,
            rtol=1e-6, atol=1e-6 * k)  # rest in the file's frame
        runs[name] = (summary, (P / k) @ M)
    ref_summary, ref = runs["ref"]
    assert np.abs(ref - ref[:1]).max() > 1e-3  # it moved
    for name in ("zup-mm", "zup-front"):
        summary, back = runs[name]
        assert np.abs(back - ref).max() < 1e-6  # metres: under a micrometre
        assert summary["retarget"] == ref_summary["retarget"]
        f = summary["avatar_frame"]
        assert f["up_axis"] == "+Z" and f["front_axis"] == "-Y"
    assert runs["zup-mm"][0]["avatar_frame"]["units"] == "mm"
    assert runs["zup-mm"][0]["avatar_frame"]["orientation"] == "detected"


def test_render_reads_millimetres_like_animate(tmp_path, capsys):
    """`vfa render` used to refuse a millimetre mesh; now it reads its units as animate does."""
    from PIL import Image

    from vfa.cli import main

    ball = trimesh.creation.icosphere(subdivisions=3, radius=100.0)  # mm
    ball.export(tmp_path / "ball.ply")
    assert main(["render", str(tmp_path / "ball.ply"), "--out", str(tmp_path / "r"), "--size", "64"]) == 0
    assert "avatar in mm (x0.001 to metres, detected)" in capsys.readouterr().out
    meta = json.loads((tmp_path / "r" / "camera.json").read_text())
    assert meta["mesh_frame"]["units"] == "mm"
    np.testing.assert_allclose(np.array(meta["mesh_to_world"])[:3, :3], 0.001 * np.eye(3))
    depth = np.array(Image.open(tmp_path / "r" / "depth.png"))
    z = depth[depth > 0] * meta["depth_scale_m"]  # metres, of the ball 0.1 m in radius
    assert 0.0 < z.max() - z.min() < 0.1 + 1e-3


@pytest.mark.slow
def test_six_orientations_three_units_animate_to_the_same_motion(tmp_path):
    """The issue's acceptance figure: max difference after undoing the transform < 0.5 mm."""
    if not DEMO.exists():
        pytest.skip("no bundled demo avatar")
    rows = measure(frames=12, out=tmp_path)
    assert len(rows) == len(ORIENTATIONS) * len(SCALES)
    assert rows[0]["max_motion_mm"] > 1.0  # the reference does move
    for r in rows:
        assert r["frames"] == 12
        assert r["max_diff_mm"] < 0.5, r


@pytest.mark.parametrize("kind", ["remeshed", "stylised"])
def test_camera_frame_avatar_of_another_identity_is_upright(kind):
    """The issue's reproduction 3: camera-frame meshes (y down, facing -z) came out upside down, and
    for another identity MediaPipe found no face at all."""
    from vfa.synthetic.avatars import make_avatar

    a = make_avatar(kind, n_vertices=3000, seed=1) if kind == "remeshed" else make_avatar(kind, seed=1)
    mesh = a.head.mesh()
    M = ORIENTATIONS["camera"]
    fr = detect_avatar_frame(_moved(mesh, M))
    assert fr.orientation == "detected", fr.describe()
    np.testing.assert_allclose(fr.R, M.T, atol=1e-9)
