"""The RGBD generator (paper Sec. 3.1 "Generator", Fig. 3): warp network + refinement network.

From a learned 4x4 constant, ``StyleConv`` layers modulated by ``z_{S->D}`` decode one pyramid level
per resolution (8 px .. size). At level ``i``:

* ``to_flows[i]`` (1x1 modulated conv + the upsampled logits of level ``i-1``) gives 3 logits:
  ``phi_i = identity + tanh(logits[:2])`` (backward flow, ``grid_sample`` coordinates,
  ``align_corners=False``) and ``m_i = sigmoid(logits[2])`` (occlusion mask);
* ``x_i' = m_i * f_w(x_i^enc, phi_i)`` warps the source encoder feature of that level;
* with depth dictionaries, ``x_i^depth = x_i' + sum_j beta_ij d_ij``, ``beta_i`` read from the
  decoder feature ``h_i`` (default) or from ``x_i'`` (``ModelConfig.depth_beta_input="warped"``,
  the authors' code);
* refinement, coarse to fine: ``rgb_i = to_rgbs[i](x_i') + up(rgb_{i-1})``,
  ``depth_i = to_depths[i](x_i^depth) + up(depth_{i-1})``;
* the next level decodes from ``x_i' + (1 - m_i) * h_i`` (inpainting of occluded parts by the
  decoder feature ``h_i``).

The output frame is ``cat(rgb, depth)`` of the last level, ``(B,4,size,size)``, not clamped.
The RGB path (``input``, ``conv1``, ``convs``, ``to_flows``, ``to_rgbs``) has LIA's layout and
parameter names; depth (``to_depths``, ``depth_dicts``) is VFA's addition.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from .config import ModelConfig
from .layers import BLUR_KERNEL, ConstantInput, ConvLayer, ModulatedConv2d, StyledConv, Upsample, offsets_to_flow, warp
from .motion import DepthMotionDictionary

__all__ = ["ToImage", "ToFlow", "Generator"]


class ToImage(nn.Module):
    """LIA's ``ToRGB`` generalised to ``out_channels``: 1x1 ConvLayer + bias + upsampled skip."""

    def __init__(self, in_channels: int, out_channels: int, upsample: bool = True):
        super().__init__()
        self.conv = ConvLayer(in_channels, out_channels, 1)
        self.bias = nn.Parameter(torch.zeros(1, out_channels, 1, 1))
        self.upsample = Upsample(BLUR_KERNEL) if upsample else None

    def forward(self, x: Tensor, skip: Tensor | None = None) -> Tensor:
        """``x (B,C,H,W)``, ``skip (B,out,H/2,W/2)`` or None -> ``(B,out,H,W)``."""
        out = self.conv(x) + self.bias.to(x.dtype)
        if skip is not None:
            out = out + self.upsample(skip)
        return out


class ToFlow(nn.Module):
    """Flow + mask logits of one level: 1x1 modulated conv (no demodulation) + bias + upsampled skip.

    The conv weight starts at zero (LIA draws it from N(0,1)): a fresh model starts from the
    identity flow and half-open masks instead of large random flows whose summed logits saturate
    ``tanh`` (measured: with LIA's init, the final-level flow of ``tiny-64`` starts ~11 px off and
    does not return to identity when trained on a pair of identical frames).
    """

    def __init__(self, in_channels: int, style_dim: int, upsample: bool = True):
        super().__init__()
        self.conv = ModulatedConv2d(in_channels, 3, 1, style_dim, demodulate=False)
        nn.init.zeros_(self.conv.weight)
        self.bias = nn.Parameter(torch.zeros(1, 3, 1, 1))
        self.upsample = Upsample(BLUR_KERNEL) if upsample else None

    def forward(self, x: Tensor, style: Tensor, skip: Tensor | None = None) -> Tensor:
        """``x (B,C,H,W)``, ``style (B,D)``, ``skip (B,3,H/2,W/2)`` -> logits ``(B,3,H,W)``."""
        out = self.conv(x, style) + self.bias.to(x.dtype)
        if skip is not None:
            out = out + self.upsample(skip)
        return out


