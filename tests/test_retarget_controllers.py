"""Controllers from MediaPipe on a render of a synthetic head; no-face error; landmark files."""

import json

import numpy as np
import pytest
import trimesh

from vfa.errors import InputError
from vfa.geometry.camera import frame_mesh
from vfa.geometry.mesh import Mesh
from vfa.retarget.controllers import (LOWER_LIDS, UPPER_LIDS, Controllers, _crowding, controllers_from_file,
                                      eyelid_landmarks, find_controllers, lip_landmarks)


@pytest.fixture(scope="module")
def head():
    world = pytest.importorskip("vfa.synthetic.world")
    h = world.template_head("astronaut", 3000)
    return h, h.mesh(), h.camera(256)


def test_controllers_on_synthetic_head(head):
    h, mesh, cam = head
    ctrl, rep = find_controllers(mesh, cam, return_report=True)
    assert rep["landmarks"] == 478
    assert rep["kept"] == len(ctrl) and 60 < len(ctrl) < 478
    assert rep["off_surface"] + rep["depth_discontinuity"] + rep["crowded"] + rep["kept"] == 478
    # surface points really are on their triangles
    P = np.einsum("kc,kcd->kd", ctrl.bary, mesh.vertices[mesh.faces[ctrl.tri]])
    assert np.allclose(P, ctrl.points) and np.all(ctrl.bary >= -1e-9)
    # vertex i of the synthetic face is landmark i: a detected landmark lands near its vertex
    face = ctrl.landmark < 468
    d = np.linalg.norm(ctrl.points[face] - mesh.vertices[ctrl.landmark[face]], axis=1)
    assert np.median(d) < 0.004  # MediaPipe on a render of its own template: a few mm
    # crowding: no two kept controllers closer than 10 px unless on different lips or lids
    uv = cam.project(ctrl.points)[:, :2]
    D = np.linalg.norm(uv[:, None] - uv[None], axis=2) + np.eye(len(uv)) * 1e9
    lips = np.isin(ctrl.landmark, lip_landmarks())
    lids = np.isin(ctrl.landmark, eyelid_landmarks())
    close = D < 10 - 1e-6
    assert not close[~(lips | lids)][:, ~(lips | lids)].any()
    assert lips.sum() >= 8  # both lips keep controllers
    upper, lower = np.isin(ctrl.landmark, UPPER_LIDS), np.isin(ctrl.landmark, LOWER_LIDS)
    assert upper.sum() >= 4 and lower.sum() >= 4  # both lids of both eyes
    # and they sit on the lid skin, not on the eyeball behind the margin
    assert (mesh.faces[ctrl.tri[upper | lower]] < h.n_face_vertices).all()


def test_crowding_keeps_both_lips_of_a_closed_mouth():
    # upper-lip landmark 13 and lower-lip landmark 14 are 2 px apart; face landmark 1 too
    uv = np.array([[100.0, 100.0], [100.0, 102.0], [101.0, 101.0]])
    ids = np.array([13, 14, 1])
    kept = _crowding(uv, [0, 1, 2], ids, 10.0)
    assert kept == [0, 1]


def test_crowding_keeps_both_lids_of_an_eye():
    # upper-lid 159 and lower-lid 145 are 3 px apart (an eye nearly closed); iris 468 between them
    uv = np.array([[100.0, 100.0], [100.0, 103.0], [100.0, 101.5], [104.0, 100.0]])
    ids = np.array([159, 145, 468, 158])
    assert _crowding(uv, [0, 1, 2, 3], ids, 10.0) == [0, 1]  # 158: same lid as 159, 4 px away


def test_no_face_is_a_clear_error():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    mesh = Mesh.from_arrays(sphere.vertices, sphere.faces)
    cam = frame_mesh(mesh.vertices, 256, 256, front=(0, 0, 1))
    with pytest.raises(InputError, match="--yaw/--pitch.*--controllers"):
        find_controllers(mesh, cam)


def test_landmark_pixels_instead_of_mediapipe():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    mesh = Mesh.from_arrays(sphere.vertices, sphere.faces)
    cam = frame_mesh(mesh.vertices, 128, 128, front=(0, 0, 1))
    uv = np.array([[64.0, 64.0], [40.0, 64.0], [0.0, 0.0], [66.0, 64.0]])  # corner: background
    ctrl, rep = find_controllers(mesh, cam, landmarks_px=uv, return_report=True)
    assert rep["off_surface"] == 1 and rep["crowded"] == 1 and len(ctrl) == 2
    assert np.allclose(cam.project(ctrl.points)[:, :2], uv[:2], atol=1e-6)
    assert np.allclose(np.linalg.norm(ctrl.points, axis=1), 0.1, atol=0.003)


@pytest.mark.parametrize("fmt", ["npy", "txt", "json", "npz", "csv"])
def test_controllers_file_formats(tmp_path, fmt):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    mesh = Mesh.from_arrays(sphere.vertices, sphere.faces)
    P = np.array([[0.0, 0.0, 0.12], [0.12, 0.0, 0.0], [0.0, -0.09, 0.0]])
    path = tmp_path / f"c.{fmt}"
    if fmt == "npy":
        np.save(path, P)
    elif fmt == "txt":
        np.savetxt(path, P)
    elif fmt == "csv":
        np.savetxt(path, P, delimiter=",")
    elif fmt == "npz":
        np.savez(path, points=P)
    else:
        path.write_text(json.dumps({"points": P.tolist()}))
    ctrl = controllers_from_file(path, mesh)
    assert len(ctrl) == 3
    # snapped onto the surface along the radius
    assert np.allclose(ctrl.points / np.linalg.norm(ctrl.points, axis=1, keepdims=True),
                       P / np.linalg.norm(P, axis=1, keepdims=True), atol=0.02)
    # round trip
    ctrl.save(tmp_path / "saved.npz")
    back = Controllers.load(tmp_path / "saved.npz")
    assert np.array_equal(back.tri, ctrl.tri)


def test_controllers_file_errors(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2)
    mesh = Mesh.from_arrays(sphere.vertices, sphere.faces)
    bad = tmp_path / "c.txt"
    bad.write_text("1 2\n3 4\n")
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        controllers_from_file(bad, mesh)
    with pytest.raises(InputError, match="must be"):
        controllers_from_file(tmp_path / "c.xyz", mesh)
    with pytest.raises(InputError, match="cannot read"):
        controllers_from_file(tmp_path / "missing.npy", mesh)
    nan = tmp_path / "n.npy"
    np.save(nan, np.array([[0.0, np.nan, 1.0]]))
    with pytest.raises(InputError, match="NaN"):
        controllers_from_file(nan, mesh)
