"""Configuration of the RGBD animation network (paper Sec. 3.1).

One dataclass describes every model size; :meth:`ModelConfig.preset` returns the named presets:

============  ====  ======================================  ======  ======  ===
name          size  channels (4 px ... size px)             latent  motion  M
============  ====  ======================================  ======  ======  ===
``paper-256``  256  512, 512, 512, 512, 256, 128, 64           512      20    5
``small-128``  128  128, 128, 128, 96, 64, 32                  128      20    5
``tiny-64``     64  32, 32, 32, 16, 16                          32       8    5
============  ====  ======================================  ======  ======  ===

``paper-256`` is LIA's layout (its public ``vox.pt`` imports into it, see
:func:`vfa.animation.persist.import_lia_checkpoint`); the pyramid has one level per resolution
from 8 px to ``size`` (6 levels at 256 px). The checkpoint stores :meth:`ModelConfig.to_dict`, so a
model rebuilds from its file alone.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

__all__ = ["ModelConfig", "PRESETS", "DEPTH_BETA_INPUTS"]

DEPTH_BETA_INPUTS = ("decoder", "warped")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Sizes of the encoder, generator, motion dictionaries and dense flow generator.

    Attributes:
        size: input/output resolution in pixels (square, a power of two, >= 16).
        channels: feature widths for the resolutions ``4, 8, ..., size`` (``log2(size) - 1``
            values). The encoder skip feature and the decoder feature of each pyramid level share
            the width of its resolution.
        latent_dim: width of the latent code ``z`` (LIA: 512).
        motion_dim: number of directions of the motion dictionary ``D_m`` (LIA: 20); must be
            ``<= latent_dim``.
        motion_mlp_layers: number of linear layers of the MLP mapping ``z_{D->R}`` to the
            magnitudes ``A_{R->D}`` (LIA: 5, the last one ``latent_dim -> motion_dim``).
        motion_mlp_activation: leaky-ReLU between the MLP layers. LIA has none (its ``EqualLinear``
            layers are built without activation); keep ``False`` to import LIA weights.
        depth_dict_size: ``M``, basis vectors per level of the depth motion dictionaries
            (paper: 5; 0 disables them); must be ``<=`` the smallest pyramid width.
        depth_beta_input: which feature the depth dictionaries' magnitudes ``beta`` are read
            from (ablation, issue 16): ``"decoder"`` the level's decoder feature ``h_i`` before
            any warping (VFA's default), or ``"warped"`` the warped, masked encoder feature
            ``m_i * f_w(x_i^enc, phi_i)`` (the authors' code; the feature the paper's
            ``x_i^depth`` adds the offsets to).
        flow_channels: widths of the dense flow generator's U-Net, from full resolution down
            (each further entry halves the resolution).
        image_channels: channels of the network tensors, RGB + normalised depth (4).
        motion_reader: **not in the paper** (empty, the default: off). Widths of a plain CNN
            (:class:`~vfa.animation.encoder.MotionReader`: stride-2 4x4 convolutions, no equalised
            learning rate) whose output is added to the motion magnitudes ``A``; its last layer
            starts at zero, so a trained model gains one without changing what it does.
        motion_reader_relative: **not in the paper** (False: the reader's term is added to every
            frame's ``A``). True: the reader's term enters the latent only as a difference, its
            reading of the driving frame minus its reading of the source frame (absolute mode) or
            of the reference driving frame (relative mode): ``z_S + D(A_D - r(S))``, or
            ``z_S + D(A_D) - D(A_D0) + D(A_S - r(S))``. A frame's state that the frozen encoder
            does not read (a source already smiling) then cancels instead of making the target
            of the driving frame's reading depend on the source.
        motion_landmarks: **not in the paper** (0, the default: off). Width of
            :class:`~vfa.animation.landmark_motion.LandmarkMotion`, an MLP from the pose-free change
            of MediaPipe's 478 landmarks between the reference frame and the driving frame to a term
            added to the driving frame's ``A`` (its last layer starts at zero). The model's
            callers then pass that change (:func:`~vfa.animation.landmark_motion.landmark_features`).
    """

    size: int = 256
    channels: tuple[int, ...] = (512, 512, 512, 512, 256, 128, 64)
    latent_dim: int = 512
    motion_dim: int = 20
    motion_mlp_layers: int = 5
    motion_mlp_activation: bool = False
    depth_dict_size: int = 5
    depth_beta_input: str = "decoder"
    flow_channels: tuple[int, ...] = (32, 64, 128, 256)
    image_channels: int = 4
    motion_reader: tuple[int, ...] = ()
    motion_reader_relative: bool = False
    motion_landmarks: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        object.__setattr__(self, "flow_channels", tuple(int(c) for c in self.flow_channels))
        object.__setattr__(self, "motion_reader", tuple(int(c) for c in self.motion_reader))
        log_size = math.log2(self.size) if self.size > 0 else -1
        if self.size < 16 or log_size != int(log_size):
            raise ValueError(f"size should be a power of two >= 16, got {self.size}")
        if len(self.channels) != int(log_size) - 1:
            raise ValueError(
                f"channels should hold {int(log_size) - 1} widths (for 4..{self.size} px), "
                f"got {len(self.channels)}: {self.channels}"
            )
        if min(self.channels) < 1 or self.latent_dim < 1:
            raise ValueError("channel widths and latent_dim should be positive")
        if not 1 <= self.motion_dim <= self.latent_dim:
            raise ValueError(
                f"motion_dim should be in [1, latent_dim={self.latent_dim}], got {self.motion_dim}"
            )
        if self.motion_mlp_layers < 1:
            raise ValueError(f"motion_mlp_layers should be >= 1, got {self.motion_mlp_layers}")
        if not 0 <= self.depth_dict_size <= min(self.level_channels):
            raise ValueError(
                f"depth_dict_size should be in [0, {min(self.level_channels)}] (smallest level "
                f"width), got {self.depth_dict_size}"
            )
        if self.depth_beta_input not in DEPTH_BETA_INPUTS:
            raise ValueError(f"depth_beta_input should be one of {DEPTH_BETA_INPUTS}, got "
                             f"{self.depth_beta_input!r}")
        if not self.flow_channels or min(self.flow_channels) < 1:
            raise ValueError(f"flow_channels should be positive widths, got {self.flow_channels}")
        if 2 ** (len(self.flow_channels) - 1) > self.size // 4:
            raise ValueError(
                f"{len(self.flow_channels)} dense flow levels are too many for size {self.size}"
            )
        if self.image_channels < 1:
            raise ValueError(f"image_channels should be >= 1, got {self.image_channels}")
        if self.motion_reader and (min(self.motion_reader) < 1 or 2 ** len(self.motion_reader) > self.size):
            raise ValueError(f"motion_reader should be positive widths, at most log2(size)={int(log_size)} "
                             f"of them, got {self.motion_reader}")
        if self.motion_reader_relative and not self.motion_reader:
            raise ValueError("motion_reader_relative needs a motion_reader (its widths)")
        if int(self.motion_landmarks) != self.motion_landmarks or self.motion_landmarks < 0:
            raise ValueError(f"motion_landmarks should be a width >= 0 (0: off), got {self.motion_landmarks}")

    # -- derived sizes -------------------------------------------------------------------------
    @property
    def resolutions(self) -> tuple[int, ...]:
        """Resolutions of the pyramid levels, coarse to fine: ``(8, 16, ..., size)``."""
        return tuple(2**i for i in range(3, int(math.log2(self.size)) + 1))

    @property
    def num_levels(self) -> int:
        """Number of pyramid levels (flow fields, masks, depth dictionaries): 6 at 256 px."""
        return len(self.resolutions)

    @property
    def level_channels(self) -> tuple[int, ...]:
        """Feature width of each pyramid level, coarse to fine (``channels[1:]``)."""
        return self.channels[1:]

    def channel(self, resolution: int) -> int:
        """Width at ``resolution`` px (4 .. size)."""
        return self.channels[int(math.log2(resolution)) - 2]

    # -- (de)serialisation ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict; ``ModelConfig.from_dict(cfg.to_dict()) == cfg``."""
        d = dataclasses.asdict(self)
        d["channels"] = list(self.channels)
        d["flow_channels"] = list(self.flow_channels)
        if self.motion_reader:
            d["motion_reader"] = list(self.motion_reader)
        else:  # the paper's encoder: its config reads as those written before the field
            del d["motion_reader"]
        if not self.motion_reader_relative:
            del d["motion_reader_relative"]
        if not self.motion_landmarks:
            del d["motion_landmarks"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError`` naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown ModelConfig keys: {unknown}")
        return cls(**d)

    @classmethod
    def preset(cls, name: str) -> "ModelConfig":
        """The named preset (``paper-256``, ``small-128``, ``tiny-64``)."""
        try:
            return PRESETS[name]
        except KeyError:
            raise ValueError(
                f"unknown model preset {name!r}; expected one of {sorted(PRESETS)}"
            ) from None

    def replace(self, **changes: Any) -> "ModelConfig":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, ModelConfig] = {
    "paper-256": ModelConfig(),
    "small-128": ModelConfig(
        size=128,
        channels=(128, 128, 128, 96, 64, 32),
        latent_dim=128,
        motion_dim=20,
        depth_dict_size=5,
        flow_channels=(16, 32, 64, 96),
    ),
    "tiny-64": ModelConfig(
        size=64,
        channels=(32, 32, 32, 16, 16),
        latent_dim=32,
        motion_dim=8,
        motion_mlp_layers=3,
        depth_dict_size=5,
        flow_channels=(8, 16, 32),
    ),
}
