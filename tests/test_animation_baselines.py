"""The RGBD baselines (FOMM, OSFV, DaGAN): configs, shapes, known cases by numbers, gradients."""

import math

import pytest
import torch

from vfa.animation.baselines import ARCHS, PRESETS, DaGANConfig, FOMMConfig, OSFVConfig, build, config_from_dict, preset
from vfa.animation.baselines.common import (gaussian_heatmap, identity_grid_3d, relative_keypoints, soft_argmax,
                                            sparse_motions, upsample_flow)
from vfa.animation.baselines.dagan import DepthAwareAttention
from vfa.animation.baselines.fomm import KeypointDetector
from vfa.animation.baselines.osfv import bins_to_degrees, flow_2d, rotation_matrix, transform_keypoints
from vfa.animation.layers import identity_grid

ARCH_NAMES = sorted(ARCHS)


def _frames(b, seed, size=64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 4, size, size, generator=g) * 2 - 1


@pytest.fixture(scope="module")
def models():
    torch.manual_seed(0)
    return {arch: build(f"{arch}-64").eval() for arch in ARCH_NAMES}


# -- configs ------------------------------------------------------------------------------------
def test_config_round_trip_and_registry():
    for name, (arch, cfg) in PRESETS.items():
        assert name.startswith(arch)
        d = cfg.to_dict()
        assert config_from_dict(arch, d) == cfg
        assert type(cfg).from_dict(d) == cfg
        assert all(not isinstance(v, tuple) for v in d.values())
    assert {FOMMConfig.arch, OSFVConfig.arch, DaGANConfig.arch} == set(ARCHS) == {"fomm", "osfv", "dagan"}
    assert preset("osfv-128")[1].size == 128
    with pytest.raises(ValueError, match="unknown FOMMConfig keys"):
        FOMMConfig.from_dict({"size": 64, "nonsense": 1})
    with pytest.raises(ValueError, match="unknown baseline preset"):
        preset("fomm-512")
    with pytest.raises(ValueError, match="unknown model arch"):
        build("lia")
    with pytest.raises(TypeError, match="needs a OSFVConfig"):
        build("osfv", FOMMConfig())
    with pytest.raises(ValueError, match="power of two"):
        FOMMConfig(size=100)
    with pytest.raises(ValueError, match="kp_scale"):
        FOMMConfig(size=64, kp_scale=0.3)
    with pytest.raises(ValueError, match="head_kernel_3d"):
        OSFVConfig(head_kernel_3d=4)
    assert isinstance(build("dagan", {"size": 64, "num_kp": 4}).config, DaGANConfig)


# -- shapes, contract ----------------------------------------------------------------------------
@pytest.mark.parametrize("arch", ARCH_NAMES)
def test_forward_contract(models, arch):
    m = models[arch]
    src, drv = _frames(1, 1), _frames(3, 2)
    with torch.no_grad():
        out = m(src, drv)
        df = m.dense_flow(src, drv)
    assert out["rgbd"].shape == (3, 4, 64, 64)
    assert out["flow"].shape == (3, 64, 64, 2) and out["mask"].shape == (3, 1, 64, 64)
    assert out["warped"].shape == (3, 4, 64, 64)
    assert out["flows"][-1] is out["flow"] and all(f.shape[-1] == 2 for f in out["flows"])
    assert float(out["rgbd"].abs().max()) <= 1 and 0 <= float(out["mask"].min()) <= float(out["mask"].max()) <= 1
    # warped is the source sampled at flow
    ref = torch.nn.functional.grid_sample(src.expand(3, -1, -1, -1), out["flow"], align_corners=False)
    torch.testing.assert_close(out["warped"], ref)
    assert set(df) >= {"flow", "mask", "rgbd"}
    torch.testing.assert_close(df["flow"], out["flow"])
    kp = out["kp_driving"]["value"]
    assert kp.shape == (3, m.config.num_kp, 3 if arch == "osfv" else 2)


@pytest.mark.parametrize("arch", ARCH_NAMES)
def test_bad_inputs(models, arch):
    m = models[arch]
    with pytest.raises(ValueError, match=r"driving should have shape \(B,4,64,64\)"):
        m(_frames(1, 0), torch.zeros(1, 3, 64, 64))
    with pytest.raises(ValueError, match="source has batch 2"):
        m(_frames(2, 0), _frames(3, 1))
    with pytest.raises(ValueError, match="source_ref is only used in relative mode"):
        m(_frames(1, 0), _frames(1, 1), source_ref=_frames(1, 2))
    with pytest.raises(TypeError, match="source should be a torch.Tensor"):
        m(None, _frames(1, 1))


