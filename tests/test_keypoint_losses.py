"""The keypoint baselines' own losses (vfa.training.keypoint_losses): the random TPS warp against
hand-computed points and slow references, equivariance 0 for a detector equivariant by
construction and the known value otherwise, the keypoint prior's known values, the config's
resolution per arch, and the trainer: the baselines train with the terms, VFA exactly as before."""

from __future__ import annotations

import json
import math

import pytest
import torch

from vfa.animation.layers import identity_grid
from vfa.data.datasets import FixedPairDataset
from vfa.errors import InputError
from vfa.training.config import TrainConfig
from vfa.training.keypoint_losses import (KeypointLoss, KeypointLossWeights, RandomTPS, equivariance_jacobian_loss,
                                          equivariance_value_loss, expression_loss, keypoint_prior_loss)
from vfa.training.stages import make_stage
from vfa.training.trainer import Trainer

S = 32  # test frames


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _affine(theta, b=1, dtype=torch.float64):
    return RandomTPS(torch.tensor(theta, dtype=dtype).reshape(1, 2, 3).expand(b, 2, 3).contiguous())


def _random_tps(b=2, seed=0, sigma_tps=0.05, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    t = RandomTPS.sample(b, 0.1, sigma_tps, 5, generator=g)
    return RandomTPS(t.theta.to(dtype), t.control_params.to(dtype))


def _slow_warp(tps: RandomTPS, b: int, x: float, y: float) -> tuple[float, float]:
    """FOMM's formula point by point: A z + a + sum_p c_p r^2 log(r + 1e-6), r the L1 distance."""
    th = tps.theta[b].tolist()
    wx = th[0][0] * x + th[0][1] * y + th[0][2]
    wy = th[1][0] * x + th[1][1] * y + th[1][2]
    s = 0.0
    n = round(tps.control_params.shape[1] ** 0.5)
    for iy in range(n):
        for ix in range(n):
            qx, qy = -1 + 2 * ix / (n - 1), -1 + 2 * iy / (n - 1)
            r = abs(x - qx) + abs(y - qy)
            s += float(tps.control_params[b, iy * n + ix]) * r * r * math.log(r + 1e-6)
    return wx + s, wy + s


# -- the warp -----------------------------------------------------------------------------------
def test_tps_is_the_identity_at_zero_parameters():
    tps = RandomTPS(torch.eye(2, 3, dtype=torch.float64)[None].repeat(2, 1, 1), torch.zeros(2, 25, dtype=torch.float64))
    pts = torch.rand(2, 7, 2, dtype=torch.float64) * 2 - 1
    torch.testing.assert_close(tps.warp_coordinates(pts), pts, rtol=0, atol=1e-15)
    torch.testing.assert_close(tps.jacobian(pts), torch.eye(2, dtype=torch.float64).expand(2, 7, 2, 2), rtol=0,
                               atol=1e-15)
    frame = torch.rand(2, 4, S, S, dtype=torch.float64)
    torch.testing.assert_close(tps.transform_frame(frame), frame, rtol=0, atol=1e-12)
    zero = RandomTPS.sample(3, 0.0, 0.0, 5)  # sigmas 0: the identity too
    torch.testing.assert_close(zero.warp_coordinates(pts[:1].float()), pts[:1].float().expand(3, 7, 2))
    with pytest.raises(ValueError, match=r"theta should have shape \(B,2,3\)"):
        RandomTPS(torch.eye(3)[None])


def test_tps_known_points():
    # affine part alone, by hand: (0.3, -0.4) -> (1.1*0.3 + 0.2*-0.4 + 0.05, -0.1*0.3 + 0.9*-0.4 - 0.2)
    tps = _affine([[1.1, 0.2, 0.05], [-0.1, 0.9, -0.2]])
    out = tps.warp_coordinates(torch.tensor([[[0.3, -0.4]]], dtype=torch.float64))
    torch.testing.assert_close(out, torch.tensor([[[0.30, -0.59]]], dtype=torch.float64))
    # one radial term: c = 0.01 at control point (1, 1) (index 24: y outer, x inner); at (0, 0) the
    # L1 distance is 2 and both coordinates move by 0.01 * 4 log(2 + 1e-6)
    params = torch.zeros(1, 25, dtype=torch.float64)
    params[0, 24] = 0.01
    tps = RandomTPS(torch.eye(2, 3, dtype=torch.float64)[None], params)
    torch.testing.assert_close(tps.control_points[24], torch.tensor([1.0, 1.0], dtype=torch.float64))
    out = tps.warp_coordinates(torch.zeros(1, 1, 2, dtype=torch.float64))
    v = 0.04 * math.log(2 + 1e-6)
    torch.testing.assert_close(out, torch.tensor([[[v, v]]], dtype=torch.float64))


def test_tps_matches_the_slow_formula_and_its_jacobian_autograd():
    tps = _random_tps(b=2)
    pts = torch.rand(2, 5, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 1.8 - 0.9
    out = tps.warp_coordinates(pts)
    for b in range(2):
        for k in range(5):
            ref = _slow_warp(tps, b, float(pts[b, k, 0]), float(pts[b, k, 1]))
            torch.testing.assert_close(out[b, k], torch.tensor(ref, dtype=torch.float64), rtol=0, atol=1e-12)
    jac = tps.jacobian(pts)
    for b in range(2):
        for k in range(5):
            ref = torch.autograd.functional.jacobian(
                lambda z: tps.warp_coordinates(z.reshape(1, 1, 2).expand(2, 1, 2))[b, 0], pts[b, k])
            torch.testing.assert_close(jac[b, k], ref, rtol=0, atol=1e-10)


def test_transform_frame_samples_the_warped_pixel_centres():
    # a pure shift by 2 pixels in x: the output is the frame moved left by 2 (away from the border)
    shift = 2 * 2 / S
    frame = torch.rand(1, 4, S, S, dtype=torch.float64)
    out = _affine([[1, 0, shift], [0, 1, 0]]).transform_frame(frame)
    torch.testing.assert_close(out[..., :S - 2], frame[..., 2:], rtol=0, atol=1e-12)
    # a frame holding its own x and y coordinates comes back as W(z) (bilinear is exact on a linear
    # ramp) wherever W(z) stays inside the pixel centres
    tps = _random_tps(b=2, sigma_tps=0.01)
    grid = identity_grid(S, S, dtype=torch.float64)
    ramp = grid.permute(0, 3, 1, 2).expand(2, 2, S, S)
    out = tps.transform_frame(ramp).permute(0, 2, 3, 1)
    want = tps.warp_coordinates(grid.reshape(1, -1, 2)).reshape(2, S, S, 2)
    inside = (want.abs() < 1 - 1 / S).all(-1)
    assert inside.float().mean() > 0.5
    torch.testing.assert_close(out[inside], want[inside], rtol=0, atol=1e-10)


# -- equivariance ------------------------------------------------------------------------------
def _blob(centre=(0.1, -0.2), sigma=0.15) -> torch.Tensor:
    g = identity_grid(S, S, dtype=torch.float64)[0]
    d2 = ((g - torch.tensor(centre, dtype=torch.float64)) ** 2).sum(-1)
    return torch.exp(-d2 / (2 * sigma * sigma)).expand(1, 4, S, S)


def _centroid(frame: torch.Tensor) -> torch.Tensor:
    """An equivariant detector by construction: the intensity-weighted centroid ``(B,1,2)``."""
    w = frame[:, 0]
    g = identity_grid(S, S, dtype=frame.dtype)[0]
    return ((w.unsqueeze(-1) * g).flatten(1, 2).sum(1) / w.flatten(1).sum(1, keepdim=True)).unsqueeze(1)


def test_equivariance_zero_for_an_equivariant_detector_positive_otherwise():
    frame = _blob()
    s = (3 * 2 / S, -0.7 * 2 / S)  # a shift of (3, -0.7) pixels
    tps = _affine([[1, 0, s[0]], [0, 1, s[1]]])
    warped = tps.transform_frame(frame)
    kp_d, kp_t = _centroid(frame), _centroid(warped)
    assert equivariance_value_loss(kp_d, kp_t, tps) < 1e-6
    eye = torch.eye(2, dtype=torch.float64).expand(1, 1, 2, 2)
    assert equivariance_jacobian_loss(eye, kp_t, eye, tps) < 1e-12
    # a detector that ignores the image: the loss is the shift, mean over x and y
    fixed = torch.tensor([[[0.1, 0.2]]], dtype=torch.float64)
    torch.testing.assert_close(equivariance_value_loss(fixed, fixed, tps),
                               torch.tensor((abs(s[0]) + abs(s[1])) / 2, dtype=torch.float64))
    # identity jacobians under a rotation by a: mean |I - R| = (2 (1 - cos a) + 2 sin a) / 4
    a = 0.3
    rot = _affine([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0]])
    torch.testing.assert_close(equivariance_jacobian_loss(eye, fixed, eye, rot),
                               torch.tensor((2 * (1 - math.cos(a)) + 2 * math.sin(a)) / 4, dtype=torch.float64))
    # jacobians that follow the warp: J_D = A J_D' gives 0
    scale = _affine([[2, 0, 0], [0, 0.5, 0]])
    jd = torch.tensor([[[[2.0, 0.4], [0.1, 0.5]]]], dtype=torch.float64)
    jt = torch.tensor([[[[1.0, 0.2], [0.2, 1.0]]]], dtype=torch.float64)
    assert equivariance_jacobian_loss(jd, fixed, jt, scale) < 1e-12


# -- the priors --------------------------------------------------------------------------------
def _slow_prior(kp: torch.Tensor) -> float:
    b, k, _ = kp.shape
    total = 0.0
    for i in range(k):
        for j in range(k):
            if i != j:
                total += sum(max(0.0, 0.1 - float(((kp[n, i] - kp[n, j]) ** 2).sum())) for n in range(b)) / b
    return total + sum(abs(float(kp[n, :, 2].mean()) - 0.33) for n in range(b)) / b


def test_keypoint_prior_known_values_and_slow_reference():
    spread = torch.tensor([[[-0.5, -0.5, 0.33], [0.5, -0.5, 0.33], [-0.5, 0.5, 0.33], [0.5, 0.5, 0.33]]])
    assert float(keypoint_prior_loss(spread)) == pytest.approx(0.0, abs=1e-7)
    two = torch.tensor([[[0.2, 0.1, 0.33], [0.2, 0.1, 0.33]]])
    assert float(keypoint_prior_loss(two)) == pytest.approx(0.2, abs=1e-7)  # pairs (0,1) and (1,0)
    two[..., 2] = 0.0
    assert float(keypoint_prior_loss(two)) == pytest.approx(0.2 + 0.33, abs=1e-7)
    kp = torch.rand(3, 6, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2)) * 0.6 - 0.3
    assert float(keypoint_prior_loss(kp)) == pytest.approx(_slow_prior(kp), abs=1e-12)


