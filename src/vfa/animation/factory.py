"""One model factory for every architecture: VFA's :class:`~vfa.animation.model.RGBDAnimator` and
the baselines of :mod:`vfa.animation.baselines` (FOMM, OSFV, DaGAN).

A model is named by an ``arch`` (``"vfa"``, ``"fomm"``, ``"osfv"``, ``"dagan"``) and its config;
checkpoints store both (persist: safetensors metadata ``vfa_arch``; the trainer's ``step-*.pt``:
key ``model_arch``; absent means ``"vfa"``, so files written before the baselines load unchanged).
A preset name (``tiny-64``, ``small-128``, ``paper-256``, ``fomm-64``, ``osfv-128``, ...) gives both.
"""

from __future__ import annotations

from typing import Any

from torch import nn

import vfa.animation.baselines as baselines
from .config import PRESETS as VFA_PRESETS
from .config import ModelConfig
from .model import RGBDAnimator

__all__ = ["VFA_ARCH", "ARCHS", "preset_names", "config_for_preset", "config_from_dict", "arch_of_config",
           "arch_of", "build_model", "is_model"]

VFA_ARCH = "vfa"
ARCHS: tuple[str, ...] = (VFA_ARCH,) + tuple(baselines.ARCHS)


def preset_names() -> list[str]:
    """Every model preset name, VFA's first."""
    return list(VFA_PRESETS) + list(baselines.PRESETS)


def config_for_preset(name: str, overrides: dict[str, Any] | None = None) -> ModelConfig | baselines.BaselineConfig:
    """The config of a preset with field ``overrides``; ``ValueError`` naming every preset otherwise."""
    overrides = dict(overrides or {})
    if name in VFA_PRESETS:
        return ModelConfig.preset(name).replace(**overrides)
    if name in baselines.PRESETS:
        return baselines.preset(name)[1].replace(**overrides)
    raise ValueError(f"unknown model preset {name!r}; expected one of {preset_names()}")


def config_from_dict(arch: str, d: dict[str, Any]) -> ModelConfig | baselines.BaselineConfig:
    """A config from its ``to_dict()`` and its arch (``"vfa"`` for :class:`ModelConfig`)."""
    if arch == VFA_ARCH:
        return ModelConfig.from_dict(d)
    return baselines.config_from_dict(arch, d)


def arch_of_config(config: ModelConfig | baselines.BaselineConfig) -> str:
    if isinstance(config, ModelConfig):
        return VFA_ARCH
    if isinstance(config, baselines.BaselineConfig) and config.arch in baselines.ARCHS:
        return config.arch
    raise TypeError(f"not a model config: {type(config).__name__}")


def arch_of(model: nn.Module) -> str:
    """The arch of a model instance (``TypeError`` for anything else)."""
    if isinstance(model, RGBDAnimator):
        return VFA_ARCH
    for arch, (_, cls) in baselines.ARCHS.items():
        if type(model) is cls:
            return arch
    raise TypeError(f"not an animation model: {type(model).__name__}")


def is_model(model: nn.Module) -> bool:
    """Whether ``model`` is one of the architectures (not a wrapper)."""
    try:
        arch_of(model)
    except TypeError:
        return False
    return True


def build_model(config: ModelConfig | baselines.BaselineConfig) -> nn.Module:
    """A fresh model of ``config``'s architecture."""
    arch = arch_of_config(config)
    if arch == VFA_ARCH:
        return RGBDAnimator(config)
    return baselines.ARCHS[arch][1](config)