@pytest.mark.parametrize("arch", ARCH_NAMES)
def test_identical_frames_give_identity_flow(models, arch):
    """Source == driving: equal keypoints, every sparse motion is the identity, so is the flow."""
    m = models[arch]
    x = _frames(2, 3)
    with torch.no_grad():
        out = m(x, x)
        rel = m(x, _frames(2, 4), driving_ref=_frames(2, 4))  # relative: D == D0 -> no motion
    grid = identity_grid(64, 64, dtype=x.dtype).expand(2, -1, -1, -1)
    torch.testing.assert_close(out["flow"], grid, atol=1e-5, rtol=0)
    torch.testing.assert_close(out["warped"], x, atol=1e-4, rtol=0)
    torch.testing.assert_close(rel["flow"], grid, atol=1e-5, rtol=0)
    torch.testing.assert_close(rel["kp_driving"]["value"], rel["kp_source"]["value"], atol=1e-6, rtol=0)


@pytest.mark.parametrize("arch", ARCH_NAMES)
def test_gradients_reach_every_part(arch):
    torch.manual_seed(1)
    m = build(arch, {"size": 64, "num_kp": 4})
    if arch == "dagan":  # gamma starts at 0 (as DaGAN): open the attention so q/k/v get gradients
        with torch.no_grad():
            m.generator.attention.gamma.fill_(0.5)
    out = m(_frames(2, 5), _frames(2, 6))
    (out["rgbd"].abs().mean() + out["warped"].abs().mean()).backward()
    for name, p in m.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
    for part in ("kp_detector", "dense_motion", "generator"):
        g = sum(float(p.grad.abs().sum()) for p in getattr(m, part).parameters())
        assert g > 0, part


# -- keypoint geometry by numbers ---------------------------------------------------------------
def test_soft_argmax_of_a_delta_is_its_position():
    logits = torch.full((1, 2, 8, 16), -1e4, dtype=torch.float64)
    logits[0, 0, 3, 5] = 0
    logits[0, 1, 7, 0] = 0
    kp, heat = soft_argmax(logits, temperature=0.1)
    grid = identity_grid(8, 16, dtype=torch.float64)[0]
    torch.testing.assert_close(kp[0, 0], grid[3, 5])
    torch.testing.assert_close(kp[0, 1], grid[7, 0])
    assert heat.sum((-2, -1)).allclose(torch.ones(1, 2, dtype=torch.float64))
    # 3-D: (x, y, z) of voxel (d, h, w) = (2, 1, 3) in a 4x4x4 volume
    l3 = torch.full((1, 1, 4, 4, 4), -1e4, dtype=torch.float64)
    l3[0, 0, 2, 1, 3] = 0
    kp3, _ = soft_argmax(l3)
    # pixel centres (2i+1)/n - 1: x = 7/4 - 1, y = 3/4 - 1, z = 5/4 - 1
    torch.testing.assert_close(kp3[0, 0], torch.tensor([0.75, -0.25, 0.25], dtype=torch.float64))
    torch.testing.assert_close(identity_grid_3d(4, 4, 4, dtype=torch.float64)[0, 2, 1, 3], kp3[0, 0])
    # uniform logits: the centre
    kp_u, _ = soft_argmax(torch.zeros(1, 1, 6, 6))
    torch.testing.assert_close(kp_u, torch.zeros(1, 1, 2), atol=1e-6, rtol=0)


def test_gaussian_heatmap_values():
    kp = torch.tensor([[[0.0, 0.0]]], dtype=torch.float64)
    heat = gaussian_heatmap(kp, (4, 4), variance=0.01)
    grid = identity_grid(4, 4, dtype=torch.float64)[0]
    for i in range(4):
        for j in range(4):
            d2 = float((grid[i, j] ** 2).sum())
            assert math.isclose(float(heat[0, 0, i, j]), math.exp(-0.5 * d2 / 0.01), rel_tol=1e-12)