def test_expression_loss_known_value():
    exp = torch.tensor([[[0.1, -0.2, 0.0], [0.0, 0.0, 0.3]], [[0.0, 0.0, 0.0], [-0.4, 0.0, 0.0]]])
    assert float(expression_loss(exp)) == pytest.approx((0.6 + 0.4) / 2)


# -- configuration -----------------------------------------------------------------------------
def test_weights_per_arch_and_errors():
    w = TrainConfig.of(model="tiny-64").keypoint_loss_weights()
    assert not w.active and w == KeypointLossWeights()
    fomm = TrainConfig.of(model="fomm-64").keypoint_loss_weights()
    assert (fomm.equivariance, fomm.equivariance_jacobian, fomm.kp_prior, fomm.expression) == (10, 10, 0, 0)
    assert TrainConfig.of(model="dagan-64").keypoint_loss_weights() == fomm
    osfv = TrainConfig.of(model="osfv-64").keypoint_loss_weights()
    assert (osfv.equivariance, osfv.equivariance_jacobian, osfv.kp_prior, osfv.expression) == (20, 0, 10, 5)
    nojac = TrainConfig.of(model="fomm-64", model_overrides={"estimate_jacobian": False}).keypoint_loss_weights()
    assert nojac.equivariance == 10 and nojac.equivariance_jacobian == 0
    off = TrainConfig.of(model="fomm-64", lambda_equivariance=0, lambda_equivariance_jacobian=0).keypoint_loss_weights()
    assert not off.active
    nested = TrainConfig.from_dict({"model": {"preset": "osfv-64"}, "loss": {"lambda_kp_prior": 3}})
    assert nested.keypoint_loss_weights().kp_prior == 3
    for opts, msg in ((dict(model="tiny-64", lambda_equivariance=1.0), "has no keypoints"),
                      (dict(model="osfv-64", lambda_equivariance_jacobian=1.0), "needs keypoint jacobians"),
                      (dict(model="fomm-64", lambda_kp_prior=1.0), "needs OSFV's 3-D keypoints"),
                      (dict(model="dagan-64", lambda_expression=1.0), "needs OSFV's 3-D keypoints"),
                      (dict(model="fomm-64", lambda_equivariance=-1.0), "lambda_equivariance should be >= 0"),
                      (dict(model="fomm-64", equivariance_points_tps=1), "equivariance_points_tps >= 2")):
        with pytest.raises(InputError, match=msg):
            TrainConfig.of(**opts).validate()


