"""Losses against slow, obviously-right references (explicit loops on small tensors)."""

from __future__ import annotations

import math

import pytest
import torch

from vfa.training import losses as L
from vfa.training import perceptual as P


def _ref_laplacian_loss(pred, target):
    B, C, H, W = pred.shape
    out = []
    for b in range(B):
        acc, n = 0.0, 0
        for y in range(1, H - 1):
            for x in range(1, W - 1):
                sq = 0.0
                for c in range(C):
                    def lap(D):
                        return (D[b, c, y, x + 1] + D[b, c, y, x - 1] + D[b, c, y + 1, x]
                                + D[b, c, y - 1, x] - 4 * D[b, c, y, x]).item()
                    sq += (lap(target) - lap(pred)) ** 2
                acc += math.sqrt(sq)
                n += 1
        out.append(acc / n)
    return torch.tensor(out, dtype=torch.float64)


def _ref_structure_loss(pred, target, window=5):
    B, C, H, W = pred.shape
    r = window // 2

    def grad_mag(D, b):
        g = {}
        for y in range(1, H - 1):
            for x in range(1, W - 1):
                s = 0.0
                for c in range(C):
                    gx = (D[b, c, y, x + 1] - D[b, c, y, x - 1]).item()
                    gy = (D[b, c, y + 1, x] - D[b, c, y - 1, x]).item()
                    s += gx * gx + gy * gy
                g[(y, x)] = math.sqrt(s)
        return g

    out = []
    for b in range(B):
        gt, gp = grad_mag(target, b), grad_mag(pred, b)
        acc, n = 0.0, 0
        for y in range(1, H - 1):
            for x in range(1, W - 1):
                mt = max(gt[(yy, xx)] for yy in range(y - r, y + r + 1)
                         for xx in range(x - r, x + r + 1) if (yy, xx) in gt)
                mp = max(gp[(yy, xx)] for yy in range(y - r, y + r + 1)
                         for xx in range(x - r, x + r + 1) if (yy, xx) in gp)
                acc += abs(mt - mp)
                n += 1
        out.append(acc / n)
    return torch.tensor(out, dtype=torch.float64)


@pytest.mark.parametrize("shape", [(2, 1, 7, 9), (1, 2, 6, 6), (1, 1, 12, 5)])
def test_smooth_loss_matches_loops(shape):
    g = torch.Generator().manual_seed(sum(shape))
    pred = torch.randn(shape, generator=g, dtype=torch.float64)
    target = torch.randn(shape, generator=g, dtype=torch.float64)
    got = L.smooth_loss(pred, target, per_sample=True)
    torch.testing.assert_close(got, _ref_laplacian_loss(pred, target))
    torch.testing.assert_close(L.smooth_loss(pred, target), got.mean())


@pytest.mark.parametrize("shape,window", [((2, 1, 9, 8), 5), ((1, 1, 6, 11), 3), ((1, 2, 7, 7), 5)])
def test_structure_loss_matches_loops(shape, window):
    g = torch.Generator().manual_seed(7 + sum(shape))
    pred = torch.randn(shape, generator=g, dtype=torch.float64)
    target = torch.randn(shape, generator=g, dtype=torch.float64)
    got = L.structure_loss(pred, target, window=window, per_sample=True)
    torch.testing.assert_close(got, _ref_structure_loss(pred, target, window), atol=1e-9, rtol=1e-9)


def test_rec_loss_matches_loops():
    g = torch.Generator().manual_seed(3)
    pred, target = torch.randn(2, 3, 4, 5, generator=g), torch.randn(2, 3, 4, 5, generator=g)
    ref = sum(abs(pred[b, c, y, x].item() - target[b, c, y, x].item())
              for b in range(2) for c in range(3) for y in range(4) for x in range(5)) / 120
    assert L.rec_loss(pred, target).item() == pytest.approx(ref, rel=1e-6)


def test_losses_zero_on_identical_and_gradients_finite():
    x = torch.zeros(2, 1, 8, 8, requires_grad=True)  # flat: gradient magnitude 0 everywhere
    t = torch.zeros(2, 1, 8, 8)
    loss = L.structure_loss(x, t) + L.smooth_loss(x, t)
    loss.backward()
    assert torch.isfinite(x.grad).all()
    y = torch.randn(1, 1, 8, 8)
    assert L.structure_loss(y, y).item() == 0.0
    assert L.smooth_loss(y, y).item() == 0.0


def test_smooth_loss_ignores_affine_depth_change():
    # the Laplacian of a plane is 0: a tilted plane against a flat one costs nothing in L_sm
    yy, xx = torch.meshgrid(torch.arange(10.0), torch.arange(10.0), indexing="ij")
    plane = (0.1 * xx + 0.05 * yy)[None, None]
    assert L.smooth_loss(plane, torch.zeros_like(plane)).item() == pytest.approx(0.0, abs=1e-6)
    assert L.structure_loss(plane, torch.zeros_like(plane)).item() > 0.1


