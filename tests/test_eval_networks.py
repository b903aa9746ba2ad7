"""LPIPS and FID's InceptionV3 written here, loaded from small random checkpoints in the public key
layouts (torchvision AlexNet/VGG16 ``features.*``, lpips ``lin<k>.model.1.weight``, pytorch-fid's
``pt_inception`` names), checked against independent references."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vfa.errors import InputError
from vfa.evaluation.fid import FIDInception, load_fid_inception
from vfa.evaluation.lpips import BACKBONES, LPIPS, load_lpips

ALEX_CONVS = {0: (64, 3, 11), 3: (192, 64, 5), 6: (384, 192, 3), 8: (256, 384, 3), 10: (256, 256, 3)}


def _alex_state(seed=0):
    """A torchvision-AlexNet-shaped state dict (random), with a (small, ignored) classifier."""
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for i, (co, ci, k) in ALEX_CONVS.items():
        sd[f"features.{i}.weight"] = torch.randn(co, ci, k, k, generator=g) / (ci * k * k) ** 0.5
        sd[f"features.{i}.bias"] = torch.randn(co, generator=g) * 0.1
    sd["classifier.1.weight"] = torch.zeros(4, 9)
    return sd


def _lin_state(channels, seed=1):
    g = torch.Generator().manual_seed(seed)
    return {f"lin{k}.model.1.weight": torch.rand(1, c, 1, 1, generator=g) for k, c in enumerate(channels)}


def _ref_lpips(sd, lin, x, y):
    """AlexNet LPIPS written out from the state dicts with functional ops (no module of ours)."""
    shift = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
    scale = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)

    def taps(h):
        h = (h - shift) / scale
        out = []
        for i, (stride, pad) in zip((0, 3, 6, 8, 10), ((4, 2), (1, 2), (1, 1), (1, 1), (1, 1))):
            if i in (3, 6):
                h = F.max_pool2d(h, 3, 2)
            h = F.relu(F.conv2d(h, sd[f"features.{i}.weight"], sd[f"features.{i}.bias"], stride, pad))
            out.append(h)
        return out

    total = 0.0
    for k, (a, b) in enumerate(zip(taps(x), taps(y))):
        a = a / (a.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
        b = b / (b.pow(2).sum(1, keepdim=True).sqrt() + 1e-10)
        w = lin[f"lin{k}.model.1.weight"].view(-1)
        total = total + torch.einsum("bchw,c->b", (a - b) ** 2, w) / (a.shape[2] * a.shape[3])
    return total


def test_lpips_keys_are_the_public_layouts():
    m = LPIPS("alex")
    keys = set(m.state_dict())
    want = {f"features.{i}.{p}" for i in ALEX_CONVS for p in ("weight", "bias")}
    want |= {f"lin{k}.model.1.weight" for k in range(5)}
    assert keys == want
    for k, c in enumerate(BACKBONES["alex"]["channels"]):
        assert tuple(m.state_dict()[f"lin{k}.model.1.weight"].shape) == (1, c, 1, 1)
    v = LPIPS("vgg16").state_dict()
    convs = [0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28]
    assert {k for k in v if k.startswith("features.")} == {f"features.{i}.{p}" for i in convs
                                                           for p in ("weight", "bias")}
    # torchvision's parameter counts of the two ``features`` stacks
    assert sum(t.numel() for k, t in m.state_dict().items() if k.startswith("features.")) == 2469696
    assert sum(t.numel() for k, t in v.items() if k.startswith("features.")) == 14714688


def test_lpips_loaded_matches_reference(tmp_path):
    from safetensors.torch import save_file

    sd, lin = _alex_state(), _lin_state(BACKBONES["alex"]["channels"])
    save_file(sd, tmp_path / "alexnet.safetensors")
    torch.save(lin, tmp_path / "alex.pth")  # the lpips package ships a torch.save file
    m = load_lpips(tmp_path / "alex.pth", tmp_path / "alexnet.safetensors")
    assert m.backbone == "alex"
    g = torch.Generator().manual_seed(3)
    x = torch.rand(2, 3, 64, 64, generator=g) * 2 - 1
    y = (x + 0.3 * torch.randn(2, 3, 64, 64, generator=g)).clamp(-1, 1)
    got = m(x, y)
    ref = _ref_lpips(sd, lin, x, y)
    np.testing.assert_allclose(got.numpy(), ref.numpy(), rtol=1e-4)
    assert torch.all(got > 0)
    assert torch.all(m(x, x) == 0)  # identical images: 0
    np.testing.assert_allclose(m(y, x).numpy(), got.numpy(), rtol=1e-6)  # symmetric
    m.train()
    assert not m.training  # dropout never on


def test_lpips_weight_errors(tmp_path):
    sd, lin = _alex_state(), _lin_state(BACKBONES["alex"]["channels"])
    torch.save(sd, tmp_path / "alex_bb.pth")
    bad_lin = dict(lin)
    del bad_lin["lin3.model.1.weight"]
    torch.save(bad_lin, tmp_path / "lin_missing.pth")
    with pytest.raises(InputError, match="lin3.model.1.weight"):
        load_lpips(tmp_path / "lin_missing.pth", tmp_path / "alex_bb.pth")
    with pytest.raises(InputError, match="not vgg16"):
        load_lpips(tmp_path / "lin_missing.pth", tmp_path / "alex_bb.pth", backbone="vgg16")
    torch.save({"features.0.weight": torch.zeros(64, 3, 7, 7)}, tmp_path / "odd.pth")
    with pytest.raises(InputError, match="neither AlexNet"):
        load_lpips(tmp_path / "alex.pth", tmp_path / "odd.pth")
    with pytest.raises(InputError, match="no such weights file"):
        load_lpips(tmp_path / "nope.pth", tmp_path / "alex_bb.pth")
    wrong = dict(lin)
    wrong["lin0.model.1.weight"] = torch.zeros(1, 3, 1, 1)
    torch.save(wrong, tmp_path / "lin_wrong.pth")
    with pytest.raises(InputError, match="has shape"):
        load_lpips(tmp_path / "lin_wrong.pth", tmp_path / "alex_bb.pth")


def test_weights_with_code_are_refused(tmp_path):
    import os

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    torch.save({"lin0.model.1.weight": Evil()}, tmp_path / "evil.pth")
    torch.save(_alex_state(), tmp_path / "alex_bb.pth")
    with pytest.raises(InputError, match="refused"):
        load_lpips(tmp_path / "evil.pth", tmp_path / "alex_bb.pth")


def _fid_state(seed=0):
    """pytorch-fid's key layout (torchvision Inception3 names, with ``num_batches_tracked`` and the
    1008-way ``fc``), random values, batch-norm statistics near identity."""
    g = torch.Generator().manual_seed(seed)
    sd = {}
    for k, t in FIDInception().state_dict().items():
        if k.endswith("conv.weight"):
            fan = t[0].numel()
            sd[k] = torch.randn(t.shape, generator=g) * (2.0 / fan) ** 0.5
        elif k.endswith("running_var"):
            sd[k] = 0.5 + torch.rand(t.shape, generator=g)
        elif k.endswith(("running_mean", "bn.bias")):
            sd[k] = 0.1 * torch.randn(t.shape, generator=g)
        elif k.endswith("bn.weight"):
            sd[k] = 0.5 + torch.rand(t.shape, generator=g)
        else:
            sd[k] = t.clone()
    for k in list(sd):
        if k.endswith("bn.running_var"):
            sd[k.replace("running_var", "num_batches_tracked")] = torch.tensor(0)
    sd["fc.weight"] = torch.zeros(1008, 2048)
    sd["fc.bias"] = torch.zeros(1008)
    return sd


def test_fid_inception_layout_and_loading(tmp_path):
    m = FIDInception()
    n = sum(p.numel() for p in m.parameters())
    # torchvision's inception_v3 without aux logits is 23,834,568 parameters with its 1000-way fc
    assert n == 23834568 - (2048 * 1000 + 1000)
    for key in ("Conv2d_1a_3x3.conv.weight", "Mixed_5b.branch_pool.bn.running_mean",
                "Mixed_6e.branch7x7dbl_5.conv.weight", "Mixed_7c.branch3x3dbl_3b.bn.running_var"):
        assert key in m.state_dict()
    sd = _fid_state()
    torch.save(sd, tmp_path / "pt_inception.pth")
    loaded = load_fid_inception(tmp_path / "pt_inception.pth")
    for k, t in loaded.state_dict().items():
        if not k.endswith("num_batches_tracked"):
            assert torch.equal(t, sd[k]), k
    bad = dict(sd)
    del bad["Mixed_6b.branch7x7_2.bn.weight"]
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(InputError, match="Mixed_6b.branch7x7_2.bn.weight"):
        load_fid_inception(tmp_path / "bad.pth")


def test_fid_features_and_identical_sets(tmp_path):
    from safetensors.torch import save_file

    from vfa.evaluation.metrics import FeatureMoments

    sd = {k: v for k, v in _fid_state(1).items() if not k.endswith("num_batches_tracked")}
    save_file(sd, tmp_path / "fid.safetensors")
    m = load_fid_inception(tmp_path / "fid.safetensors")
    g = torch.Generator().manual_seed(0)
    x = torch.rand(3, 3, 64, 64, generator=g) * 2 - 1
    f = m(x)
    assert f.shape == (3, 2048) and torch.isfinite(f).all() and f.std() > 0
    assert torch.allclose(m(x[:1]), f[:1], atol=1e-5)  # batch-independent (eval-mode batch norm)
    a, b = FeatureMoments(2048), FeatureMoments(2048)
    a.add(f)
    b.add(m(x))
    # ~0: rounding-level eigenvalues of the rank-2 covariance add a few 1e-6 of its trace
    assert abs(a.fid(b)) < 1e-5 * float(np.trace(a.cov()))
    c = FeatureMoments(2048)
    c.add(m(-x))
    assert a.fid(c) > 1e-3


def test_the_lpips_packages_own_linear_layers_load(tmp_path):
    """The real v0.1 files the ``lpips`` package ships (legacy pickles saved on CUDA) load weights-only,
    bit for bit; skipped where the package is not installed (it pulls torchvision, so it is not a
    dependency). Found without importing it."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.find_spec("lpips")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("the lpips package is not installed")
    wdir = Path(spec.submodule_search_locations[0]) / "weights" / "v0.1"
    from vfa.safeload import load_torch_file

    torch.save(_alex_state(), tmp_path / "alex_bb.pth")
    m = load_lpips(wdir / "alex.pth", tmp_path / "alex_bb.pth")
    for k, t in load_torch_file(wdir / "alex.pth").items():
        assert torch.equal(m.state_dict()[k], t), k
    vgg = load_torch_file(wdir / "vgg.pth")
    own = LPIPS("vgg16").state_dict()
    assert {k: tuple(t.shape) for k, t in vgg.items()} == {k: tuple(own[k].shape) for k in vgg}
