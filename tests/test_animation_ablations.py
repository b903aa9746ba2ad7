"""The ablation options of the animation network (issue 16, paper Table 3 and the beta input)."""

import pytest
import torch

from vfa.animation import ModelConfig, RGBDAnimator
from vfa.animation.layers import warp

# tiny-64 with levels wide enough for M = 20 (M <= the smallest level width)
WIDE = ModelConfig.preset("tiny-64").replace(channels=(32, 32, 32, 24, 24))


def _frames(b, seed, size=64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 4, size, size, generator=g) * 2 - 1


@pytest.mark.parametrize("m", [0, 5, 10, 20])
def test_depth_dictionary_sizes(m):
    torch.manual_seed(0)
    model = RGBDAnimator(WIDE.replace(depth_dict_size=m)).eval()
    with torch.no_grad():
        out = model(_frames(1, 1), _frames(2, 2))
    assert out["rgbd"].shape == (2, 4, 64, 64)
    assert len(model.generator.depth_dicts) == (WIDE.num_levels if m else 0)
    assert len(out["betas"]) == (WIDE.num_levels if m else 0)
    for beta, r in zip(out["betas"], WIDE.resolutions):
        assert beta.shape == (2, m, r, r)
        torch.testing.assert_close(beta.sum(1), torch.ones(2, r, r))
    n_depth = sum(p.numel() for p in model.parameter_groups()["generator_depth"])
    assert (n_depth > sum(p.numel() for p in model.generator.to_depths.parameters())) == (m > 0)


def test_depth_beta_input_validation_and_round_trip():
    cfg = WIDE.replace(depth_beta_input="warped")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    d = WIDE.to_dict()
    del d["depth_beta_input"]  # a config saved before the option existed
    assert ModelConfig.from_dict(d).depth_beta_input == "decoder"
    with pytest.raises(ValueError, match="depth_beta_input should be one of"):
        WIDE.replace(depth_beta_input="encoder")


def _generator_outputs(mode, feats, latent):
    torch.manual_seed(3)
    model = RGBDAnimator(WIDE.replace(depth_beta_input=mode)).eval()
    with torch.no_grad():
        return model, model.generator(latent, feats)


def test_beta_read_from_the_warped_masked_feature():
    """``warped``: beta_i = softmax(conv(m_i * f_w(x_i^enc, phi_i), z) + up(logits_{i-1}));
    ``decoder``: beta_i depends on the latent alone (the decoder feature), not on the source."""
    torch.manual_seed(4)
    latent = torch.randn(2, WIDE.latent_dim)
    feats = [torch.randn(2, c, r, r) for c, r in zip(WIDE.level_channels, WIDE.resolutions)]
    feats2 = [f + torch.randn_like(f) for f in feats]
    for mode in ("warped", "decoder"):
        model, out = _generator_outputs(mode, feats, latent)
        _, out2 = _generator_outputs(mode, feats2, latent)
        # level 0 (8 px): the first level has no skip logits, so its beta can be recomputed alone
        dd = model.generator.depth_dicts[0]
        fw = warp(feats[0], out["flows"][0]) * out["masks"][0]
        with torch.no_grad():
            ref = torch.softmax(dd.beta(fw, latent) + dd.bias, dim=1)
        if mode == "warped":
            torch.testing.assert_close(out["betas"][0], ref)
            assert not torch.allclose(out["betas"][0], out2["betas"][0])
        else:
            assert not torch.allclose(out["betas"][0], ref)
            torch.testing.assert_close(out["betas"][0], out2["betas"][0])
        # the RGB path never sees the option
        assert out["rgbd"].shape == (2, 4, 64, 64)


def test_beta_modes_share_weights():
    """The two modes have the same parameters: one state dict loads into either (same budget)."""
    a = RGBDAnimator(WIDE)
    b = RGBDAnimator(WIDE.replace(depth_beta_input="warped"))
    b.load_state_dict(a.state_dict())
    assert sum(p.numel() for p in a.parameters()) == sum(p.numel() for p in b.parameters())