def test_sparse_motions_against_a_loop():
    torch.manual_seed(2)
    b, k, h, w = 2, 3, 5, 6
    kp_s, kp_d = torch.rand(b, k, 2, dtype=torch.float64) - 0.5, torch.rand(b, k, 2, dtype=torch.float64) - 0.5
    j_s = torch.eye(2, dtype=torch.float64) + 0.3 * torch.randn(b, k, 2, 2, dtype=torch.float64)
    j_d = torch.eye(2, dtype=torch.float64) + 0.3 * torch.randn(b, k, 2, 2, dtype=torch.float64)
    got = sparse_motions((h, w), kp_s, kp_d, j_s, j_d)
    grid = identity_grid(h, w, dtype=torch.float64)[0]
    assert got.shape == (b, k + 1, h, w, 2)
    torch.testing.assert_close(got[:, 0], grid.expand(b, -1, -1, -1))
    for bi in range(b):
        for ki in range(k):
            a = j_s[bi, ki] @ torch.linalg.inv(j_d[bi, ki])
            for i in range(h):
                for j in range(w):
                    ref = kp_s[bi, ki] + a @ (grid[i, j] - kp_d[bi, ki])
                    torch.testing.assert_close(got[bi, ki + 1, i, j], ref)
    # equal keypoints and jacobians (any jacobian): identity motion; translation-only without them
    same = sparse_motions((h, w), kp_s, kp_s, j_s, j_s)
    torch.testing.assert_close(same, grid.expand(b, k + 1, -1, -1, -1))
    trans = sparse_motions((h, w), kp_s, kp_d)
    torch.testing.assert_close(trans[:, 1:], grid + (kp_s - kp_d)[:, :, None, None, :])


def test_fresh_keypoint_detector_jacobian_is_identity():
    det = KeypointDetector(5, 4, 8, 32, 2, 0.1, 0.5, True).eval()
    with torch.no_grad():
        kp = det(_frames(2, 7))
    torch.testing.assert_close(kp["jacobian"], torch.eye(2).expand(2, 5, 2, 2), atol=1e-6, rtol=0)


def test_relative_keypoints():
    torch.manual_seed(3)
    kp_s, kp_d, kp_r = (torch.randn(2, 4, 2, dtype=torch.float64) for _ in range(3))
    j_s, j_d, j_r = (torch.eye(2, dtype=torch.float64) + 0.2 * torch.randn(2, 4, 2, 2, dtype=torch.float64)
                     for _ in range(3))
    kp, jac = relative_keypoints(kp_s, kp_d, kp_r, j_s, j_d, j_r)
    torch.testing.assert_close(kp, kp_s + kp_d - kp_r)
    torch.testing.assert_close(jac, j_d @ torch.linalg.inv(j_r) @ j_s)
    kp, jac = relative_keypoints(kp_s, kp_r, kp_r, j_s, j_r, j_r)
    torch.testing.assert_close(kp, kp_s)
    torch.testing.assert_close(jac, j_s)


def test_upsample_flow_keeps_identity_and_translation():
    g = identity_grid(8, 8, dtype=torch.float64)
    torch.testing.assert_close(upsample_flow(g, (32, 32)), identity_grid(32, 32, dtype=torch.float64))
    shift = torch.tensor([0.1, -0.2], dtype=torch.float64)
    torch.testing.assert_close(upsample_flow(g + shift, (32, 32)), identity_grid(32, 32, dtype=torch.float64) + shift)


# -- OSFV geometry ------------------------------------------------------------------------------
def test_rotation_matrix_against_scipy():
    from scipy.spatial.transform import Rotation

    angles = torch.tensor([[0.0, 0.0, 0.0], [30.0, -20.0, 10.0], [-75.0, 40.0, 95.0]], dtype=torch.float64)
    yaw, pitch, roll = angles.unbind(1)
    r = rotation_matrix(yaw, pitch, roll)
    for i in range(3):
        ref = Rotation.from_euler("XYZ", [pitch[i], yaw[i], roll[i]], degrees=True).as_matrix()
        torch.testing.assert_close(r[i], torch.as_tensor(ref))
    torch.testing.assert_close(r[0], torch.eye(3, dtype=torch.float64))


def test_head_pose_bins_and_keypoint_transform():
    n = 66
    onehot = torch.full((1, n), -1e4)
    onehot[0, 33] = 0
    assert math.isclose(float(bins_to_degrees(onehot)), 0.0, abs_tol=1e-4)
    assert math.isclose(float(bins_to_degrees(torch.zeros(1, n))), -1.5, abs_tol=1e-4)
    kc = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]], dtype=torch.float64)
    t = torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64)
    e = torch.zeros(1, 2, 3, dtype=torch.float64)
    e[0, 1, 2] = 0.5
    z = torch.zeros(1, dtype=torch.float64)
    out = transform_keypoints(kc, torch.full((1,), 90.0, dtype=torch.float64), z, z, t, e)
    # yaw 90 deg about y: x -> -z; y unchanged
    torch.testing.assert_close(out[0, 0], torch.tensor([0.1, 0.2, -0.7], dtype=torch.float64))
    torch.testing.assert_close(out[0, 1], torch.tensor([0.1, 1.2, 0.8], dtype=torch.float64))


