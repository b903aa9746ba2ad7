"""Short trainings on one pair of identical frames: the flows must approach the identity.

Figures measured when these were written (tiny-64, Adam 2e-3, one 64x64 textured RGBD frame):
flow perturbed to ~3.6 px mean error -> ~0.35 px after 40 steps with ``L1(rgbd) + L1(warped)``;
from the fresh (identity) init, 40 steps of ``L1(rgbd)`` alone halve the loss and keep every level
within ~0.5 px of the identity; 25 distillation steps (Adam 1e-2) of the dense flow generator
against that frozen generator bring its L1 from 0.160 to 0.121.
"""

import torch
import torch.nn.functional as F

from vfa.animation import ModelConfig, RGBDAnimator
from vfa.animation.flow import distillation_targets
from vfa.animation.layers import identity_grid


TINY = ModelConfig.preset("tiny-64")


def _textured_frame(seed=1):
    g = torch.Generator().manual_seed(seed)
    low = torch.rand(1, 4, 16, 16, generator=g) * 2 - 1
    return F.interpolate(low, size=64, mode="bicubic", align_corners=False).clamp(-1, 1)


def _flow_error_px(flow):
    """Mean distance of a ``(B,H,W,2)`` flow from the identity, in pixels of that level."""
    h, w = flow.shape[1:3]
    d = (flow - identity_grid(h, w)).abs()
    return (d[..., 0].mean() * w / 2 + d[..., 1].mean() * h / 2).item() / 2


def _train(model, frame, steps, warp_weight, lr=2e-3):
    opt = torch.optim.Adam(model.animation_parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        out = model(frame, frame)
        loss = (out["rgbd"] - frame).abs().mean() + warp_weight * (out["warped"] - frame).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    with torch.no_grad():
        out = model(frame, frame)
    return out, losses


def test_perturbed_flow_returns_to_identity_on_identical_frames():
    torch.manual_seed(0)
    model = RGBDAnimator(TINY)
    with torch.no_grad():  # random flows, as a LIA-style N(0, s) init of the flow heads gives
        for tf in model.generator.to_flows:
            tf.conv.weight.normal_(0, 0.3)
    frame = _textured_frame()
    with torch.no_grad():
        before = model(frame, frame)
    err0 = [_flow_error_px(f) for f in before["flows"]]
    assert err0[-1] > 2.0, err0  # the start is far from the identity
    out, losses = _train(model, frame, steps=40, warp_weight=1.0)
    err1 = [_flow_error_px(f) for f in out["flows"]]
    assert err1[-1] < 0.25 * err0[-1], (err0, err1)
    assert err1[-1] < 0.8, err1
    assert all(e1 < e0 for e0, e1 in zip(err0, err1)), (err0, err1)
    assert (out["warped"] - frame).abs().mean() < 0.5 * (before["warped"] - frame).abs().mean()
    assert losses[-1] < 0.6 * losses[0]


def test_fresh_model_learns_reconstruction_without_leaving_identity_then_distills():
    torch.manual_seed(0)
    model = RGBDAnimator(TINY)
    frame = _textured_frame(seed=2)
    out, losses = _train(model, frame, steps=40, warp_weight=0.0)
    assert losses[-1] < 0.6 * losses[0], losses[::10]
    errs = [_flow_error_px(f) for f in out["flows"]]
    assert max(errs) < 1.0, errs
    # distillation of the dense flow generator against the frozen generator
    opt = torch.optim.Adam(model.dense_flow_parameters(), lr=1e-2)
    dl = []
    for _ in range(25):
        d = distillation_targets(model, frame, frame)
        loss = (d["student"] - d["target"]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        dl.append(loss.item())
    assert dl[-1] < 0.85 * dl[0], dl[::5]  # measured: 0.160 -> 0.121
    assert _flow_error_px(d["flow"]) < 1.0
