"""Layers of the animation network against slow, obviously-right references."""

import math

import pytest
import torch
import torch.nn.functional as F

from vfa.animation.layers import (
    Blur,
    ConvLayer,
    ModulatedConv2d,
    Upsample,
    identity_grid,
    make_kernel,
    offsets_to_flow,
    upfirdn2d,
    warp,
)


def _upfirdn_naive(x, k, up, down, pad):
    """Zero insertion by explicit index loop, padding, then a Python loop over the filter taps."""
    b, c, h, w = x.shape
    z = torch.zeros(b, c, h * up, w * up, dtype=x.dtype)
    for i in range(h):
        for j in range(w):
            z[:, :, i * up, j * up] = x[:, :, i, j]
    p0, p1 = pad
    z = F.pad(z, [p0, p1, p0, p1])
    kh, kw = k.shape
    oh, ow = z.shape[2] - kh + 1, z.shape[3] - kw + 1
    out = torch.zeros(b, c, oh, ow, dtype=x.dtype)
    for a in range(kh):
        for bb in range(kw):
            # true convolution: flipped kernel
            out += k[kh - 1 - a, kw - 1 - bb] * z[:, :, a:a + oh, bb:bb + ow]
    return out[:, :, ::down, ::down]


@pytest.mark.parametrize("up,down,pad", [(1, 1, (1, 2)), (2, 1, (2, 1)), (1, 2, (1, 1)), (2, 2, (1, 1))])
def test_upfirdn2d_matches_naive(up, down, pad):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, 5, 6, generator=g, dtype=torch.float64)
    k = torch.rand(4, 4, generator=g, dtype=torch.float64)  # asymmetric: catches a missing flip
    ref = _upfirdn_naive(x, k, up, down, pad)
    got = upfirdn2d(x, k, up=up, down=down, pad=pad)
    assert got.shape == ref.shape
    torch.testing.assert_close(got, ref, rtol=1e-12, atol=1e-12)


def test_upsample_and_blur_keep_constants_in_the_interior():
    x = torch.full((1, 2, 8, 8), 3.0)
    up = Upsample()(x)
    assert up.shape == (1, 2, 16, 16)
    torch.testing.assert_close(up[:, :, 2:-2, 2:-2], torch.full((1, 2, 12, 12), 3.0))
    bl = Blur((1, 3, 3, 1), pad=(2, 1))(x)
    assert bl.shape == (1, 2, 8, 8)
    torch.testing.assert_close(bl[:, :, 2:-2, 2:-2], torch.full((1, 2, 4, 4), 3.0))
    assert make_kernel((1, 3, 3, 1)).sum().item() == pytest.approx(1.0)


def test_downsampling_convlayer_halves_resolution():
    layer = ConvLayer(3, 5, 3, downsample=True)
    assert layer(torch.randn(2, 3, 16, 16)).shape == (2, 5, 8, 8)


def _modconv_fused_reference(conv: ModulatedConv2d, x, style):
    """LIA/StyleGAN2's fused form: per-sample modulated weights, grouped (transposed) convolution."""
    b, cin, h, w = x.shape
    k = conv.kernel_size
    s = F.linear(style, conv.modulation.weight * conv.modulation.scale, conv.modulation.bias)
    weight = conv.scale * conv.weight * s.view(b, 1, cin, 1, 1)  # (B,O,I,k,k)
    if conv.demodulate:
        weight = weight * torch.rsqrt(weight.pow(2).sum([2, 3, 4]) + 1e-8).view(b, -1, 1, 1, 1)
    o = weight.shape[1]
    if conv.upsample:
        wt = weight.transpose(1, 2).reshape(b * cin, o, k, k)
        out = F.conv_transpose2d(x.reshape(1, b * cin, h, w), wt, stride=2, groups=b)
        out = out.view(b, o, out.shape[2], out.shape[3])
        return conv.blur(out)
    out = F.conv2d(x.reshape(1, b * cin, h, w), weight.view(b * o, cin, k, k), padding=k // 2, groups=b)
    return out.view(b, o, h, w)


@pytest.mark.parametrize("upsample,demodulate,k", [(False, True, 3), (True, True, 3), (False, False, 1)])
def test_modulated_conv_equals_fused_grouped_form(upsample, demodulate, k):
    torch.manual_seed(0)
    conv = ModulatedConv2d(6, 5, k, style_dim=7, demodulate=demodulate, upsample=upsample).double()
    with torch.no_grad():
        conv.modulation.bias.normal_()  # per-sample styles that differ clearly
    x = torch.randn(3, 6, 8, 8, dtype=torch.float64)
    style = torch.randn(3, 7, dtype=torch.float64)
    got = conv(x, style)
    ref = _modconv_fused_reference(conv, x, style)
    assert got.shape == ((3, 5, 16, 16) if upsample else (3, 5, 8, 8))
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-10)


