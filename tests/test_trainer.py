"""Trainer on the tiny config: learning, exact resume after a kill, torchrun (gloo), stage two."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from vfa.data.datasets import FixedPairDataset, pair_from_frames
from vfa.errors import InputError
from vfa.training.config import TrainConfig
from vfa.training.trainer import Trainer, list_checkpoints, load_checkpoint, next_run_dir

from frames import blob_frame as _blob

SIZE = 64


def _blob_sized(t: float):
    return _blob(t, SIZE)


@pytest.fixture(autouse=True)
def one_thread():
    """In-process training on one thread: on a shared 2-core machine two OpenMP threads
    contend with everything else and steps get many times slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def layout_data(tmp_path_factory):
    from vfa.data.layout import ClipWriter

    root = tmp_path_factory.mktemp("data")
    K = np.array([[128.0, 0, 31.5], [0, 128.0, 31.5], [0, 0, 1]])
    for c in range(2):
        with ClipWriter(root, "train", f"p{c}", f"c{c}", fps=25, K=K) as w:
            for i in range(5):
                w.write(*_blob_sized((i + c) / 5))
    return root


def tiny_cfg(**kw) -> TrainConfig:
    base = dict(model="tiny-64", batch_size=2, steps=6, lr=1e-3, ckpt_every=2, log_every=1,
                image_every=3, pairs_per_clip=4, seed=1)
    base.update(kw)
    return TrainConfig.of(**base)


def fixed_pair():
    cs, zs = _blob_sized(0.0)
    cd, zd = _blob_sized(1.0)
    return pair_from_frames(cs, zs, cd, zd, SIZE)


def _eval_loss(trainer, src, drv):
    trainer.model.eval()
    with torch.no_grad():
        out = trainer.model(src[None], drv[None])
        loss, _ = trainer.loss_fn(out["rgbd"], drv[None], torch.tensor([True]))
    trainer.model.train()
    return loss.item()


def _weights(path):
    from vfa.animation.persist import read_checkpoint

    return read_checkpoint(path)[1]


def test_twenty_steps_on_a_fixed_pair_lower_the_loss(tmp_path):
    src, drv = fixed_pair()
    cfg = tiny_cfg(batch_size=1, steps=20, lr=2e-3, ckpt_every=100)
    tr = Trainer(cfg, out_dir=tmp_path, dataset=FixedPairDataset(src, drv, length=1))
    tr.setup()
    before = _eval_loss(tr, src, drv)
    result = tr.run()
    after = _eval_loss(tr, src, drv)
    assert result["step"] == 20 and not result["interrupted"]
    assert after < 0.7 * before, (before, after)
    run = result["run_dir"]
    assert run.name == "00000-tiny-64-generator-custom-b1"
    saved = json.loads((run / "config.json").read_text())
    assert saved["train"]["optim"]["steps"] == 20 and saved["summary"]["world_size"] == 1
    assert (run / "model.safetensors").is_file()
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == list(range(1, 21))
    assert {"loss/rec", "loss/sm", "loss/sp", "loss/vgg", "loss/total"} <= set(log[0])
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run), size_guidance={"images": 0})  # 0: keep every image
    ea.Reload()
    assert {"loss/total", "loss/rec", "lr"} <= set(ea.Tags()["scalars"])
    grids = ea.Images("samples")  # every 3 steps: source | driving | output, color over depth
    assert [g.step for g in grids] == [3, 6, 9, 12, 15, 18]
    assert (grids[0].width, grids[0].height) == (3 * SIZE, 2 * SIZE)
    assert next_run_dir(tmp_path, "x").name == "00001-x"


