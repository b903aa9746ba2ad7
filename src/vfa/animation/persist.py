"""Saving, loading and importing animation networks.

* :func:`save_model` / :func:`load_model`: safetensors weights with the JSON
  :class:`~vfa.animation.config.ModelConfig`, so a model rebuilds from its file alone; round trip
  is bit-exact (dtype included). Two layouts:

  - ``<name>.safetensors``: one file, config in the safetensors metadata (key ``vfa_config``);
  - a directory: ``config.json`` + ``model.safetensors`` (diffusers-style), config in both.

  The architecture is the metadata key ``vfa_arch`` (``vfa``, ``fomm``, ``osfv``, ``dagan``; absent
  in files from before the baselines: ``vfa``), and in a trainer checkpoint the key ``model_arch``;
  :mod:`vfa.animation.factory` rebuilds the right class from it and the config.

* :func:`load_pretrained`: **the** loader behind ``Animator.from_pretrained``, ``vfa animate
  --checkpoint`` and ``vfa train --init``: a :func:`save_model` file or directory, a trainer
  checkpoint (``step-*.pt``, format :data:`TRAIN_CHECKPOINT_FORMAT`), or a LIA checkpoint.

* :func:`import_lia_checkpoint`: the public LIA checkpoints (``vox.pt``, ``taichi.pt``, ``ted.pt``:
  a ``torch.save`` dict with keys ``gen``, ``dis``, ``g_optim``, ``d_optim``, ``args``) into the RGB
  parts of a :class:`~vfa.animation.model.RGBDAnimator`, for warm starts as the paper did.
  LIA's encoder/decoder keys (``enc.*``, ``dec.*``) map one to one onto ``encoder.*``,
  ``motion.*`` (LIA's ``dec.direction``) and ``generator.*``; the 3-channel stem gets a zero depth
  input channel (and its RGB weights are rescaled by ``sqrt(4/3)`` to keep LIA's effective weights
  under the equalised-lr scale ``1/sqrt(fan_in)``), so the imported model's RGB output ignores
  depth until trained. Depth layers,
  depth dictionaries and the dense flow generator keep their initialisation. Ignored LIA keys:
  FIR kernels (``*.kernel``), noise weights (LIA never injects noise), ``dec.to_rgb1`` (unused
  by LIA's forward), the discriminator and optimiser states.

  Two behavioural differences from LIA's code remain after import: the identity grid is the pixel
  centres (``align_corners=False``, the project's flow convention) where LIA adds
  ``linspace(-1, 1, W)`` (a zoom of up to half a pixel at the borders), and fresh VFA models start
  their flow heads at zero (imported ones keep LIA's weights). The test suite checks the imported
  model against a functional re-implementation of LIA's forward pass (max deviation ~1e-6).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import Tensor, nn

from ..errors import InputError, atomic_path
from .config import ModelConfig
from .factory import VFA_ARCH, arch_of, arch_of_config, build_model, config_from_dict, is_model
from .model import RGBDAnimator

__all__ = [
    "FORMAT",
    "TRAIN_CHECKPOINT_FORMAT",
    "load_pretrained",
    "unwrap_model",
    "save_model",
    "load_model",
    "read_checkpoint",
    "infer_lia_config",
    "lia_state_to_vfa",
    "import_lia_checkpoint",
]

FORMAT = "vfa.animation.RGBDAnimator/1"
TRAIN_CHECKPOINT_FORMAT = "vfa-train-checkpoint"  # the trainer's step-*.pt (vfa.training.trainer)
_WEIGHTS = "model.safetensors"
_CONFIG = "config.json"


def unwrap_model(model: nn.Module) -> nn.Module:
    """The :class:`RGBDAnimator` (or baseline, :mod:`vfa.animation.baselines`) inside
    ``torch.compile`` (``_orig_mod``) / DDP (``module``) wrappers."""
    seen = 0
    while not is_model(model):
        inner = getattr(model, "_orig_mod", None) or getattr(model, "module", None)
        if inner is None or seen > 4:
            raise TypeError(f"expected an RGBDAnimator or a baseline (possibly compiled or DDP-wrapped), "
                            f"got {type(model).__name__}")
        model, seen = inner, seen + 1
    return model


def save_model(model: nn.Module, path: str | os.PathLike, extra_metadata: Mapping[str, str] | None = None) -> Path:
    """Save weights + config atomically.

    Args:
        model: an :class:`RGBDAnimator` or a baseline (compiled / DDP wrappers are removed first).
        path: ``*.safetensors`` for a single file, anything else for a directory
            (``config.json`` + ``model.safetensors``).
        extra_metadata: more string entries for the safetensors metadata (e.g. training step).

    Returns:
        The written path.
    """
    from safetensors.torch import save_file

    model = unwrap_model(model)
    path = Path(path)
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    config_json = json.dumps(model.config.to_dict(), sort_keys=True)
    metadata = {"format": FORMAT, "vfa_config": config_json, "vfa_arch": arch_of(model)}
    if extra_metadata:
        metadata.update({str(k): str(v) for k, v in extra_metadata.items()})
    if path.suffix == ".safetensors":
        with atomic_path(path) as tmp:
            save_file(state, str(tmp), metadata=metadata)
            tmp.chmod(0o644)  # safetensors creates its files owner-only
    else:
        with atomic_path(path) as tmp:
            tmp.mkdir()
            save_file(state, str(tmp / _WEIGHTS), metadata=metadata)
            (tmp / _WEIGHTS).chmod(0o644)  # safetensors creates its files owner-only
            (tmp / _CONFIG).write_text(json.dumps(model.config.to_dict(), indent=2, sort_keys=True) + "\n")
    return path


def read_checkpoint(path: str | os.PathLike, map_location: torch.device | str = "cpu") -> tuple[Any, dict[str, Tensor], dict[str, str]]:
    """``(config, state_dict, metadata)`` of a file or directory written by :func:`save_model`."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    if path.is_dir():
        weights, cfg_file = path / _WEIGHTS, path / _CONFIG
    else:
        weights, cfg_file = path, None
    if not weights.is_file():
        raise InputError("no such model file (expected a .safetensors file or a directory with "
                         f"{_WEIGHTS})", weights)
    device = str(torch.device(map_location))
    try:
        with safe_open(str(weights), framework="pt", device=device) as f:
            metadata = dict(f.metadata() or {})
            state = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as err:
        raise InputError(f"not a readable safetensors file ({err})", weights) from None
    try:
        if cfg_file is not None and cfg_file.is_file():
            cfg_dict = json.loads(cfg_file.read_text())
        elif "vfa_config" in metadata:
            cfg_dict = json.loads(metadata["vfa_config"])
        else:
            raise InputError("no model config (neither config.json nor 'vfa_config' metadata)", path)
        config = config_from_dict(metadata.get("vfa_arch", VFA_ARCH), cfg_dict)
    except (ValueError, TypeError) as err:
        raise InputError(f"invalid model config: {err}", path) from None
    return config, state, metadata


