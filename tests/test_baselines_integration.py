"""The baselines through the project's machinery: save/load by arch, the one loader, the trainer
(`vfa train --model fomm-64`), inference (Animator, the retarget path's session), and the
Animator's flow option (distilled dense flow vs the generator's own flow)."""

from __future__ import annotations

import json

import pytest
import torch

from vfa.animation import ModelConfig, RGBDAnimator
from vfa.animation.baselines import build
from vfa.animation.inference import Animator
from vfa.animation.persist import load_model, load_pretrained, read_checkpoint, save_model
from vfa.errors import InputError
from vfa.training.config import TrainConfig
from vfa.training.trainer import Trainer

ARCHS = ("fomm", "osfv", "dagan")


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _frames(b, seed, size=64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 4, size, size, generator=g) * 2 - 1


def _small(arch):
    torch.manual_seed(0)
    return build(arch, {"size": 64, "num_kp": 3}).eval()


@pytest.mark.parametrize("arch", ARCHS)
def test_save_load_round_trip_by_arch(tmp_path, arch):
    m = _small(arch)
    src, drv = _frames(1, 1), _frames(2, 2)
    with torch.no_grad():
        ref = m(src, drv)["rgbd"]
    paths = [tmp_path / "m.safetensors"] + ([tmp_path / "dir"] if arch == "fomm" else [])
    for path in paths:
        save_model(m, path)
        cfg, state, meta = read_checkpoint(path)
        assert meta["vfa_arch"] == arch and cfg == m.config
        for loaded in (load_model(path), load_pretrained(path)):
            assert type(loaded) is type(m) and loaded.config == m.config
            with torch.no_grad():
                torch.testing.assert_close(loaded(src, drv)["rgbd"], ref, rtol=0, atol=0)
    if arch == "fomm":
        assert json.loads((tmp_path / "dir" / "config.json").read_text()) == m.config.to_dict()


def test_trainer_checkpoint_arch_key_and_old_files(tmp_path):
    m = _small("fomm")
    path = tmp_path / "step-00000001.pt"
    torch.save({"format": "vfa-train-checkpoint", "model_arch": "fomm", "model_config": m.config.to_dict(),
                "model": m.state_dict()}, path)
    loaded = load_pretrained(path)
    assert type(loaded) is type(m)
    # a file without the arch key is VFA's (as every checkpoint from before the baselines)
    v = RGBDAnimator(ModelConfig.preset("tiny-64"))
    old = tmp_path / "old.pt"
    torch.save({"format": "vfa-train-checkpoint", "model_config": v.config.to_dict(), "model": v.state_dict()}, old)
    assert isinstance(load_pretrained(old), RGBDAnimator)
    bad = tmp_path / "bad.pt"
    torch.save({"format": "vfa-train-checkpoint", "model_arch": "fomm", "model_config": v.config.to_dict(),
                "model": v.state_dict()}, bad)
    with pytest.raises(InputError, match="invalid model config"):
        load_pretrained(bad)


@pytest.mark.parametrize("arch", ARCHS)
def test_animator_drives_a_baseline(arch):
    m = _small(arch)
    anim = Animator(m, batch_size=2)
    src, drv = _frames(1, 3), _frames(3, 4)
    rgbd, flow = anim.animate(src, drv)
    assert rgbd.shape == (3, 4, 64, 64) and flow.shape == (3, 64, 64, 2)
    with torch.no_grad():
        ref = m.dense_flow(src, drv)
    torch.testing.assert_close(flow, ref["flow"], atol=1e-5, rtol=0)
    # relative mode with the first driving frame as reference: that frame gets no motion
    chunks = [drv[:2], drv[2:]]
    out = list(anim.animate_stream(src[0], chunks, driving_ref="first"))
    from vfa.animation.layers import identity_grid

    torch.testing.assert_close(out[0][1][0], identity_grid(64, 64)[0], atol=1e-5, rtol=0)


def test_animator_flow_option():
    torch.manual_seed(0)
    m = RGBDAnimator(ModelConfig.preset("tiny-64"))
    with torch.no_grad():  # a dense flow generator that differs from the generator's flow
        m.flow_generator.head.weight.normal_(0, 0.5)
    src, drv = _frames(1, 5), _frames(3, 6)
    _, dense = Animator(m).animate(src, drv)
    _, own = Animator(m, flow="generator").animate(src, drv)
    with torch.no_grad():
        out = m(src, drv)
        df = m.dense_flow(src, drv)
    torch.testing.assert_close(own, out["flow"], atol=1e-5, rtol=0)
    torch.testing.assert_close(dense, df["flow"], atol=1e-5, rtol=0)
    assert not torch.allclose(own, dense, atol=1e-3)
    with pytest.raises(ValueError, match="flow should be one of"):
        Animator(m, flow="exact")


def test_train_config_baselines():
    cfg = TrainConfig.of(model="fomm-64", model_overrides={"num_kp": 4}).validate()
    assert cfg.model_config().num_kp == 4 and cfg.model_config().arch == "fomm"
    with pytest.raises(InputError, match="trains in stage 'generator' only"):
        TrainConfig.of(model="osfv-64", stage="flow", init="x").validate()
    with pytest.raises(InputError, match="lambda_motion reads VFA's motion magnitudes"):
        TrainConfig.of(model="dagan-64", lambda_motion=1.0).validate()
    with pytest.raises(InputError, match="unknown model preset 'fomm-32'"):
        TrainConfig.of(model="fomm-32").validate()


def test_trainer_trains_a_baseline_and_the_loader_rebuilds_it(tmp_path):
    from vfa.data.datasets import FixedPairDataset

    src, drv = _frames(1, 7)[0], _frames(1, 8)[0]
    cfg = TrainConfig.of(model="fomm-64", model_overrides={"num_kp": 3}, batch_size=1, steps=3, lr=1e-3,
                      ckpt_every=100, log_every=1, image_every=0, seed=1)
    res = Trainer(cfg, out_dir=tmp_path, dataset=FixedPairDataset(src, drv, length=1)).run()
    run = res["run_dir"]
    assert res["step"] == 3
    saved = json.loads((run / "config.json").read_text())
    assert saved["summary"]["model_arch"] == "fomm"
    ckpt = torch.load(sorted((run / "checkpoints").glob("step-*.pt"))[-1], weights_only=True)
    assert ckpt["model_arch"] == "fomm"
    for path in (run / "model.safetensors", sorted((run / "checkpoints").glob("step-*.pt"))[-1]):
        m = load_pretrained(path)
        assert type(m).__name__ == "FOMM" and m.config.num_kp == 3
    # resume into a different arch is refused
    other = TrainConfig.of(model="dagan-64", model_overrides={"num_kp": 3}, batch_size=1, steps=4,
                        ckpt_every=100, image_every=0)
    with pytest.raises(InputError, match="model config differs"):
        Trainer(other, out_dir=tmp_path, resume=run, dataset=FixedPairDataset(src, drv, length=1)).run()
