"""The shared encoder of source and driving frames (paper Sec. 3.1 "Encoder", LIA's ``Encoder``).

A residual CNN maps an RGBD frame ``(B,4,H,W)`` to the latent ``z (B,latent_dim)`` (``z_{S->R}``
for the source, ``z_{D->R}`` for a driving frame) and to the skip features ``x_i^enc`` of every
pyramid level (8 px .. size), which the generator warps. An MLP maps ``z_{D->R}`` to the motion
magnitudes ``A_{R->D} (B,motion_dim)``.

Beyond the paper (``ModelConfig.motion_reader``, off by default): a plain CNN that reads the
frame directly and adds its output to ``A``. Measured (README, "Why smiles ... do not come
through"): a plain CNN reads a smile from our frames after some 50k of them, where the equalised
residual encoder does not learn it in the CPU rounds' budget.
"""

from __future__ import annotations

from torch import Tensor, nn

from .config import ModelConfig
from .layers import ConvLayer, EqualConv2d, EqualLinear, ResBlock

__all__ = ["AppearanceEncoder", "Encoder", "MotionReader"]


class AppearanceEncoder(nn.Module):
    """Residual encoder: ``convs.0`` 1x1 stem, ``convs.1..n`` ResBlocks down to 4 px, last a 4x4 conv."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        res = list(reversed((4,) + config.resolutions))  # size .. 4
        self.convs = nn.ModuleList([ConvLayer(config.image_channels, config.channel(config.size), 1)])
        for hi, lo in zip(res[:-1], res[1:]):
            self.convs.append(ResBlock(config.channel(hi), config.channel(lo)))
        self.convs.append(EqualConv2d(config.channel(4), config.latent_dim, 4, padding=0, bias=False))

    def forward(self, x: Tensor) -> tuple[Tensor, list[Tensor]]:
        """Encode frames.

        Args:
            x: ``(B,C_img,size,size)`` in [-1,1].

        Returns:
            ``(z (B,latent_dim), feats)`` with ``feats[i] (B,channels[i+1],8*2^i,8*2^i)``, coarse to
            fine (8 px first, ``size`` px last).
        """
        outs = []
        h = x
        for conv in self.convs:
            h = conv(h)
            outs.append(h)
        z = h.flatten(1)
        # outs: size, size/2, ..., 4, 1 px; the pyramid uses 8 .. size px, coarse first.
        feats = outs[-3::-1]
        return z, feats


class MotionReader(nn.Module):
    """Plain CNN ``(B,C_img,size,size) -> (B,motion_dim)``: stride-2 4x4 convolutions of widths
    ``config.motion_reader`` with leaky ReLUs, then a linear layer that starts at zero."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        layers: list[nn.Module] = []
        ch = (config.image_channels,) + config.motion_reader
        for a, b in zip(ch[:-1], ch[1:]):
            layers += [nn.Conv2d(a, b, 4, 2, 1), nn.LeakyReLU(0.2)]
        self.convs = nn.Sequential(*layers)
        side = config.size // 2 ** len(config.motion_reader)
        self.out = nn.Linear(ch[-1] * side * side, config.motion_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.out(self.convs(x).flatten(1))


class Encoder(nn.Module):
    """Appearance encoder ``net_app`` + motion MLP ``fc`` (``z -> A``), and the optional
    :class:`MotionReader` ``reader`` (``x -> `` a term added to ``A``)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.net_app = AppearanceEncoder(config)
        d = config.latent_dim
        layers = [EqualLinear(d, d, activation=config.motion_mlp_activation)
                  for _ in range(config.motion_mlp_layers - 1)]
        layers.append(EqualLinear(d, config.motion_dim))
        self.fc = nn.Sequential(*layers)
        self.reader = MotionReader(config) if config.motion_reader else None

    def forward(self, x: Tensor) -> tuple[Tensor, list[Tensor]]:
        """``x (B,C_img,size,size) -> (z (B,latent_dim), feats)``; see :class:`AppearanceEncoder`."""
        if x.ndim != 4 or x.shape[1] != self.config.image_channels or x.shape[-2:] != (self.config.size,) * 2:
            raise ValueError(
                f"expected frames of shape (B,{self.config.image_channels},{self.config.size},"
                f"{self.config.size}), got {tuple(x.shape)}"
            )
        return self.net_app(x)

    def magnitudes(self, z: Tensor, x: Tensor | None = None) -> Tensor:
        """Motion magnitudes ``A (B,motion_dim)`` of latents ``z (B,latent_dim)``; with a
        :class:`MotionReader`, plus its reading of the frames ``x (B,C_img,size,size)`` (needed)."""
        a = self.fc(z)
        if self.reader is None:
            return a
        if x is None:
            raise ValueError("this encoder has a motion reader: magnitudes() needs the frames x")
        return a + self.reader(x).to(a.dtype)
