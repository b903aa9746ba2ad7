"""The dense flow generator (paper Sec. 3.1, last paragraph; DESIGN "Dense flow generator").

The RGBD generator warps encoder *features* at six resolutions, so no single field of it maps the
source image onto the animated frame. The dense flow generator predicts that field: an image-space
backward flow ``Phi (B,H,W,2)`` (for each pixel of the animated frame, where to sample the source)
and a mask ``m``, plus an inpainting image, such that

    ``rgbd_hat = m * f_w(S, Phi) + (1 - m) * inpaint``

reproduces the frozen generator's frame ``D_hat``. It is a small U-Net fed with the source frame,
the generator's final flow/mask logits and the source warped by that flow; its decoder is modulated
by the latent ``z_{S->D}``. Its head starts at zero, so before training ``Phi`` equals the
generator's final-level flow. It is trained by distillation (:func:`distillation_targets` gives the
teacher's frame; the trainer applies ``200 * L1 + perceptual``).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import ModelConfig
from .layers import ConvLayer, EqualConv2d, StyledConv, offsets_to_flow, warp

__all__ = ["DenseFlowGenerator", "distillation_targets"]


class DenseFlowGenerator(nn.Module):
    """Image-space flow + mask + inpainting from the generator's final logits and latent.

    Widths ``config.flow_channels`` (full resolution first, each next entry at half resolution).
    Input channels: source ``C_img`` + logits 3 + warped source ``C_img``.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        ch = config.flow_channels
        c_img = config.image_channels
        self.stem = ConvLayer(2 * c_img + 3, ch[0], 3)
        self.down = nn.ModuleList([ConvLayer(a, b, 3, downsample=True) for a, b in zip(ch[:-1], ch[1:])])
        self.mid = StyledConv(ch[-1], ch[-1], 3, config.latent_dim)
        self.up = nn.ModuleList(
            [StyledConv(ch[i + 1] + ch[i], ch[i], 3, config.latent_dim) for i in reversed(range(len(ch) - 1))]
        )
        self.head = EqualConv2d(ch[0], 3 + c_img, 1)
        nn.init.zeros_(self.head.weight)

    def forward(self, source: Tensor, flow_logits: Tensor, latent: Tensor) -> dict[str, Tensor]:
        """Predict the dense flow.

        Args:
            source: ``(B,C_img,H,W)`` source frame in [-1,1].
            flow_logits: ``(B,3,H,W)`` the generator's final-level flow/mask logits.
            latent: ``(B,latent_dim)`` ``z_{S->D}``.

        Returns:
            dict with ``flow (B,H,W,2)`` (``grid_sample`` coordinates, ``align_corners=False``),
            ``mask (B,1,H,W)``, ``inpaint (B,C_img,H,W)``, ``warped (B,C_img,H,W)`` (source warped by
            ``flow``) and ``rgbd (B,C_img,H,W) = mask * warped + (1 - mask) * inpaint``.
        """
        base_flow = offsets_to_flow(flow_logits)
        x = torch.cat([source, flow_logits.to(source.dtype), warp(source, base_flow)], dim=1)
        skips = [self.stem(x)]
        for layer in self.down:
            skips.append(layer(skips[-1]))
        y = self.mid(skips[-1], latent)
        for layer, skip in zip(self.up, reversed(skips[:-1])):
            y = F.interpolate(y, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            y = layer(torch.cat([y, skip.to(y.dtype)], dim=1), latent)
        r = self.head(y)
        logits = flow_logits.to(r.dtype) + r[:, :3]
        flow = offsets_to_flow(logits)
        mask = torch.sigmoid(logits[:, 2:3])
        inpaint = r[:, 3:]
        warped = warp(source, flow)
        rgbd = mask.to(warped.dtype) * warped + (1 - mask.to(warped.dtype)) * inpaint.to(warped.dtype)
        return {"flow": flow, "mask": mask, "inpaint": inpaint, "warped": warped, "rgbd": rgbd}


def distillation_targets(model: nn.Module, source: Tensor, driving: Tensor, driving_ref: Tensor | None = None,
                         source_ref: Tensor | None = None, flow_generator: nn.Module | None = None,
                         landmarks=None) -> dict[str, Any]:
    """One distillation forward: the frozen generator's frame (teacher) and the dense flow's (student).

    The encoder and generator run under ``torch.no_grad`` (they are the frozen teacher); gradients
    reach only ``model.flow_generator``. The trainer's loss is ``200 * L1(student, target) + perceptual``.

    Args:
        model: an :class:`~vfa.animation.model.RGBDAnimator`.
        source, driving: ``(B,C_img,H,W)`` in [-1,1].
        driving_ref, source_ref: as in :meth:`RGBDAnimator.forward`.
        flow_generator: the module to run as the student (default ``model.flow_generator``; the
            trainer passes its DDP wrapper).
        landmarks: as in :meth:`RGBDAnimator.forward` (a model with a landmark motion term).

    Returns:
        dict with ``target (B,C_img,H,W)`` (teacher frame, detached), ``student (B,C_img,H,W)``,
        ``flow (B,H,W,2)``, ``mask (B,1,H,W)``, ``warped (B,C_img,H,W)`` (student's warped source).
    """
    with torch.no_grad():
        extra = {} if landmarks is None else {"landmarks": landmarks}  # the baselines' forward has no such argument
        teacher = model(source, driving, driving_ref=driving_ref, source_ref=source_ref, **extra)
    source_b = teacher["source"]
    student = model.flow_generator if flow_generator is None else flow_generator
    out = student(source_b, teacher["flow_logits"].detach(), teacher["latent"].detach())
    return {
        "target": teacher["rgbd"].detach(),
        "student": out["rgbd"],
        "flow": out["flow"],
        "mask": out["mask"],
        "warped": out["warped"],
    }