def test_animator_loss_weights_and_rgb_only_samples():
    g = torch.Generator().manual_seed(0)
    pred, target = torch.randn(2, 4, 16, 16, generator=g), torch.randn(2, 4, 16, 16, generator=g)
    loss = L.AnimatorLoss()  # paper defaults, no perceptual net
    assert (loss.weights.rec, loss.weights.sm, loss.weights.sp, loss.weights.vgg) == (200, 200, 50, 1)
    total, terms = loss(pred, target, torch.tensor([True, True]))
    ref_rec = (pred - target).abs().mean()
    ref_sm = L.smooth_loss(pred[:, 3:], target[:, 3:])
    ref_sp = L.structure_loss(pred[:, 3:], target[:, 3:])
    torch.testing.assert_close(terms["rec"], ref_rec)
    torch.testing.assert_close(total, 200 * ref_rec + 200 * ref_sm + 50 * ref_sp)
    # RGB-only: depth out of every term; changing the predicted depth changes nothing
    t1, terms1 = loss(pred, target, torch.tensor([False, False]))
    pred2 = pred.clone()
    pred2[:, 3] += 5.0
    t2, _ = loss(pred2, target, torch.tensor([False, False]))
    torch.testing.assert_close(t1, t2)
    torch.testing.assert_close(terms1["rec"], (pred[:, :3] - target[:, :3]).abs().mean())
    assert terms1["sm"].item() == 0.0 and terms1["sp"].item() == 0.0
    # mixed batch: depth terms average over the samples that have depth only
    _, tm = loss(pred, target, torch.tensor([True, False]))
    torch.testing.assert_close(tm["sm"], L.smooth_loss(pred[:1, 3:], target[:1, 3:]))
    with pytest.raises(ValueError, match="B,4,H,W"):
        loss(pred[:, :3], target[:, :3])


# --- perceptual -----------------------------------------------------------------------------

def _fake_torchvision_state_dict(seed=1):
    """A state dict in torchvision's vgg19 key format (features.* plus a classifier)."""
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for i, m in enumerate(P.make_vgg19_features()):
        if isinstance(m, torch.nn.Conv2d):
            sd[f"features.{i}.weight"] = torch.randn(m.weight.shape, generator=g) * 0.05
            sd[f"features.{i}.bias"] = torch.randn(m.bias.shape, generator=g) * 0.01
    sd["classifier.0.weight"] = torch.zeros(4, 4)
    return sd


def test_vgg_layout_matches_torchvision_names():
    names = [k for k, _ in P.make_vgg19_features().named_parameters()]
    convs = [0, 2, 5, 7, 10, 12, 14, 16, 19, 21, 23, 25, 28, 30, 32, 34]
    assert names == [f"{i}.{p}" for i in convs for p in ("weight", "bias")]


def test_vgg_loads_weights_from_env_and_config(tmp_path, monkeypatch):
    sd = _fake_torchvision_state_dict()
    path = tmp_path / "vgg19-dcbbb2c1.pth"
    torch.save(sd, path)
    monkeypatch.setenv(P.ENV_VAR, str(path))
    vgg = P.load_vgg19(None, fallback="off")
    assert vgg is not None
    torch.testing.assert_close(vgg.features[28].weight, sd["features.28.weight"])
    monkeypatch.delenv(P.ENV_VAR)
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "nohub"))
    assert P.find_vgg19_weights(None) is None
    vgg2 = P.load_vgg19(path)
    torch.testing.assert_close(vgg2.features[0].bias, sd["features.0.bias"])
    feats = vgg2(torch.rand(1, 3, 32, 32))
    assert [f.shape[1] for f in feats] == [64, 128, 256, 512, 512]
    assert [f.shape[-1] for f in feats] == [32, 16, 8, 4, 2]
    bad = tmp_path / "bad.pth"
    torch.save({"features.0.weight": torch.zeros(1)}, bad)
    with pytest.raises(ValueError, match="torchvision VGG-19"):
        P.load_vgg19(bad)