def test_killed_and_resumed_run_matches_an_uninterrupted_one(tmp_path, layout_data):
    # augmentation on; an epoch is 2 steps (8 pairs / (2 x 2)), checkpoints every 3 steps land
    # mid-epoch, so the resumed data position matters
    cfg = tiny_cfg(grad_accum=2, steps=12, ckpt_every=3, data=str(layout_data))
    cfg_path = tmp_path / "cfg.json"
    cfg.save(cfg_path)
    cmd = [sys.executable, "-m", "vfa.cli", "train", "--config", str(cfg_path)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    full = subprocess.run(cmd + ["--out", str(tmp_path / "full")], env=env, capture_output=True,
                          text=True, timeout=300)
    assert full.returncode == 0, full.stderr[-2000:]
    (full_run,) = (tmp_path / "full").iterdir()

    proc = subprocess.Popen(cmd + ["--out", str(tmp_path / "killed")], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 240
    run_dir = None
    while time.time() < deadline and proc.poll() is None:
        runs = list((tmp_path / "killed").glob("0*")) if (tmp_path / "killed").is_dir() else []
        if runs and list_checkpoints(runs[0]):
            run_dir = runs[0]
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.01)
    proc.wait(timeout=60)
    assert run_dir is not None and proc.returncode == -signal.SIGKILL, "run ended before the kill"
    assert not (run_dir / "model.safetensors").exists()
    step_killed = load_checkpoint(list_checkpoints(run_dir)[-1])["step"]
    assert 3 <= step_killed < 12

    res = subprocess.run([sys.executable, "-m", "vfa.cli", "train", "--resume", str(run_dir)],
                         env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "resumed from" in res.stderr
    a, b = _weights(full_run / "model.safetensors"), _weights(run_dir / "model.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ca = load_checkpoint(list_checkpoints(full_run)[-1])
    cb = load_checkpoint(list_checkpoints(run_dir)[-1])
    assert ca["step"] == cb["step"] == 12 and ca["micro_batches"] == cb["micro_batches"] == 24
    # and training did something: weights moved from the seed's initialisation
    from vfa.animation.model import RGBDAnimator

    torch.manual_seed(1)
    init = RGBDAnimator(cfg.model_config()).state_dict()
    assert any(not torch.equal(init[k], a[k]) for k in a)


def test_interrupted_in_process_and_resumed_matches(tmp_path, layout_data):
    cfg = tiny_cfg(steps=5, data=str(layout_data), ckpt_every=100)
    full = Trainer(cfg, out_dir=tmp_path / "a").run()
    first = Trainer(cfg, out_dir=tmp_path / "b").run(max_steps=2)  # stops as if interrupted
    assert first["step"] == 2 and not (first["run_dir"] / "model.safetensors").exists()
    second = Trainer(cfg, out_dir=tmp_path / "b", resume=first["run_dir"]).run()
    assert second["run_dir"] == first["run_dir"] and second["step"] == 5
    a, b = _weights(full["run_dir"] / "model.safetensors"), _weights(second["run_dir"] / "model.safetensors")
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_two_process_torchrun_gloo_matches_one_process(tmp_path, layout_data):
    common = ["train", "--data", str(layout_data), "--model", "tiny-64", "--steps", "3",
              "--lr", "1e-3", "--seed", "1", "--set", "augment=false", "--set",
              "pairs_per_clip=4", "--device", "cpu"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r2 = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                         "--nproc_per_node", "2", "-m", "vfa.cli", *common, "--batch-size", "1",
                         "--out", str(tmp_path / "ddp")],
                        env=env, capture_output=True, text=True, timeout=300)
    assert r2.returncode == 0, r2.stderr[-3000:]
    (run,) = (tmp_path / "ddp").iterdir()  # one run directory: only rank 0 writes
    ck = load_checkpoint(list_checkpoints(run)[-1])
    assert ck["world_size"] == 2 and len(ck["rng"]) == 2
    assert json.loads((run / "config.json").read_text())["summary"]["effective_batch"] == 2
    r1 = subprocess.run([sys.executable, "-m", "vfa.cli", *common, "--batch-size", "2",
                         "--out", str(tmp_path / "one")], env=env, capture_output=True,
                        text=True, timeout=300)
    assert r1.returncode == 0, r1.stderr[-3000:]
    (run1,) = (tmp_path / "one").iterdir()
    # 2 ranks x batch 1 see the same samples as 1 rank x batch 2: same weights up to rounding
    a, b = _weights(run / "model.safetensors"), _weights(run1 / "model.safetensors")
    diffs = torch.cat([(a[k] - b[k]).abs().flatten() for k in a])
    # equal up to float rounding; Adam divides by sqrt(v), so a weight whose gradient is ~0 can
    # take a rounding-sized gradient to a step of up to lr at every step: bound the mean tightly,
    # the max by steps x lr (a bound of one lr failed on a loaded machine: 0.0019 after 3 steps)
    assert diffs.mean() < 1e-6 and diffs.max() < 3 * 1e-3, (diffs.mean(), diffs.max())


def test_stage_two_distils_only_the_dense_flow(tmp_path):
    src, drv = fixed_pair()
    data = FixedPairDataset(src, drv, length=1)
    g = Trainer(tiny_cfg(batch_size=1, steps=3, ckpt_every=100), out_dir=tmp_path,
                dataset=data).run()
    init = g["run_dir"] / "model.safetensors"
    tr = Trainer(tiny_cfg(stage="flow", init=str(init), batch_size=1, steps=15, lr=3e-3,
                          ckpt_every=100), out_dir=tmp_path, dataset=data)
    tr.setup()

    def distill_loss():
        with torch.no_grad():
            loss, _, _ = tr._forward_loss({"source": src[None], "driving": drv[None],
                                           "has_depth": torch.tensor([True])})
        return loss.item()

    before = distill_loss()
    res = tr.run()
    after = distill_loss()
    assert after < before, (before, after)
    a, b = _weights(init), _weights(res["run_dir"] / "model.safetensors")
    changed = {k for k in a if not torch.equal(a[k], b[k])}
    assert changed and all(k.startswith("flow_generator.") for k in changed)
    assert res["run_dir"].name.startswith("00001-tiny-64-flow")


def test_config_errors_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="batch_size should be >= 1"):
        tiny_cfg(batch_size=0).validate()
    with pytest.raises(InputError, match="needs init"):
        tiny_cfg(stage="flow").validate()
    with pytest.raises(InputError, match=r"steady_pairs should be in \[0, 1\], got 1.5"):
        tiny_cfg(steady_pairs=1.5).validate()
    with pytest.raises(InputError, match="steady_max_turn_deg should be > 0 or null"):
        tiny_cfg(steady_max_turn_deg=0).validate()
    with pytest.raises(InputError, match="unknown training options"):
        TrainConfig.from_dict({"stepz": 3})
    p = tmp_path / "c.yaml"
    p.write_text("model: tiny-64\nsteps: 7\njitter: [0, 0, 0, 0]\n")
    c = TrainConfig.load(p)  # flat names, as configs were before the option groups
    assert c.optim.steps == 7 and c.data.jitter == (0.0, 0.0, 0.0, 0.0) and c.model.preset == "tiny-64"
    assert TrainConfig.from_dict(c.to_dict()) == c
    p.write_text("model: {preset: tiny-64}\noptim: {steps: 7}\ndata: {jitter: [0, 0, 0, 0]}\n")
    assert TrainConfig.load(p) == c  # the same, nested by group
    assert c.replace(**{"optim.lr": 1e-3}) == c.replace(lr=1e-3) != c
    with pytest.raises(InputError, match=r"unknown training options \['optim.lambda_flow'\]"):
        c.replace(**{"optim.lambda_flow": 1.0})  # a real option, in another group
    assert TrainConfig.from_dict({"depth_scale": 5000}).data.depth_scale_m == 1 / 5000  # units per metre, once
    with pytest.raises(InputError, match="no usable training clip"):
        Trainer(tiny_cfg(data=str(tmp_path)), out_dir=tmp_path / "runs").setup()
    src, drv = fixed_pair()
    with pytest.raises(InputError, match="fewer than one batch"):
        Trainer(tiny_cfg(batch_size=4), out_dir=tmp_path,
                dataset=FixedPairDataset(src, drv, length=2)).setup()


def test_cli_dry_run_writes_nothing(tmp_path, layout_data, capsys):
    from vfa.cli import main

    out = tmp_path / "runs"
    rc = main(["train", "--data", str(layout_data), "--model", "tiny-64", "--out", str(out),
               "--dry-run"])
    assert rc == 0 and not out.exists()
    plan = json.loads(capsys.readouterr().out)
    assert plan["run_dir"].endswith("00000-tiny-64-generator-" + Path(layout_data).name + "-b4")
    assert plan["summary"]["dataset_clips"] == 2
    assert main(["train", "--data", str(tmp_path / "nothing"), "--out", str(out)]) == 2


def test_gradient_accumulation_matches_a_larger_batch(tmp_path, layout_data):
    common = dict(steps=3, data=str(layout_data), augment=False, ckpt_every=100)
    a = Trainer(tiny_cfg(batch_size=2, grad_accum=1, **common), out_dir=tmp_path / "a").run()
    b = Trainer(tiny_cfg(batch_size=1, grad_accum=2, **common), out_dir=tmp_path / "b").run()
    wa, wb = _weights(a["run_dir"] / "model.safetensors"), _weights(b["run_dir"] / "model.safetensors")
    diffs = torch.cat([(wa[k] - wb[k]).abs().flatten() for k in wa])
    # equal up to float rounding; Adam divides by sqrt(v), so a weight whose gradient is ~0 can
    # take a rounding-sized gradient to a step of up to lr at every step: bound the mean tightly,
    # the max by steps x lr (a bound of one lr failed on a loaded machine: 0.0019 after 3 steps)
    assert diffs.mean() < 1e-6 and diffs.max() < 3 * 1e-3, (diffs.mean(), diffs.max())
    # one sample per step instead of two is visibly different: the check has teeth
    c = Trainer(tiny_cfg(batch_size=1, grad_accum=1, **common), out_dir=tmp_path / "c").run()
    wc = _weights(c["run_dir"] / "model.safetensors")
    assert torch.cat([(wa[k] - wc[k]).abs().flatten() for k in wa]).mean() > 1e-5


def test_perceptual_term_with_torchvision_format_weights(tmp_path, monkeypatch):
    from vfa.training import perceptual as P

    g = torch.Generator().manual_seed(0)
    sd = {f"features.{i}.{n}": torch.randn(getattr(m, n).shape, generator=g) * 0.05
          for i, m in enumerate(P.make_vgg19_features()) if isinstance(m, torch.nn.Conv2d)
          for n in ("weight", "bias")}
    path = tmp_path / "vgg19-dcbbb2c1.pth"
    torch.save(sd, path)
    src, drv = fixed_pair()
    tr = Trainer(tiny_cfg(batch_size=1, steps=2, ckpt_every=100, vgg_weights=str(path)),
                 out_dir=tmp_path, dataset=FixedPairDataset(src, drv))
    res = tr.run()
    assert tr.summary["perceptual"] == "on"
    assert res["last"]["vgg"] > 0
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "empty"))
    monkeypatch.delenv(P.ENV_VAR, raising=False)
    off = Trainer(tiny_cfg(batch_size=1, steps=1, ckpt_every=100), out_dir=tmp_path,
                  dataset=FixedPairDataset(src, drv))
    assert off.run()["last"]["vgg"] == 0.0 and off.summary["perceptual"] == "off"