# -- the trainer -------------------------------------------------------------------------------
def _pair(seed=7, size=64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(4, size, size, generator=g) * 2 - 1, torch.rand(4, size, size, generator=g) * 2 - 1


def _cfg(model, **kw):
    base = dict(model=model, batch_size=2, steps=2, lr=1e-3, ckpt_every=100, log_every=1, image_every=0, seed=1,
                vgg_fallback="off")
    if model != "tiny-64":
        base["model_overrides"] = {"num_kp": 3}
    base.update(kw)
    return TrainConfig.of(**base)


@pytest.mark.parametrize("model,terms", [("fomm-64", {"equivariance": 10, "equivariance_jacobian": 10}),
                                         ("osfv-64", {"equivariance": 20, "kp_prior": 10, "expression": 5}),
                                         ("dagan-64", {"equivariance": 10, "equivariance_jacobian": 10})])
def test_baselines_train_with_their_terms(tmp_path, model, terms):
    src, drv = _pair()
    res = Trainer(_cfg(model), out_dir=tmp_path, dataset=FixedPairDataset(src, drv, length=2)).run()
    log = [json.loads(line) for line in (res["run_dir"] / "log.jsonl").read_text().splitlines()]
    absent = {"equivariance", "equivariance_jacobian", "kp_prior", "expression"} - set(terms)
    for row in log:
        assert all(row[f"loss/{t}"] > 0 for t in terms) and not any(f"loss/{t}" in row for t in absent)
        ours = 200 * row["loss/rec"] + 200 * row["loss/sm"] + 50 * row["loss/sp"]
        assert row["loss/total"] == pytest.approx(ours + sum(w * row[f"loss/{t}"] for t, w in terms.items()),
                                                  rel=1e-5)
    summary = json.loads((res["run_dir"] / "config.json").read_text())["summary"]
    assert {t: summary["keypoint_losses"][t] for t in terms} == terms


def test_equivariance_trains_the_keypoint_detector_only():
    from vfa.animation.baselines import build

    torch.manual_seed(0)
    model = build("fomm", {"size": 64, "num_kp": 3})
    stage = make_stage(_cfg("fomm-64"))
    src, drv = (x.unsqueeze(0).repeat(2, 1, 1, 1) for x in _pair())
    net = stage.ddp_target(model)
    assert stage.ddp_target(model) is net and net.model is model
    tps = stage.keypoint_loss.sample_transform(2, drv.device)
    kl, terms = stage.keypoint_loss(net(src, drv, transformed=tps.transform_frame(drv)), tps)
    assert set(terms) == {"equivariance", "equivariance_jacobian"}
    kl.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.kp_detector.kp.parameters())
    assert all(p.grad is None for p in model.generator.parameters())


