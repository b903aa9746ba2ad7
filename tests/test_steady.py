"""Steadied driving frames (vfa.data.steady) against slow, obviously-right references."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vfa.data.steady import DrivingSteadier, warp_rgbd_rigid

K = np.array([[90.0, 0, 23.5], [0, 90.0, 23.5], [0, 0, 1]])  # a 48 px crop
NORMAL, D0 = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0]), 0.55
CENTRE = np.array([0.0, 0.0, 0.55])  # the head turns about a point on the face
SKULL = CENTRE + np.random.default_rng(0).normal(scale=0.03, size=(20, 3))


def _motion(deg=(6, -2, 1), move=(0.004, -0.002, -0.03)):
    """A turn about CENTRE and a move of it: ``(R, t)`` with ``X -> R X + t``."""
    R = Rotation.from_euler("yxz", deg, degrees=True).as_matrix()
    c = SKULL.mean(0)
    return R, c + np.asarray(move, float) - R @ c


def _plane_render(K, n, d0, R=None, t=None, size=48):
    """Ray-traced color and depth of the textured plane ``n . X = d0`` (reference pose) moved by
    ``X -> R X + t``: each pixel's ray meets the moved plane; the texture is a smooth function of
    the point taken back to the reference pose."""
    R = np.eye(3) if R is None else R
    t = np.zeros(3) if t is None else t
    v, u = np.mgrid[0:size, 0:size].astype(float)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    nm, dm = R @ n, d0 + (R @ n) @ t  # the moved plane: (R n) . Y = d0 + (R n) . t
    lam = dm / (rays @ nm)
    Y = rays * lam[..., None]
    X = (Y - t) @ R  # back in the reference pose
    color = np.stack([127 + 100 * np.sin(60 * X[..., 0] + 40 * X[..., 1] + p) for p in (0, 1, 2)], -1)
    return color.round().astype(np.uint8), Y[..., 2].astype(np.float32)


def test_rigid_steadying_shows_a_moved_plane_as_in_the_reference_frame():
    ref_c, ref_d = _plane_render(K, NORMAL, D0)
    R, t = _motion()  # 6 degrees of yaw, 3 cm nearer the camera
    cur_c, cur_d = _plane_render(K, NORMAL, D0, R, t)
    assert np.abs(cur_c.astype(float) - ref_c).mean() > 20  # the motion shows
    got_c, got_d = warp_rgbd_rigid(cur_c, cur_d, K, R, t, ref_d)
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(got_d[inner] - ref_d[inner]).max() < 2e-3  # nearest-pixel depth, moved back
    assert np.abs(got_c[inner].astype(float) - ref_c[inner]).max() <= 12  # bilinear of a smooth texture
    assert np.abs(got_c[inner].astype(float) - ref_c[inner]).mean() < 2
    # background: a pixel whose moved ray finds no depth stays background
    hole = cur_d.copy()
    hole[:, :10] = 0
    _, got_d = warp_rgbd_rigid(cur_c, hole, K, R, t, ref_d)
    assert (got_d == 0).any() and set(np.unique(got_d[got_d <= 0])) == {0.0}


def test_steadier_undoes_the_measured_motion_and_leaves_a_still_head_untouched():
    ref_c, ref_d = _plane_render(K, NORMAL, D0)
    R, t = _motion()
    cur_c, cur_d = _plane_render(K, NORMAL, D0, R, t)
    st = DrivingSteadier(dead_band=(0, 0), max_turn_deg=None)
    c0, d0 = st(ref_c, ref_d, K, (np.eye(3), np.zeros(3)), SKULL)
    assert c0 is ref_c and d0 is ref_d  # the reference frame comes back as it came
    got_c, got_d = st(cur_c, cur_d, K, (R, t), SKULL)
    want_c, want_d = warp_rgbd_rigid(cur_c, cur_d, K, R, t, ref_d)
    assert np.array_equal(got_c, want_c) and np.array_equal(got_d, want_d)
    assert st.stats == {"frames": 2, "frames_unsteadied": 0, "frames_steadied": 1, "frames_turn_capped": 0}
    # a turn beyond max_turn_deg is undone only up to it, about the same axis (the move in full)
    capped = DrivingSteadier(dead_band=(0, 0), max_turn_deg=4.0)
    capped(ref_c, ref_d, K, (np.eye(3), np.zeros(3)), SKULL)
    R30, t30 = _motion(deg=(30, 0, 0), move=(0.002, 0, -0.01))
    got_c, got_d = capped(cur_c, cur_d, K, (R30, t30), SKULL)
    R4, t4 = _motion(deg=(4, 0, 0), move=(0.002, 0, -0.01))
    want_c, want_d = warp_rgbd_rigid(cur_c, cur_d, K, R4, t4, ref_d)
    assert np.array_equal(got_c, want_c) and np.abs(got_d - want_d).max() < 1e-6
    assert capped.stats["frames_turn_capped"] == 1
    # with the default dead band (0.1 degrees, 2 mm) a still head measured a little off is not resampled
    st2 = DrivingSteadier()
    st2(ref_c, ref_d, K, (np.eye(3), np.zeros(3)), SKULL)
    c1, d1 = st2(ref_c, ref_d, K, _motion(deg=(0.06, 0.03, 0), move=(0.001, 0, 0.001)), SKULL)
    assert c1 is ref_c and d1 is ref_d
    # no motion measured (no face), no reference points, no depth: unchanged, counted
    for args in ((cur_d, None, SKULL), (cur_d, (R, t), None), (None, (R, t), SKULL)):
        c2, _ = st2(cur_c, args[0], K, args[1], args[2])
        assert c2 is cur_c
    assert st2.stats["frames_unsteadied"] == 3


def test_steadier_dead_band_is_a_backlash():
    ref_c, ref_d = _plane_render(K, NORMAL, D0)
    st = DrivingSteadier(dead_band=(0.5, 0.002))
    st(ref_c, ref_d, K, (np.eye(3), np.zeros(3)), SKULL)
    for x_mm, held_mm in ((1.5, 0.0), (6.0, 4.0), (5.0, 4.0), (1.0, 3.0)):
        st(ref_c, ref_d, K, _motion(deg=(0, 0, 0), move=(x_mm / 1e3, 0, 0)), SKULL)
        assert st._held[1] == pytest.approx([held_mm / 1e3, 0, 0], abs=1e-12)
    for yaw, held in ((0.4, 0.0), (2.0, 1.5), (1.8, 1.5), (0.5, 1.0)):
        st(ref_c, ref_d, K, _motion(deg=(yaw, 0, 0), move=(0, 0, 0)), SKULL)
        assert np.degrees(np.linalg.norm(st._held[0])) == pytest.approx(held, abs=1e-9)


def test_capped_motion_turns_about_the_centre_by_at_most_the_cap():
    from vfa.data.steady import capped_motion

    axis = np.array([0.3, -0.8, 0.2]) / np.linalg.norm([0.3, -0.8, 0.2])
    c, move = np.array([0.01, -0.02, 0.5]), np.array([0.004, 0.001, -0.03])
    R, t, capped = capped_motion(np.radians(30) * axis, move, c, np.radians(10))
    assert capped
    got = Rotation.from_matrix(R).as_rotvec()
    np.testing.assert_allclose(got, np.radians(10) * axis, atol=1e-12)  # same axis, 10 degrees
    np.testing.assert_allclose(R @ c + t, c + move, atol=1e-12)  # the centre moves in full
    R2, t2, capped = capped_motion(np.radians(4) * axis, move, c, np.radians(10))
    assert not capped
    np.testing.assert_allclose(R2, Rotation.from_rotvec(np.radians(4) * axis).as_matrix(), atol=1e-12)
    assert not capped_motion(np.radians(30) * axis, move, c, None)[2]


def test_clip_head_motion_recovers_a_known_rigid_motion(tmp_path):
    """Skull points moved by a known turn and shift, written as ground truth and as a prepared
    capture's face mesh: the motion between the frames comes back."""
    from vfa.data.correspondence import ClipHeadMotion
    from vfa.retarget.rigid import STABLE_LANDMARKS

    rng = np.random.default_rng(2)
    P = CENTRE + rng.normal(scale=0.04, size=(468, 3))
    R, t = _motion(deg=(8, -3, 2), move=(0.01, 0.005, -0.02))
    world_R = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # camera: world turned over
    world_t = np.array([0.0, 0.0, 0.6])
    # ground truth holds world positions: X_cam = world_R X + world_t
    to_world = lambda X: (X - world_t) @ world_R
    np.savez(tmp_path / "gt.npz", vertices=np.stack([to_world(P), to_world(P @ R.T + t)]),
             landmark_vertex_ids=np.arange(468, dtype=np.int32), camera_R=world_R, camera_t=world_t)
    rotvec, move, c = ClipHeadMotion.from_gt(tmp_path / "gt.npz")(0, 1)
    skull = P[list(STABLE_LANDMARKS)]
    np.testing.assert_allclose(c, skull.mean(0), atol=1e-12)
    np.testing.assert_allclose(rotvec, Rotation.from_matrix(R).as_rotvec(), atol=1e-9)
    np.testing.assert_allclose(move, skull.mean(0) @ R.T + t - skull.mean(0), atol=1e-9)
    # a flat face mesh in pixels shifted by (3, -2) px is the head moving by that much at its depth
    from vfa.data.pseudo_depth import landmarks_to_camera

    Kf = np.array([[120.0, 0, 63.5], [0, 120.0, 63.5], [0, 0, 1]])
    lm = np.concatenate([rng.uniform(30, 98, (468, 2)), np.zeros((468, 1))], 1)
    lm[234, :2], lm[454, :2] = (34, 64), (94, 64)
    np.savez(tmp_path / "lm.npz", landmarks=np.stack([lm, lm + [3.0, -2.0, 0]]).astype(np.float32))
    rotvec, move, c = ClipHeadMotion.from_landmarks(tmp_path / "lm.npz", Kf)(0, 1)
    cam = landmarks_to_camera(lm.astype(np.float32) - [0.5, 0.5, 0], Kf)[list(STABLE_LANDMARKS)]
    assert np.abs(rotvec).max() < 1e-7  # float32 pixels
    np.testing.assert_allclose(move, [3 / 120 * cam[0, 2], -2 / 120 * cam[0, 2], 0], atol=1e-7)
    with pytest.raises(ValueError, match="gt.npz: ground truth lacks"):
        np.savez(tmp_path / "gt.npz", vertices=np.zeros((2, 468, 3)))
        ClipHeadMotion.from_gt(tmp_path / "gt.npz")