def test_demodulation_normalises_output_channels():
    """With demodulation, unit-variance i.i.d. input gives unit-variance output channels."""
    torch.manual_seed(1)
    conv = ModulatedConv2d(64, 8, 3, style_dim=4)
    style = torch.randn(2, 4) * 3
    out = conv(torch.randn(2, 64, 48, 48), style)
    std = out[:, :, 2:-2, 2:-2].std(dim=(2, 3))
    assert torch.all((std - 1).abs() < 0.1), std


def test_identity_grid_and_warp_conventions():
    h, w = 5, 7
    g = identity_grid(h, w, dtype=torch.float64)
    assert g.shape == (1, h, w, 2)
    # pixel centres, align_corners=False: x = (2j+1)/W - 1 (x first)
    assert g[0, 0, 0, 0].item() == pytest.approx(1 / w - 1)
    assert g[0, 0, 0, 1].item() == pytest.approx(1 / h - 1)
    assert g[0, h - 1, w - 1, 0].item() == pytest.approx(1 - 1 / w)
    x = torch.randn(2, 3, h, w, dtype=torch.float64)
    torch.testing.assert_close(warp(x, g.expand(2, -1, -1, -1)), x)
    # a flow pointing one pixel to the right samples the right neighbour
    shift = g.clone()
    shift[..., 0] += 2 / w
    out = warp(x, shift.expand(2, -1, -1, -1))
    torch.testing.assert_close(out[..., :-1], x[..., 1:])
    assert torch.all(out[..., -1] == 0)


def test_layers_follow_input_dtype():
    conv = ModulatedConv2d(4, 4, 3, style_dim=3, upsample=True).double()
    out = conv(torch.randn(1, 4, 4, 4, dtype=torch.float64), torch.randn(1, 3, dtype=torch.float64))
    assert out.dtype == torch.float64
    assert identity_grid(2, 2, dtype=torch.float16).dtype == torch.float16
    assert math.isfinite(out.abs().sum().item())


def test_offsets_to_flow_is_assembled_at_float32_under_bf16_autocast():
    """identity + tanh(offset), pixel by pixel, against the helper fed bf16 logits inside autocast:
    the flow stays float32 (a bf16 sum would round it to 2^-8 near the borders: 1/4 px at 128)."""
    h, w = 6, 128
    logits = (torch.randn(2, 3, h, w) * 1e-3).to(torch.bfloat16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        flow = offsets_to_flow(logits)
    assert flow.dtype == torch.float32 and flow.shape == (2, h, w, 2)
    ref = torch.empty(2, h, w, 2, dtype=torch.float64)
    for b in range(2):
        for i in range(h):
            for j in range(w):
                ref[b, i, j, 0] = (2 * j + 1) / w - 1 + math.tanh(float(logits[b, 0, i, j]))
                ref[b, i, j, 1] = (2 * i + 1) / h - 1 + math.tanh(float(logits[b, 1, i, j]))
    assert (flow.double() - ref).abs().max().item() < 1e-6
    # float64 logits keep float64
    assert offsets_to_flow(logits.double()).dtype == torch.float64


def test_warp_samples_half_precision_images_at_the_flows_positions():
    """A bf16 image warped by a float32 flow a tenth of a pixel off the grid equals the float32 warp
    of the same image (rounded once at the end), not a warp at bf16-rounded positions."""
    h, w = 4, 128
    x = torch.randn(1, 2, h, w).to(torch.bfloat16)
    flow = identity_grid(h, w)
    flow[..., 0] += 0.1 * 2 / w
    out = warp(x, flow)
    assert out.dtype == torch.bfloat16
    ref = F.grid_sample(x.float(), flow, mode="bilinear", padding_mode="zeros", align_corners=False)
    torch.testing.assert_close(out, ref.to(torch.bfloat16), rtol=0, atol=0)
    rounded = F.grid_sample(x.float(), flow.to(torch.bfloat16).float(), mode="bilinear", padding_mode="zeros",
                            align_corners=False)
    assert (rounded - ref).abs().max() > 1e-2  # what the bf16 grid used to do
