"""Output directories written as one unit.

``--out DIR`` of ``vfa animate``, ``vfa demo`` and ``vfa render`` is written through
:class:`OutputSet`: every file of the run goes into a private temporary folder beside ``DIR``
(``.DIR.vfa-<pid>-<random>.partial``), and only when the run succeeded are its files moved into
``DIR``, under an exclusive lock on ``DIR``, replacing that command's files of an earlier run
(outputs an earlier run wrote that this one does not, such as ``preview.mp4`` after
``--no-preview``, are removed). So two runs into one ``DIR`` never mix files, a failed run
changes nothing, and what a killed run leaves (its ``.partial`` folder) is removed by the next
run into the same place. Other files in ``DIR`` are left alone.

:func:`check_out_dir` is the check every command makes before any work: a ``--out`` that is a
file, lies under a file, or cannot be written is a one-line :class:`~vfa.errors.InputError`.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import shutil
import tempfile
from pathlib import Path

from vfa.errors import InputError

_PARTIAL_RE = r"^\.{name}\.vfa-(\d+)-[A-Za-z0-9_]+\.partial$"


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and not p.is_symlink():
        if p.parent == p:
            break
        p = p.parent
    return p


def check_out_dir(out: str | os.PathLike) -> Path:
    """Raise a one-line :class:`InputError` unless ``out`` is (or can be created as) a writable
    directory. Writes nothing that stays (a probe folder is created and removed again)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a directory", out)
    base = _nearest_existing(out.absolute())
    if not base.is_dir():
        raise InputError(f"cannot be created: {base} is a file, not a directory", out)
    try:  # the real test (a read-only file system, permissions, a full disk)
        probe = tempfile.mkdtemp(prefix=".vfa-probe-", dir=base)
        os.rmdir(probe)
    except OSError as err:
        reason = err.strerror or errno.errorcode.get(err.errno, str(err))
        raise InputError(f"cannot be written ({reason} in {base})", out) from None
    return out


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def clean_stale(out: str | os.PathLike, names=()) -> list[Path]:
    """Remove what killed runs into ``out`` left: ``.partial`` folders beside it whose process is
    gone, and (from older versions) ``.<name>.*.tmp`` / ``.positions.scratch`` inside it for the
    command's output ``names``. Returns what was removed."""
    out = Path(out)
    removed = []
    parent = out.parent
    if parent.is_dir():
        pat = re.compile(_PARTIAL_RE.format(name=re.escape(out.name)))
        for p in parent.iterdir():
            m = pat.match(p.name)
            if m and not _pid_alive(int(m.group(1))):
                shutil.rmtree(p, ignore_errors=True)
                removed.append(p)
    if out.is_dir():
        pats = [re.compile(rf"^\.{re.escape(n)}\.[A-Za-z0-9_]+\.tmp$") for n in names]
        for p in out.iterdir():
            if p.name == ".positions.scratch" or any(q.match(p.name) for q in pats):
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
                removed.append(p)
    return removed


@contextlib.contextmanager
def _locked(directory: Path):
    """An exclusive ``flock`` on ``directory`` (POSIX; elsewhere no lock)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    fd = os.open(directory, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


class OutputSet:
    """``with OutputSet(out, names) as o: write into o.dir ...; o.commit()``.

    ``names``: every output file name the command can write (those of an earlier run that this
    run does not write are removed from ``out`` at commit). Files written into ``o.dir`` whose
    name starts with ``.`` (scratch files) are never moved. Leaving the block without
    :meth:`commit` (an exception, Ctrl-C) removes the temporary folder and any parent folders
    this call created, and leaves ``out`` as it was.
    """

    def __init__(self, out: str | os.PathLike, names):
        self.out = Path(out)
        self.names = tuple(names)
        self.dir: Path | None = None
        self.committed: list[str] = []
        self._created: list[Path] = []

    def __enter__(self) -> "OutputSet":
        check_out_dir(self.out)
        clean_stale(self.out, self.names)
        parent = self.out.absolute().parent
        missing = []
        p = parent
        while not p.exists():
            missing.append(p)
            p = p.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self._created = missing
            self.dir = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.vfa-{os.getpid()}-",
                                             suffix=".partial", dir=parent))
        except OSError as err:
            self._remove_created()
            raise InputError(f"cannot be written ({err.strerror or err})", self.out) from None
        return self

    def commit(self) -> list[str]:
        """Move the run's files into ``out`` (atomically per file, all under ``out``'s lock)."""
        assert self.dir is not None, "commit() outside the with block"
        produced = sorted(p.name for p in self.dir.iterdir() if not p.name.startswith("."))
        self.out.mkdir(parents=True, exist_ok=True)
        with _locked(self.out):
            for name in self.names:
                if name not in produced:
                    old = self.out / name
                    if old.is_file() or old.is_symlink():
                        old.unlink()
            for name in produced:
                dst = self.out / name
                if dst.is_dir() and not dst.is_symlink():
                    shutil.rmtree(dst)
                os.replace(self.dir / name, dst)
        self.committed = produced
        return produced

    def _remove_created(self) -> None:
        for p in self._created:  # innermost first
            try:
                p.rmdir()
            except OSError:
                break

    def __exit__(self, exc_type, exc, tb) -> None:
        if self.dir is not None:
            shutil.rmtree(self.dir, ignore_errors=True)
        if not self.committed:
            self._remove_created()
