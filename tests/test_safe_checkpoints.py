"""Checkpoints never run code: a pickle naming anything beyond tensors and plain data is refused
unread by every command that loads one (``vfa animate/demo --checkpoint``, ``vfa train --init``,
``--resume``); checkpoints the trainer writes load with ``torch.load(weights_only=True)``."""

from __future__ import annotations

import os
import pickle
import random

import numpy as np
import pytest
import torch

from vfa.cli import main
from vfa.errors import InputError


class _Evil:
    """Unpickling this calls ``exec``, which would create the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').close()",))


def _evil_files(tmp_path):
    marker = tmp_path / "MARKER"
    pt = tmp_path / "evil.pt"  # torch.save zip, shaped like a trainer checkpoint
    torch.save({"format": "vfa-train-checkpoint", "model": {}, "model_config": {},
                "train_config": {"stage": "generator"}, "payload": _Evil(marker)}, pt)
    pkl = tmp_path / "evil.pkl"  # a bare (legacy-format) pickle
    with open(pkl, "wb") as fh:
        pickle.dump({"gen": _Evil(marker)}, fh)
    # the marker is created by a plain unpickle: the files really are armed
    pickle.loads(pickle.dumps(_Evil(marker)))
    assert marker.exists()
    marker.unlink()
    return marker, [pt, pkl]


def _one_line_refusal(capsys, rc, path):
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1, err
    assert err[0].startswith(f"vfa: error: {path}: refused: the file holds pickled Python objects")
    return err[0]


def test_animate_checkpoint_refuses_a_malicious_pickle(tmp_path, capsys):
    from vfa.commands.demo import demo_paths

    avatar, driving = demo_paths()
    if driving is None:
        pytest.skip("no bundled demo clip")
    marker, files = _evil_files(tmp_path)
    for f in files:
        rc = main(["animate", "--avatar", str(avatar), "--driving", str(driving), "--out",
                   str(tmp_path / "out"), "--checkpoint", str(f), "--no-preview"])
        line = _one_line_refusal(capsys, rc, f)
        assert not marker.exists()
        assert not (tmp_path / "out").exists()
    assert "builtins.exec" in line or "exec" in line or "refused" in line


def test_demo_checkpoint_refuses_a_malicious_pickle(tmp_path, capsys):
    marker, (pt, _) = _evil_files(tmp_path)
    rc = main(["demo", "--out", str(tmp_path / "demo"), "--checkpoint", str(pt), "--no-preview"])
    if rc == 2 and "no demo data" in capsys.readouterr().err:
        pytest.skip("no bundled demo data")
    assert rc == 2 and not marker.exists()


def test_train_init_and_resume_refuse_a_malicious_pickle(tmp_path, capsys):
    from vfa.data.layout import ClipWriter

    from frames import blob_frame

    data = tmp_path / "data"
    K = np.array([[128.0, 0, 31.5], [0, 128.0, 31.5], [0, 0, 1]])
    with ClipWriter(data, "train", "p0", "c0", fps=25, K=K) as w:
        for i in range(4):
            w.write(*blob_frame(i / 4, 64))
    marker, files = _evil_files(tmp_path)
    for f in files:
        rc = main(["train", "--data", str(data), "--model", "tiny-64", "--batch-size", "1",
                   "--out", str(tmp_path / "runs"), "--init", str(f), "--dry-run"])
        _one_line_refusal(capsys, rc, f)
        assert not marker.exists()
        rc = main(["train", "--out", str(tmp_path / "runs"), "--resume", str(f)])
        _one_line_refusal(capsys, rc, f)
        assert not marker.exists()
    # a run directory whose newest checkpoint is armed
    run = tmp_path / "runs" / "00000-x" / "checkpoints"
    run.mkdir(parents=True)
    (run / "step-00000002.pt").write_bytes(files[0].read_bytes())
    rc = main(["train", "--resume", str(run.parent)])
    _one_line_refusal(capsys, rc, run / "step-00000002.pt")
    assert not marker.exists()


def test_load_functions_refuse_and_name_what_they_refused(tmp_path):
    from vfa.animation.inference import Animator
    from vfa.animation.persist import import_lia_checkpoint, load_pretrained
    from vfa.training.trainer import load_checkpoint

    marker, (pt, pkl) = _evil_files(tmp_path)
    for fn in (load_checkpoint, load_pretrained, Animator.from_pretrained, import_lia_checkpoint):
        for f in (pt, pkl):
            with pytest.raises(InputError, match="refused") as info:
                fn(f)
            assert "\n" not in str(info.value)
    with pytest.raises(InputError, match=r"it names \S*exec\)"):
        load_checkpoint(pt)
    assert not marker.exists()
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    with pytest.raises(InputError, match="not a loadable torch checkpoint"):
        load_checkpoint(text)


def test_trainer_checkpoints_are_weights_only_and_resume(tmp_path):
    from vfa.data.datasets import FixedPairDataset, pair_from_frames
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer, load_checkpoint, set_rng_state

    from frames import blob_frame

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        src, drv = pair_from_frames(*blob_frame(0.0, 64), *blob_frame(1.0, 64), 64)
        cfg = TrainConfig.of(model="tiny-64", batch_size=1, steps=2, ckpt_every=1, log_every=1,
                          image_every=0, lambda_vgg=0.0, seed=3)
        res = Trainer(cfg, out_dir=tmp_path / "runs", dataset=FixedPairDataset(src, drv, length=2)).run()
        # plain torch.load with weights_only=True and no allow-list at all
        ckpt = torch.load(res["checkpoint"], map_location="cpu", weights_only=True)
        assert ckpt["step"] == 2 and ckpt["optimizer"]["state"]
        assert ckpt["train_config"]["run"]["seed"] == 3
        # its RNG states restore exactly
        set_rng_state(ckpt["rng"][0])
        a = (random.random(), np.random.rand(), torch.rand(1).item())
        set_rng_state(ckpt["rng"][0])
        assert (random.random(), np.random.rand(), torch.rand(1).item()) == a
        again = Trainer(cfg.replace(steps=3), out_dir=tmp_path / "runs",
                        dataset=FixedPairDataset(src, drv, length=2), resume=res["checkpoint"]).run()
        assert again["step"] == 3
    finally:
        torch.set_num_threads(n)
    # a checkpoint written before RNG states were stored as tensors (numpy's array inside) still loads
    old = dict(ckpt)
    old["rng"] = [{"python": random.getstate(), "numpy": np.random.get_state(),
                   "torch": torch.get_rng_state()}]
    torch.save(old, tmp_path / "old.pt")
    back = load_checkpoint(tmp_path / "old.pt")
    np.random.seed(5)
    x = np.random.rand()
    np.random.set_state(old["rng"][0]["numpy"])
    want = np.random.rand()
    np.random.seed(5)
    set_rng_state(back["rng"][0])
    assert np.random.rand() == want and x != want
