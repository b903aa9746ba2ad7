"""Motion dictionary and depth motion dictionaries."""

import pytest
import torch

from vfa.animation.motion import DepthMotionDictionary, MotionDictionary, orthonormal_basis


@pytest.mark.parametrize("shape", [(512, 20), (32, 8), (16, 5)])
def test_orthonormal_basis_columns(shape):
    torch.manual_seed(0)
    w = torch.randn(*shape) * 7 + 2  # far from orthonormal
    q = orthonormal_basis(w)
    assert q.shape == shape
    torch.testing.assert_close(q.t() @ q, torch.eye(shape[1]), atol=1e-5, rtol=0)
    # spans the same subspace as w: w = q (q^T w)
    torch.testing.assert_close(q @ (q.t() @ w), w, atol=1e-3, rtol=1e-4)


def test_motion_dictionary_is_orthonormal_and_linear():
    torch.manual_seed(0)
    md = MotionDictionary(32, 8)
    d = md.basis()
    torch.testing.assert_close(d.t() @ d, torch.eye(8), atol=1e-5, rtol=0)
    a = torch.randn(3, 8)
    w = md(a)
    ref = torch.stack([sum(a[b, i] * d[:, i] for i in range(8)) for b in range(3)])  # sum_i A_i d_i
    torch.testing.assert_close(w, ref, atol=1e-5, rtol=1e-5)
    # magnitudes are recovered by projection on the orthonormal basis
    torch.testing.assert_close(w @ d, a, atol=1e-5, rtol=1e-5)


def test_motion_dictionary_orthonormal_after_training_steps():
    torch.manual_seed(0)
    md = MotionDictionary(16, 4)
    opt = torch.optim.SGD(md.parameters(), lr=0.5)
    for _ in range(5):
        loss = (md(torch.randn(4, 4)) - torch.randn(4, 16)).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    d = md.basis()
    torch.testing.assert_close(d.t() @ d, torch.eye(4), atol=1e-5, rtol=0)


def test_motion_dictionary_rejects_too_many_directions():
    with pytest.raises(ValueError, match="motion_dim"):
        MotionDictionary(4, 5)


def test_depth_dictionary_offsets_are_convex_combinations_of_the_basis():
    torch.manual_seed(0)
    dd = DepthMotionDictionary(channels=12, size=5, style_dim=6, upsample=True)
    feat = torch.randn(2, 12, 8, 8)
    style = torch.randn(2, 6)
    skip = torch.randn(2, 5, 4, 4)
    offset, beta, logits = dd(feat, style, skip)
    assert offset.shape == (2, 12, 8, 8) and beta.shape == (2, 5, 8, 8) and logits.shape == (2, 5, 8, 8)
    torch.testing.assert_close(beta.sum(1), torch.ones(2, 8, 8))
    assert torch.all(beta > 0)
    q = dd.basis()
    torch.testing.assert_close(q.t() @ q, torch.eye(5), atol=1e-5, rtol=0)
    b, i, j = 1, 3, 6
    ref = sum(beta[b, m, i, j] * q[:, m] for m in range(5))  # sum_j beta_j d_j at one pixel
    torch.testing.assert_close(offset[b, :, i, j], ref, atol=1e-6, rtol=1e-5)
    # the skip logits of the level below enter before the softmax
    _, _, logits_noskip = dd(feat, style, None)
    torch.testing.assert_close(logits - logits_noskip, dd.upsample(skip))


def test_depth_dictionary_size_checked():
    with pytest.raises(ValueError):
        DepthMotionDictionary(channels=4, size=5, style_dim=3, upsample=False)
