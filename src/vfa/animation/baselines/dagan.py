"""DaGAN, the depth-aware generative adversarial network (Hong et al., CVPR 2022), adapted to RGBD.

Architecture as in the authors' code (harlanhong/CVPR2022-DaGAN, ``modules/model.py`` in its
``rgbd`` mode, ``modules/generator.py`` ``DepthAwareGenerator``), every image 4-channel RGBD in [-1,1]:

* depth: DaGAN estimates it with a self-supervised face-depth network (frozen); the RGBD
  adaptation reads it from the input's depth channel instead (the paper's setting: the sensor
  gives depth).
* depth-aware keypoints: FOMM's keypoint detector (keypoints + local affine jacobians) on the
  concatenation of colour and depth (DaGAN's ``rgbd`` mode), i.e. the 4-channel frame itself.
* dense motion: FOMM's dense motion network (sparse motions, K+1 softmax, occlusion).
* :class:`DaGANGenerator`: the appearance encoder's feature is warped and occlusion-masked as in
  FOMM; a depth encoder of the same layout encodes the *source* depth map; the cross-modal
  :class:`DepthAwareAttention` takes its query from the depth feature and its keys and values from
  the warped appearance feature (``out = gamma * attention + warped``, ``gamma`` starting at 0,
  ReLU on the projections as in the code); then FOMM's bottleneck, up blocks and sigmoid head
  (``2 sigmoid - 1`` here), 4 output channels.

What is reduced (64 / 128 px defaults): the same widths and depths as :mod:`.fomm` (DaGAN's vox
configuration is FOMM's: K = 15 there, 10 here); the attention runs at the bottleneck resolution
(16 px at 64 px input; 64 px in DaGAN at 256). Trained by the project's losses plus DaGAN's
(FOMM's) two equivariance terms (:mod:`vfa.training.keypoint_losses`); not its GAN, nor its
``kp_distance`` term (zero gradient).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import Tensor, nn

from .common import KeypointAnimator, assemble_output
from .fomm import DenseMotionNetwork, FOMMConfig, FOMMGenerator, ImageEncoder, KeypointDetector

__all__ = ["DaGANConfig", "DepthAwareAttention", "DaGANGenerator", "DaGAN"]


@dataclasses.dataclass(frozen=True)
class DaGANConfig(FOMMConfig):
    """FOMM's sizes plus ``attention_reduction`` [8]: query/key width = channels // it."""

    arch = "dagan"
    attention_reduction: int = 8

    def validate(self) -> None:
        super().validate()
        if self.attention_reduction < 1:
            raise ValueError(f"attention_reduction should be >= 1, got {self.attention_reduction}")


class DepthAwareAttention(nn.Module):
    """Cross-modal attention: ``(depth_feat, feat) (B,C,h,w) -> (out (B,C,h,w), attention (B,N,N))``.

    ``q = relu(W_q depth_feat)``, ``k = relu(W_k feat)``, ``v = relu(W_v feat)`` (1x1 convs),
    ``attention[i, j] = softmax_j(q_i . k_j)``, ``out_i = gamma * sum_j attention[i, j] v_j + feat_i``.
    """

    def __init__(self, channels: int, reduction: int = 8):
        super().__init__()
        c = max(1, channels // reduction)
        self.query = nn.Conv2d(channels, c, 1)
        self.key = nn.Conv2d(channels, c, 1)
        self.value = nn.Conv2d(channels, channels, 1)
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, depth_feat: Tensor, feat: Tensor) -> tuple[Tensor, Tensor]:
        b, c, h, w = feat.shape
        q = torch.relu(self.query(depth_feat)).flatten(2).transpose(1, 2)  # (B,N,c')
        k = torch.relu(self.key(feat)).flatten(2)  # (B,c',N)
        v = torch.relu(self.value(feat)).flatten(2)  # (B,C,N)
        attn = torch.softmax(q @ k, dim=-1)  # (B,N,N)
        out = (v @ attn.transpose(1, 2)).reshape(b, c, h, w)
        return self.gamma * out + feat, attn


class DaGANGenerator(FOMMGenerator):
    """FOMM's generator plus a source-depth encoder and :class:`DepthAwareAttention` after warping."""

    def __init__(self, cfg: DaGANConfig):
        super().__init__(cfg.image_channels, cfg.block_expansion, cfg.max_features, cfg.num_down_blocks,
                         cfg.num_bottleneck_blocks)
        self.depth_encoder = ImageEncoder(1, cfg.block_expansion, cfg.max_features, cfg.num_down_blocks)
        self.attention = DepthAwareAttention(self.bottleneck_channels, cfg.attention_reduction)

    def forward(self, source: Tensor, flow: Tensor, occlusion: Tensor) -> tuple[Tensor, Tensor]:
        feat = self.warp_feature(self.encode(source), flow, occlusion)
        depth_feat = self.depth_encoder(source[:, 3:4])
        feat, attn = self.attention(depth_feat, feat)
        return self.decode(feat), attn


class DaGAN(KeypointAnimator):
    """DaGAN in RGBD: submodules ``kp_detector`` (on RGBD), ``dense_motion``, ``generator``."""

    def __init__(self, config: DaGANConfig | None = None):
        super().__init__()
        cfg = config or DaGANConfig()
        self.config = cfg
        self.kp_detector = KeypointDetector(cfg.num_kp, cfg.image_channels, cfg.kp_block_expansion,
                                            cfg.kp_max_features, cfg.kp_num_blocks, cfg.temperature,
                                            cfg.kp_scale, cfg.estimate_jacobian)
        self.dense_motion = DenseMotionNetwork(cfg.num_kp, cfg.image_channels, cfg.motion_block_expansion,
                                               cfg.motion_max_features, cfg.motion_num_blocks,
                                               cfg.motion_scale, cfg.kp_variance)
        self.generator = DaGANGenerator(cfg)

    def keypoints(self, x: Tensor, source: bool, source_kp: dict | None = None) -> dict:
        return self.kp_detector(x)

    def animate(self, source: Tensor, kp_source: dict, kp_driving: dict) -> dict[str, Any]:
        dm = self.dense_motion(source, kp_source, kp_driving)
        rgbd, attn = self.generator(source, dm["flow"], dm["occlusion"])
        out = assemble_output(source, rgbd, dm["flow"], dm["occlusion"])
        out["attention"], out["motion_mask"] = attn, dm["motion_mask"]
        return out