def state_mismatch(model: nn.Module, state: dict) -> str | None:
    """One line naming how ``state`` does not fit ``model`` (shape mismatches, missing and
    unexpected keys, with counts and the first few names), or None when it fits."""
    own = model.state_dict()
    shapes = [f"{k} {tuple(v.shape)} vs {tuple(own[k].shape)}" for k, v in state.items()
              if k in own and hasattr(v, "shape") and tuple(v.shape) != tuple(own[k].shape)]
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    parts = []
    for what, items in (("shape mismatches (checkpoint vs config)", shapes),
                        ("missing keys", missing), ("unexpected keys", unexpected)):
        if items:
            more = f", ... {len(items) - 3} more" if len(items) > 3 else ""
            parts.append(f"{len(items)} {what}: {', '.join(items[:3])}{more}")
    return "; ".join(parts) or None


def load_model(path: str | os.PathLike, map_location: torch.device | str = "cpu") -> nn.Module:
    """Rebuild the model saved at ``path`` (file or directory), weights bit-exact, on ``map_location``.

    The model gets the dtype of the saved weights. Returned in eval mode.
    """
    config, state, _ = read_checkpoint(path, map_location=map_location)
    model = build_model(config)
    dtypes = {v.dtype for v in state.values() if v.is_floating_point()}
    if len(dtypes) == 1:
        model = model.to(dtypes.pop())
    model = model.to(torch.device(map_location))
    problem = state_mismatch(model, state)
    if problem:
        raise InputError(f"weights do not match the config ({problem})", path)
    model.load_state_dict(state)
    return model.eval()


