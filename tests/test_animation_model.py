"""RGBDAnimator: configs, shapes, latent composition, determinism, gradients, autocast."""

import pytest
import torch

from vfa.animation import ModelConfig, RGBDAnimator
from vfa.animation.flow import distillation_targets
from vfa.animation.layers import identity_grid, warp


TINY = ModelConfig.preset("tiny-64")


def _frames(b, seed, size=64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 4, size, size, generator=g) * 2 - 1


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return RGBDAnimator(TINY)


def test_config_round_trip_and_validation():
    for name in ("paper-256", "small-128", "tiny-64"):
        cfg = ModelConfig.preset(name)
        assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    cfg = ModelConfig.preset("paper-256")
    assert cfg.num_levels == 6 and cfg.resolutions == (8, 16, 32, 64, 128, 256)
    assert cfg.level_channels == (512, 512, 512, 256, 128, 64)
    assert (cfg.latent_dim, cfg.motion_dim, cfg.depth_dict_size) == (512, 20, 5)
    with pytest.raises(ValueError, match="unknown model preset"):
        ModelConfig.preset("huge")
    with pytest.raises(ValueError, match="power of two"):
        ModelConfig(size=100)
    with pytest.raises(ValueError, match="channels should hold"):
        TINY.replace(channels=(32, 32))
    with pytest.raises(ValueError, match="depth_dict_size"):
        TINY.replace(depth_dict_size=17)
    with pytest.raises(ValueError, match="unknown ModelConfig keys"):
        ModelConfig.from_dict({**TINY.to_dict(), "width": 3})


def test_paper_config_parameter_count():
    torch.manual_seed(0)
    n = RGBDAnimator("paper-256").num_parameters()
    # LIA's encoder + decoder are ~45M; with depth layers and the dense flow generator ~48M
    assert 45e6 <= n["encoder"] + n["motion_dictionary"] + n["generator_rgb"] <= 46e6
    assert 45e6 <= n["total"] <= 50e6


def test_forward_shapes(model):
    src, drv = _frames(2, 1), _frames(2, 2)
    out = model(src, drv)
    assert out["rgbd"].shape == (2, 4, 64, 64)
    assert out["flow"].shape == (2, 64, 64, 2)
    assert out["mask"].shape == (2, 1, 64, 64)
    assert out["warped"].shape == (2, 4, 64, 64)
    assert [tuple(f.shape) for f in out["flows"]] == [(2, r, r, 2) for r in (8, 16, 32, 64)]
    assert [tuple(m.shape) for m in out["masks"]] == [(2, 1, r, r) for r in (8, 16, 32, 64)]
    assert [tuple(b.shape) for b in out["betas"]] == [(2, 5, r, r) for r in (8, 16, 32, 64)]
    assert out["flow_logits"].shape == (2, 3, 64, 64) and out["latent"].shape == (2, TINY.latent_dim)
    assert out["flow"] is out["flows"][-1]
    torch.testing.assert_close(out["warped"], warp(src, out["flow"]))
    assert all(torch.all((m >= 0) & (m <= 1)) for m in out["masks"])
    d = model.dense_flow(src, drv)
    assert d["flow"].shape == (2, 64, 64, 2) and d["mask"].shape == (2, 1, 64, 64)
    assert d["rgbd"].shape == d["reconstruction"].shape == (2, 4, 64, 64)


def test_depth_dictionaries_off():
    torch.manual_seed(0)
    m = RGBDAnimator(TINY.replace(depth_dict_size=0))
    out = m(_frames(1, 1), _frames(1, 2))
    assert out["betas"] == [] and out["rgbd"].shape == (1, 4, 64, 64)
    assert not any("depth_dicts" in k for k in m.state_dict())


