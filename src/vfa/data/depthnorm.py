"""Per-clip depth normalisation (DESIGN "Network tensors").

Depth in metres becomes a network channel in [-1, 1] by a map fixed once per clip from its
reference frame: ``d = clip((z0 - z) / half_range_m, -1 + margin, 1)`` for foreground pixels
(nearer = larger), and ``background`` (default -1) where ``z == 0``. Foreground values are
kept strictly above ``background + margin`` so the inverse can tell them apart. The map is
invertible on the foreground: ``z = z0 - d * half_range_m``; values at or below
``background + margin / 2`` decode to 0 (background).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class DepthNorm:
    """Invertible per-clip depth map. ``z0_m``: median foreground depth of the reference frame."""

    z0_m: float
    half_range_m: float = 0.15
    background: float = -1.0
    margin: float = 0.05

    @classmethod
    def from_reference(cls, depth_m, half_range_m: float = 0.15) -> "DepthNorm":
        """Fix the map from a reference depth frame ``(H, W)`` in metres (0 = background)."""
        d = np.asarray(depth_m.detach().cpu() if hasattr(depth_m, "detach") else depth_m)
        fg = d[d > 0]
        if fg.size == 0:
            raise ValueError("reference depth frame has no foreground (all zero)")
        return cls(z0_m=float(np.median(fg)), half_range_m=float(half_range_m))

    def normalize(self, depth_m):
        """Metres ``(..., H, W)`` -> normalised ``(..., H, W)``; numpy or torch, dtype kept."""
        lo = self.background + self.margin
        d = (self.z0_m - depth_m) / self.half_range_m
        d = d.clip(lo, 1.0)
        fg = depth_m > 0
        return d * fg + self.background * (~fg if hasattr(fg, "__invert__") else 1 - fg)

    def denormalize(self, d):
        """Normalised ``(..., H, W)`` -> metres ``(..., H, W)``, 0 where it decodes to background."""
        fg = d > self.background + self.margin / 2
        return (self.z0_m - d * self.half_range_m) * fg

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "DepthNorm":
        return cls(**{k: float(v) for k, v in data.items() if k in cls.__dataclass_fields__})
