"""Ground-truth motion codes (synthetic data) and the motion-code term that supervises A."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from vfa.synthetic.expressions import (EXPRESSIONS, MOTION_CODE_NAMES, POSE_CODE_UNITS,
                                            motion_code)


def test_motion_code_layout_and_units():
    e = np.arange(len(EXPRESSIONS), dtype=np.float64) / 10
    p = np.array([14.0, -3.5, 2.5, 0.01, -0.005, 0.03])
    c = motion_code(e, p)
    assert c.shape == (len(MOTION_CODE_NAMES),) and c.dtype == np.float32
    np.testing.assert_allclose(c[:len(EXPRESSIONS)], e, rtol=1e-6)
    np.testing.assert_allclose(c[len(EXPRESSIONS):], [1.0, -0.5, 0.5, 1.0, -0.5, 1.0], rtol=1e-6)
    # batched the same as one by one
    E, P = np.stack([e, 2 * e]), np.stack([p, -p])
    np.testing.assert_allclose(motion_code(E, P)[1], motion_code(2 * e, -p))
    m = motion_code(e, p, mirror=True)
    r, l = EXPRESSIONS.index("blink_right"), EXPRESSIONS.index("blink_left")
    assert m[r] == pytest.approx(c[l]) and m[l] == pytest.approx(c[r])
    np.testing.assert_allclose(m[len(EXPRESSIONS):], [-1.0, -0.5, -0.5, -1.0, -0.5, 1.0], rtol=1e-6)
    np.testing.assert_allclose(motion_code(e, p, mirror=True), motion_code(E, P, mirror=True)[0])
    with pytest.raises(ValueError, match="expected expr"):
        motion_code(e[:3], p)


def test_mirrored_code_is_the_mirrored_head():
    """The template head is left-right symmetric: the head posed by the mirrored code is the
    mirror image of the head posed by the code (nearest-point distance over the vertices)."""
    from scipy.spatial import cKDTree

    from vfa.synthetic.world import template_head

    h = template_head(n_vertices=2000)
    e = np.zeros(len(EXPRESSIONS))
    e[EXPRESSIONS.index("blink_right")] = 1.0
    e[EXPRESSIONS.index("smile")] = 0.5
    p = np.array([10.0, 3.0, 4.0, 0.008, 0.004, 0.01])
    code = motion_code(e, p, mirror=True)
    e2, p2 = code[:len(EXPRESSIONS)], code[len(EXPRESSIONS):] * np.asarray(POSE_CODE_UNITS)
    mirrored = h.vertices(e, p) * np.array([-1.0, 1.0, 1.0])

    def dist(a, b):
        return cKDTree(b).query(a)[0].mean()

    asym = dist(h.vertices() * np.array([-1.0, 1.0, 1.0]), h.vertices())  # the template's own
    assert dist(mirrored, h.vertices(e2, p2)) < asym + 2e-4
    assert dist(mirrored, h.vertices(e, p)) > 4 * asym  # not mirroring the code is far off


def test_dataset_motion_targets(tiny_world):
    from vfa.data.datasets import PairDataset

    gt = np.load(next(Path(tiny_world).glob("*/*/gt/*.npz")))
    items = {}
    for flip_p in (0.0, 1.0):
        ds = PairDataset(tiny_world, 64, pairs_per_clip=4, motion_targets=True, flip_p=flip_p, seed=2)
        items[flip_p] = [ds[k] for k in range(len(ds))]
    for a, b in zip(items[0.0], items[1.0]):
        i, j = a["frames"].tolist()
        assert a["motion"].shape == (2, len(MOTION_CODE_NAMES)) and bool(a["motion_valid"])
        np.testing.assert_allclose(a["motion"].numpy(), motion_code(gt["expression"][[i, j]], gt["pose"][[i, j]]))
        np.testing.assert_allclose(b["motion"].numpy(),
                                   motion_code(gt["expression"][[i, j]], gt["pose"][[i, j]], mirror=True))


def test_dataset_without_ground_truth_gives_no_valid_codes(tmp_path, tiny_world):
    import shutil

    from vfa.data.datasets import PairDataset

    root = tmp_path / "nogt"
    shutil.copytree(tiny_world, root)
    for p in root.glob("*/*/gt/*.npz"):
        p.unlink()
    item = PairDataset(root, 64, pairs_per_clip=1, motion_targets=True)[0]
    assert not bool(item["motion_valid"]) and not item["motion"].any()


def test_motion_code_probe_numbers():
    from vfa.training.losses import MotionCodeProbe

    g = torch.Generator().manual_seed(0)
    probe = MotionCodeProbe(20, 15, scale=4.0, code_std=torch.linspace(0.1, 1.0, 15))
    with torch.no_grad():
        probe.bias.copy_(torch.randn(15, generator=g))
    alpha = torch.randn(3, 20, generator=g)
    code = torch.randn(3, 15, generator=g)
    W = probe.weight.detach().numpy().astype(np.float64)
    U = W / np.linalg.norm(W, axis=1, keepdims=True)
    pred = alpha.numpy() @ U.T / 4.0 + probe.bias.detach().numpy()
    np.testing.assert_allclose(probe(alpha).detach().numpy(), pred, rtol=1e-5, atol=1e-6)
    std = probe.code_std.numpy()
    ref = np.mean([((pred[b, k] - float(code[b, k])) / std[k]) ** 2 for b in range(3) for k in range(15)])
    assert probe.loss(alpha, code).item() == pytest.approx(ref, rel=1e-5)
    valid = torch.tensor([True, False, True])
    ref2 = np.mean([((pred[b, k] - float(code[b, k])) / std[k]) ** 2 for b in (0, 2) for k in range(15)])
    assert probe.loss(alpha, code, valid).item() == pytest.approx(ref2, rel=1e-5)
    # the read-out cannot grow: moving alpha by `scale` along a row moves that code by exactly 1
    step = torch.from_numpy(U[4]).float() * 4.0
    d = probe(alpha + step) - probe(alpha)
    assert d[:, 4].tolist() == pytest.approx([1.0] * 3, rel=1e-5)
    with torch.no_grad():
        probe.weight.mul_(100.0)
    torch.testing.assert_close(probe(alpha + step) - probe(alpha), d)
    # no valid sample: zero loss, zero gradients
    alpha.requires_grad_(True)
    none = probe.loss(alpha, code, torch.zeros(3, dtype=torch.bool))
    none.backward()
    assert none.item() == 0 and alpha.grad.abs().sum() == 0
    with pytest.raises(ValueError, match="maps 20 magnitudes"):
        probe.loss(torch.zeros(3, 8), code)
    with pytest.raises(ValueError, match="code_std"):
        MotionCodeProbe(20, 15, code_std=torch.zeros(15))


def test_model_returns_motion_magnitudes():
    from vfa.animation.model import RGBDAnimator

    m = RGBDAnimator("tiny-64").eval()
    x = torch.rand(2, 4, 64, 64) * 2 - 1
    with torch.no_grad():
        out = m(x, x.flip(0))
        torch.testing.assert_close(out["alpha_driving"], m.encode(x.flip(0))[2])
        torch.testing.assert_close(out["alpha_source"], m.encode(x)[2])


def test_trainer_motion_term(tmp_path, tiny_world):
    from vfa.errors import InputError
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer, load_checkpoint

    cfg = TrainConfig.of(model="tiny-64", data=str(tiny_world), steps=2, batch_size=2, lambda_motion=1.0,
                      lambda_vgg=0.0, log_every=1, image_every=0, pairs_per_clip=4, ckpt_every=1)
    tr = Trainer(cfg, out_dir=tmp_path / "runs")
    res = tr.run()
    logged = [json.loads(l) for l in (Path(res["run_dir"]) / "log.jsonl").read_text().splitlines()
              if "loss/motion" in l]
    assert logged and all(r["loss/motion"] > 0 for r in logged)
    # the read-out: its spread measured on the clip, its own lr, and in the checkpoint
    gt = np.load(next(Path(tiny_world).glob("*/*/gt/*.npz")))
    std = motion_code(gt["expression"], gt["pose"]).std(0).clip(min=0.05)
    np.testing.assert_allclose(tr.motion_probe.code_std.numpy(), std, rtol=1e-5)
    assert [g["lr"] for g in tr.optimizer.param_groups] == pytest.approx([cfg.optim.lr, 10 * cfg.optim.lr])
    ckpt = load_checkpoint(res["checkpoint"])
    torch.testing.assert_close(ckpt["motion_probe"]["weight"], tr.motion_probe.weight.detach())
    # exact resume carries the read-out on
    cfg3 = cfg.replace(steps=3)
    tr3 = Trainer(cfg3, out_dir=tmp_path / "runs", resume=res["checkpoint"])
    tr3.setup()
    torch.testing.assert_close(tr3.motion_probe.weight, tr.motion_probe.weight)
    with pytest.raises(InputError, match="trained with lambda_motion"):
        Trainer(cfg.replace(lambda_motion=0.0), out_dir=tmp_path / "runs",
                resume=res["checkpoint"]).setup()
    with pytest.raises(InputError, match="lambda_motion"):
        TrainConfig.of(lambda_motion=-1.0).validate()
    with pytest.raises(InputError, match="motion_code_scale"):
        TrainConfig.of(motion_code_scale=0.0).validate()
    with pytest.raises(InputError, match="motion_probe_lr_mul"):
        TrainConfig.of(motion_probe_lr_mul=0.0).validate()
    with pytest.raises(InputError, match="stage 'generator' only"):
        TrainConfig.of(lambda_motion=1.0, stage="flow", init="x.pt").validate()


def test_trainer_motion_term_needs_ground_truth(tmp_path):
    from vfa.data.datasets import FixedPairDataset
    from vfa.errors import InputError
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer

    x = torch.zeros(4, 64, 64)
    cfg = TrainConfig.of(model="tiny-64", steps=1, batch_size=1, lambda_motion=1.0, lambda_vgg=0.0,
                      image_every=0)
    with pytest.raises(InputError, match="ground-truth motion codes"):
        Trainer(cfg, out_dir=tmp_path, dataset=FixedPairDataset(x, x, length=1)).run()


def test_trainer_encoder_lr_mul(tmp_path, tiny_world):
    from vfa.errors import InputError
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer

    cfg = TrainConfig.of(model="tiny-64", data=str(tiny_world), steps=1, batch_size=2, encoder_lr_mul=3.0,
                      lambda_vgg=0.0, image_every=0, pairs_per_clip=4)
    tr = Trainer(cfg, out_dir=tmp_path / "runs")
    tr.run()
    rest, enc = tr.optimizer.param_groups
    assert {id(q) for q in enc["params"]} == {id(q) for q in tr.model.encoder.parameters()}
    assert not {id(q) for q in rest["params"]} & {id(q) for q in enc["params"]}
    assert rest["lr"] == pytest.approx(cfg.optim.lr) and enc["lr"] == pytest.approx(3 * cfg.optim.lr)
    plain = Trainer(cfg.replace(encoder_lr_mul=1.0), out_dir=tmp_path / "plain")
    plain.setup(dry_run=True)
    assert len(plain.optimizer.param_groups) == 1  # the layout older checkpoints resume into
    with pytest.raises(InputError, match="encoder_lr_mul"):
        TrainConfig.of(encoder_lr_mul=0.0).validate()


def test_trainer_train_only_freezes_the_rest(tmp_path, tiny_world):
    """train_only: one step moves exactly the named parameters (the motion dictionary here) and
    leaves every other weight bit for bit; a prefix that names nothing is refused."""
    from vfa.errors import InputError
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer

    cfg = TrainConfig.of(model="tiny-64", data=str(tiny_world), steps=1, batch_size=2, lambda_vgg=0.0,
                         image_every=0, pairs_per_clip=4, train_only=["motion."])
    assert TrainConfig.from_dict(cfg.to_dict()).optim.train_only == ("motion.",)
    tr = Trainer(cfg, out_dir=tmp_path / "runs")
    tr.setup(dry_run=True)
    before = {n: p.detach().clone() for n, p in tr.model.named_parameters()}
    tr = Trainer(cfg, out_dir=tmp_path / "runs")
    tr.run()
    moved = {n for n, p in tr.model.named_parameters() if not torch.equal(p.detach(), before[n])}
    assert moved == {"motion.weight"}
    assert [n for n, p in tr.model.named_parameters() if p.requires_grad] == ["motion.weight"]
    with pytest.raises(InputError, match="train_only"):
        Trainer(cfg.replace(train_only=["decoder.nothing"]), out_dir=tmp_path / "bad").setup(dry_run=True)


def test_motion_reader_starts_at_zero_and_adds_to_the_magnitudes(tmp_path):
    """A model with a motion reader (not in the paper) built from a trained one's weights animates
    exactly as it did; once the reader's output layer moves, A moves by exactly the reader's
    output (checked against the two parts computed by hand); the config survives a save."""
    import dataclasses

    from vfa.animation.config import ModelConfig
    from vfa.animation.encoder import MotionReader
    from vfa.animation.model import RGBDAnimator
    from vfa.animation.persist import load_pretrained, save_model

    torch.manual_seed(0)
    base = RGBDAnimator("tiny-64").eval()
    cfg = dataclasses.replace(base.config, motion_reader=(8, 8, 16))
    m = RGBDAnimator(cfg).eval()
    missing, unexpected = m.load_state_dict(base.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("encoder.reader.") for k in missing)
    x = torch.rand(2, 4, 64, 64) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(m(x, x.flip(0))["rgbd"], base(x, x.flip(0))["rgbd"], rtol=0, atol=0)
        torch.nn.init.normal_(m.encoder.reader.out.weight, std=0.1)
        z, _, a = m.encode(x)
        h = x
        for layer in m.encoder.reader.convs:  # by hand: conv, leaky ReLU, ... then the linear layer
            h = layer(h)
        assert h.shape == (2, 16, 8, 8)
        torch.testing.assert_close(a, m.encoder.fc(z) + h.flatten(1) @ m.encoder.reader.out.weight.T
                                   + m.encoder.reader.out.bias)
        assert not torch.allclose(a, base.encode(x)[2])
    with pytest.raises(ValueError, match="needs the frames"):
        m.encoder.magnitudes(z)
    save_model(m, tmp_path / "r.safetensors")
    back = load_pretrained(tmp_path / "r.safetensors")
    assert back.config.motion_reader == (8, 8, 16)
    with torch.no_grad():
        torch.testing.assert_close(back.encode(x)[2], a)
    # the paper's encoder writes no such key: configs from before the field read the same
    assert "motion_reader" not in base.config.to_dict()
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert isinstance(m.encoder.reader, MotionReader) and base.encoder.reader is None
    with pytest.raises(ValueError, match="motion_reader"):
        dataclasses.replace(base.config, motion_reader=(8,) * 7)  # 64 px halves 6 times at most
    with pytest.raises(ValueError, match="motion_reader"):
        dataclasses.replace(base.config, motion_reader=(8, 0))


def test_relative_motion_reader_enters_only_as_a_difference(tmp_path):
    """``motion_reader_relative`` (not in the paper): the latent is ``z_S + D(fc(z_D) + r(D) - r(S))``
    in absolute mode and ``z_S + D(A_D) - D(A_D0) + D(fc(z_S))`` in relative mode (checked against
    the parts computed by hand); a frame driving itself is animated exactly as without the reader
    (its reading cancels); the streaming session gives model.forward's frames; the config survives
    a save and is refused without reader widths."""
    import dataclasses

    from vfa.animation.config import ModelConfig
    from vfa.animation.inference import Animator
    from vfa.animation.model import RGBDAnimator
    from vfa.animation.persist import load_pretrained, save_model

    torch.manual_seed(0)
    base = RGBDAnimator("tiny-64").eval()
    cfg = dataclasses.replace(base.config, motion_reader=(8, 8, 16), motion_reader_relative=True)
    m = RGBDAnimator(cfg).eval()
    m.load_state_dict(base.state_dict(), strict=False)
    torch.nn.init.normal_(m.encoder.reader.out.weight, std=0.1)
    s, d = torch.rand(1, 4, 64, 64) * 2 - 1, torch.rand(3, 4, 64, 64) * 2 - 1
    ref = d[:1]
    with torch.no_grad():
        r_s, r_d = m.encoder.reader(s), m.encoder.reader(d)
        assert r_s.abs().max() > 1e-3  # the reader reads something
        z_s, z_d = m.encoder(s)[0], m.encoder(d)[0]
        fc_s, fc_d = m.encoder.fc(z_s), m.encoder.fc(z_d)
        out = m(s, d)
        torch.testing.assert_close(out["latent"], z_s + m.motion(fc_d + r_d - r_s))
        # the source driving itself: exactly the reader-less model's frame
        torch.testing.assert_close(m(s, s)["rgbd"], base(s, s)["rgbd"], rtol=0, atol=1e-6)
        rel = m(s, d, driving_ref=ref)
        want = z_s + m.motion(fc_d + r_d) - m.motion(fc_d[:1] + r_d[:1]) + m.motion(fc_s)
        torch.testing.assert_close(rel["latent"], want)
        # the inference session composes the same latent, in both modes
        anim = Animator(m, device="cpu", batch_size=2)
        torch.testing.assert_close(anim.animate(s[0], d)[0], out["rgbd"].clamp(-1, 1), rtol=0, atol=1e-5)
        torch.testing.assert_close(anim.animate(s[0], d, driving_ref=ref[0])[0], rel["rgbd"].clamp(-1, 1),
                                   rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="source_reading"):
        m.compose_latent(z_s, fc_d)
    with pytest.raises(ValueError, match="source_reading"):
        base.compose_latent(z_s, fc_d, source_reading=r_s)
    save_model(m, tmp_path / "rel.safetensors")
    assert load_pretrained(tmp_path / "rel.safetensors").config.motion_reader_relative is True
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert "motion_reader_relative" not in dataclasses.replace(cfg, motion_reader_relative=False).to_dict()
    with pytest.raises(ValueError, match="motion_reader_relative needs a motion_reader"):
        dataclasses.replace(base.config, motion_reader_relative=True)


def test_init_takes_over_a_reader_or_its_composition_and_refuses_other_changes(tmp_path):
    """``load_pretrained(path, config)`` (what ``vfa train --init`` calls) builds the configured model
    when it differs from the checkpoint's only by a motion reader the checkpoint lacks (which starts
    at zero: the same frames) or by ``motion_reader_relative``; any other difference is refused in
    one line naming the file."""
    import dataclasses

    from vfa.animation.model import RGBDAnimator
    from vfa.animation.persist import load_pretrained, save_model
    from vfa.errors import InputError

    torch.manual_seed(0)
    base = RGBDAnimator("tiny-64").eval()
    save_model(base, tmp_path / "base.safetensors")
    rel = dataclasses.replace(base.config, motion_reader=(8, 8, 16), motion_reader_relative=True)
    m = load_pretrained(tmp_path / "base.safetensors", rel).eval()
    assert m.config == rel
    x = torch.rand(2, 4, 64, 64) * 2 - 1
    with torch.no_grad():
        torch.testing.assert_close(m(x, x.flip(0))["rgbd"], base(x, x.flip(0))["rgbd"], rtol=0, atol=0)
        torch.nn.init.normal_(m.encoder.reader.out.weight, std=0.1)
    save_model(m, tmp_path / "rel.safetensors")
    absolute = dataclasses.replace(rel, motion_reader_relative=False)
    back = load_pretrained(tmp_path / "rel.safetensors", absolute)
    assert back.config == absolute
    torch.testing.assert_close(back.encoder.reader.out.weight, m.encoder.reader.out.weight)
    for other in (dataclasses.replace(rel, motion_reader=(8, 16, 16)), dataclasses.replace(base.config, motion_dim=8)):
        with pytest.raises(InputError, match="differs from the configured") as err:
            load_pretrained(tmp_path / "rel.safetensors", other)
        assert "rel.safetensors" in str(err.value)
    with pytest.raises(InputError, match="differs from the configured"):  # a reader is not dropped
        load_pretrained(tmp_path / "rel.safetensors", base.config)


def test_reader_code_term_numbers():
    """``ReaderCodeTerm`` (not in the paper): the mean over valid samples of
    ``mean_k ((r_D - r_S) - (g(c_D) - g(c_S)))^2``, checked against g computed by hand; zero when
    the readings differ exactly as g of the codes; a reading that changes with nothing but the
    pose (same codes) is penalised by its own square; bad shapes refused."""
    from vfa.training.losses import ReaderCodeTerm

    torch.manual_seed(0)
    t = ReaderCodeTerm(motion_dim=5, code_dim=3, hidden=4, seed=1)
    c_s, c_d = torch.rand(6, 3), torch.rand(6, 3)
    r_s, r_d = torch.randn(6, 5), torch.randn(6, 5)

    def g(c):  # by hand
        h = c @ t.hidden.weight.T + t.hidden.bias
        h = torch.where(h > 0, h, 0.2 * h)
        return h @ t.out.weight.T + t.out.bias

    with torch.no_grad():
        want = (((r_d - r_s) - (g(c_d) - g(c_s))) ** 2).mean(1)
        torch.testing.assert_close(t.loss(r_s, r_d, c_s, c_d), want.mean())
        valid = torch.tensor([True, False, True, True, False, False])
        torch.testing.assert_close(t.loss(r_s, r_d, c_s, c_d, valid), want[valid].mean())
        assert float(t.loss(r_s, r_s + g(c_d) - g(c_s), c_s, c_d)) == pytest.approx(0.0, abs=1e-10)
        same = c_s.clone()  # the expression did not change: the readings' whole difference counts
        torch.testing.assert_close(t.loss(r_s, r_d, same, same), ((r_d - r_s) ** 2).mean())
        assert float(t.loss(r_s, r_d, c_s, c_d, torch.zeros(6, dtype=torch.bool))) == 0.0
    # gradients reach the readings and g
    r_d.requires_grad_(True)
    t.loss(r_s, r_d, c_s, c_d).backward()
    assert r_d.grad.abs().sum() > 0 and t.out.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="expected readings"):
        t.loss(r_s[:, :4], r_d[:, :4], c_s, c_d)
    with pytest.raises(ValueError, match="expected codes"):
        t.loss(r_s, r_d, c_s[:, :2], c_d[:, :2])


def test_forward_returns_the_readers_readings():
    import dataclasses

    from vfa.animation.model import RGBDAnimator

    torch.manual_seed(0)
    base = RGBDAnimator("tiny-64").eval()
    for relative in (False, True):
        m = RGBDAnimator(dataclasses.replace(base.config, motion_reader=(8, 8, 16),
                                             motion_reader_relative=relative)).eval()
        torch.nn.init.normal_(m.encoder.reader.out.weight, std=0.1)
        s, d = torch.rand(1, 4, 64, 64) * 2 - 1, torch.rand(3, 4, 64, 64) * 2 - 1
        with torch.no_grad():
            out = m(s, d, readings=True)
            torch.testing.assert_close(out["reading_source"], m.encoder.reader(s))
            torch.testing.assert_close(out["reading_driving"], m.encoder.reader(d))
            torch.testing.assert_close(out["rgbd"], m(s, d)["rgbd"])  # the frames are the same
            out = m(s, d, driving_ref=d[:1], source_ref=d[2:], readings=True)
            torch.testing.assert_close(out["reading_source"], m.encoder.reader(d[2:]))
    with pytest.raises(ValueError, match="motion reader"):
        base(s, d, readings=True)


def test_trainer_reader_code_term(tmp_path, tiny_world):
    """``lambda_reader_code``: logged, g trained at its own lr and carried in the checkpoint and on
    resume; refused without a reader, outside the generator stage, and on a resume that changes it."""
    from vfa.errors import InputError
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer, load_checkpoint

    over = {"motion_reader": [8, 8, 16], "motion_reader_relative": True}
    cfg = TrainConfig.of(model="tiny-64", data=str(tiny_world), steps=2, batch_size=2, lambda_reader_code=10.0,
                         overrides=over, lambda_vgg=0.0, log_every=1, image_every=0, pairs_per_clip=4,
                         ckpt_every=1, train_only=["encoder.reader"])
    tr = Trainer(cfg, out_dir=tmp_path / "runs")
    tr.setup()
    g0 = tr.stage.reader_code.out.weight.detach().clone()
    res = tr.run()
    logged = [json.loads(l) for l in (Path(res["run_dir"]) / "log.jsonl").read_text().splitlines()
              if "loss/reader_code" in l]
    assert len(logged) == 2 and all(np.isfinite(r["loss/reader_code"]) for r in logged)
    assert [g["lr"] for g in tr.optimizer.param_groups] == pytest.approx([cfg.optim.lr, 10 * cfg.optim.lr])
    assert not torch.equal(tr.stage.reader_code.out.weight, g0)  # g is trained
    ckpt = load_checkpoint(res["checkpoint"])
    assert ckpt["motion_probe"] is None
    torch.testing.assert_close(ckpt["reader_code"]["out.weight"], tr.stage.reader_code.out.weight.detach())
    tr3 = Trainer(cfg.replace(steps=3), out_dir=tmp_path / "runs", resume=res["checkpoint"])
    tr3.setup()
    torch.testing.assert_close(tr3.stage.reader_code.out.weight, tr.stage.reader_code.out.weight)
    with pytest.raises(InputError, match="trained with lambda_reader_code"):
        Trainer(cfg.replace(lambda_reader_code=0.0), out_dir=tmp_path / "runs", resume=res["checkpoint"]).setup()
    Trainer(cfg.replace(lambda_reader_code=0.0, steps=1), out_dir=tmp_path / "runs2").run()
    plain = next((tmp_path / "runs2").glob("*/checkpoints/step-*.pt"))
    with pytest.raises(InputError, match="trained without lambda_reader_code"):
        Trainer(cfg.replace(steps=2), out_dir=tmp_path / "runs2", resume=plain).setup()
    with pytest.raises(InputError, match="the model has none"):
        TrainConfig.of(model="tiny-64", lambda_reader_code=1.0).validate()
    with pytest.raises(InputError, match="stage 'generator' only"):
        TrainConfig.of(model="tiny-64", lambda_reader_code=1.0, overrides=over, stage="flow", init="x.pt").validate()
    with pytest.raises(InputError, match="lambda_reader_code"):
        TrainConfig.of(lambda_reader_code=-1.0).validate()
    with pytest.raises(InputError, match="reader_code_lr_mul"):
        TrainConfig.of(reader_code_lr_mul=0.0).validate()


def test_reader_pose_loss_numbers():
    """``reader_pose_loss`` (not in the paper): ``w * mean_k (r_D - r_S)^2`` with ``w =
    exp(-|c_D - c_S|^2 / sigma^2)``, averaged over valid pairs, against a loop by hand; a pair
    whose expression changed much is free, one whose expression did not change pays its whole
    difference; bad input refused."""
    from vfa.training.losses import reader_pose_loss

    g = torch.Generator().manual_seed(0)
    r_s, r_d = torch.randn(5, 4, generator=g), torch.randn(5, 4, generator=g)
    c_s = torch.rand(5, 9, generator=g)
    c_d = c_s + torch.tensor([0.0, 0.05, 0.1, 0.3, 2.0])[:, None] * torch.ones(9) / 3
    want = []
    for b in range(5):
        dc2 = sum(float(c_d[b, k] - c_s[b, k]) ** 2 for k in range(9))
        want.append(np.exp(-dc2 / 0.1**2) * np.mean([float(r_d[b, m] - r_s[b, m]) ** 2 for m in range(4)]))
    assert float(reader_pose_loss(r_s, r_d, c_s, c_d, 0.1)) == pytest.approx(np.mean(want), rel=1e-5)
    valid = torch.tensor([True, False, True, False, True])
    assert float(reader_pose_loss(r_s, r_d, c_s, c_d, 0.1, valid)) == pytest.approx(
        np.mean([want[0], want[2], want[4]]), rel=1e-5)
    # the unchanged expression pays in full, the changed one (|dc| = 2 x 3 / 3) not at all
    assert want[0] == pytest.approx(float(((r_d[0] - r_s[0]) ** 2).mean()), rel=1e-6) and want[4] < 1e-30
    assert float(reader_pose_loss(r_s, r_d, c_s, c_d, 0.1, torch.zeros(5, dtype=torch.bool))) == 0.0
    with pytest.raises(ValueError, match="expected readings"):
        reader_pose_loss(r_s, r_d[:, :3], c_s, c_d, 0.1)
    with pytest.raises(ValueError, match="expected codes"):
        reader_pose_loss(r_s, r_d, c_s[:4], c_d[:4], 0.1)
    with pytest.raises(ValueError, match="sigma"):
        reader_pose_loss(r_s, r_d, c_s, c_d, 0.0)


def test_trainer_reader_pose_term(tmp_path, tiny_world):
    from vfa.errors import InputError
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer, load_checkpoint

    over = {"motion_reader": [8, 8, 16], "motion_reader_relative": True}
    cfg = TrainConfig.of(model="tiny-64", data=str(tiny_world), steps=2, batch_size=2, lambda_reader_pose=10.0,
                         reader_pose_sigma=0.5, overrides=over, lambda_vgg=0.0, log_every=1, image_every=0,
                         pairs_per_clip=4, ckpt_every=1, train_only=["encoder.reader"])
    res = Trainer(cfg, out_dir=tmp_path / "runs").run()
    logged = [json.loads(l) for l in (Path(res["run_dir"]) / "log.jsonl").read_text().splitlines()
              if "loss/reader_pose" in l]
    assert len(logged) == 2 and all(np.isfinite(r["loss/reader_pose"]) for r in logged)
    assert all("loss/reader_code" not in r for r in logged)
    ckpt = load_checkpoint(res["checkpoint"])  # no trained module of its own
    assert ckpt["reader_code"] is None and ckpt["motion_probe"] is None
    with pytest.raises(InputError, match="the model has none"):
        TrainConfig.of(model="tiny-64", lambda_reader_pose=1.0).validate()
    with pytest.raises(InputError, match="reader_pose_sigma"):
        TrainConfig.of(reader_pose_sigma=0.0).validate()
    with pytest.raises(InputError, match="lambda_reader_pose trains the motion reader"):
        TrainConfig.of(model="tiny-64", lambda_reader_pose=1.0, overrides=over, stage="flow", init="x.pt").validate()