def test_clip_head_motion_of_a_synthetic_clip_is_its_pose_change(tiny_world):
    """On a rendered clip (expressions on), the skull landmarks' motion is the ground-truth pose change
    (to the 1-2 mm that the brows drag the upper forehead by)."""
    from vfa.data.correspondence import ClipHeadMotion
    from vfa.synthetic.expressions import pose_matrix

    gt_path = next(tiny_world.glob("*/*/gt/*.npz"))
    motion = ClipHeadMotion.from_gt(gt_path)
    with np.load(gt_path) as g:
        pose, E = g["pose"], np.eye(4)
        E[:3, :3], E[:3, 3] = g["camera_R"], g["camera_t"]
    turned = 0
    for i, j in ((0, 7), (2, 5), (6, 1)):
        rotvec, move, c = motion(i, j)
        M = E @ pose_matrix(pose[j]) @ np.linalg.inv(pose_matrix(pose[i])) @ np.linalg.inv(E)
        truth = Rotation.from_matrix(M[:3, :3]).as_rotvec()
        assert np.degrees(np.linalg.norm(rotvec - truth)) < 0.3
        true_move = M[:3, :3] @ c + M[:3, 3] - c
        assert np.linalg.norm(move - true_move) < min(2e-3, 0.25 * np.linalg.norm(true_move))
        turned = max(turned, np.degrees(np.linalg.norm(truth)))
    assert turned > 1  # the clip's head does move


