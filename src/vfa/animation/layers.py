"""Building blocks of the animation network (StyleGAN2/LIA style layers).

Equalised-learning-rate convolutions and linear layers, FIR blur/up/down-sampling, modulated
convolution (``StyleConv``), and the warping helpers. Parameter names and shapes follow LIA's
(``weight``, ``bias``, ``modulation.*``, ``conv.0.weight`` ...) so its checkpoints map onto these
modules one to one; FIR kernels are non-persistent buffers (not in the state dict).

Everything takes device and dtype from its inputs: no numpy, no device constants.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "BLUR_KERNEL",
    "make_kernel",
    "upfirdn2d",
    "fused_leaky_relu",
    "FusedLeakyReLU",
    "ScaledLeakyReLU",
    "Blur",
    "Upsample",
    "EqualConv2d",
    "EqualLinear",
    "ConvLayer",
    "ResBlock",
    "ModulatedConv2d",
    "StyledConv",
    "ConstantInput",
    "identity_grid",
    "offsets_to_flow",
    "warp",
]

BLUR_KERNEL: tuple[int, ...] = (1, 3, 3, 1)
_SQRT2 = math.sqrt(2.0)


def make_kernel(k: Sequence[float]) -> Tensor:
    """Separable FIR kernel ``(K,K)`` from its 1-D taps, normalised to sum 1 (float32)."""
    t = torch.tensor(list(k), dtype=torch.float32)
    if t.ndim == 1:
        t = t[None, :] * t[:, None]
    return t / t.sum()


def upfirdn2d(x: Tensor, kernel: Tensor, up: int = 1, down: int = 1, pad: tuple[int, int] = (0, 0)) -> Tensor:
    """Upsample by zero insertion, pad, FIR-filter depthwise, downsample.

    Args:
        x: ``(B,C,H,W)``.
        kernel: ``(K,K)`` filter (flipped, i.e. true convolution as in StyleGAN2).
        up, down: integer factors.
        pad: ``(pad0, pad1)`` applied to both axes (before, after); negative values crop.

    Returns:
        ``(B, C, (H*up + pad0 + pad1 - K + 1) // down, ...)``.
    """
    b, c, h, w = x.shape
    if up > 1:
        z = x.new_zeros(b, c, h * up, w * up)
        z[:, :, ::up, ::up] = x
        x = z
    x = F.pad(x, [pad[0], pad[1], pad[0], pad[1]])
    k = torch.flip(kernel, [0, 1]).to(device=x.device, dtype=x.dtype)
    weight = k[None, None].expand(c, 1, k.shape[0], k.shape[1])
    x = F.conv2d(x, weight, groups=c)
    if down > 1:
        x = x[:, :, ::down, ::down]
    return x


def fused_leaky_relu(x: Tensor, bias: Tensor, negative_slope: float = 0.2, scale: float = _SQRT2) -> Tensor:
    """``leaky_relu(x + bias) * sqrt(2)``; ``bias`` broadcasts over ``x``."""
    return F.leaky_relu(x + bias.to(x.dtype), negative_slope) * scale


class FusedLeakyReLU(nn.Module):
    """Bias + leaky ReLU (slope 0.2) + gain sqrt(2). Parameter ``bias (1,C,1,1)``."""

    def __init__(self, channels: int):
        super().__init__()
        self.bias = nn.Parameter(torch.zeros(1, channels, 1, 1))

    def forward(self, x: Tensor) -> Tensor:
        """``x (B,C,H,W) -> (B,C,H,W)``."""
        return fused_leaky_relu(x, self.bias)


class ScaledLeakyReLU(nn.Module):
    """Leaky ReLU with slope 0.2 and no parameters."""

    def forward(self, x: Tensor) -> Tensor:
        return F.leaky_relu(x, 0.2)


class Blur(nn.Module):
    """FIR blur with padding ``pad``; ``upsample_factor`` scales the kernel to keep the gain."""

    def __init__(self, kernel: Sequence[float], pad: tuple[int, int], upsample_factor: int = 1):
        super().__init__()
        k = make_kernel(kernel)
        if upsample_factor > 1:
            k = k * upsample_factor**2
        self.register_buffer("kernel", k, persistent=False)
        self.pad = pad

    def forward(self, x: Tensor) -> Tensor:
        """``(B,C,H,W) -> (B,C,H+pad0+pad1-K+1, ...)``."""
        return upfirdn2d(x, self.kernel, pad=self.pad)


class Upsample(nn.Module):
    """FIR upsampling by ``factor`` (output ``(B,C,H*factor,W*factor)``)."""

    def __init__(self, kernel: Sequence[float] = BLUR_KERNEL, factor: int = 2):
        super().__init__()
        self.factor = factor
        k = make_kernel(kernel) * factor**2
        self.register_buffer("kernel", k, persistent=False)
        p = k.shape[0] - factor
        self.pad = ((p + 1) // 2 + factor - 1, p // 2)

    def forward(self, x: Tensor) -> Tensor:
        return upfirdn2d(x, self.kernel, up=self.factor, pad=self.pad)


class EqualConv2d(nn.Module):
    """Convolution with equalised learning rate: ``weight ~ N(0,1)`` scaled by ``1/sqrt(fan_in)``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 padding: int = 0, bias: bool = True):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(out_channels, in_channels, kernel_size, kernel_size))
        self.scale = 1.0 / math.sqrt(in_channels * kernel_size**2)
        self.stride = stride
        self.padding = padding
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None

    def forward(self, x: Tensor) -> Tensor:
        """``(B,C_in,H,W) -> (B,C_out,H',W')``."""
        return F.conv2d(x, self.weight * self.scale, bias=self.bias, stride=self.stride, padding=self.padding)

    def extra_repr(self) -> str:
        o, i, k, _ = self.weight.shape
        return f"{i}, {o}, k={k}, stride={self.stride}, padding={self.padding}"


