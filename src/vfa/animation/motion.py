"""Motion dictionaries: the latent motion dictionary ``D_m`` and the per-level depth dictionaries.

* :class:`MotionDictionary` (Linear Motion Decomposition, LIA): a learnable ``latent_dim x
  motion_dim`` matrix orthonormalised by ``torch.linalg.qr`` at every call; a magnitude vector
  ``A (B,motion_dim)`` maps to the latent path ``w = sum_i A_i d_i = A @ Q^T``.
* :class:`DepthMotionDictionary` (paper Sec. 3.1, "depth motion dictionaries"): per pyramid level a
  learnable ``C x M`` basis, QR-orthonormalised; magnitudes ``beta (B,M,H,W)`` are spatial maps,
  ``softmax_M`` of a 1x1 modulated conv of the level's decoder feature plus the upsampled logits of
  the level below; ``sum_j beta_j d_j (B,C,H,W)`` is added to the warped feature before to-depth.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from .layers import BLUR_KERNEL, ModulatedConv2d, Upsample

__all__ = ["orthonormal_basis", "MotionDictionary", "DepthMotionDictionary"]


def orthonormal_basis(weight: Tensor) -> Tensor:
    """Q factor of ``weight (N,K)``, ``N >= K``: ``(N,K)`` with orthonormal columns.

    Computed in float32 (or float64 if ``weight`` is float64): QR has no half-precision kernels, and
    autocast must not lower it.
    """
    w = weight if weight.dtype == torch.float64 else weight.float()
    with torch.autocast(device_type=w.device.type, enabled=False):
        q, _ = torch.linalg.qr(w, mode="reduced")
    return q


class MotionDictionary(nn.Module):
    """Learnable orthonormal motion basis ``D_m`` (``weight (latent_dim, motion_dim)``, LIA's ``direction``)."""

    def __init__(self, latent_dim: int, motion_dim: int):
        super().__init__()
        if motion_dim > latent_dim:
            raise ValueError(f"motion_dim {motion_dim} > latent_dim {latent_dim}")
        self.weight = nn.Parameter(torch.randn(latent_dim, motion_dim))

    def basis(self) -> Tensor:
        """Orthonormal directions ``(latent_dim, motion_dim)``, columns ``d_i``."""
        return orthonormal_basis(self.weight)

    def forward(self, magnitudes: Tensor) -> Tensor:
        """Latent path ``w = sum_i A_i d_i``: ``magnitudes (B,motion_dim) -> (B,latent_dim)``."""
        q = self.basis().to(magnitudes.dtype)
        return magnitudes @ q.t()


class DepthMotionDictionary(nn.Module):
    """Depth motion dictionary of one pyramid level.

    Parameters: ``basis_weight (C,M)`` (QR-orthonormalised when used), ``beta.weight``/``beta.modulation.*``
    (a 1x1 modulated conv ``C -> M`` without demodulation), ``bias (1,M,1,1)``.
    """

    def __init__(self, channels: int, size: int, style_dim: int, upsample: bool,
                 blur_kernel: Sequence[float] = BLUR_KERNEL):
        super().__init__()
        if not 1 <= size <= channels:
            raise ValueError(f"depth dictionary size {size} should be in [1, {channels}]")
        self.basis_weight = nn.Parameter(torch.randn(channels, size))
        self.beta = ModulatedConv2d(channels, size, 1, style_dim, demodulate=False)
        self.bias = nn.Parameter(torch.zeros(1, size, 1, 1))
        self.upsample = Upsample(blur_kernel) if upsample else None

    def basis(self) -> Tensor:
        """Orthonormal basis ``(C,M)``, columns ``d_j``."""
        return orthonormal_basis(self.basis_weight)

    def forward(self, feature: Tensor, style: Tensor, skip: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Depth motion of one level.

        Args:
            feature: decoder feature of the level ``(B,C,H,W)``.
            style: latent ``z_{S->D}`` ``(B,style_dim)``.
            skip: logits of the level below ``(B,M,H/2,W/2)`` (upsampled here) or None.

        Returns:
            ``(offset (B,C,H,W) = sum_j beta_j d_j, beta (B,M,H,W), logits (B,M,H,W))``.
        """
        logits = self.beta(feature, style) + self.bias.to(feature.dtype)
        if skip is not None:
            if self.upsample is None:
                raise ValueError("this level was built without upsampling of the skip logits")
            logits = logits + self.upsample(skip)
        beta = torch.softmax(logits, dim=1)
        q = self.basis().to(beta.dtype)
        offset = torch.einsum("bmhw,cm->bchw", beta, q)
        return offset, beta, logits