def test_lr_schedule_warmup_and_cosine():
    c = TrainConfig.of(lr=1.0, steps=11, lr_schedule="cosine", lr_warmup_steps=2, lr_decay_start=4,
                    lr_final_ratio=0.1)
    lrs = [c.lr_at(s) for s in range(11)]
    assert lrs[:5] == [0.5, 1.0, 1.0, 1.0, 1.0]
    assert lrs[-1] == pytest.approx(0.1)
    assert all(a > b for a, b in zip(lrs[4:], lrs[5:]))  # strictly decreasing after the start
    assert lrs[7] == pytest.approx(0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * 3 / 6)))
    assert TrainConfig.of(lr=2e-4).lr_at(123) == 2e-4


def test_time_budget_stops_as_done_and_resumes(tmp_path, layout_data, capsys):
    """``max_minutes``: training stops at the budget with a checkpoint and the model file, and
    ``--resume`` goes on from there."""
    cfg = tiny_cfg(steps=10000, data=str(layout_data), ckpt_every=100000, max_minutes=0.02)
    t0 = time.time()
    res = Trainer(cfg, out_dir=tmp_path).run()
    assert time.time() - t0 < 60
    assert 0 < res["step"] < 10000 and not res["interrupted"]
    assert (res["run_dir"] / "model.safetensors").exists() and res["checkpoint"] is not None
    assert "time budget of 0.02 min spent" in capsys.readouterr().err
    more = Trainer(cfg, out_dir=tmp_path, resume=res["run_dir"]).run()
    assert more["step"] > res["step"]