def test_vgg_fallbacks_without_weights(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv(P.ENV_VAR, raising=False)
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    P._warned.clear()
    assert P.load_vgg19(None, fallback="off") is None
    assert "perceptual loss L_vgg is off" in capsys.readouterr().err
    a, b = P.load_vgg19(None, fallback="random", seed=3), P.load_vgg19(None, fallback="random", seed=3)
    torch.testing.assert_close(a.features[10].weight, b.features[10].weight)
    assert "random" in capsys.readouterr().err
    with pytest.raises(ValueError):
        P.load_vgg19(None, fallback="imagenet")


def test_perceptual_loss_matches_explicit_sum():
    vgg = P.VGG19Features(_fake_torchvision_state_dict(2))
    g = torch.Generator().manual_seed(5)
    pred = torch.rand(2, 3, 64, 64, generator=g) * 2 - 1
    target = torch.rand(2, 3, 64, 64, generator=g) * 2 - 1
    weights = (1.0, 2.0, 3.0, 4.0, 5.0)
    loss = P.PerceptualLoss(vgg, scales=(1.0, 0.5, 0.25), layer_weights=weights)
    got = loss(pred, target)
    # reference: scale 0.25 (16 px) is skipped; layers by running the modules one at a time
    ref = 0.0
    for s in (1.0, 0.5):
        size = int(64 * s)
        p01 = (pred + 1) / 2
        t01 = (target + 1) / 2
        if s != 1.0:
            p01 = torch.nn.functional.interpolate(p01, size=(size, size), mode="bilinear",
                                                  antialias=True, align_corners=False)
            t01 = torch.nn.functional.interpolate(t01, size=(size, size), mode="bilinear",
                                                  antialias=True, align_corners=False)
        mean = torch.tensor(P.IMAGENET_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(P.IMAGENET_STD).view(1, 3, 1, 1)
        hp, ht = (p01 - mean) / std, (t01 - mean) / std
        k = 0
        for i in range(30):
            hp, ht = vgg.features[i](hp), vgg.features[i](ht)
            if i in (1, 6, 11, 20, 29):
                ref += weights[k] * (hp - ht).abs().mean().item()
                k += 1
    assert got.item() == pytest.approx(ref, rel=1e-5)
    pred.requires_grad_(True)
    loss(pred, target).backward()
    assert torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0
    assert loss(target, target).item() == 0.0


def test_warp_term_off_by_default_and_an_l1_of_the_warped_source_when_on():
    g = torch.Generator().manual_seed(5)
    pred, target, warped = (torch.rand(2, 4, 12, 12, generator=g) * 2 - 1 for _ in range(3))
    has_depth = torch.tensor([True, False])
    base, terms = L.AnimatorLoss()(pred, target, has_depth, warped=warped)
    assert "warp" not in terms  # the paper's loss
    on, terms_on = L.AnimatorLoss(L.LossWeights(warp=7.0))(pred, target, has_depth, warped=warped)
    # slow reference: mean |.| over RGB, plus depth for the sample that has it, averaged per sample
    per = []
    for b in range(2):
        vals = [abs(float(warped[b, c, y, x] - target[b, c, y, x]))
                for c in range(4 if has_depth[b] else 3) for y in range(12) for x in range(12)]
        rgb = sum(vals[: 3 * 144]) / (3 * 144)
        dep = sum(vals[3 * 144:]) / 144 if has_depth[b] else 0.0
        per.append((3 * rgb + (dep if has_depth[b] else 0.0)) / (4 if has_depth[b] else 3))
    assert float(terms_on["warp"]) == pytest.approx(sum(per) / 2, rel=1e-5)
    assert float(on) == pytest.approx(float(base) + 7.0 * sum(per) / 2, rel=1e-5)
    with pytest.raises(ValueError, match="warped source"):
        L.AnimatorLoss(L.LossWeights(warp=1.0))(pred, target, has_depth)


def test_rec_depth_weight_reweighs_the_depth_channel_only():
    g = torch.Generator().manual_seed(6)
    pred, target = (torch.rand(2, 4, 10, 10, generator=g) * 2 - 1 for _ in range(2))
    has_depth = torch.tensor([True, False])
    _, t1 = L.AnimatorLoss()(pred, target, has_depth)
    _, t5 = L.AnimatorLoss(L.LossWeights(rec_depth=5.0))(pred, target, has_depth)
    d = (pred - target).abs()
    rgb, dep = d[:, :3].mean((1, 2, 3)), d[:, 3].mean((1, 2))
    # with depth: (3 rgb + w dep) / (3 + w); without: rgb only, whatever w is
    assert float(t1["rec"]) == pytest.approx(float(((3 * rgb[0] + dep[0]) / 4 + rgb[1]) / 2), rel=1e-5)
    assert float(t5["rec"]) == pytest.approx(float(((3 * rgb[0] + 5 * dep[0]) / 8 + rgb[1]) / 2), rel=1e-5)


def test_flow_term_needs_its_inputs():
    pred = target = torch.zeros(1, 4, 8, 8)
    with pytest.raises(ValueError, match="ground-truth flow"):
        L.AnimatorLoss(L.LossWeights(flow=1.0))(pred, target)
    with pytest.raises(ValueError, match="ground-truth flow"):
        L.DistillLoss(flow_weight=1.0)(pred, target)