def _torch_checkpoint(path: Path) -> tuple[Any, Any] | None:
    """``(obj, config)`` of a torch checkpoint file at ``path``: a LIA checkpoint (``config`` None)
    or a trainer checkpoint (its model config); None for a :func:`save_model` file or directory.
    Raises ``InputError`` for a missing path or a foreign torch file."""
    from ..safeload import is_safetensors, load_torch_file, looks_like_torch_file

    if not path.exists():
        raise InputError("model checkpoint not found", path)
    if not (path.is_file() and not is_safetensors(path) and looks_like_torch_file(path)):
        return None
    obj = load_torch_file(path)  # weights only: a pickle naming anything else is refused unread
    if isinstance(obj, dict) and "gen" in obj:  # LIA (vox.pt): the paper's warm start
        return obj, None
    if not (isinstance(obj, dict) and "model" in obj and "model_config" in obj):
        raise InputError("a torch file that is neither a vfa trainer checkpoint nor a LIA "
                         "checkpoint (no 'model'/'model_config' or 'gen')", path)
    try:  # the arch: key 'model_arch' (absent in checkpoints from before the baselines: VFA)
        return obj, config_from_dict(obj.get("model_arch", VFA_ARCH), obj["model_config"])
    except (ValueError, TypeError) as err:
        raise InputError(f"invalid model config: {err}", path) from None


def checkpoint_model_config(path: str | os.PathLike):
    """The model config a checkpoint :func:`load_pretrained` reads was saved with (None for a LIA
    checkpoint, which has none); the same ``InputError`` as :func:`load_pretrained` otherwise."""
    path = Path(path)
    torch_file = _torch_checkpoint(path)
    return torch_file[1] if torch_file is not None else read_checkpoint(path)[0]


def load_pretrained(path: str | os.PathLike, model_config: ModelConfig | None = None,
                    map_location: torch.device | str = "cpu", log=None) -> nn.Module:
    """An :class:`RGBDAnimator` (or a baseline, by the checkpoint's arch) from any checkpoint VFA
    reads; the one loader of the project.

    Args:
        path: a file or directory written by :func:`save_model` (the trainer's
            ``model.safetensors``), a trainer checkpoint ``step-*.pt`` (its ``model`` and
            ``model_config``), or a LIA checkpoint (``vox.pt``: RGB parts imported, depth layers
            and dense flow initialised). Torch files are read weights-only (:mod:`vfa.safeload`).
        model_config: when given, the checkpoint's config must equal it, up to a motion reader
            it lacks, a landmark motion term it lacks, or ``motion_reader_relative`` (taken over; a
            LIA import is built with it).
        map_location: device of the returned model.
        log: called with one line about a LIA import (what was loaded and initialised).

    Raises:
        InputError: a missing path, a foreign or broken file, weights that do not fit.
    """
    path = Path(path)
    torch_file = _torch_checkpoint(path)
    if torch_file is not None:
        obj, config = torch_file
        if config is None:  # LIA (vox.pt): the paper's warm start
            if model_config is not None and not isinstance(model_config, ModelConfig):
                raise InputError("a LIA checkpoint imports into VFA's network only, not into "
                                 f"{arch_of_config(model_config)}", path)
            model, report = import_lia_checkpoint(obj, config=model_config)
            if log is not None:
                log(f"LIA weights from {path}: {len(report['loaded'])} tensors loaded, "
                    f"{len(report['initialised'])} initialised (depth layers, dense flow)")
            return model.to(torch.device(map_location))
        model = _config_checked(build_model(config), model_config, path)
        problem = state_mismatch(model, obj["model"])
        if problem:
            raise InputError(f"the weights do not fit the checkpoint's model config ({problem})", path)
        model.load_state_dict(obj["model"])
        return model.to(torch.device(map_location))
    return _config_checked(load_model(path, map_location=map_location), model_config, path)


