"""Controller filters (graph/mesh Laplacian smoothing, One-Euro) against loops, and the depth head pose."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vfa.retarget.filters import OneEuro, smooth_on_graph, smooth_vertices


def test_smooth_on_graph_against_loop():
    rng = np.random.default_rng(0)
    K = 12
    x = rng.normal(size=(K, 3))
    nb = np.stack([np.roll(np.arange(K), s) for s in (0, 1, -1, 2)], axis=1)
    valid = np.ones(K, bool)
    valid[4] = False
    got = smooth_on_graph(x, nb, valid, lam=0.5, iters=3)
    ref = x.copy()
    for _ in range(3):
        new = ref.copy()
        for k in range(K):
            if not valid[k]:
                continue
            ns = [j for j in nb[k] if j != k and valid[j]]
            new[k] = ref[k] + 0.5 * (np.mean([ref[j] for j in ns], axis=0) - ref[k])
        ref = new
    assert np.allclose(got, ref)
    assert np.array_equal(got[4], x[4])


def test_smooth_vertices_keeps_linear_fields_on_a_closed_mesh_and_damps_noise():
    import trimesh

    from vfa.evaluation.surface import umbrella_operator

    m = trimesh.creation.icosphere(subdivisions=2)
    L = umbrella_operator(m.faces, len(m.vertices))
    const = np.tile([0.1, -0.2, 0.3], (len(m.vertices), 1))
    assert np.allclose(smooth_vertices(const, L), const)
    noise = np.random.default_rng(1).normal(size=(len(m.vertices), 3))
    assert np.abs(smooth_vertices(noise, L)).mean() < 0.5 * np.abs(noise).mean()
    ref = noise.copy()
    for _ in range(5):
        ref = ref - 0.6 * (L @ ref)
    assert np.allclose(smooth_vertices(noise, L, 0.6, 5), ref)


def _one_euro_scalar(xs, fps, min_cutoff, beta, d_cutoff):
    """The One-Euro filter as published (Casiez et al. 2012), one scalar track."""
    def alpha(c):
        te = 1.0 / fps
        tau = 1.0 / (2 * math.pi * c)
        return 1.0 / (1.0 + tau / te)

    out, x_prev, dx_prev = [], None, 0.0
    for x in xs:
        if x_prev is None:
            x_prev = x
            out.append(x)
            continue
        dx = (x - x_prev) * fps
        dx_hat = alpha(d_cutoff) * dx + (1 - alpha(d_cutoff)) * dx_prev
        a = alpha(min_cutoff + beta * abs(dx_hat))
        x_hat = a * x + (1 - a) * x_prev
        out.append(x_hat)
        x_prev, dx_prev = x_hat, dx_hat
    return np.array(out)


def test_one_euro_against_the_published_scalar_filter_and_gaps():
    rng = np.random.default_rng(2)
    xs = np.cumsum(rng.normal(size=40)) * 0.01
    f = OneEuro(fps=30, min_cutoff=1.0, beta=5.0, d_cutoff=1.0)
    got = np.array([f(np.array([[x, 0.0, 0.0]]))[0, 0] for x in xs])
    assert np.allclose(got, _one_euro_scalar(xs, 30, 1.0, 5.0, 1.0))
    # a row lost for a frame passes through, and starts afresh when seen again
    f = OneEuro(fps=30, min_cutoff=1.0)
    f(np.zeros((2, 3)))
    y = f(np.ones((2, 3)), np.array([True, False]))
    assert 0 < y[0, 0] < 1 and y[1, 0] == 1
    y = f(np.full((2, 3), 2.0))
    assert y[1, 0] == 2.0 and y[0, 0] < 2.0
    with pytest.raises(ValueError):
        OneEuro(fps=0)


def _fake_retargeter(points, ids):
    from vfa.geometry.camera import Camera

    R = Rotation.from_euler("y", 180, degrees=True).as_matrix()  # a camera looking along -z of the world
    cam = Camera(K=np.array([[300.0, 0, 64], [0, 300.0, 64], [0, 0, 1]]), width=128, height=128, R=R,
                 t=np.array([0.0, 0.0, 0.6]))
    return SimpleNamespace(controllers=SimpleNamespace(landmark=ids, points=points), camera=cam)


def test_depth_head_pose_maps_the_driving_motion_into_the_avatar_world(monkeypatch):
    from vfa.retarget.headpose import DepthHeadPose
    from vfa.retarget.rigid import STABLE_LANDMARKS, apply_rigid

    rng = np.random.default_rng(3)
    ids = np.array(STABLE_LANDMARKS[:20])
    avatar_world = rng.normal(size=(20, 3)) * 0.04
    rt = _fake_retargeter(avatar_world, ids)
    cam = rt.camera
    A_cam = avatar_world @ cam.R.T + cam.t
    D0 = 0.5 * A_cam + np.array([0.01, 0.0, 0.1])  # a driving face half the avatar's size, elsewhere
    R_c = Rotation.from_euler("yxz", [10, -4, 3], degrees=True).as_matrix()
    t_c = np.array([0.004, -0.002, -0.015])
    frames = [D0, apply_rigid(D0, R_c, t_c), None, "no-depth"]
    hp = DepthHeadPose(rt, detector=lambda img: None)

    def lift(color, depth, K):
        X = frames[color]
        if X is None:
            return None
        out = np.full((478, 3), np.nan)
        if not isinstance(X, str):  # "no-depth": every landmark without depth
            out[ids] = X
        return out[hp.tracker.ids]

    monkeypatch.setattr(hp.tracker, "_lift", lift)
    assert "size_ratio" not in hp.stats  # not measured before the reference frame
    R0, t0 = hp.observe(0, None, None)
    assert np.allclose(R0, np.eye(3)) and np.allclose(t0, 0)
    assert hp.scale == pytest.approx(2.0) and hp.stats["size_ratio"] == pytest.approx(2.0)
    R_w, t_w = hp.observe(1, None, None)
    # expected in the avatar camera: the driving motion about the skull centroid, its displacement x 2
    c_d, c_a = D0.mean(0), A_cam.mean(0)
    delta = R_c @ c_d + t_c - c_d
    want_cam = (A_cam - c_a) @ R_c.T + c_a + 2 * delta
    got_cam = apply_rigid(avatar_world, R_w, t_w) @ cam.R.T + cam.t
    assert np.abs(got_cam - want_cam).max() < 1e-9
    # missed face and missing depth: hold the last pose, counted
    for i in (2, 3):
        R_h, t_h = hp.observe(i, None, None)
        assert np.allclose(R_h, R_w) and np.allclose(t_h, t_w)
    assert hp.stats["frames_held_no_face"] == 1 and hp.stats["frames_held_no_depth"] == 1


def test_depth_head_pose_needs_skull_controllers():
    from vfa.retarget.headpose import DepthHeadPose

    rt = _fake_retargeter(np.zeros((3, 3)), np.array([-1, -1, 13]))
    with pytest.raises(ValueError, match="--head depth needs"):
        DepthHeadPose(rt, detector=lambda img: None)


def test_smoothed_weights_equal_smoothing_the_blended_displacements():
    import trimesh

    from vfa.evaluation.surface import umbrella_operator
    from vfa.geometry.skinning import SkinWeights, blend
    from vfa.retarget.filters import smoothed_weights

    m = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    V, F = np.asarray(m.vertices), np.asarray(m.faces)
    rng = np.random.default_rng(4)
    K = 30
    ctrl = V[rng.choice(len(V), K, replace=False)]
    d = np.linalg.norm(V[:, None] - ctrl[None], axis=-1)
    idx = np.argsort(d, axis=1)[:, :6]
    skin = SkinWeights.from_knn(idx, np.take_along_axis(d, idx, 1), K, eps=1e-6)
    t = rng.normal(size=(K, 3)) * 0.01
    raw, _ = blend(V, skin, t)
    ref = V + smooth_vertices(raw - V, umbrella_operator(F, len(V)), 0.6, 4)
    sm = smoothed_weights(skin, F, 0.6, 4, prune=0.0)
    got, _ = blend(V, sm, t)
    assert np.abs(got - ref).max() < 1e-6  # float32 blend
    assert np.allclose(sm.weight.sum(1), 1)
    pruned, _ = blend(V, smoothed_weights(skin, F, 0.6, 4), t)
    assert np.abs(pruned - ref).max() < 2e-5


def test_offsets_bypass_the_temporal_filters():
    """Measured eyelid offsets are added after the One-Euro filter: a blink is not lagged."""
    from test_retarget import dome, grid_controllers

    from vfa.evaluation.retarget_eval import oracle_flow
    from vfa.geometry.camera import frame_mesh
    from vfa.retarget.retarget import NETWORK_FILTERS, MeshRetargeter

    mesh = dome()
    cam = frame_mesh(mesh.vertices, 128, 128, front=(0, 0, 1))
    rt = MeshRetargeter(mesh, cam, controllers=grid_controllers(mesh), cache_dir=None, **NETWORK_FILTERS)
    flow, depth = oracle_flow(mesh.vertices, mesh, cam)
    rt.deform_cleaned(flow, depth)
    K = len(rt.controllers)
    d = np.array([0.0, -0.002, 0.0])
    out = rt.deform_cleaned(flow, depth, offsets=(np.tile(d, (K, 1)), np.ones(K, bool)))
    inner = np.linalg.norm(mesh.vertices[:, :2], axis=1) < 0.05
    assert np.abs((out - mesh.vertices)[inner] - d).max() < 2e-4


def test_head_pose_dead_band_is_a_backlash():
    """dead_band: motion inside the band is held; beyond it the pose follows by the excess."""
    from scipy.spatial.transform import Rotation

    from vfa.retarget.headpose import DepthHeadPose

    hp = DepthHeadPose.__new__(DepthHeadPose)
    hp.dead_band = (0.5, 0.001)
    hp._held = (np.eye(3), np.zeros(3))
    rot = lambda deg: Rotation.from_rotvec(np.radians(deg) * np.array([0.0, 0.0, 1.0])).as_matrix()  # noqa: E731
    R, d = hp._backlash(rot(0.3), np.array([0.0005, 0.0, 0.0]))
    assert np.allclose(R, np.eye(3)) and np.allclose(d, 0.0)
    R, d = hp._backlash(rot(2.0), np.array([0.003, 0.0, 0.0]))
    assert np.isclose(np.degrees(Rotation.from_matrix(R).magnitude()), 1.5)
    assert np.allclose(d, [0.002, 0.0, 0.0])
    R, d = hp._backlash(rot(1.8), np.array([0.0025, 0.0, 0.0]))  # back inside the band: held
    assert np.isclose(np.degrees(Rotation.from_matrix(R).magnitude()), 1.5) and np.allclose(d, [0.002, 0, 0])


def _centered_reference(X, sigma, pin_first=True):
    """The slow, obvious centred Gaussian: every output from the whole sequence at once."""
    import math

    r = math.ceil(2 * sigma)
    k = np.arange(-r, r + 1)
    w = np.exp(-0.5 * (k / sigma) ** 2)
    w /= w.sum()
    out = np.empty_like(X, dtype=np.float64)
    for t in range(len(X)):
        out[t] = sum(wj * X[min(max(t + kj, 0), len(X) - 1)] for wj, kj in zip(w, k))
    if pin_first:
        out[0] = X[0]
    return out


@pytest.mark.parametrize("sigma,n", [(0.7, 9), (1.0, 1), (1.0, 3), (1.5, 12), (3.0, 5)])
def test_centered_smoother_stream_equals_the_whole_sequence_filter(sigma, n):
    from vfa.retarget.filters import CenteredSmoother

    X = np.random.default_rng(int(10 * sigma) + n).normal(size=(n, 7, 3))
    s = CenteredSmoother(sigma)
    outs, ready_at = [], []
    for t, x in enumerate(X):
        got = s.push(x)
        outs += got
        ready_at += [t] * len(got)
    assert all(t - i == s.r for i, t in enumerate(ready_at))  # each output r frames late
    outs += s.flush()
    assert len(outs) == n and s.flush() == []
    np.testing.assert_allclose(np.stack(outs), _centered_reference(X, sigma), rtol=0, atol=1e-12)
    assert s._ring.shape == (2 * s.r + 1, 21)  # holds a window, not the stream


def test_centered_smoother_keeps_constants_and_ramps_and_lowers_noise():
    from vfa.retarget.filters import CenteredSmoother, centered_weights

    w = centered_weights(1.0)
    assert len(w) == 5 and abs(w.sum() - 1) < 1e-15 and np.allclose(w, w[::-1])
    t = np.arange(40, dtype=np.float64)
    ramp = np.stack([t, 2 * t + 1], 1)[:, None, :]  # (T, 1, 2): a linear motion has no lag
    s = CenteredSmoother(1.0)
    out = np.stack([o for x in ramp for o in s.push(x)] + s.flush())
    np.testing.assert_allclose(out[3:-3], ramp[3:-3], atol=1e-12)
    noise = np.random.default_rng(0).normal(size=(400, 50, 3))
    s = CenteredSmoother(1.0)
    sm = np.stack([o for x in noise for o in s.push(x)] + s.flush())
    second = lambda a: np.abs(a[2:] - 2 * a[1:-1] + a[:-2]).mean()  # noqa: E731
    assert second(sm) < 0.2 * second(noise)
    with pytest.raises(ValueError, match="sigma must be positive"):
        CenteredSmoother(0.0)