class EqualLinear(nn.Module):
    """Linear layer with equalised learning rate; optional fused leaky ReLU."""

    def __init__(self, in_dim: int, out_dim: int, bias: bool = True, bias_init: float = 0.0,
                 lr_mul: float = 1.0, activation: bool = False):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(out_dim, in_dim).div_(lr_mul))
        self.bias = nn.Parameter(torch.full((out_dim,), float(bias_init))) if bias else None
        self.activation = activation
        self.scale = lr_mul / math.sqrt(in_dim)
        self.lr_mul = lr_mul

    def forward(self, x: Tensor) -> Tensor:
        """``(B,in_dim) -> (B,out_dim)``."""
        bias = None if self.bias is None else self.bias * self.lr_mul
        if self.activation:
            out = F.linear(x, self.weight * self.scale)
            return out if bias is None else fused_leaky_relu(out, bias)
        return F.linear(x, self.weight * self.scale, bias=bias)

    def extra_repr(self) -> str:
        return f"{self.weight.shape[1]}, {self.weight.shape[0]}, activation={self.activation}"


class ConvLayer(nn.Sequential):
    """[blur] + EqualConv2d + [activation], as LIA/StyleGAN2's ``ConvLayer``.

    With ``downsample`` the output has half the resolution (blur, then stride-2 conv).
    Children are numbered like LIA's (``0`` blur or conv, ...), so state-dict keys match.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, downsample: bool = False,
                 blur_kernel: Sequence[float] = BLUR_KERNEL, bias: bool = True, activate: bool = True):
        layers: list[nn.Module] = []
        if downsample:
            p = (len(blur_kernel) - 2) + (kernel_size - 1)
            layers.append(Blur(blur_kernel, pad=((p + 1) // 2, p // 2)))
            stride, padding = 2, 0
        else:
            stride, padding = 1, kernel_size // 2
        layers.append(EqualConv2d(in_channels, out_channels, kernel_size, padding=padding, stride=stride,
                                  bias=bias and not activate))
        if activate:
            layers.append(FusedLeakyReLU(out_channels) if bias else ScaledLeakyReLU())
        super().__init__(*layers)


class ResBlock(nn.Module):
    """Residual downsampling block of the encoder: ``(B,C_in,H,W) -> (B,C_out,H/2,W/2)``."""

    def __init__(self, in_channels: int, out_channels: int, blur_kernel: Sequence[float] = BLUR_KERNEL):
        super().__init__()
        self.conv1 = ConvLayer(in_channels, in_channels, 3, blur_kernel=blur_kernel)
        self.conv2 = ConvLayer(in_channels, out_channels, 3, downsample=True, blur_kernel=blur_kernel)
        self.skip = ConvLayer(in_channels, out_channels, 1, downsample=True, activate=False, bias=False,
                              blur_kernel=blur_kernel)

    def forward(self, x: Tensor) -> Tensor:
        return (self.conv2(self.conv1(x)) + self.skip(x)) / _SQRT2


class ModulatedConv2d(nn.Module):
    """StyleGAN2 modulated convolution (the paper's ``StyleConv`` kernel).

    The style ``s = modulation(z)`` scales the input channels; with ``demodulate`` every output
    channel is renormalised by ``rsqrt(sum_{i,k} (w_{oik} s_i)^2 + 1e-8)``. Computed in the
    non-fused form (modulate activations, one shared conv, scale outputs), which equals LIA's
    per-sample grouped convolution and runs on cuDNN/oneDNN with any batch size and under autocast.

    Parameters: ``weight (1,C_out,C_in,k,k)``, ``modulation.weight (C_in,style_dim)``,
    ``modulation.bias (C_in,)`` initialised to 1.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, style_dim: int,
                 demodulate: bool = True, upsample: bool = False, blur_kernel: Sequence[float] = BLUR_KERNEL):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.upsample = upsample
        self.demodulate = demodulate
        if upsample:
            p = (len(blur_kernel) - 2) - (kernel_size - 1)
            self.blur = Blur(blur_kernel, pad=((p + 1) // 2 + 1, p // 2 + 1), upsample_factor=2)
        self.scale = 1.0 / math.sqrt(in_channels * kernel_size**2)
        self.padding = kernel_size // 2
        self.weight = nn.Parameter(torch.randn(1, out_channels, in_channels, kernel_size, kernel_size))
        self.modulation = EqualLinear(style_dim, in_channels, bias_init=1.0)

    def forward(self, x: Tensor, style: Tensor) -> Tensor:
        """``x (B,C_in,H,W)``, ``style (B,style_dim)`` -> ``(B,C_out,H',W')`` (``H' = 2H`` if upsample)."""
        s = self.modulation(style)  # (B, C_in)
        w = self.weight[0] * self.scale  # (C_out, C_in, k, k)
        x = x * s[:, :, None, None].to(x.dtype)
        if self.upsample:
            out = F.conv_transpose2d(x, w.transpose(0, 1).to(x.dtype), stride=2)
            out = self.blur(out)
        else:
            out = F.conv2d(x, w.to(x.dtype), padding=self.padding)
        if self.demodulate:
            dt = torch.promote_types(torch.promote_types(w.dtype, s.dtype), torch.float32)  # >= fp32
            with torch.autocast(device_type=x.device.type, enabled=False):
                wsq = w.to(dt).pow(2).sum(dim=(2, 3))  # (C_out, C_in)
                demod = torch.rsqrt(s.to(dt).pow(2) @ wsq.t() + 1e-8)  # (B, C_out)
            out = out * demod[:, :, None, None].to(out.dtype)
        return out

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, k={self.kernel_size}, upsample={self.upsample}, "
                f"demodulate={self.demodulate}")


class StyledConv(nn.Module):
    """Modulated conv + bias + leaky ReLU (LIA's ``StyledConv`` without its unused noise input)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, style_dim: int,
                 upsample: bool = False, blur_kernel: Sequence[float] = BLUR_KERNEL):
        super().__init__()
        self.conv = ModulatedConv2d(in_channels, out_channels, kernel_size, style_dim, upsample=upsample,
                                    blur_kernel=blur_kernel)
        self.activate = FusedLeakyReLU(out_channels)

    def forward(self, x: Tensor, style: Tensor) -> Tensor:
        """``x (B,C_in,H,W)``, ``style (B,style_dim)`` -> ``(B,C_out,H',W')``."""
        return self.activate(self.conv(x, style))


class ConstantInput(nn.Module):
    """Learned constant ``input (1,C,size,size)`` repeated over the batch."""

    def __init__(self, channels: int, size: int = 4):
        super().__init__()
        self.input = nn.Parameter(torch.randn(1, channels, size, size))

    def forward(self, batch: int) -> Tensor:
        """-> ``(batch,C,size,size)``."""
        return self.input.repeat(batch, 1, 1, 1)


def identity_grid(height: int, width: int, device: torch.device | str | None = None,
                  dtype: torch.dtype | None = None) -> Tensor:
    """Identity sampling grid ``(1,H,W,2)`` in ``grid_sample`` coordinates, ``align_corners=False``.

    ``grid[0, i, j] = ((2j+1)/W - 1, (2i+1)/H - 1)`` (x first): pixel centres.
    """
    ys = (torch.arange(height, device=device, dtype=dtype) * 2 + 1) / height - 1
    xs = (torch.arange(width, device=device, dtype=dtype) * 2 + 1) / width - 1
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack((gx, gy), dim=-1)[None]


def offsets_to_flow(logits: Tensor) -> Tensor:
    """``identity + tanh(logits[:, :2])``: ``logits (B,>=2,H,W) -> flow (B,H,W,2)`` in ``grid_sample``
    coordinates (``align_corners=False``), at least float32.

    Under bf16 autocast the logits are bf16, and a bf16 sum with the identity grid would round the
    flow to 2^-8 of the half-width near the borders (a quarter pixel at 128 px): the flow is
    assembled at float32 (or the logits' own precision when higher) instead.
    """
    _, _, h, w = logits.shape
    dt = torch.promote_types(logits.dtype, torch.float32)
    with torch.autocast(device_type=logits.device.type, enabled=False):
        off = torch.tanh(logits[:, :2].to(dt)).permute(0, 2, 3, 1)
        return off + identity_grid(h, w, device=logits.device, dtype=dt)


def warp(x: Tensor, flow: Tensor) -> Tensor:
    """Backward warping ``f_w``: ``out[b,:,i,j] = x[b,:, flow[b,i,j]]`` (bilinear, zeros outside).

    Args:
        x: ``(B,C,H_in,W_in)``.
        flow: ``(B,H,W,2)`` sampling positions in ``grid_sample`` coordinates
            (``align_corners=False``, x first).

    Returns:
        ``(B,C,H,W)`` in ``x``'s dtype.
    """
    if x.dtype in (torch.float16, torch.bfloat16) and flow.dtype in (torch.float32, torch.float64):
        # sample at the flow's precision: a half-precision grid would round the sampling positions
        return F.grid_sample(x.to(flow.dtype), flow, mode="bilinear", padding_mode="zeros",
                             align_corners=False).to(x.dtype)
    return F.grid_sample(x, flow.to(x.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
