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
