"""Reading third-party network weights (LPIPS, FID's InceptionV3) without running code.

A weights file is safetensors or a ``torch.save`` state dict, read through
:func:`vfa.safeload.load_torch_file` (``torch.load(weights_only=True)``); a dict nested under
``state_dict`` / ``model`` is unwrapped. :func:`load_into` checks every key and shape the module
expects and names the first problem in a one-line :class:`~vfa.errors.InputError`.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn

from vfa.errors import InputError


def read_state_file(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """The tensors of a safetensors file or a weights-only ``torch.save`` state dict."""
    from vfa.safeload import is_safetensors, load_torch_file

    path = Path(path)
    if not path.is_file():
        raise InputError("no such weights file", path)
    if is_safetensors(path):
        from safetensors.torch import load_file

        try:
            return load_file(str(path), device="cpu")
        except Exception as err:  # a damaged header or data
            raise InputError(f"unreadable safetensors file ({type(err).__name__}: "
                             f"{(str(err).splitlines() or [''])[0][:200]})", path) from None
    obj = load_torch_file(path)
    for key in ("state_dict", "model"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                            for k, v in obj.items()):
        raise InputError("not a state dict (a mapping of names to tensors)", path)
    return obj


def load_into(module: nn.Module, state: dict[str, torch.Tensor], path, prefix: str = "",
              ignore=()) -> None:
    """Copy ``state[prefix + name]`` into each parameter/buffer ``name`` of ``module``; a missing
    key or a wrong shape is an :class:`InputError` naming it. Keys of ``state`` outside the
    module are ignored (a classifier head, auxiliary logits); ``ignore``: module keys that may be
    missing (``num_batches_tracked``)."""
    own = module.state_dict()
    picked = {}
    for name, t in own.items():
        key = prefix + name
        if key not in state:
            if any(name.endswith(s) for s in ignore):
                continue
            raise InputError(f"weights lack {key!r} ({len(state)} tensors in the file, e.g. "
                             f"{', '.join(list(state)[:3])})", path)
        if tuple(state[key].shape) != tuple(t.shape):
            raise InputError(f"{key!r} has shape {tuple(state[key].shape)}, expected "
                             f"{tuple(t.shape)}", path)
        picked[name] = state[key].to(t.dtype)
    module.load_state_dict(picked, strict=False)