def test_steadied_pairs_show_the_driving_expression_in_the_source_pose(tiny_world):
    """``PairDataset(steady_pairs=1)``: the driving frame's flow target is the flow of its mesh moved
    back onto the source's head pose (within a fraction of a pixel), its pose code the source's;
    ``steady_pairs`` that never fires leaves every item as it was (the same draws)."""
    import torch

    from vfa.data import layout
    from vfa.data.correspondence import correspondence_flow
    from vfa.data.datasets import PairDataset
    from vfa.geometry.camera import Camera

    kw = dict(pairs_per_clip=8, flow_targets=True, motion_targets=True, seed=4)
    ds = PairDataset(tiny_world, 64, augment=False, steady_pairs=1.0, **kw)
    g = np.load(ds.clips[0].ref.gt_path)
    cam = Camera(g["camera_K"], 64, 64, R=g["camera_R"], t=g["camera_t"])
    epe, moved = [], []
    for n in range(len(ds)):
        item = ds[n]
        i, j = item["frames"].tolist()
        assert item["steadied"].item() is (i != j)
        if i == j:
            continue
        torch.testing.assert_close(item["motion"][1, -6:], item["motion"][0, -6:])
        R, t, _ = ds._steadying(0, i, j, layout.read_frames(ds.clips[0].ref, [i])[0].depth)
        Vc = g["vertices"][j] @ g["camera_R"].T + g["camera_t"]  # driving mesh, camera frame
        back = ((Vc - t) @ R - g["camera_t"]) @ g["camera_R"]  # moved back, in the world
        truth, ok = correspondence_flow(g["vertices"][i], back, g["faces"].astype(np.int64), cam, 0.003)
        flow, valid = item["flow"].numpy(), item["flow_valid"].numpy()
        both = valid & ok
        assert both.sum() > 0.9 * valid.sum() > 0
        epe.append(np.linalg.norm(flow[both] - truth[both], axis=-1).mean() * 32)  # grid units -> px
        plain, plain_ok = ds.target_flow(0, i, j)[:2]
        moved.append(np.linalg.norm(plain[plain_ok & ok] - truth[plain_ok & ok], axis=-1).mean() * 32)
    assert np.mean(epe) < 0.3 and np.mean(moved) > 2 * np.mean(epe)
    # a probability that never fires: the same items as without the option (flip, jitter, frames)
    a = PairDataset(tiny_world, 64, steady_pairs=1e-12, **kw)
    b = PairDataset(tiny_world, 64, **kw)
    for n in range(4):
        x, y = a[n], b[n]
        assert x.pop("steadied").item() is False
        assert x.keys() == y.keys()
        for key in x:
            torch.testing.assert_close(torch.as_tensor(x[key]), torch.as_tensor(y[key]))