def _config_checked(model: nn.Module, want, path) -> nn.Module:
    """``model`` if its config is ``want`` (or ``want`` is None). Differences that keep every
    trained weight's meaning are taken over: a motion reader or a landmark motion term the
    checkpoint lacks (added, its output layer at zero: the model animates as it did) and
    ``motion_reader_relative`` (how the reader's term is composed); any other raises ``InputError``."""
    if want is None or model.config == want:
        return model
    have = model.config
    if isinstance(have, ModelConfig) and isinstance(want, ModelConfig):
        same = dataclasses.replace(have, motion_reader=want.motion_reader,
                                   motion_reader_relative=want.motion_reader_relative,
                                   motion_landmarks=want.motion_landmarks) == want
        if (same and have.motion_reader in ((), want.motion_reader)
                and have.motion_landmarks in (0, want.motion_landmarks)):
            new = build_model(want)
            missing, unexpected = new.load_state_dict(model.state_dict(), strict=False)
            if not unexpected and all(k.startswith(("encoder.reader.", "landmark_motion.")) for k in missing):
                return new.to(next(model.parameters()).device)
    raise InputError(f"the checkpoint's model config {have} differs from the configured {want}", path)


# -- LIA import ---------------------------------------------------------------------------------
_LIA_IGNORED = re.compile(r"(\.kernel$|\.noise\.weight$|^dec\.to_rgb1\.)")


def _lia_generator_state(obj: Any, path: str | os.PathLike | None = None) -> dict[str, Tensor]:
    if isinstance(obj, Mapping) and "gen" in obj and isinstance(obj["gen"], Mapping):
        obj = obj["gen"]
    if not isinstance(obj, Mapping):
        raise InputError("not a LIA checkpoint (expected a dict with key 'gen')", path)
    state = {}
    for k, v in obj.items():
        if not isinstance(v, Tensor):
            continue
        k = k[len("module."):] if k.startswith("module.") else k
        state[k] = v
    if not any(k.startswith("enc.net_app.") for k in state) or "dec.direction.weight" not in state:
        raise InputError("not a LIA generator state (no 'enc.net_app.*' / 'dec.direction.weight' keys)", path)
    return state


def infer_lia_config(lia_state: Mapping[str, Tensor], **overrides: Any) -> ModelConfig:
    """The :class:`ModelConfig` whose RGB parts have the shapes of a LIA generator state dict.

    Fields LIA does not have (``depth_dict_size``, ``flow_channels``, ...) take the defaults, or
    ``overrides``.
    """
    state = _lia_generator_state(lia_state)
    n_blocks = len({int(m.group(1)) for k in state if (m := re.match(r"enc\.net_app\.convs\.(\d+)\.conv1\.", k))})
    size = 2 ** (n_blocks + 2)
    stem = state["enc.net_app.convs.0.0.weight"]
    channels = [int(stem.shape[0])]  # size px
    for i in range(1, n_blocks + 1):
        channels.append(int(state[f"enc.net_app.convs.{i}.conv2.1.weight"].shape[0]))
    channels = tuple(reversed(channels))  # 4 .. size
    direction = state["dec.direction.weight"]
    n_fc = len({int(m.group(1)) for k in state if (m := re.match(r"enc\.fc\.(\d+)\.weight", k))})
    fields: dict[str, Any] = dict(size=size, channels=channels, latent_dim=int(direction.shape[0]),
                                  motion_dim=int(direction.shape[1]), motion_mlp_layers=n_fc,
                                  motion_mlp_activation=False)
    if size != ModelConfig().size:
        base = {c.size: c for c in (ModelConfig.preset(n) for n in ("small-128", "tiny-64"))}
        if size in base:
            fields["flow_channels"] = base[size].flow_channels
        else:
            fields["flow_channels"] = tuple(min(32 * 2**i, 256) for i in range(min(4, n_blocks - 1)))
    fields.update(overrides)
    return ModelConfig(**fields)


def _lia_to_vfa_key(key: str) -> str:
    if key.startswith("enc."):
        return "encoder." + key[len("enc."):]
    if key.startswith("dec.direction."):
        return "motion." + key[len("dec.direction."):]
    if key.startswith("dec."):
        return "generator." + key[len("dec."):]
    return key


