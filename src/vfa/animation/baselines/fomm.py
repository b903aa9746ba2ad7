"""FOMM, the First Order Motion Model (Siarohin et al., NeurIPS 2019), adapted to RGBD.

Architecture (as in the authors' ``modules/keypoint_detector.py``, ``dense_motion.py``,
``generator.py``), every image 4-channel RGBD in [-1,1]:

* :class:`KeypointDetector`: hourglass on the frame downscaled by ``kp_scale``; ``num_kp``
  heatmaps (7x7 conv, spatial softmax at temperature 0.1); keypoints are their expected positions
  (soft-argmax) and each keypoint's 2x2 local affine jacobian is the heatmap-weighted mean of a
  ``4 K``-channel map (a 7x7 conv initialised to the identity ``[1,0,0,1]``).
* :class:`DenseMotionNetwork`: at ``motion_scale`` resolution, the per-keypoint backward motions
  ``kp_s + J_s J_d^-1 (z - kp_d)`` plus the background identity warp the source ``K+1`` times;
  an hourglass on ``[gaussian(kp_d) - gaussian(kp_s), warped sources]`` gives a softmax over the
  ``K+1`` motions (their weighted sum is the dense backward flow) and a sigmoid occlusion map.
* :class:`FOMMGenerator`: encoder (7x7 same block + down blocks), the encoder feature warped by
  the flow and multiplied by the occlusion map, bottleneck residual blocks, up blocks, 7x7 conv
  and the sigmoid head (here ``2 sigmoid - 1`` for [-1,1] tensors), 4 output channels.

What is reduced (defaults for 64 / 128 px, CPU trainable): widths (hourglass 16 vs 32/64, max 128
vs 1024, generator 16 vs 64), hourglass depth (3 and 2 blocks vs 5), bottleneck (2 vs 6 residual
blocks). Training uses the project's losses (``L_vgg + 200 L_rec + 200 L_sm + 50 L_sp``) plus FOMM's
equivariance losses (:mod:`vfa.training.keypoint_losses`), not its GAN (off in its vox-256
config); relative motion transfer leaves out FOMM's hull-area scale.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import Tensor, nn

from ..layers import warp
from .common import (BaselineConfig, DownBlock, Hourglass, KeypointAnimator, ResBlock, SameBlock, UpBlock,
                     assemble_output, deform, gaussian_heatmap, resize, soft_argmax, sparse_motions,
                     to_unit_range)

__all__ = ["FOMMConfig", "KeypointDetector", "DenseMotionNetwork", "ImageEncoder", "FOMMGenerator", "FOMM"]


@dataclasses.dataclass(frozen=True)
class FOMMConfig(BaselineConfig):
    """Sizes of FOMM (authors' vox-256 values in brackets).

    Attributes:
        num_kp: keypoints K [10].
        estimate_jacobian: local affine jacobians [True]; False gives translation-only motions.
        temperature: heatmap softmax temperature [0.1].
        kp_scale: keypoint detector input scale [0.25]; kp_block_expansion [32],
            kp_max_features [1024], kp_num_blocks [5].
        motion_scale: dense motion network input scale [0.25]; motion_block_expansion [64],
            motion_max_features [1024], motion_num_blocks [5]; kp_variance [0.01].
        block_expansion [64], max_features [512], num_down_blocks [2], num_bottleneck_blocks [6]:
            the generator.
    """

    arch = "fomm"
    num_kp: int = 10
    estimate_jacobian: bool = True
    temperature: float = 0.1
    kp_scale: float = 0.5
    kp_block_expansion: int = 16
    kp_max_features: int = 128
    kp_num_blocks: int = 3
    motion_scale: float = 0.25
    motion_block_expansion: int = 16
    motion_max_features: int = 128
    motion_num_blocks: int = 2
    kp_variance: float = 0.01
    block_expansion: int = 16
    max_features: int = 64
    num_down_blocks: int = 2
    num_bottleneck_blocks: int = 2

    def validate(self) -> None:
        if self.num_kp < 1:
            raise ValueError(f"num_kp should be >= 1, got {self.num_kp}")
        for name in ("kp_scale", "motion_scale"):
            s = getattr(self, name)
            r = self.size * s
            if not 0 < s <= 1 or r != int(r):
                raise ValueError(f"{name} should be in (0,1] and give a whole resolution, got {s}")
        if (self.size * self.kp_scale) % 2 ** self.kp_num_blocks:
            raise ValueError(f"kp_scale {self.kp_scale} x size {self.size} is not divisible by "
                             f"2**kp_num_blocks ({2 ** self.kp_num_blocks})")
        if (self.size * self.motion_scale) % 2 ** self.motion_num_blocks:
            raise ValueError(f"motion_scale {self.motion_scale} x size {self.size} is not divisible by "
                             f"2**motion_num_blocks ({2 ** self.motion_num_blocks})")
        if self.size % 2 ** (self.num_down_blocks + 2):
            raise ValueError(f"size {self.size} too small for {self.num_down_blocks} down blocks")
        if self.temperature <= 0 or self.kp_variance <= 0:
            raise ValueError("temperature and kp_variance should be > 0")

    @property
    def kp_resolution(self) -> int:
        return int(self.size * self.kp_scale)

    @property
    def motion_resolution(self) -> int:
        return int(self.size * self.motion_scale)


class KeypointDetector(nn.Module):
    """Unsupervised keypoints + jacobians: ``(B,C_img,H,W) -> {"value" (B,K,2), "jacobian" (B,K,2,2)|None,
    "heatmap" (B,K,h,w)}`` (``h = kp_scale H``)."""

    def __init__(self, num_kp: int, in_channels: int, block_expansion: int, max_features: int,
                 num_blocks: int, temperature: float, scale: float, estimate_jacobian: bool):
        super().__init__()
        self.predictor = Hourglass(block_expansion, in_channels, num_blocks, max_features)
        self.kp = nn.Conv2d(self.predictor.out_channels, num_kp, 7, padding=3)
        self.temperature, self.scale, self.num_kp = temperature, scale, num_kp
        self.jacobian = None
        if estimate_jacobian:
            self.jacobian = nn.Conv2d(self.predictor.out_channels, 4 * num_kp, 7, padding=3)
            nn.init.zeros_(self.jacobian.weight)
            with torch.no_grad():
                self.jacobian.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 1.0]).repeat(num_kp))

    def forward(self, x: Tensor) -> dict[str, Tensor | None]:
        h = int(round(x.shape[-1] * self.scale))
        feat = self.predictor(resize(x, (h, h)))
        kp, heat = soft_argmax(self.kp(feat), self.temperature)
        jac = None
        if self.jacobian is not None:
            b, k = heat.shape[:2]
            jmap = self.jacobian(feat).reshape(b, k, 4, h, h)
            jac = (heat.unsqueeze(2) * jmap).sum((-2, -1)).reshape(b, k, 2, 2)
        return {"value": kp, "jacobian": jac, "heatmap": heat}


class DenseMotionNetwork(nn.Module):
    """Keypoints -> dense backward flow ``(B,h,h,2)`` and occlusion ``(B,1,h,h)`` at ``motion_scale``.

    Also returns ``sparse_motions (B,K+1,h,h,2)``, ``motion_mask (B,K+1,h,h)`` (softmax weights) and
    ``sparse_deformed (B,K+1,C_img,h,h)``.
    """

    def __init__(self, num_kp: int, in_channels: int, block_expansion: int, max_features: int,
                 num_blocks: int, scale: float, kp_variance: float, estimate_occlusion: bool = True):
        super().__init__()
        self.hourglass = Hourglass(block_expansion, (num_kp + 1) * (in_channels + 1), num_blocks, max_features)
        self.mask = nn.Conv2d(self.hourglass.out_channels, num_kp + 1, 7, padding=3)
        self.occlusion = nn.Conv2d(self.hourglass.out_channels, 1, 7, padding=3) if estimate_occlusion else None
        self.scale, self.kp_variance = scale, kp_variance

    def forward(self, source: Tensor, kp_source: dict, kp_driving: dict) -> dict[str, Tensor]:
        h = int(round(source.shape[-1] * self.scale))
        src = resize(source, (h, h))
        b, c = src.shape[:2]
        heat = gaussian_heatmap(kp_driving["value"], (h, h), self.kp_variance) - \
            gaussian_heatmap(kp_source["value"], (h, h), self.kp_variance)
        heat = torch.cat([heat.new_zeros(b, 1, h, h), heat], dim=1)  # background first
        motions = sparse_motions((h, h), kp_source["value"], kp_driving["value"],
                                 kp_source.get("jacobian"), kp_driving.get("jacobian"))  # (B,K+1,h,h,2)
        k1 = motions.shape[1]
        deformed = warp(src.unsqueeze(1).expand(b, k1, c, h, h).reshape(b * k1, c, h, h),
                        motions.reshape(b * k1, h, h, 2)).reshape(b, k1, c, h, h)
        x = torch.cat([heat.unsqueeze(2), deformed], dim=2).reshape(b, k1 * (c + 1), h, h)
        feat = self.hourglass(x)
        mask = torch.softmax(self.mask(feat), dim=1)
        flow = (mask.unsqueeze(-1) * motions).sum(1)
        out = {"flow": flow, "sparse_motions": motions, "motion_mask": mask, "sparse_deformed": deformed}
        out["occlusion"] = torch.sigmoid(self.occlusion(feat)) if self.occlusion is not None else \
            flow.new_ones(b, 1, h, h)
        return out


class ImageEncoder(nn.Module):
    """7x7 same block + ``num_down_blocks`` down blocks: ``(B,C_in,H,W) -> (B,C_f,H/2^n,W/2^n)``,
    ``C_f = min(max_features, block_expansion * 2^n)`` (``out_channels``)."""

    def __init__(self, in_channels: int, block_expansion: int, max_features: int, num_down_blocks: int):
        super().__init__()
        w = [min(max_features, block_expansion * 2 ** i) for i in range(num_down_blocks + 1)]
        self.first = SameBlock(in_channels, block_expansion, 7)
        self.down = nn.ModuleList([DownBlock(w[i], w[i + 1]) for i in range(num_down_blocks)])
        self.out_channels = w[-1]

    def forward(self, x: Tensor) -> Tensor:
        x = self.first(x)
        for layer in self.down:
            x = layer(x)
        return x


class FOMMGenerator(nn.Module):
    """Occlusion-aware generator: ``(source (B,C_img,H,W), flow (B,h,w,2), occlusion (B,1,h,w))
    -> (B,C_img,H,W)`` in [-1,1]."""

    def __init__(self, channels: int, block_expansion: int, max_features: int, num_down_blocks: int,
                 num_bottleneck_blocks: int):
        super().__init__()
        w = [min(max_features, block_expansion * 2 ** i) for i in range(num_down_blocks + 1)]
        self.encoder = ImageEncoder(channels, block_expansion, max_features, num_down_blocks)
        self.bottleneck = nn.Sequential(*[ResBlock(w[-1]) for _ in range(num_bottleneck_blocks)])
        self.up = nn.ModuleList([UpBlock(w[i + 1], w[i]) for i in reversed(range(num_down_blocks))])
        self.final = nn.Conv2d(block_expansion, channels, 7, padding=3)
        self.bottleneck_channels = w[-1]

    def encode(self, source: Tensor) -> Tensor:
        """``(B,C_img,H,W) -> (B,C_f,H/2^n,W/2^n)``."""
        return self.encoder(source)

    def decode(self, feat: Tensor) -> Tensor:
        x = self.bottleneck(feat)
        for layer in self.up:
            x = layer(x)
        return to_unit_range(self.final(x))

    def warp_feature(self, feat: Tensor, flow: Tensor, occlusion: Tensor) -> Tensor:
        """Backward-warp a feature and multiply by the occlusion map (both resampled to its size)."""
        out = deform(feat, flow)
        return out * resize(occlusion, tuple(out.shape[-2:]))

    def forward(self, source: Tensor, flow: Tensor, occlusion: Tensor) -> Tensor:
        return self.decode(self.warp_feature(self.encode(source), flow, occlusion))


class FOMM(KeypointAnimator):
    """FOMM in RGBD: ``FOMM(FOMMConfig()) (source, driving) -> dict`` (see :meth:`KeypointAnimator.forward`).

    Submodules ``kp_detector``, ``dense_motion``, ``generator``.
    """

    def __init__(self, config: FOMMConfig | None = None):
        super().__init__()
        cfg = config or FOMMConfig()
        self.config = cfg
        self.kp_detector = KeypointDetector(cfg.num_kp, cfg.image_channels, cfg.kp_block_expansion,
                                            cfg.kp_max_features, cfg.kp_num_blocks, cfg.temperature,
                                            cfg.kp_scale, cfg.estimate_jacobian)
        self.dense_motion = DenseMotionNetwork(cfg.num_kp, cfg.image_channels, cfg.motion_block_expansion,
                                               cfg.motion_max_features, cfg.motion_num_blocks,
                                               cfg.motion_scale, cfg.kp_variance)
        self.generator = FOMMGenerator(cfg.image_channels, cfg.block_expansion, cfg.max_features,
                                       cfg.num_down_blocks, cfg.num_bottleneck_blocks)

    def keypoints(self, x: Tensor, source: bool, source_kp: dict | None = None) -> dict:
        return self.kp_detector(x)

    def animate(self, source: Tensor, kp_source: dict, kp_driving: dict) -> dict[str, Any]:
        dm = self.dense_motion(source, kp_source, kp_driving)
        rgbd = self.generator(source, dm["flow"], dm["occlusion"])
        out = assemble_output(source, rgbd, dm["flow"], dm["occlusion"])
        out["motion_mask"] = dm["motion_mask"]
        return out
