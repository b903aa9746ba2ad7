"""OSFV, one-shot free-view talking heads / face-vid2vid (Wang et al., CVPR 2021), adapted to RGBD.

Architecture as in the public re-implementation (zhanglonghao1992/One-Shot_Free-View_Neural_Talking_Head_Synthesis,
``modules/keypoint_detector.py``, ``dense_motion.py``, ``generator.py``), every image 4-channel
RGBD in [-1,1]:

* :class:`AppearanceFeatureExtractor`: 2-D encoder, a 1x1 conv to ``feature_channels *
  feature_depth`` channels reshaped into a 3-D feature volume ``(B,C_v,D,h,w)``, 3-D residual blocks.
* :class:`CanonicalKeypointDetector`: 2-D down blocks, a 1x1 conv reshaped into a 3-D volume,
  3-D up blocks, a 7x7x7 conv to K heatmaps; 3-D soft-argmax gives the canonical keypoints
  ``x_c (B,K,3)`` of the source identity.
* :class:`HeadExpressionEstimator`: yaw, pitch, roll as 66-bin classifications (degrees
  ``3 * E[bin] - 99``), translation ``t (B,3)`` and expression deformations ``delta (B,K,3)``.
* keypoints of a frame: ``x = R(yaw, pitch, roll) x_c + t + delta`` (:func:`transform_keypoints`).
* :class:`DenseMotionNetwork3D`: translation-only 3-D sparse motions ``z - x_d + x_s`` warp the
  compressed source volume ``K+1`` times; a 3-D hourglass on ``[gaussian(x_d) - gaussian(x_s),
  warped volumes]`` gives a softmax over the motions (the 3-D backward flow ``(B,D,h,w,3)``) and,
  with its depth axis folded into channels, a sigmoid 2-D occlusion map.
* :class:`OSFVGenerator`: the source volume warped by the 3-D flow, depth folded into channels,
  a 3x3 and a 1x1 conv, times the occlusion map, 2-D residual blocks, up blocks, 7x7 conv and the
  sigmoid head (``2 sigmoid - 1`` here).

Image-space flow (the contract's ``flow (B,H,W,2)``): face-vid2vid has none, it warps a volume.
Here it is the mean over the volume's depth of the 3-D flow's (x, y) (:func:`flow_2d`), which is
exact where the motion does not vary along depth and is what ``warped`` and the retargeter use.

What is reduced (64 / 128 px defaults): keypoints 10 vs 15; volume 8 channels x 8 depth vs 32 x 16;
widths 16 vs 64 (max 64-128 vs 512-1024); hourglass depths 3/2 vs 5; 2 vs 6 residual blocks in
both the volume and the decoder; the head-pose / expression estimator is a small CNN, not a
ResNet-50; no jacobians (the re-implementation's default too), no head-pose supervision
by a pretrained HopeNet, no GAN: the project's losses train it, plus face-vid2vid's equivariance,
keypoint-prior and expression losses (:mod:`vfa.training.keypoint_losses`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .common import (BaselineConfig, DownBlock, Hourglass, KeypointAnimator, ResBlock, SameBlock, UpBlock,
                     assemble_output, gaussian_heatmap, resize, soft_argmax, sparse_motions, to_unit_range)

__all__ = ["OSFVConfig", "rotation_matrix", "bins_to_degrees", "transform_keypoints", "flow_2d",
           "AppearanceFeatureExtractor", "CanonicalKeypointDetector", "HeadExpressionEstimator",
           "DenseMotionNetwork3D", "OSFVGenerator", "OSFV"]


@dataclasses.dataclass(frozen=True)
class OSFVConfig(BaselineConfig):
    """Sizes of OSFV (the re-implementation's vox-256 values in brackets).

    Attributes:
        num_kp [15]; temperature [0.1]; kp_variance [0.01]; num_bins [66] head-pose bins (3 deg).
        block_expansion [64], max_features [512], num_down_blocks [2]: appearance encoder and
            decoder; feature_channels [32] x feature_depth [16]: the 3-D volume;
            num_resblocks_3d [6] in the volume, num_resblocks [6] in the decoder.
        kp_scale [0.25] (input scale of the keypoint detector), kp_block_expansion [32],
            kp_max_features [1024], kp_num_blocks [5], kp_depth [16], kp_channels [1024 ->
            16384/16]: its volume.
        motion_block_expansion [32], motion_max_features [1024], motion_num_blocks [5],
            motion_compress [4]: the dense motion network.
        he_block_expansion [64 (ResNet-50)], he_num_blocks: head-pose / expression estimator.
        head_kernel_3d [7]: kernel of the 3-D keypoint and motion-mask heads (3-D convolution
            backward is the CPU cost of this model: 7 makes a step ~5x slower at 64 px).
    """

    arch = "osfv"
    num_kp: int = 10
    temperature: float = 0.1
    kp_variance: float = 0.01
    num_bins: int = 66
    block_expansion: int = 16
    max_features: int = 64
    num_down_blocks: int = 2
    feature_channels: int = 8
    feature_depth: int = 8
    num_resblocks_3d: int = 2
    num_resblocks: int = 2
    kp_scale: float = 0.5
    kp_block_expansion: int = 16
    kp_max_features: int = 128
    kp_num_blocks: int = 3
    kp_depth: int = 8
    kp_channels: int = 8
    motion_block_expansion: int = 16
    motion_max_features: int = 64
    motion_num_blocks: int = 2
    motion_compress: int = 4
    he_block_expansion: int = 16
    he_num_blocks: int = 3
    head_kernel_3d: int = 3

    def validate(self) -> None:
        if self.num_kp < 1 or self.num_bins < 2:
            raise ValueError("num_kp should be >= 1 and num_bins >= 2")
        r = self.size * self.kp_scale
        if not 0 < self.kp_scale <= 1 or r != int(r) or int(r) % 2 ** self.kp_num_blocks:
            raise ValueError(f"kp_scale {self.kp_scale} x size {self.size} should be a whole resolution "
                             f"divisible by 2**kp_num_blocks ({2 ** self.kp_num_blocks})")
        fr = self.size // 2 ** self.num_down_blocks
        if self.size % 2 ** self.num_down_blocks or fr % 2 ** self.motion_num_blocks:
            raise ValueError(f"feature resolution {fr} not divisible by 2**motion_num_blocks")
        if self.size // 2 ** self.he_num_blocks < 2:
            raise ValueError(f"he_num_blocks {self.he_num_blocks} too many for size {self.size}")
        if self.temperature <= 0 or self.kp_variance <= 0:
            raise ValueError("temperature and kp_variance should be > 0")
        if self.head_kernel_3d < 1 or self.head_kernel_3d % 2 == 0:
            raise ValueError(f"head_kernel_3d should be odd, got {self.head_kernel_3d}")

    @property
    def feature_resolution(self) -> int:
        return self.size // 2 ** self.num_down_blocks


# -- pure geometry ------------------------------------------------------------------------------
def rotation_matrix(yaw: Tensor, pitch: Tensor, roll: Tensor) -> Tensor:
    """``R = R_x(pitch) R_y(yaw) R_z(roll)`` from angles in degrees ``(B,)`` -> ``(B,3,3)``."""
    p, y, r = (torch.deg2rad(a) for a in (pitch, yaw, roll))
    one, zero = torch.ones_like(p), torch.zeros_like(p)
    rx = torch.stack([one, zero, zero, zero, p.cos(), -p.sin(), zero, p.sin(), p.cos()], -1).reshape(-1, 3, 3)
    ry = torch.stack([y.cos(), zero, y.sin(), zero, one, zero, -y.sin(), zero, y.cos()], -1).reshape(-1, 3, 3)
    rz = torch.stack([r.cos(), -r.sin(), zero, r.sin(), r.cos(), zero, zero, zero, one], -1).reshape(-1, 3, 3)
    return rx @ ry @ rz


def bins_to_degrees(logits: Tensor) -> Tensor:
    """Head-pose bin logits ``(B,N)`` -> degrees ``(B,)``: ``3 * E_softmax[bin index] - 3 N / 2``
    (``- 99`` for the 66 bins of HopeNet, covering [-99, 99))."""
    n = logits.shape[-1]
    idx = torch.arange(n, device=logits.device, dtype=logits.dtype)
    return 3 * (torch.softmax(logits, -1) * idx).sum(-1) - 1.5 * n


def transform_keypoints(canonical: Tensor, yaw: Tensor, pitch: Tensor, roll: Tensor, t: Tensor,
                        expression: Tensor) -> Tensor:
    """``x = R x_c + t + delta``: ``canonical (B,K,3)``, angles ``(B,)`` degrees, ``t (B,3)``,
    ``expression (B,K,3)`` -> ``(B,K,3)``."""
    rot = rotation_matrix(yaw, pitch, roll).to(canonical.dtype)
    return canonical @ rot.transpose(1, 2) + t.unsqueeze(1) + expression


def flow_2d(flow3d: Tensor) -> Tensor:
    """Image-space backward flow ``(B,h,w,2)`` from a volume flow ``(B,D,h,w,3)``: mean of (x, y) over D."""
    return flow3d[..., :2].mean(1)


# -- modules ------------------------------------------------------------------------------------
class AppearanceFeatureExtractor(nn.Module):
    """``(B,C_img,H,W) -> (B,C_v,D,h,w)`` source feature volume (``h = H / 2**num_down_blocks``)."""

    def __init__(self, cfg: OSFVConfig):
        super().__init__()
        w = [min(cfg.max_features, cfg.block_expansion * 2 ** i) for i in range(cfg.num_down_blocks + 1)]
        self.first = SameBlock(cfg.image_channels, cfg.block_expansion, 7)
        self.down = nn.ModuleList([DownBlock(w[i], w[i + 1]) for i in range(cfg.num_down_blocks)])
        self.second = nn.Conv2d(w[-1], cfg.feature_channels * cfg.feature_depth, 1)
        self.resblocks = nn.Sequential(*[ResBlock(cfg.feature_channels, dims=3) for _ in range(cfg.num_resblocks_3d)])
        self.c, self.d = cfg.feature_channels, cfg.feature_depth

    def forward(self, x: Tensor) -> Tensor:
        y = self.first(x)
        for layer in self.down:
            y = layer(y)
        y = self.second(y)
        b, _, h, w = y.shape
        return self.resblocks(y.reshape(b, self.c, self.d, h, w))


class CanonicalKeypointDetector(nn.Module):
    """``(B,C_img,H,W) -> {"value" (B,K,3), "heatmap" (B,K,D_k,h_k,w_k)}`` canonical 3-D keypoints."""

    def __init__(self, cfg: OSFVConfig):
        super().__init__()
        n, be, mx = cfg.kp_num_blocks, cfg.kp_block_expansion, cfg.kp_max_features
        w = [min(mx, be * 2 ** (i + 1)) for i in range(n)]
        self.down = nn.ModuleList([DownBlock(cfg.image_channels if i == 0 else w[i - 1], w[i]) for i in range(n)])
        self.reshape = nn.Conv2d(w[-1], cfg.kp_channels * cfg.kp_depth, 1)
        c3 = [cfg.kp_channels] + [max(be, min(mx, be * 2 ** (n - 1 - i)) // 4) for i in range(n)]
        self.up = nn.ModuleList([UpBlock(c3[i], c3[i + 1], dims=3) for i in range(n)])
        self.kp = nn.Conv3d(c3[-1], cfg.num_kp, cfg.head_kernel_3d, padding=cfg.head_kernel_3d // 2)
        self.scale, self.temperature = cfg.kp_scale, cfg.temperature
        self.kc, self.kd = cfg.kp_channels, cfg.kp_depth

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        h = int(round(x.shape[-1] * self.scale))
        y = resize(x, (h, h))
        for layer in self.down:
            y = layer(y)
        y = self.reshape(y)
        b, _, hh, ww = y.shape
        y = y.reshape(b, self.kc, self.kd, hh, ww)
        for layer in self.up:
            y = layer(y)
        kp, heat = soft_argmax(self.kp(y), self.temperature)
        return {"value": kp, "heatmap": heat}


class HeadExpressionEstimator(nn.Module):
    """``(B,C_img,H,W) -> {"yaw","pitch","roll" (B,) degrees, "t" (B,3), "exp" (B,K,3)}``."""

    def __init__(self, cfg: OSFVConfig):
        super().__init__()
        be, n = cfg.he_block_expansion, cfg.he_num_blocks
        w = [be * 2 ** i for i in range(n + 1)]
        self.first = SameBlock(cfg.image_channels, be, 7)
        self.blocks = nn.Sequential(*[nn.Sequential(DownBlock(w[i], w[i + 1]), ResBlock(w[i + 1]))
                                      for i in range(n)])
        self.fc_angles = nn.Linear(w[-1], 3 * cfg.num_bins)
        self.fc_t = nn.Linear(w[-1], 3)
        self.fc_exp = nn.Linear(w[-1], 3 * cfg.num_kp)
        self.num_bins, self.num_kp = cfg.num_bins, cfg.num_kp

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        f = self.blocks(self.first(x)).mean((-2, -1))
        ang = self.fc_angles(f).reshape(-1, 3, self.num_bins)
        yaw, pitch, roll = (bins_to_degrees(ang[:, i]) for i in range(3))
        return {"yaw": yaw, "pitch": pitch, "roll": roll, "t": self.fc_t(f),
                "exp": self.fc_exp(f).reshape(-1, self.num_kp, 3)}


class DenseMotionNetwork3D(nn.Module):
    """Volume + 3-D keypoints -> ``flow (B,D,h,w,3)``, ``occlusion (B,1,h,w)``, ``motion_mask (B,K+1,D,h,w)``."""

    def __init__(self, cfg: OSFVConfig):
        super().__init__()
        k1, c = cfg.num_kp + 1, cfg.motion_compress
        self.compress = nn.Conv3d(cfg.feature_channels, c, 1)
        self.norm = nn.BatchNorm3d(c)
        self.hourglass = Hourglass(cfg.motion_block_expansion, k1 * (c + 1), cfg.motion_num_blocks,
                                   cfg.motion_max_features, dims=3)
        self.mask = nn.Conv3d(self.hourglass.out_channels, k1, cfg.head_kernel_3d, padding=cfg.head_kernel_3d // 2)
        self.occlusion = nn.Conv2d(self.hourglass.out_channels * cfg.feature_depth, 1, 7, padding=3)
        self.kp_variance = cfg.kp_variance

    def forward(self, volume: Tensor, kp_source: Tensor, kp_driving: Tensor) -> dict[str, Tensor]:
        b, _, d, h, w = volume.shape
        feat = F.relu(self.norm(self.compress(volume)))
        c = feat.shape[1]
        sp = (d, h, w)
        heat = gaussian_heatmap(kp_driving, sp, self.kp_variance) - gaussian_heatmap(kp_source, sp, self.kp_variance)
        heat = torch.cat([heat.new_zeros(b, 1, *sp), heat], dim=1)
        motions = sparse_motions(sp, kp_source, kp_driving)  # (B,K+1,D,h,w,3)
        k1 = motions.shape[1]
        deformed = F.grid_sample(feat.unsqueeze(1).expand(b, k1, c, *sp).reshape(b * k1, c, *sp),
                                 motions.reshape(b * k1, *sp, 3).to(feat.dtype), mode="bilinear",
                                 padding_mode="zeros", align_corners=False).reshape(b, k1, c, *sp)
        x = torch.cat([heat.unsqueeze(2), deformed], dim=2).reshape(b, k1 * (c + 1), *sp)
        pred = self.hourglass(x)
        mask = torch.softmax(self.mask(pred), dim=1)
        flow = (mask.unsqueeze(-1) * motions).sum(1)
        occ = torch.sigmoid(self.occlusion(pred.reshape(b, -1, h, w)))
        return {"flow": flow, "occlusion": occ, "motion_mask": mask, "sparse_motions": motions}


class OSFVGenerator(nn.Module):
    """``(volume (B,C_v,D,h,w), flow (B,D,h,w,3), occlusion (B,1,h,w)) -> (B,C_img,H,W)`` in [-1,1]."""

    def __init__(self, cfg: OSFVConfig):
        super().__init__()
        w = [min(cfg.max_features, cfg.block_expansion * 2 ** i) for i in range(cfg.num_down_blocks + 1)]
        mid = w[-1]
        self.third = SameBlock(cfg.feature_channels * cfg.feature_depth, mid, 3)
        self.fourth = nn.Conv2d(mid, mid, 1)
        self.resblocks = nn.Sequential(*[ResBlock(mid) for _ in range(cfg.num_resblocks)])
        self.up = nn.ModuleList([UpBlock(w[i + 1], w[i]) for i in reversed(range(cfg.num_down_blocks))])
        self.final = nn.Conv2d(cfg.block_expansion, cfg.image_channels, 7, padding=3)

    def forward(self, volume: Tensor, flow: Tensor, occlusion: Tensor) -> Tensor:
        b, c, d, h, w = volume.shape
        warped = F.grid_sample(volume, flow.to(volume.dtype), mode="bilinear", padding_mode="zeros",
                               align_corners=False)
        x = self.fourth(self.third(warped.reshape(b, c * d, h, w)))
        x = self.resblocks(x * occlusion)
        for layer in self.up:
            x = layer(x)
        return to_unit_range(self.final(x))


class OSFV(KeypointAnimator):
    """face-vid2vid in RGBD: submodules ``appearance``, ``kp_detector``, ``he_estimator``,
    ``dense_motion``, ``generator``. Keypoints carry ``canonical``, ``value`` (transformed, (B,K,3))
    and the pose (``yaw``, ``pitch``, ``roll``, ``t``, ``exp``)."""

    def __init__(self, config: OSFVConfig | None = None):
        super().__init__()
        cfg = config or OSFVConfig()
        self.config = cfg
        self.appearance = AppearanceFeatureExtractor(cfg)
        self.kp_detector = CanonicalKeypointDetector(cfg)
        self.he_estimator = HeadExpressionEstimator(cfg)
        self.dense_motion = DenseMotionNetwork3D(cfg)
        self.generator = OSFVGenerator(cfg)

    def keypoints(self, x: Tensor, source: bool, source_kp: dict | None = None) -> dict:
        canonical = self.kp_detector(x)["value"] if source else source_kp["canonical"]
        he = self.he_estimator(x)
        value = transform_keypoints(canonical, he["yaw"], he["pitch"], he["roll"], he["t"], he["exp"])
        return dict(he, canonical=canonical, value=value, jacobian=None)

    def animate(self, source: Tensor, kp_source: dict, kp_driving: dict) -> dict[str, Any]:
        volume = self.appearance(source)
        dm = self.dense_motion(volume, kp_source["value"], kp_driving["value"])
        rgbd = self.generator(volume, dm["flow"], dm["occlusion"])
        out = assemble_output(source, rgbd, flow_2d(dm["flow"]), dm["occlusion"])
        out["flow_3d"], out["motion_mask"] = dm["flow"], dm["motion_mask"]
        return out

