"""Landmark baseline with a scripted detector (exact landmarks), against known motions."""

import warnings

import numpy as np
import pytest

from vfa.evaluation.retarget_eval import oracle_flow
from vfa.geometry.camera import frame_mesh
from vfa.retarget.controllers import controllers_from_points
from vfa.retarget.landmarks import LandmarkRetargeter
from vfa.retarget.retarget import MeshRetargeter

from test_retarget import dome


@pytest.fixture(scope="module")
def setup():
    mesh = dome()
    cam = frame_mesh(mesh.vertices, 128, 128, front=(0, 0, 1))
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.05, 0.05, (478, 2))
    xy[33], xy[263] = (-0.03, 0.01), (0.03, 0.01)  # the eye corners used for scale
    pts = np.c_[xy, 0.03 * np.exp(-(xy**2).sum(1) / 0.004)]
    ctrl = controllers_from_points(mesh, pts, landmark=np.arange(478))
    rt = MeshRetargeter(mesh, cam, controllers=ctrl, cache_dir=None)
    return mesh, cam, ctrl, rt


def scripted_detector(ctrl, cam, shifts):
    """image[0, 0, 0] = frame id; landmarks = projections of the controllers moved by shifts[id];
    frame id 255 = no face."""
    def detect(img):
        i = int(img[0, 0, 0])
        if i == 255:
            return None
        uvz = cam.project(ctrl.points + shifts[i])
        return np.c_[uvz[:, :2], np.zeros(len(uvz))]
    return detect


def frame(i):
    img = np.zeros((128, 128, 3), np.uint8)
    img[0, 0, 0] = i
    return img


def test_depth_path_reproduces_a_translation(setup):
    mesh, cam, ctrl, rt = setup
    shifts = {0: np.zeros(3), 1: np.array([0.003, -0.002, 0.008])}
    lr = LandmarkRetargeter(rt, detector=scripted_detector(ctrl, cam, shifts))
    _, d0 = oracle_flow(mesh.vertices, mesh, cam)
    _, d1 = oracle_flow(mesh.vertices, mesh.with_vertices(mesh.vertices + shifts[1]), cam)
    lr.deform_cleaned(frame(0), d0, cam.K)
    out = lr.deform_cleaned(frame(1), d1, cam.K)
    err = np.linalg.norm(out - (mesh.vertices + shifts[1]), axis=1)
    assert np.median(err) < 5e-4  # depth read 8 mm nearer at the same pixels: sub-mm on the dome


def test_rgb_path_sees_image_plane_motion(setup):
    mesh, cam, ctrl, rt = setup
    shifts = {0: np.zeros(3), 1: np.array([0.004, 0.003, 0.0])}
    lr = LandmarkRetargeter(rt, detector=scripted_detector(ctrl, cam, shifts))
    lr.deform_cleaned(frame(0))
    out = lr.deform_cleaned(frame(1))
    disp = np.median(out - mesh.vertices, axis=0)
    assert np.allclose(disp[:2], shifts[1][:2], atol=4e-4)


def test_no_face_in_a_driving_frame_is_a_counted_fallback(setup):
    mesh, cam, ctrl, rt = setup
    shifts = {0: np.zeros(3), 1: np.array([0.004, 0.0, 0.0])}
    lr = LandmarkRetargeter(rt, detector=scripted_detector(ctrl, cam, shifts))
    lr.deform_cleaned(frame(0))
    a = lr.deform_cleaned(frame(1))
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        b = lr.deform_cleaned(frame(255))
    assert np.array_equal(a, b) and lr.stats == {"frames": 3, "frames_fallback": 1}
    out = lr.deform(frame(1))
    assert out.dtype == np.float32 and out.shape == mesh.source_vertices.shape


def test_needs_mediapipe_controllers(setup):
    mesh, cam, ctrl, _ = setup
    rt = MeshRetargeter(mesh, cam, controllers=controllers_from_points(mesh, ctrl.points[:20]), cache_dir=None)
    with pytest.raises(ValueError, match="MediaPipe"):
        LandmarkRetargeter(rt, detector=lambda img: None)
