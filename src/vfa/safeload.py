"""Loading ``torch.save`` files without running code from them.

Everything a user passes in (``--checkpoint``, ``--init``, ``--resume``, LIA's ``vox.pt``) goes
through :func:`load_torch_file`: ``torch.load(weights_only=True)``, whose unpickler builds only
tensors, containers, numbers and strings, plus an explicit allow-list of two harmless classes:

- ``argparse.Namespace`` (LIA's checkpoints keep their training arguments in one);
- numpy's array rebuild for ``uint32`` arrays (``np.random.get_state()`` inside trainer
  checkpoints written before the RNG state was stored as a tensor).

Anything else (a pickle that names ``os.system``, ``builtins.eval``, any class of ours) is refused
with one line, before any of it is built. Safetensors files never reach this module.
"""

from __future__ import annotations

import argparse
import os
import pickle
import re
import warnings
import zipfile
from pathlib import Path
from typing import Any

from vfa.errors import InputError

_SAFETENSORS_MAX_HEADER = 100_000_000


def _numpy_globals() -> list:
    import numpy as np

    try:
        from numpy._core.multiarray import _reconstruct  # numpy >= 2
    except ImportError:  # numpy 1.x
        from numpy.core.multiarray import _reconstruct
    out = [_reconstruct, np.ndarray, np.dtype]
    dtypes = getattr(np, "dtypes", None)
    if dtypes is not None:  # numpy >= 1.25 pickles the dtype's class
        out.append(dtypes.UInt32DType)
    return out


def allowed_globals() -> list:
    """The classes and functions a checkpoint may name, besides torch's tensor rebuilds."""
    return [argparse.Namespace, *_numpy_globals()]


def is_safetensors(path: str | os.PathLike) -> bool:
    """True when ``path`` is a file that starts like a safetensors file (8-byte header length,
    then a JSON object)."""
    p = Path(path)
    if not p.is_file():
        return False
    with open(p, "rb") as fh:
        head = fh.read(9)
    if len(head) < 9:
        return False
    n = int.from_bytes(head[:8], "little")
    return 0 < n < _SAFETENSORS_MAX_HEADER and head[8:9] == b"{"


def looks_like_torch_file(path: str | os.PathLike) -> bool:
    """A zip archive (``torch.save``'s format) or a legacy pickle stream."""
    p = Path(path)
    if not p.is_file():
        return False
    if zipfile.is_zipfile(p):
        return True
    with open(p, "rb") as fh:
        head = fh.read(2)
    return len(head) == 2 and head[0] == 0x80 and head[1] <= pickle.HIGHEST_PROTOCOL


def load_torch_file(path: str | os.PathLike, map_location: Any = "cpu") -> Any:
    """``torch.load(path, weights_only=True)`` with :func:`allowed_globals`; any failure is an
    :class:`InputError` with a one-line reason (a refused global names what it was)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise InputError("no such checkpoint file", path)
    if not looks_like_torch_file(path):
        raise InputError("not a loadable torch checkpoint (neither a torch.save zip archive nor a pickle)", path)
    try:
        with torch.serialization.safe_globals(allowed_globals()), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "Detected pickle protocol 4": harmless, not for the user
            return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        # torch's message names what it refused, e.g. "unsupported GLOBAL posix.system whose module
        # posix is blocked" or "Unsupported global: GLOBAL os.system"; keep that part only
        m = re.search(r"GLOBAL ([\w.]+)", str(err))
        what = f" (it names {m.group(1)})" if m else ""
        raise InputError("refused: the file holds pickled Python objects beyond tensors and plain data"
                         f"{what}; loading it could run code, so nothing of it was loaded (VFA loads "
                         "safetensors + JSON and weights-only trainer checkpoints)", path) from None
    except Exception as err:  # zip/format errors: a damaged file
        first = (str(err).splitlines() or [""])[0][:200]
        raise InputError(f"not a loadable torch checkpoint ({type(err).__name__}: {first})", path) from None