def test_input_validation(model):
    with pytest.raises(ValueError, match=r"source should have shape \(B,4,64,64\)"):
        model(torch.zeros(1, 3, 64, 64), _frames(1, 0))
    with pytest.raises(ValueError, match="driving should have shape"):
        model(_frames(1, 0), torch.zeros(1, 4, 32, 32))
    with pytest.raises(ValueError, match="batch"):
        model(_frames(2, 0), _frames(3, 0))
    with pytest.raises(ValueError, match="relative mode"):
        model(_frames(1, 0), _frames(1, 0), source_ref=_frames(1, 0))


def test_latent_composition_absolute_and_relative(model):
    src, drv, ref = _frames(2, 1), _frames(2, 2), _frames(1, 3)
    z_s, _, a_s = model.encode(src)
    _, _, a_d = model.encode(drv)
    _, _, a_r = model.encode(ref)
    d = model.motion.basis()
    out = model(src, drv)
    torch.testing.assert_close(out["latent"], z_s + a_d @ d.t(), atol=1e-5, rtol=1e-5)
    rel = model(src, drv, driving_ref=ref)
    torch.testing.assert_close(rel["latent"], z_s + (a_d - a_r + a_s) @ d.t(), atol=1e-5, rtol=1e-5)
    # driving_ref == driving: the driving motion cancels, the source keeps its own motion
    same = model(src, drv, driving_ref=drv)
    torch.testing.assert_close(same["latent"], z_s + a_s @ d.t(), atol=1e-5, rtol=1e-5)
    # source_ref replaces the source's own motion
    sref = _frames(1, 4)
    _, _, a_sr = model.encode(sref)
    rel2 = model(src, drv, driving_ref=ref, source_ref=sref)
    torch.testing.assert_close(rel2["latent"], z_s + (a_d - a_r + a_sr) @ d.t(), atol=1e-5, rtol=1e-5)


def test_source_batch_of_one_broadcasts(model):
    src, drv = _frames(1, 1), _frames(3, 2)
    out = model(src, drv)
    out_rep = model(src.expand(3, -1, -1, -1).contiguous(), drv)
    torch.testing.assert_close(out["rgbd"], out_rep["rgbd"], atol=1e-5, rtol=1e-5)
    # frames are independent: the batch equals one frame at a time
    single = model(src, drv[1:2])
    torch.testing.assert_close(out["rgbd"][1:2], single["rgbd"], atol=1e-5, rtol=1e-5)


def test_determinism_under_seed():
    src, drv = _frames(2, 5), _frames(2, 6)
    outs = []
    for _ in range(2):
        torch.manual_seed(123)
        m = RGBDAnimator(TINY)
        outs.append((m.state_dict(), m(src, drv)["rgbd"], m.dense_flow(src, drv)["flow"]))
    (sd1, r1, f1), (sd2, r2, f2) = outs
    assert sd1.keys() == sd2.keys() and all(torch.equal(sd1[k], sd2[k]) for k in sd1)
    assert torch.equal(r1, r2) and torch.equal(f1, f2)
    torch.manual_seed(124)
    r3 = RGBDAnimator(TINY)(src, drv)["rgbd"]
    assert not torch.allclose(r1, r3)


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    m = RGBDAnimator(TINY)
    with torch.no_grad():  # a non-identity start, so every flow/mask path carries gradient
        for tf in m.generator.to_flows:
            tf.conv.weight.normal_(0, 0.3)
        m.flow_generator.head.weight.normal_(0, 0.3)  # zero-initialised head blocks gradients upstream
    src, drv, ref = _frames(2, 1), _frames(2, 2), _frames(1, 3)
    out = m(src, drv, driving_ref=ref)
    loss = (out["rgbd"] - drv).abs().mean() + (out["warped"] - drv).abs().mean()
    loss.backward()
    dist = distillation_targets(m, src, drv)
    assert dist["target"].requires_grad is False
    (dist["student"] - dist["target"]).abs().mean().backward()
    groups = m.parameter_groups()
    assert set(groups) == {"encoder", "motion_dictionary", "generator_rgb", "generator_depth", "dense_flow"}
    assert sum(len(v) for v in groups.values()) == len(list(m.parameters()))
    for name, p in m.named_parameters():
        assert p.grad is not None, f"no gradient for {name}"
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, f"zero gradient for {name}"