def lia_state_to_vfa(model: RGBDAnimator, lia_state: Mapping[str, Tensor], strict: bool = True) -> dict[str, list[str]]:
    """Copy a LIA generator state dict into ``model``'s RGB parts, in place.

    Args:
        model: the target (its config must have LIA's shapes, see :func:`infer_lia_config`).
        lia_state: LIA's ``gen`` state dict (or the whole checkpoint dict).
        strict: raise if one of the model's LIA-equivalent parameters has no LIA key.

    Returns:
        ``{"loaded": [vfa keys], "ignored": [LIA keys], "initialised": [vfa keys not from LIA]}``.
    """
    model = unwrap_model(model)
    state = _lia_generator_state(lia_state)
    own = model.state_dict()
    loaded, ignored, mismatched = [], [], []
    updates: dict[str, Tensor] = {}
    for k, v in state.items():
        if _LIA_IGNORED.search(k):
            ignored.append(k)
            continue
        ours = _lia_to_vfa_key(k)
        if ours not in own:
            ignored.append(k)
            continue
        target = own[ours]
        v = v.detach().to(device=target.device, dtype=target.dtype)
        if ours == "encoder.net_app.convs.0.0.weight" and v.shape[1] < target.shape[1] and v.shape[0] == target.shape[0]:
            # RGB stem: copy the RGB input weights, zero the extra (depth) input channel(s). The
            # equalised-lr scale is 1/sqrt(fan_in): rescale so the effective RGB weights are LIA's.
            w = torch.zeros_like(target)
            w[:, : v.shape[1]] = v * ((target.shape[1] / v.shape[1]) ** 0.5)
            v = w
        elif v.shape != target.shape and v.numel() == target.numel():
            v = v.reshape(target.shape)
        if v.shape != target.shape:
            mismatched.append(f"{k} {tuple(v.shape)} -> {ours} {tuple(target.shape)}")
            continue
        updates[ours] = v
        loaded.append(ours)
    if mismatched:
        raise InputError(f"LIA weights do not fit this config: {mismatched[:4]}")
    lia_like = re.compile(r"^(encoder\.|motion\.|generator\.(input|conv1|convs|to_flows|to_rgbs)\.)")
    missing = [k for k in own if lia_like.match(k) and k not in updates]
    if strict and missing:
        raise InputError(f"LIA checkpoint lacks {len(missing)} parameters of the RGB parts, e.g. {missing[:4]}")
    with torch.no_grad():
        for k, v in updates.items():
            own[k].copy_(v)
    initialised = [k for k in own if k not in updates]
    return {"loaded": loaded, "ignored": ignored, "initialised": initialised}


def _torch_load(path: str | os.PathLike, map_location: Any) -> Any:
    """``torch.load`` restricted to tensors and LIA's ``args`` namespace (no arbitrary pickles)."""
    from ..safeload import load_torch_file

    return load_torch_file(path, map_location=map_location)


def import_lia_checkpoint(source: str | os.PathLike | Mapping[str, Any], config: ModelConfig | None = None,
                          map_location: torch.device | str = "cpu", strict: bool = True,
                          ) -> tuple[RGBDAnimator, dict[str, list[str]]]:
    """Build an :class:`RGBDAnimator` warm-started from a LIA checkpoint.

    Args:
        source: path of ``vox.pt`` (or taichi/ted), or an already loaded checkpoint / ``gen`` dict.
        config: target config; default :func:`infer_lia_config` (``paper-256`` for ``vox.pt``).
        map_location: device of the returned model.
        strict: see :func:`lia_state_to_vfa`.

    Returns:
        ``(model, report)``, the report as in :func:`lia_state_to_vfa`.
    """
    path = None
    if isinstance(source, (str, os.PathLike)):
        path = source
        source = _torch_load(source, map_location="cpu")
    state = _lia_generator_state(source, path)
    if config is None:
        config = infer_lia_config(state)
    model = RGBDAnimator(config)
    try:
        report = lia_state_to_vfa(model, state, strict=strict)
    except InputError as err:
        raise InputError(err.problem, path) from None
    return model.to(torch.device(map_location)), report
