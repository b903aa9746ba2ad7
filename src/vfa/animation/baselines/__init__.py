"""The paper's baselines adapted to RGBD (paper Sec. 4, Table 1): FOMM, OSFV (face-vid2vid), DaGAN.

Each takes and produces 4-channel RGBD frames in [-1,1] and has the forward contract of
:class:`vfa.animation.model.RGBDAnimator`: ``model(source, driving)`` returns a dict with at least
``rgbd (B,4,H,W)``, ``flow (B,H,W,2)`` (backward, ``grid_sample`` coordinates,
``align_corners=False``), ``mask (B,1,H,W)``, ``warped`` and ``flows`` (coarse to fine), and
``model.dense_flow(source, driving)`` gives ``flow``, ``mask``, ``rgbd`` for the retargeter.

Registry: ``ARCHS[arch] = (config class, model class)``; ``PRESETS["fomm-64"]`` etc. are
``(arch, config)``; :func:`build` makes a model from either.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from .common import BaselineConfig
from .dagan import DaGAN, DaGANConfig
from .fomm import FOMM, FOMMConfig
from .osfv import OSFV, OSFVConfig

__all__ = ["ARCHS", "PRESETS", "BaselineConfig", "FOMM", "FOMMConfig", "OSFV", "OSFVConfig", "DaGAN",
           "DaGANConfig", "build", "config_from_dict", "preset"]

ARCHS: dict[str, tuple[type[BaselineConfig], type[nn.Module]]] = {
    FOMMConfig.arch: (FOMMConfig, FOMM),
    OSFVConfig.arch: (OSFVConfig, OSFV),
    DaGANConfig.arch: (DaGANConfig, DaGAN),
}


def _presets() -> dict[str, tuple[str, BaselineConfig]]:
    out: dict[str, tuple[str, BaselineConfig]] = {}
    for arch, (cfg_cls, _) in ARCHS.items():
        out[f"{arch}-64"] = (arch, cfg_cls(size=64))
        # 128 px: the keypoint detector and dense motion see 32 px, as the authors' 0.25 x 256 / 2
        # (OSFV: one more down block, so its feature volume stays 16 px)
        extra: dict[str, Any] = {"kp_scale": 0.25}
        if arch == "osfv":
            extra["num_down_blocks"] = 3
        out[f"{arch}-128"] = (arch, cfg_cls(size=128, **extra))
    return out


PRESETS: dict[str, tuple[str, BaselineConfig]] = _presets()
"""``fomm-64``, ``fomm-128``, ``osfv-64``, ``osfv-128``, ``dagan-64``, ``dagan-128``."""


def preset(name: str) -> tuple[str, BaselineConfig]:
    """``(arch, config)`` of a named preset; ``ValueError`` listing them otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown baseline preset {name!r}; expected one of {sorted(PRESETS)}") from None


def config_from_dict(arch: str, d: dict[str, Any]) -> BaselineConfig:
    """The config of ``arch`` from its :meth:`~BaselineConfig.to_dict`."""
    if arch not in ARCHS:
        raise ValueError(f"unknown model arch {arch!r}; expected one of {sorted(ARCHS)}")
    return ARCHS[arch][0].from_dict(d)


def build(arch_or_preset: str, config: BaselineConfig | dict | None = None) -> nn.Module:
    """A fresh baseline: ``build("fomm-64")``, ``build("fomm", FOMMConfig(...))`` or ``build("fomm", {...})``."""
    if config is None and arch_or_preset in PRESETS:
        arch, config = PRESETS[arch_or_preset]
    else:
        arch = arch_or_preset
        if arch not in ARCHS:
            raise ValueError(f"unknown model arch {arch!r}; expected one of {sorted(ARCHS)} or a preset "
                             f"{sorted(PRESETS)}")
        if config is None:
            config = ARCHS[arch][0]()
        elif isinstance(config, dict):
            config = config_from_dict(arch, config)
        elif not isinstance(config, ARCHS[arch][0]):
            raise TypeError(f"arch {arch!r} needs a {ARCHS[arch][0].__name__}, got {type(config).__name__}")
    return ARCHS[arch][1](config)