def test_flow_2d_of_a_depth_constant_flow_is_exact():
    f = torch.randn(2, 1, 5, 5, 3).expand(2, 4, 5, 5, 3)
    torch.testing.assert_close(flow_2d(f), f[:, 0, :, :, :2])


# -- DaGAN attention ----------------------------------------------------------------------------
def test_depth_aware_attention_against_a_loop():
    torch.manual_seed(4)
    att = DepthAwareAttention(16, reduction=4).double()
    with torch.no_grad():
        att.gamma.fill_(0.7)
    d, f = torch.randn(1, 16, 3, 4, dtype=torch.float64), torch.randn(1, 16, 3, 4, dtype=torch.float64)
    out, attn = att(d, f)
    q = torch.relu(att.query(d))[0].flatten(1)  # (c', N)
    k = torch.relu(att.key(f))[0].flatten(1)
    v = torch.relu(att.value(f))[0].flatten(1)  # (C, N)
    n = q.shape[1]
    ref = torch.empty(16, n, dtype=torch.float64)
    for i in range(n):
        e = torch.stack([q[:, i] @ k[:, j] for j in range(n)])
        a = torch.softmax(e, 0)
        torch.testing.assert_close(attn[0, i], a)
        ref[:, i] = sum(a[j] * v[:, j] for j in range(n))
    torch.testing.assert_close(out[0].flatten(1), 0.7 * ref + f[0].flatten(1))


def test_osfv_driving_keypoints_use_the_source_canonical_keypoints(models):
    """face-vid2vid: x_d = R_d x_c(S) + t_d + delta_d, the canonical keypoints of the *source*."""
    m = models["osfv"]
    src, drv = _frames(1, 10), _frames(1, 11)
    with torch.no_grad():
        kp_s = m.keypoints(src, source=True)
        kp_d = m.keypoints(drv, source=False, source_kp=kp_s)
        he = m.he_estimator(drv)
        ref = transform_keypoints(m.kp_detector(src)["value"], he["yaw"], he["pitch"], he["roll"], he["t"], he["exp"])
    torch.testing.assert_close(kp_d["canonical"], kp_s["canonical"])
    torch.testing.assert_close(kp_d["value"], ref)


def test_fomm_learns_a_pair():
    """Ten Adam steps of the project's L1 on one pair lower it (the model trains)."""
    torch.manual_seed(6)
    m = build("fomm", {"size": 64, "num_kp": 4})
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    src = torch.nn.functional.avg_pool2d(_frames(2, 12), 9, stride=1, padding=4) * 3  # smooth images
    drv = torch.roll(src, 2, dims=-1)
    losses = []
    for _ in range(10):
        out = m(src, drv)
        loss = (out["rgbd"] - drv).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert max(losses[-3:]) < 0.85 * losses[0], losses


def test_model_factory():
    from vfa.animation import factory
    from vfa.animation.config import ModelConfig
    from vfa.animation.model import RGBDAnimator

    names = factory.preset_names()
    assert {"tiny-64", "fomm-64", "osfv-64", "dagan-64"} <= set(names)
    cfg = factory.config_for_preset("tiny-64", {"depth_dict_size": 0})
    assert isinstance(cfg, ModelConfig) and cfg.depth_dict_size == 0
    assert isinstance(factory.build_model(cfg), RGBDAnimator)
    for arch in ARCH_NAMES:
        c = factory.config_for_preset(f"{arch}-64", {"num_kp": 3})
        assert factory.arch_of_config(c) == arch and c.num_kp == 3
        m = factory.build_model(c)
        assert factory.arch_of(m) == arch and factory.is_model(m)
        assert factory.config_from_dict(arch, c.to_dict()) == c
    assert factory.config_from_dict("vfa", cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown model preset 'lia-64'; expected one of"):
        factory.config_for_preset("lia-64")
    with pytest.raises(TypeError, match="not an animation model"):
        factory.arch_of(torch.nn.Linear(1, 1))
    assert not factory.is_model(torch.nn.Linear(1, 1))
