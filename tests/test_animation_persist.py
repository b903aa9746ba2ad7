"""Persistence: safetensors round trip, inference API, import of the public LIA checkpoint layout.

Real LIA weights (``vox.pt``) cannot be downloaded here; the import is tested with a small random
checkpoint written in LIA's layout (``torch.save({"gen": ..., "dis": ..., "g_optim": ...,
"d_optim": ..., "args": Namespace})``), whose keys and shapes are spelled out below from LIA's
published architecture (``networks/encoder.py``, ``networks/styledecoder.py``), and with a
functional re-implementation of LIA's forward pass that runs on that state dict.
"""

import argparse
import json
import math

import pytest
import torch
import torch.nn.functional as F

from vfa.animation import Animator, ModelConfig, RGBDAnimator, import_lia_checkpoint, load_model, save_model
from vfa.animation.layers import identity_grid
from vfa.animation.persist import infer_lia_config, read_checkpoint
from vfa.errors import InputError


TINY = ModelConfig.preset("tiny-64")
SQRT2 = math.sqrt(2)


def _frames(b, seed, size=64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 4, size, size, generator=g) * 2 - 1


def _assert_same_state(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for k in sa:
        assert sa[k].dtype == sb[k].dtype, k
        assert torch.equal(sa[k], sb[k]), k


# -- save / load ----------------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["file", "dir"])
def test_save_load_round_trip_bit_exact(tmp_path, layout):
    torch.manual_seed(0)
    m = RGBDAnimator(TINY)
    with torch.no_grad():  # every parameter non-trivial, including the zero-initialised ones
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    path = tmp_path / ("m.safetensors" if layout == "file" else "m")
    save_model(m, path)
    if layout == "dir":
        assert json.loads((path / "config.json").read_text()) == TINY.to_dict()
    m2 = load_model(path)
    assert m2.config == TINY
    _assert_same_state(m, m2)
    src, drv = _frames(1, 1), _frames(2, 2)
    assert torch.equal(m.eval()(src, drv)["rgbd"], m2(src, drv)["rgbd"])
    _, _, meta = read_checkpoint(path)
    assert meta["format"].startswith("vfa.animation.RGBDAnimator")


def test_round_trip_keeps_dtype_and_unwraps_wrappers(tmp_path):
    torch.manual_seed(0)
    m = RGBDAnimator(TINY).to(torch.bfloat16)

    class Wrapper(torch.nn.Module):  # stands in for DDP's ``module`` attribute
        def __init__(self, inner):
            super().__init__()
            self.module = inner

    save_model(Wrapper(m), tmp_path / "bf16.safetensors")
    m2 = load_model(tmp_path / "bf16.safetensors")
    assert next(m2.parameters()).dtype == torch.bfloat16
    _assert_same_state(m, m2)
    assert not any(k.startswith(("module.", "_orig_mod.")) for k in read_checkpoint(tmp_path / "bf16.safetensors")[1])


def test_load_errors(tmp_path):
    with pytest.raises(InputError, match="no such model file"):
        load_model(tmp_path / "missing.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file at all")
    with pytest.raises(InputError, match="safetensors"):
        load_model(bad)
    from safetensors.torch import save_file

    save_file({"x": torch.zeros(2)}, str(tmp_path / "noconf.safetensors"))
    with pytest.raises(InputError, match="no model config"):
        load_model(tmp_path / "noconf.safetensors")
    torch.manual_seed(0)
    save_model(RGBDAnimator(TINY), tmp_path / "ok.safetensors")
    state = read_checkpoint(tmp_path / "ok.safetensors")[1]
    state.pop(next(iter(state)))
    save_file(state, str(tmp_path / "short.safetensors"), metadata={"vfa_config": json.dumps(TINY.to_dict())})
    with pytest.raises(InputError, match="missing"):
        load_model(tmp_path / "short.safetensors")


def test_animator_from_pretrained(tmp_path):
    torch.manual_seed(0)
    m = RGBDAnimator(TINY)
    save_model(m, tmp_path / "m.safetensors")
    anim = Animator.from_pretrained(tmp_path / "m.safetensors", device="cpu", batch_size=2)
    src, drv, ref = _frames(1, 1), _frames(5, 2), _frames(1, 3)
    rgbd, flow = anim.animate(src[0], drv, driving_ref=ref[0])
    assert rgbd.shape == (5, 4, 64, 64) and flow.shape == (5, 64, 64, 2)
    assert rgbd.abs().max() <= 1 and not rgbd.requires_grad
    with torch.no_grad():
        d = m.eval().dense_flow(src, drv, driving_ref=ref)
    torch.testing.assert_close(rgbd, d["rgbd"].clamp(-1, 1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(flow, d["flow"], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="driving should have shape"):
        anim.animate(src, torch.zeros(2, 4, 32, 32))
    # streaming, frame by frame, with the first frame as reference: same frames as the batch call
    chunks = list(anim.animate_stream(src[0], iter(drv), driving_ref="first"))
    assert [c[0].shape[0] for c in chunks] == [2, 2, 1]
    rgbd_first, flow_first = anim.animate(src, drv, driving_ref=drv[0])
    torch.testing.assert_close(torch.cat([c[0] for c in chunks]), rgbd_first, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(torch.cat([c[1] for c in chunks]), flow_first, atol=1e-5, rtol=1e-5)
    # one source per driving frame
    srcs = _frames(5, 7)
    rgbd_each, _ = anim.animate(srcs, drv)
    with torch.no_grad():
        torch.testing.assert_close(rgbd_each, m(srcs, drv)["rgbd"].clamp(-1, 1), atol=1e-5, rtol=1e-5)


# -- LIA layout -----------------------------------------------------------------------------------
def make_lia_gen_state(size, ch, latent, motion, n_fc, seed=0, random=True):
    """State dict with the keys/shapes of LIA's ``Generator`` (``ch``: resolution -> width).

    ``random=False`` fills zeros (fast, for shape-only checks of the paper-size layout).
    """
    g = torch.Generator().manual_seed(seed)

    def r(*shape, scale=1.0):
        return torch.randn(*shape, generator=g) * scale if random else torch.zeros(*shape)

    k = torch.tensor([1.0, 3, 3, 1])
    k = (k[None] * k[:, None]) / 64
    sd = {}
    log = int(math.log2(size))
    sd["enc.net_app.convs.0.0.weight"] = r(ch[size], 3, 1, 1)
    sd["enc.net_app.convs.0.1.bias"] = r(1, ch[size], 1, 1, scale=0.1)
    res = size
    for i in range(1, log - 1):
        cin, cout = ch[res], ch[res // 2]
        p = f"enc.net_app.convs.{i}."
        sd[p + "conv1.0.weight"] = r(cin, cin, 3, 3)
        sd[p + "conv1.1.bias"] = r(1, cin, 1, 1, scale=0.1)
        sd[p + "conv2.0.kernel"] = k.clone()
        sd[p + "conv2.1.weight"] = r(cout, cin, 3, 3)
        sd[p + "conv2.2.bias"] = r(1, cout, 1, 1, scale=0.1)
        sd[p + "skip.0.kernel"] = k.clone()
        sd[p + "skip.1.weight"] = r(cout, cin, 1, 1)
        res //= 2
    sd[f"enc.net_app.convs.{log - 1}.weight"] = r(latent, ch[4], 4, 4)
    for i in range(n_fc):
        out = motion if i == n_fc - 1 else latent
        sd[f"enc.fc.{i}.weight"] = r(out, latent)
        sd[f"enc.fc.{i}.bias"] = r(out, scale=0.1)
    sd["dec.direction.weight"] = r(latent, motion)
    sd["dec.input.input"] = r(1, ch[4], 4, 4)

    def styled(p, cin, cout, up):
        sd[p + "conv.weight"] = r(1, cout, cin, 3, 3)
        if up:
            sd[p + "conv.blur.kernel"] = k.clone() * 4
        sd[p + "conv.modulation.weight"] = r(cin, latent)
        sd[p + "conv.modulation.bias"] = 1 + r(cin, scale=0.1)
        sd[p + "noise.weight"] = torch.zeros(1)
        sd[p + "activate.bias"] = r(1, cout, 1, 1, scale=0.1)

    styled("dec.conv1.", ch[4], ch[4], False)
    sd["dec.to_rgb1.conv.0.weight"] = r(3, ch[4], 1, 1)
    sd["dec.to_rgb1.conv.1.bias"] = torch.zeros(1, 3, 1, 1)
    sd["dec.to_rgb1.bias"] = torch.zeros(1, 3, 1, 1)
    cin = ch[4]
    for lvl, res in enumerate(2**i for i in range(3, log + 1)):
        cout = ch[res]
        styled(f"dec.convs.{2 * lvl}.", cin, cout, True)
        styled(f"dec.convs.{2 * lvl + 1}.", cout, cout, False)
        p = f"dec.to_rgbs.{lvl}."
        sd[p + "upsample.kernel"] = k.clone() * 4
        sd[p + "conv.0.weight"] = r(3, cout, 1, 1)
        sd[p + "conv.1.bias"] = r(1, 3, 1, 1, scale=0.1)
        sd[p + "bias"] = r(1, 3, 1, 1, scale=0.1)
        p = f"dec.to_flows.{lvl}."
        sd[p + "upsample.kernel"] = k.clone() * 4
        sd[p + "conv.weight"] = r(1, 3, cout, 1, 1, scale=0.3)
        sd[p + "conv.modulation.weight"] = r(cout, latent)
        sd[p + "conv.modulation.bias"] = 1 + r(cout, scale=0.1)
        sd[p + "bias"] = r(1, 3, 1, 1, scale=0.1)
        cin = cout
    return sd


def lia_reference_rgb(sd, src, drv, size, ref=None, trace=None):
    """LIA's forward written out functionally on its state dict (fused grouped modulated convs).

    One deliberate difference from LIA's code: the identity grid uses pixel centres
    (``align_corners=False``, VFA's flow convention) instead of ``linspace(-1, 1)``.
    Returns ``(rgb (B,3,H,W), final flow (B,H,W,2))``.
    """
    k1 = torch.tensor([1.0, 3, 3, 1])
    kern = (k1[None] * k1[:, None]) / 64

    def blur(x, pad, gain=1.0):
        c = x.shape[1]
        x = F.pad(x, [pad[0], pad[1], pad[0], pad[1]])
        return F.conv2d(x, (kern * gain)[None, None].expand(c, 1, 4, 4), groups=c)

    def upsample(x):
        b, c, h, w = x.shape
        z = torch.zeros(b, c, 2 * h, 2 * w)
        z[:, :, ::2, ::2] = x
        return blur(z, (2, 1), gain=4.0)

    def eqconv(x, w, stride=1, padding=0):
        return F.conv2d(x, w / math.sqrt(w[0].numel()), stride=stride, padding=padding)

    def flrelu(x, b):
        return F.leaky_relu(x + b.view(1, -1, 1, 1), 0.2) * SQRT2

    def eqlinear(x, w, b):
        return F.linear(x, w / math.sqrt(w.shape[1]), b)

    def encode(x):
        h = flrelu(eqconv(x, sd["enc.net_app.convs.0.0.weight"]), sd["enc.net_app.convs.0.1.bias"])
        outs = [h]
        i = 1
        while f"enc.net_app.convs.{i}.conv1.0.weight" in sd:
            p = f"enc.net_app.convs.{i}."
            c1 = flrelu(eqconv(h, sd[p + "conv1.0.weight"], padding=1), sd[p + "conv1.1.bias"])
            c2 = flrelu(eqconv(blur(c1, (2, 2)), sd[p + "conv2.1.weight"], stride=2), sd[p + "conv2.2.bias"])
            sk = eqconv(blur(h, (1, 1)), sd[p + "skip.1.weight"], stride=2)
            h = (c2 + sk) / SQRT2
            outs.append(h)
            i += 1
        z = eqconv(h, sd[f"enc.net_app.convs.{i}.weight"]).flatten(1)
        return z, outs[-2::-1]

    def fc(z):
        i = 0
        while f"enc.fc.{i}.weight" in sd:
            z = eqlinear(z, sd[f"enc.fc.{i}.weight"], sd[f"enc.fc.{i}.bias"])
            i += 1
        return z

    def modconv(x, p, style, demod=True, up=False):
        b, cin, h, w = x.shape
        weight = sd[p + "conv.weight"]
        kk = weight.shape[-1]
        s = eqlinear(style, sd[p + "conv.modulation.weight"], sd[p + "conv.modulation.bias"])
        wt = weight / math.sqrt(cin * kk * kk) * s.view(b, 1, cin, 1, 1)
        if demod:
            wt = wt * torch.rsqrt(wt.pow(2).sum([2, 3, 4]) + 1e-8).view(b, -1, 1, 1, 1)
        o = wt.shape[1]
        if up:
            wt = wt.transpose(1, 2).reshape(b * cin, o, kk, kk)
            out = F.conv_transpose2d(x.reshape(1, b * cin, h, w), wt, stride=2, groups=b)
            return blur(out.view(b, o, out.shape[2], out.shape[3]), (1, 1), gain=4.0)
        out = F.conv2d(x.reshape(1, b * cin, h, w), wt.reshape(b * o, cin, kk, kk), padding=kk // 2, groups=b)
        return out.view(b, o, h, w)

    def styled(x, p, style, up=False):
        return flrelu(modconv(x, p, style, up=up), sd[p + "activate.bias"])

    z_s, feats = encode(src)
    z_d, _ = encode(drv)
    q = torch.linalg.qr(sd["dec.direction.weight"]).Q
    if ref is None:
        latent = z_s + fc(z_d) @ q.t()
    else:
        latent = z_s + (fc(z_d) - fc(encode(ref)[0]) + fc(z_s)) @ q.t()
    if trace is not None:
        trace.update(z=z_s, feats=feats, latent=latent, flows=[])
    b = src.shape[0]
    out = styled(sd["dec.input.input"].repeat(b, 1, 1, 1), "dec.conv1.", latent)
    rgb = logits = None
    for lvl, feat in enumerate(feats):
        out = styled(out, f"dec.convs.{2 * lvl}.", latent, up=True)
        out = styled(out, f"dec.convs.{2 * lvl + 1}.", latent)
        p = f"dec.to_flows.{lvl}."
        lg = modconv(out, p, latent, demod=False) + sd[p + "bias"]
        logits = lg if logits is None else lg + upsample(logits)
        grid = identity_grid(out.shape[2], out.shape[3])
        flow = torch.tanh(logits[:, :2]).permute(0, 2, 3, 1) + grid
        mask = torch.sigmoid(logits[:, 2:3])
        if trace is not None:
            trace["flows"].append(flow)
        fw = F.grid_sample(feat, flow, align_corners=False) * mask
        out = fw + out * (1 - mask)
        p = f"dec.to_rgbs.{lvl}."
        r = flrelu(eqconv(fw, sd[p + "conv.0.weight"]), sd[p + "conv.1.bias"]) + sd[p + "bias"]
        rgb = r if rgb is None else r + upsample(rgb)
    return rgb, flow


LIA_CH = {4: 32, 8: 32, 16: 32, 32: 16, 64: 16}  # tiny-64's widths


def _write_lia_checkpoint(path, seed=0):
    gen = make_lia_gen_state(64, LIA_CH, latent=32, motion=8, n_fc=3, seed=seed)
    ckpt = {
        "gen": gen,
        "dis": {"convs.0.0.weight": torch.randn(16, 3, 1, 1)},
        "g_optim": {"state": {}, "param_groups": []},
        "d_optim": {"state": {}, "param_groups": []},
        "args": argparse.Namespace(size=64, latent_dim_style=32, latent_dim_motion=8, channel_multiplier=1),
    }
    torch.save(ckpt, path)
    return gen


def test_lia_import_copies_rgb_parts(tmp_path):
    gen = _write_lia_checkpoint(tmp_path / "vox.pt")
    cfg = infer_lia_config(gen)
    assert (cfg.size, cfg.channels, cfg.latent_dim, cfg.motion_dim, cfg.motion_mlp_layers) == (
        64, (32, 32, 32, 16, 16), 32, 8, 3)
    torch.manual_seed(0)
    model, report = import_lia_checkpoint(tmp_path / "vox.pt")
    sd = model.state_dict()
    torch.testing.assert_close(sd["motion.weight"], gen["dec.direction.weight"], rtol=0, atol=0)
    torch.testing.assert_close(sd["generator.to_flows.2.conv.weight"], gen["dec.to_flows.2.conv.weight"], rtol=0, atol=0)
    torch.testing.assert_close(sd["encoder.fc.1.bias"], gen["enc.fc.1.bias"], rtol=0, atol=0)
    stem = sd["encoder.net_app.convs.0.0.weight"]
    assert stem.shape == (16, 4, 1, 1)
    # equalised lr: effective weight = w / sqrt(fan_in); fan_in is 4 here, 3 in LIA
    torch.testing.assert_close(stem[:, :3] / 2, gen["enc.net_app.convs.0.0.weight"] / math.sqrt(3))
    assert torch.all(stem[:, 3] == 0)
    assert all(k.endswith((".kernel", "noise.weight")) or k.startswith("dec.to_rgb1.") for k in report["ignored"])
    assert all(k.startswith(("generator.to_depths", "generator.depth_dicts", "flow_generator.")) or
               k == "encoder.net_app.convs.0.0.weight" for k in report["initialised"]
               if k not in report["loaded"])
    n_loadable = sum(1 for k in gen if not (k.endswith(("kernel", "noise.weight")) or k.startswith("dec.to_rgb1.")))
    assert len(report["loaded"]) == n_loadable


def test_checkpoint_model_config_of_each_format(tmp_path):
    """checkpoint_model_config: the saved config of a save_model file and folder and of a trainer
    checkpoint, None for LIA (it has none), and load_pretrained's errors for a missing or foreign file."""
    from vfa.animation.persist import checkpoint_model_config

    model = RGBDAnimator("tiny-64")
    save_model(model, tmp_path / "m.safetensors")
    save_model(model, tmp_path / "folder")
    torch.save({"model": model.state_dict(), "model_config": model.config.to_dict()}, tmp_path / "step.pt")
    for p in ("m.safetensors", "folder", "step.pt"):
        assert checkpoint_model_config(tmp_path / p) == model.config
    _write_lia_checkpoint(tmp_path / "vox.pt")
    assert checkpoint_model_config(tmp_path / "vox.pt") is None
    with pytest.raises(InputError, match="not found"):
        checkpoint_model_config(tmp_path / "none.safetensors")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="neither a vfa trainer checkpoint nor a LIA"):
        checkpoint_model_config(tmp_path / "other.pt")


@pytest.mark.parametrize("relative", [False, True])
def test_lia_import_reproduces_lia_forward(tmp_path, relative):
    gen = _write_lia_checkpoint(tmp_path / "vox.pt", seed=3)
    model, _ = import_lia_checkpoint(tmp_path / "vox.pt")
    model.eval()
    src, drv, ref = _frames(2, 1), _frames(2, 2), _frames(1, 4)
    with torch.no_grad():
        rgb_ref, flow_ref = lia_reference_rgb(gen, src[:, :3], drv[:, :3], 64, ref=ref[:, :3] if relative else None)
        out = model(src, drv, driving_ref=ref if relative else None)
    assert flow_ref.sub(identity_grid(64, 64)).abs().mean() > 0.01  # a real, non-identity flow
    torch.testing.assert_close(out["flow"], flow_ref, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out["rgbd"][:, :3], rgb_ref, atol=1e-4, rtol=1e-4)
    # the imported RGB path ignores the depth channel until trained
    src2, drv2 = src.clone(), drv.clone()
    src2[:, 3] = -1
    drv2[:, 3] = torch.rand(2, 64, 64)
    with torch.no_grad():
        out2 = model(src2, drv2, driving_ref=ref if relative else None)
    torch.testing.assert_close(out2["rgbd"][:, :3], out["rgbd"][:, :3], atol=1e-5, rtol=1e-5)


def test_lia_vox_layout_maps_onto_paper_256():
    """LIA's vox.pt generator (size 256, 512..64 widths, 512 x 20 motion, 5 fc layers) -> paper-256."""
    lia_ch = {4: 512, 8: 512, 16: 512, 32: 512, 64: 256, 128: 128, 256: 64}
    gen = make_lia_gen_state(256, lia_ch, latent=512, motion=20, n_fc=5, random=False)
    assert infer_lia_config(gen) == ModelConfig.preset("paper-256")
    n_lia = sum(v.numel() for k, v in gen.items() if not k.endswith(("kernel", "noise.weight")))
    assert 45e6 < n_lia < 46e6  # LIA's generator is ~45M parameters
    torch.manual_seed(0)
    model, report = import_lia_checkpoint({"gen": gen, "args": argparse.Namespace(size=256)})
    assert model.config == ModelConfig.preset("paper-256")
    n_loaded = sum(model.state_dict()[k].numel() for k in report["loaded"])
    n_to_rgb1 = sum(v.numel() for k, v in gen.items() if k.startswith("dec.to_rgb1."))  # unused by LIA
    assert n_loaded == n_lia - n_to_rgb1 + 64  # + the zero depth input channel of the stem


def test_lia_import_errors(tmp_path):
    with pytest.raises(InputError, match="no such checkpoint"):
        import_lia_checkpoint(tmp_path / "nothere.pt")
    torch.save({"gen": {"foo": torch.zeros(1)}}, tmp_path / "odd.pt")
    with pytest.raises(InputError, match="not a LIA generator state"):
        import_lia_checkpoint(tmp_path / "odd.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(InputError, match="not a loadable torch checkpoint"):
        import_lia_checkpoint(tmp_path / "junk.pt")
    gen = _write_lia_checkpoint(tmp_path / "vox.pt")
    with pytest.raises(InputError, match="do not fit"):
        import_lia_checkpoint(gen, config=TINY.replace(channels=(32, 32, 32, 32, 16)))
    partial = {k: v for k, v in gen.items() if not k.startswith("dec.to_flows.1.")}
    with pytest.raises(InputError, match="lacks"):
        import_lia_checkpoint({"gen": partial})