def logits_to_flow_mask(logits: Tensor) -> tuple[Tensor, Tensor]:
    """``logits (B,3,H,W) -> (flow (B,H,W,2), mask (B,1,H,W))``: identity + tanh offsets, sigmoid mask."""
    flow = offsets_to_flow(logits)
    mask = torch.sigmoid(logits[:, 2:3])
    return flow, mask


class Generator(nn.Module):
    """Warp + refinement network decoding ``z_{S->D}`` against the source's encoder features."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        c4 = config.channel(4)
        d = config.latent_dim
        self.input = ConstantInput(c4)
        self.conv1 = StyledConv(c4, c4, 3, d)
        self.convs = nn.ModuleList()
        self.to_flows = nn.ModuleList()
        self.to_rgbs = nn.ModuleList()
        self.to_depths = nn.ModuleList()
        self.depth_dicts = nn.ModuleList()
        depth_channels = config.image_channels - 3
        in_ch = c4
        for i, res in enumerate(config.resolutions):
            out_ch = config.channel(res)
            up = i > 0
            self.convs.append(StyledConv(in_ch, out_ch, 3, d, upsample=True))
            self.convs.append(StyledConv(out_ch, out_ch, 3, d))
            self.to_flows.append(ToFlow(out_ch, d, upsample=up))
            self.to_rgbs.append(ToImage(out_ch, 3, upsample=up))
            self.to_depths.append(ToImage(out_ch, depth_channels, upsample=up))
            if config.depth_dict_size > 0:
                self.depth_dicts.append(DepthMotionDictionary(out_ch, config.depth_dict_size, d, upsample=up))
            in_ch = out_ch

    def forward(self, latent: Tensor, feats: list[Tensor]) -> dict[str, Any]:
        """Decode one animated frame per latent.

        Args:
            latent: ``z_{S->D}`` ``(B,latent_dim)``.
            feats: source encoder features, coarse to fine, ``feats[i] (B,channels[i+1],r_i,r_i)``.

        Returns:
            dict with ``rgbd (B,4,size,size)``; ``flows`` list of ``(B,r_i,r_i,2)`` and ``masks`` list
            of ``(B,1,r_i,r_i)`` per level; ``flow_logits (B,3,size,size)`` (final level, before
            tanh/sigmoid); ``betas`` list of ``(B,M,r_i,r_i)`` (empty when ``M = 0``).
        """
        if len(feats) != self.config.num_levels:
            raise ValueError(f"expected {self.config.num_levels} feature levels, got {len(feats)}")
        b = latent.shape[0]
        out = self.conv1(self.input(b).to(latent.dtype), latent)
        logits = rgb = depth = beta_logits = None
        flows, masks, betas = [], [], []
        for i, feat in enumerate(feats):
            out = self.convs[2 * i](out, latent)
            out = self.convs[2 * i + 1](out, latent)
            logits = self.to_flows[i](out, latent, logits)
            flow, mask = logits_to_flow_mask(logits)
            feat_warp = warp(feat, flow) * mask.to(feat.dtype)
            x_depth = feat_warp
            if len(self.depth_dicts):
                beta_from = out if self.config.depth_beta_input == "decoder" else feat_warp
                offset, beta, beta_logits = self.depth_dicts[i](beta_from, latent, beta_logits)
                x_depth = feat_warp + offset.to(feat_warp.dtype)
                betas.append(beta)
            rgb = self.to_rgbs[i](feat_warp, rgb)
            depth = self.to_depths[i](x_depth, depth)
            out = feat_warp + out * (1 - mask.to(out.dtype))
            flows.append(flow)
            masks.append(mask)
        return {
            "rgbd": torch.cat([rgb, depth.to(rgb.dtype)], dim=1),
            "flows": flows,
            "masks": masks,
            "flow_logits": logits,
            "betas": betas,
        }
