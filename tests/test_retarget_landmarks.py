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


def test_eyelid_offsets_keep_the_lids_and_drop_the_head(setup):
    """A head translation moves every landmark; on top, the upper lid 159 moves down 2 mm. The
    eyelid offsets carry it on 159 (measured where lid controllers sit: 70 % of the way from the
    margin landmark to its skin neighbour 27, which stays) and nearly nothing on the other lids
    (the head motion cancels against the eye corners), with no component along the camera axis."""
    from vfa.retarget.controllers import EYE_CORNERS, LID_INSET, eyelid_landmarks
    from vfa.retarget.landmarks import EyelidDriver

    mesh, cam, ctrl, rt = setup
    head = np.array([0.004, -0.003, 0.0])
    lid = np.zeros((len(ctrl), 3))
    lid[159] = (0.0, -0.002, 0.0)  # world y is up: the lid closes
    shifts = {0: np.zeros(3), 1: head + lid}
    eyes = EyelidDriver(rt, detector=scripted_detector(ctrl, cam, shifts), region=0.0)
    assert eyes.mask.sum() == len(eyelid_landmarks()) and eyes.stats["eyelid_controllers"] == eyes.mask.sum()
    off0, m0 = eyes.offsets(frame(0))
    assert np.abs(off0).max() == 0 and m0.sum() == eyes.mask.sum()
    off, mask = eyes.offsets(frame(1))
    np.testing.assert_allclose(off[159], (1 - LID_INSET) * lid[159], atol=2e-4)
    others = mask.copy()
    others[159] = False
    assert np.abs(off[others]).max() < 2e-4 and not off[~mask].any()
    cam_axis = off @ cam.R.T  # back to camera axes
    np.testing.assert_allclose(cam_axis[:, 2], 0.0, atol=1e-12)
    assert eyes.offsets(frame(255)) is None and eyes.stats["frames_without_face"] == 1
    # region=1: also every controller within one eye width of an eye's centre (avatar render pixels)
    wide = EyelidDriver(rt, detector=scripted_detector(ctrl, cam, shifts), region=1.0)
    uv = cam.project(ctrl.points)[:, :2]
    near = np.zeros(len(ctrl), bool)
    for a, b in EYE_CORNERS:
        near |= np.linalg.norm(uv - (uv[a] + uv[b]) / 2, axis=1) < np.linalg.norm(uv[a] - uv[b])
    np.testing.assert_array_equal(wide.mask, near | eyes.mask)
    assert wide.mask.sum() > eyes.mask.sum()


def test_offsets_move_their_controllers_in_the_blend(setup):
    """deform_cleaned with offsets = the flow's deformation plus the blend of those offsets."""
    from vfa.geometry.skinning import blend

    mesh, cam, ctrl, rt = setup
    flow, depth = oracle_flow(mesh.vertices, mesh, cam)
    rt.reset()
    still = rt.deform_cleaned(flow, depth)
    off = np.zeros((len(ctrl), 3))
    mask = np.zeros(len(ctrl), bool)
    mask[[159, 145]] = True
    off[159], off[145] = (0.0, -0.002, 0.0), (0.001, 0.0, 0.0)
    rt.reset()
    moved = rt.deform_cleaned(flow, depth, offsets=(off, mask))
    valid = rt.trackable.copy()
    ref, _ = blend(mesh.vertices, rt.skin, np.where(valid[:, None], off, 0.0), valid)
    np.testing.assert_allclose(moved - still, ref - mesh.vertices, atol=1e-6)
    assert np.abs(moved - still).max() > 1e-3
    with pytest.raises(ValueError, match="offsets should be"):
        rt.deform_cleaned(flow, depth, offsets=(off[:3], mask))


def test_offsets_one_euro_filters_the_offsets_alone(setup):
    """offsets_one_euro: the offsets blended are the One-Euro filter of the given ones (the first
    frame passes through), on top of the unchanged flow deformation."""
    from vfa.geometry.skinning import blend
    from vfa.retarget.filters import OneEuro

    mesh, cam, ctrl, rt = setup
    flow, depth = oracle_flow(mesh.vertices, mesh, cam)
    rt.reset()
    still = rt.deform_cleaned(flow, depth)
    mask = np.zeros(len(ctrl), bool)
    mask[[159, 145]] = True
    offs = []
    for a in (0.0, 0.002, 0.002, 0.0005):
        off = np.zeros((len(ctrl), 3))
        off[159], off[145] = (0.0, -a, 0.0), (a / 2, 0.0, 0.0)
        offs.append(off)
    rt.offsets_one_euro = (1.0, 50.0)
    rt.reset()
    ref_filter = OneEuro(rt.fps, 1.0, 50.0)
    valid = rt.trackable.copy()
    on = valid & mask
    lagged = False
    for off in offs:
        moved = rt.deform_cleaned(flow, depth, offsets=(off, mask))
        f = np.where(on[:, None], ref_filter(np.where(on[:, None], off, 0.0), on), 0.0)
        ref, _ = blend(mesh.vertices, rt.skin, f, valid)
        np.testing.assert_allclose(moved - still, ref - mesh.vertices, atol=1e-6)
        lagged |= np.abs(f - np.where(on[:, None], off, 0.0)).max() > 1e-4
    assert lagged  # the filter did something
    rt.offsets_one_euro = None
    rt.reset()