def test_distillation_trains_only_the_dense_flow_generator():
    torch.manual_seed(0)
    m = RGBDAnimator(TINY)
    src, drv = _frames(1, 1), _frames(1, 2)
    dist = distillation_targets(m, src, drv)
    (dist["student"] - dist["target"]).abs().mean().backward()
    for name, p in m.named_parameters():
        assert (p.grad is not None) == name.startswith("flow_generator."), name
    d2 = m.distill(src, drv)
    assert torch.equal(d2["target"], dist["target"]) and torch.equal(d2["student"], dist["student"])
    # its head starts at zero: the dense flow starts as the generator's final flow
    torch.testing.assert_close(m.dense_flow(src, drv)["flow"], m(src, drv)["flow"])


def test_bf16_autocast_cpu(model):
    src, drv = _frames(2, 1), _frames(2, 2)
    ref = model(src, drv)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(src, drv)
        d = model.dense_flow(src, drv)
    for key in ("rgbd", "flow", "mask", "warped"):
        assert torch.isfinite(out[key].float()).all()
    err = (out["rgbd"].float() - ref["rgbd"]).abs().mean() / ref["rgbd"].abs().mean()
    assert err < 0.05, err
    assert torch.isfinite(d["flow"].float()).all()


def test_float64_model():
    torch.manual_seed(0)
    m = RGBDAnimator(TINY).double()
    out = m(_frames(1, 1).double(), _frames(1, 2).double())
    assert out["rgbd"].dtype == torch.float64 and out["flow"].dtype == torch.float64


def test_fresh_model_starts_at_identity_flow(model):
    out = model(_frames(1, 1), _frames(1, 2))
    for f in out["flows"]:
        torch.testing.assert_close(f, identity_grid(f.shape[1], f.shape[2]))


@pytest.mark.slow
def test_paper_256_forward_backward():
    """The paper-size model end to end on CPU (a few seconds; deselected by default)."""
    torch.manual_seed(0)
    m = RGBDAnimator("paper-256")
    src, drv = _frames(1, 1, size=256), _frames(1, 2, size=256)
    out = m(src, drv, driving_ref=src)
    assert out["rgbd"].shape == (1, 4, 256, 256) and len(out["flows"]) == 6
    assert [f.shape[1] for f in out["flows"]] == [8, 16, 32, 64, 128, 256]
    (out["rgbd"].abs().mean() + (out["warped"] - drv).abs().mean()).backward()
    assert m.generator.to_flows[0].conv.weight.grad.abs().sum() > 0
    d = m.dense_flow(src, drv)
    assert d["flow"].shape == (1, 256, 256, 2)


def test_session_matches_one_shot_animate_in_both_modes(model):
    """Regression: vfa animate re-encoded the source and reference for every batch; a session
    encodes them once and must give exactly the frames one animate() call gives."""
    from vfa.animation.inference import Animator

    g = torch.Generator().manual_seed(3)
    src, ref = torch.rand(1, 4, 64, 64, generator=g) * 2 - 1, torch.rand(1, 4, 64, 64, generator=g) * 2 - 1
    drv = torch.rand(6, 4, 64, 64, generator=g) * 2 - 1
    animator = Animator(model, batch_size=4)
    for driving_ref in (None, ref):
        rgbd, flow = animator.animate(src, drv, driving_ref)
        session = animator.session(src, driving_ref)
        parts = [session.animate(drv[:2]), session.animate(drv[2:5]), session.animate(drv[5:])]
        torch.testing.assert_close(torch.cat([p[0] for p in parts]), rgbd, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(torch.cat([p[1] for p in parts]), flow, rtol=1e-5, atol=1e-5)
    first = animator.session(src, "first")
    a = first.animate(drv[:1])
    torch.testing.assert_close(a[0], animator.animate(src, drv[:1], drv[:1])[0], rtol=1e-5, atol=1e-5)
