"""The one-line notice before numba compiles the geometry kernels (first run after an install)."""

import io
import sys

import numpy as np


def test_kernels_are_found_in_the_cache_after_a_compiled_call():
    """The file pattern matches what numba writes (a kernel called here is cached by then)."""
    from vfa.geometry.kernel_cache import kernels_cached
    from vfa.retarget.rigid import kabsch

    P = np.random.default_rng(0).normal(size=(5, 3))
    kabsch(P, P + 1.0)
    assert kernels_cached()


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_notice_only_when_nothing_is_cached_and_on_a_terminal(tmp_path, monkeypatch, capsys):
    import vfa.geometry.kernel_cache as kc

    monkeypatch.setattr(kc, "_cache_dirs", lambda: [tmp_path / "missing", tmp_path])
    assert not kc.kernels_cached()
    assert kc.announce_compile() is False and capsys.readouterr().err == ""  # captured: not a terminal
    term = _Terminal()
    assert kc.announce_compile(term) is True
    err = term.getvalue()
    assert err.count("\n") == 1 and "compiling the geometry kernels" in err
    tag = f"py{sys.version_info.major}{sys.version_info.minor}"
    (tmp_path / f"_kernels.other-12.{'py0' if tag != 'py0' else 'py1'}.nbi").write_text("")  # another Python's
    assert not kc.kernels_cached()
    (tmp_path / f"_kernels.knn_labels-29.{tag}.nbi").write_text("")
    assert kc.kernels_cached() and kc.announce_compile(_Terminal()) is False
