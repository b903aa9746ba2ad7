"""Whether the compiled geometry kernels (:mod:`vfa.geometry._kernels`, numba ``cache=True``) are
in numba's cache yet: the first run after an install compiles them, which takes 20-40 s with
nothing else to show, so the commands say so first."""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["kernels_cached", "announce_compile"]


def _cache_dirs() -> list[Path]:
    """Where numba may keep the cache of ``_kernels.py``: ``NUMBA_CACHE_DIR`` (a tree mirroring
    the source path) or ``__pycache__`` beside the source."""
    src = Path(__file__).with_name("_kernels.py").resolve()
    dirs = [src.parent / "__pycache__"]
    root = os.environ.get("NUMBA_CACHE_DIR")
    if root:
        dirs.insert(0, Path(root) / src.parent.relative_to(src.anchor))
    return dirs


def kernels_cached() -> bool:
    """True when an index file of ``_kernels`` for this Python exists in numba's cache."""
    tag = f"py{sys.version_info.major}{sys.version_info.minor}"
    return any(any(d.glob(f"_kernels.*.{tag}.nbi")) for d in _cache_dirs() if d.is_dir())


def announce_compile(stream=None) -> bool:
    """Print one line on ``stream`` (stderr) when the kernels are not cached yet and ``stream`` is a
    terminal (a person is watching; logs and captured output keep errors to their one line);
    returns whether it did."""
    stream = stream or sys.stderr
    if kernels_cached() or not getattr(stream, "isatty", lambda: False)():
        return False
    print("vfa: compiling the geometry kernels (once after an install, about 30 s) ...", file=stream, flush=True)
    return True