def test_vfa_trains_exactly_as_before(tmp_path):
    """VFA's stage adds nothing: the module is the model, the loss is AnimatorLoss of its forward and
    no random number is drawn (so the data order and every later step are unchanged)."""
    from vfa.animation.factory import build_model

    cfg = _cfg("tiny-64")
    stage = make_stage(cfg)
    assert stage.keypoint_loss is None
    torch.manual_seed(3)
    model = build_model(cfg.model_config())
    assert stage.ddp_target(model) is model
    loss_fn = stage.build_loss(None)
    src, drv = (x.unsqueeze(0).repeat(2, 1, 1, 1) for x in _pair())
    batch = {"has_depth": torch.ones(2, dtype=torch.bool)}
    rng = torch.get_rng_state()
    loss, terms, _ = stage.forward_loss(model, model, loss_fn, batch, src, drv, {})
    assert torch.equal(torch.get_rng_state(), rng)
    out = model(src, drv)
    ref, ref_terms = loss_fn(out["rgbd"], drv, batch["has_depth"], warped=out["warped"], flows=out["flows"])
    assert torch.equal(loss, ref) and set(terms) == set(ref_terms)
    res = Trainer(cfg, out_dir=tmp_path, dataset=FixedPairDataset(*_pair(), length=2)).run()
    assert json.loads((res["run_dir"] / "config.json").read_text())["summary"]["keypoint_losses"] == "off"
    # a baseline with every keypoint term set to 0 is also back to the project's losses alone
    assert make_stage(_cfg("fomm-64", lambda_equivariance=0, lambda_equivariance_jacobian=0)).keypoint_loss is None


def test_baseline_resume_repeats_the_random_warps(tmp_path):
    from vfa.animation.persist import read_checkpoint

    data = FixedPairDataset(*_pair(), length=2)
    full = Trainer(_cfg("fomm-64", steps=3), out_dir=tmp_path / "a", dataset=data).run()
    part = Trainer(_cfg("fomm-64", steps=3), out_dir=tmp_path / "b", dataset=data).run(max_steps=1)
    rest = Trainer(_cfg("fomm-64", steps=3), out_dir=tmp_path / "b", resume=part["run_dir"], dataset=data).run()
    assert rest["step"] == 3
    a = read_checkpoint(full["run_dir"] / "model.safetensors")[1]
    b = read_checkpoint(rest["run_dir"] / "model.safetensors")[1]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_keypoint_loss_outside_autocast():
    w = KeypointLossWeights(kp_prior=1.0)
    kp = {"value": torch.rand(2, 3, 3).to(torch.bfloat16)}
    with torch.autocast("cpu", dtype=torch.bfloat16):
        total, terms = KeypointLoss(w)({"kp_driving": kp}, None)
    assert total.dtype == torch.float32 and set(terms) == {"kp_prior"}
    assert float(total) == pytest.approx(float(keypoint_prior_loss(kp["value"].float())))
