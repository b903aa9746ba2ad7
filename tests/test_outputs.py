"""Outputs as one unit: an unwritable --out is a one-line error before any work (animate, demo,
render, synth, train); two runs into one --out never mix files, concurrently or one after the
other; a failed run changes nothing; what a killed run left is cleaned by the next one."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from vfa.cli import main
from vfa.errors import InputError
from vfa.outputs import OutputSet, check_out_dir, clean_stale


def _demo():
    from vfa.commands.demo import demo_paths

    avatar, driving = demo_paths()
    if driving is None:
        pytest.skip("no bundled demo data")
    return avatar, driving


def _pc2_frames(path) -> int:
    return struct.unpack("<12siiffi", Path(path).read_bytes()[:32])[5]


def _consistent(out: Path) -> int:
    """Every file of the set describes the same run; returns its frame count."""
    summary = json.loads((out / "summary.json").read_text())
    T = summary["frames"]
    assert _pc2_frames(out / "animation.pc2") == T
    assert np.load(out / "animation.npz")["positions"].shape[0] == T
    assert summary["glb_frames"] == min(T, 600)
    import pygltflib

    gl = pygltflib.GLTF2().load(str(out / "animation.glb"))
    assert len(gl.meshes[0].primitives[0].targets) == T
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(summary["outputs"]), (names, summary["outputs"])
    return T


def _vfa(*args, **kw):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "vfa.cli", *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


# -- an unwritable --out ------------------------------------------------------------------------

def _commands(tmp_path, out):
    avatar, driving = _demo()
    ball = tmp_path / "ball.ply"
    trimesh.creation.icosphere(subdivisions=2, radius=0.1).export(ball)
    return {
        "animate": ["animate", "--avatar", avatar, "--driving", driving, "--out", out, "--motion", "landmarks"],
        "demo": ["demo", "--out", out],
        "render": ["render", ball, "--out", out],
        "synth": ["synth", "--out", out, "--people", "1", "--clips-per-person", "1", "--frames", "2",
                  "--size", "64"],
        "train": ["train", "--data", tmp_path / "nothing", "--out", out, "--model", "tiny-64"],
    }


@pytest.mark.parametrize("where", ["under_a_file", "is_a_file", "read_only"])
def test_unwritable_out_is_one_line_before_any_work(tmp_path, capsys, where, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    if where == "under_a_file":
        out, expect = blocker / "sub" / "out", f"cannot be created: {blocker} is a file, not a directory"
    elif where == "is_a_file":
        out, expect = blocker, "exists and is not a directory"
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        out, expect = ro / "out", "cannot be written (Read-only file system"
        import tempfile

        real = tempfile.mkdtemp

        def mkdtemp(*a, dir=None, **k):  # a read-only mount (root ignores chmod, so simulate it)
            if dir is not None and Path(dir) == ro:
                raise OSError(30, "Read-only file system")
            return real(*a, dir=dir, **k)

        monkeypatch.setattr(tempfile, "mkdtemp", mkdtemp)
    for name, argv in _commands(tmp_path, out).items():
        t = time.perf_counter()
        rc = main([str(a) for a in argv])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2, (name, err)
        assert len(err) == 1 and err[0].startswith(f"vfa: error: {out}: {expect}"), (name, err)
        assert time.perf_counter() - t < 2.0, name  # before any work (no mesh, no model, no video)
    assert blocker.read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["a_file", "ball.ply"] + (["ro"] if where == "read_only" else []))


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder_really(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(InputError, match="cannot be written"):
            check_out_dir(ro / "out")
    finally:
        ro.chmod(0o700)


# -- two runs into one --out ----------------------------------------------------------------------

def test_sequential_runs_replace_the_whole_set(tmp_path, capsys):
    avatar, driving = _demo()
    out = tmp_path / "out"
    base = ["animate", "--avatar", str(avatar), "--driving", str(driving), "--out", str(out),
            "--motion", "landmarks", "--threads", "1"]
    (tmp_path / "out").mkdir()
    (out / "mine.txt").write_text("user file")  # not ours: left alone
    assert main(base + ["--max-frames", "7"]) == 0
    assert _consistent_with_extra(out) == 7 and (out / "preview.mp4").exists()
    assert main(base + ["--max-frames", "4", "--no-preview"]) == 0
    assert _consistent_with_extra(out) == 4
    assert not (out / "preview.mp4").exists()  # the first run's preview does not linger
    assert (out / "mine.txt").read_text() == "user file"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    # a run that fails leaves the set as it was
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main(base[:4] + [str(tmp_path / "missing.mkv")] + base[5:]) == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    capsys.readouterr()


def _consistent_with_extra(out: Path) -> int:
    extra = out / "mine.txt"
    text = extra.read_text()
    extra.rename(out.parent / "mine.txt.aside")
    try:
        return _consistent(out)
    finally:
        (out.parent / "mine.txt.aside").rename(extra)
        assert extra.read_text() == text


def test_concurrent_runs_into_one_out_do_not_mix(tmp_path):
    avatar, driving = _demo()
    out = tmp_path / "out"
    procs = [_vfa("animate", "--avatar", avatar, "--driving", driving, "--out", out, "--motion", "landmarks",
                  "--threads", "1", "--no-preview", "--max-frames", n) for n in (9, 5)]
    for p in procs:
        _, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-2000:]
    assert _consistent(out) in (9, 5)
    assert not [p for p in tmp_path.iterdir() if p.name != "out"]


def test_killed_run_leaves_nothing_the_next_run_keeps(tmp_path):
    avatar, driving = _demo()
    out = tmp_path / "out"
    out.mkdir()
    (out / ".animation.pc2.abc123.tmp").write_bytes(b"older version's leftover")
    (out / ".positions.scratch").write_bytes(b"older version's leftover")
    argv = ["animate", "--avatar", avatar, "--driving", driving, "--out", out, "--motion", "landmarks",
            "--threads", "1"]
    for sig in (signal.SIGKILL, signal.SIGTERM):
        p = _vfa(*argv)
        deadline = time.time() + 120
        partial = []
        while time.time() < deadline and p.poll() is None:
            partial = [q for q in tmp_path.iterdir() if q.name.startswith(f".out.vfa-{p.pid}-")]
            if partial and any(partial[0].iterdir()):  # it has started writing
                break
            time.sleep(0.02)
        assert partial, "the run ended before it could be killed"
        p.send_signal(sig)
        _, err = p.communicate(timeout=60)
        assert not (out / "summary.json").exists()
        left = [q for q in tmp_path.iterdir() if q.name.startswith(f".out.vfa-{p.pid}-")]
        if sig == signal.SIGTERM:  # a terminated run cleans up after itself
            assert p.returncode == 143 and "vfa: terminated" in err and not left, err[-1000:]
        else:
            assert p.returncode == -signal.SIGKILL and left
    # the second run removed, at its start, what the killed one (and an older version) left
    assert not [q for q in tmp_path.iterdir() if q.name.endswith(".partial")]
    assert sorted(p.name for p in out.iterdir()) == []


def test_output_set_unit(tmp_path):
    out = tmp_path / "deep" / "er" / "out"
    with pytest.raises(RuntimeError):
        with OutputSet(out, ("a.txt",)) as o:
            (o.dir / "a.txt").write_text("1")
            raise RuntimeError("boom")
    assert not (tmp_path / "deep").exists()  # parents it created are removed again
    with OutputSet(out, ("a.txt", "b.txt")) as o:
        (o.dir / "a.txt").write_text("1")
        (o.dir / "b.txt").write_text("1")
        (o.dir / ".scratch").write_text("never moved")
        assert o.commit() == ["a.txt", "b.txt"]
    with OutputSet(out, ("a.txt", "b.txt")) as o:
        (o.dir / "a.txt").write_text("2")
        o.commit()
    assert sorted(p.name for p in out.iterdir()) == ["a.txt"] and (out / "a.txt").read_text() == "2"
    assert sorted(p.name for p in out.parent.iterdir()) == ["out"]
    # a partial folder of a live process is not touched, one of a dead process is
    live = out.parent / f".out.vfa-{os.getpid()}-x1.partial"
    dead = out.parent / ".out.vfa-999999999-x2.partial"
    live.mkdir()
    dead.mkdir()
    assert clean_stale(out) == [dead] and live.exists()
