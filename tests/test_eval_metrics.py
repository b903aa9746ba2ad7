"""The reconstruction metrics (vfa.evaluation.metrics) against slow, obviously-right references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vfa.evaluation import metrics as M


def _pair(seed=0, B=2, S=16, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(B, 4, S, S, generator=g, dtype=dtype) * 2 - 1
    b = torch.rand(B, 4, S, S, generator=g, dtype=dtype) * 2 - 1
    return a, b


def test_rgb_l1_on_the_255_scale():
    a, b = _pair()
    got = M.rgb_l1(a, b)
    ref = [np.mean([abs(float(a[i, c, y, x] - b[i, c, y, x])) * 127.5 for c in range(3)
                    for y in range(16) for x in range(16)]) for i in range(2)]
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-5)
    assert torch.all(M.rgb_l1(a, a) == 0)
    # black against white is 255; the depth channel plays no part
    black, white = -torch.ones(1, 4, 4, 4), torch.ones(1, 4, 4, 4)
    white[:, 3] = -1
    assert float(M.rgb_l1(black, white)) == pytest.approx(255.0)
    # a prediction outside [-1,1] counts as the image it would be
    assert float(M.rgb_l1(black * 3, black)) == 0.0


def test_depth_l1_and_millimetres():
    a, b = _pair(1)
    ref = [np.mean(np.abs(a[i, 3].numpy() - b[i, 3].numpy())) for i in range(2)]
    np.testing.assert_allclose(M.depth_l1(a, b).numpy(), ref, rtol=1e-5)
    # mm through the clip's DepthNorm: a foreground shifted by 0.1 (normalised) at half range
    # 0.15 m is 15 mm; background pixels of the target do not count
    from vfa.data.depthnorm import DepthNorm

    dn = DepthNorm(z0_m=0.6, half_range_m=0.15)
    z = np.full((1, 8, 8), 0.6, np.float32)
    z[:, :, :4] = 0  # background
    t = torch.zeros(1, 4, 8, 8)
    t[:, 3] = torch.from_numpy(dn.normalize(z))
    z_pred = np.where(z > 0, z - 0.015, 0).astype(np.float32)  # 15 mm nearer
    p = t.clone()
    p[:, 3] = torch.from_numpy(dn.normalize(z_pred))
    p[:, 3, :, :4] = 0.7  # junk where the target is background: ignored
    got = M.depth_l1_mm(p, t, dn.half_range_m, dn.background, dn.margin)
    assert float(got) == pytest.approx(15.0, abs=1e-3)
    # metres decoded by the map agree on the foreground
    dz = np.abs(dn.denormalize(p[0, 3].numpy()) - dn.denormalize(t[0, 3].numpy()))[:, 4:]
    assert float(dz.mean() * 1000) == pytest.approx(15.0, abs=1e-3)
    # no foreground at all: NaN, not 0
    empty = -torch.ones(1, 4, 8, 8)
    assert torch.isnan(M.depth_l1_mm(empty, empty, 0.15))[0]


def test_smooth_metric_is_the_papers_laplacian():
    a, b = _pair(2, S=9, dtype=torch.float64)
    got = M.smooth_metric(a, b)

    def lap(D, x, y):
        return D[y, x + 1] + D[y, x - 1] + D[y + 1, x] + D[y - 1, x] - 4 * D[y, x]

    for i in range(2):
        D, Dh = b[i, 3].numpy(), a[i, 3].numpy()
        ref = np.mean([abs(lap(D, x, y) - lap(Dh, x, y)) for y in range(1, 8) for x in range(1, 8)])
        assert float(got[i]) == pytest.approx(ref, rel=1e-10)
    assert got.dtype == torch.float64
    # a plane has zero Laplacian: a tilted plane against a flat one scores 0
    yy, xx = torch.meshgrid(torch.arange(9.), torch.arange(9.), indexing="ij")
    p = torch.zeros(1, 4, 9, 9)
    p[0, 3] = 0.01 * xx + 0.02 * yy
    assert float(M.smooth_metric(p, torch.zeros_like(p))) == pytest.approx(0, abs=1e-6)


def test_keypoint_and_identity_distances():
    rng = np.random.default_rng(0)
    lm = rng.uniform(0, 100, (68, 2))
    assert M.keypoint_distance(lm, lm) == 0
    assert M.keypoint_distance(lm + [3.0, 4.0], lm) == pytest.approx(5.0)
    e = rng.normal(size=128)
    assert M.identity_distance(e, e) == 0 and M.identity_cosine(e, e) == pytest.approx(1)
    assert M.identity_cosine(e, -2 * e) == pytest.approx(-1)
    f = rng.normal(size=128)
    assert M.identity_distance(e, f) == pytest.approx(np.sqrt(((e - f) ** 2).sum()))
    with pytest.raises(ValueError):
        M.keypoint_distance(lm, lm[:5])


def test_frechet_distance_on_known_gaussians():
    rng = np.random.default_rng(1)
    C = 6
    # diagonal covariances: closed form sum (s1 + s2 - 2 sqrt(s1 s2)) + |mu1 - mu2|^2
    mu1, mu2 = rng.normal(size=C), rng.normal(size=C)
    s1, s2 = rng.uniform(0.5, 2, C), rng.uniform(0.5, 2, C)
    ref = ((mu1 - mu2) ** 2).sum() + (s1 + s2 - 2 * np.sqrt(s1 * s2)).sum()
    assert M.frechet_distance(mu1, np.diag(s1), mu2, np.diag(s2)) == pytest.approx(ref, rel=1e-9)
    # full covariances: rotate both by one orthogonal Q (the distance is rotation invariant)
    Q, _ = np.linalg.qr(rng.normal(size=(C, C)))
    got = M.frechet_distance(Q @ mu1, Q @ np.diag(s1) @ Q.T, Q @ mu2, Q @ np.diag(s2) @ Q.T)
    assert got == pytest.approx(ref, rel=1e-7)
    A = rng.normal(size=(C, C))
    S = A @ A.T + np.eye(C)
    assert M.frechet_distance(mu1, S, mu1, S) == pytest.approx(0, abs=1e-8)
    # general covariances against pytorch-fid's formula (scipy's sqrtm), singular ones included
    from scipy import linalg

    for rank in (C, 3):
        X, Y = rng.normal(size=(rank, C)), rng.normal(size=(rank, C))
        S1, S2 = X.T @ X + 1e-3 * (rank == C) * np.eye(C), Y.T @ Y
        ref = ((mu1 - mu2) ** 2).sum() + np.trace(S1 + S2) - 2 * np.trace(np.real(linalg.sqrtm(S1 @ S2)))
        assert M.frechet_distance(mu1, S1, mu2, S2) == pytest.approx(ref, rel=1e-6, abs=1e-6)


def test_feature_moments_match_numpy_and_fid_of_samples():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(500, 5)) * [1, 2, 3, 0.5, 1] + [0, 1, 2, 3, 4]
    m = M.FeatureMoments(5)
    for chunk in np.array_split(x, 7):
        m.add(torch.from_numpy(chunk))
    np.testing.assert_allclose(m.mean(), x.mean(0), rtol=1e-12)
    np.testing.assert_allclose(m.cov(), np.cov(x, rowvar=False), rtol=1e-10, atol=1e-12)
    assert m.fid(m) == pytest.approx(0, abs=1e-8)
    # samples of two known Gaussians: the sample FID is near the closed form
    y = rng.normal(size=(20000, 5)) + 1.0
    z = rng.normal(size=(20000, 5)) * 2.0
    my, mz = M.FeatureMoments(5), M.FeatureMoments(5)
    my.add(y)
    mz.add(z)
    assert my.fid(mz) == pytest.approx(5 * 1.0 + 5 * (1 + 4 - 2 * 2), rel=0.05)
    with pytest.raises(ValueError):
        M.FeatureMoments(5).cov()


def test_frechet_in_sample_space_equals_the_covariance_formula():
    from scipy import linalg

    rng = np.random.default_rng(3)
    for n1, n2, C in ((4, 7, 10), (12, 9, 5), (30, 30, 30)):
        x = rng.normal(size=(n1, C)) * rng.uniform(0.5, 2, C)
        y = rng.normal(size=(n2, C)) + 0.5
        s1, s2 = np.cov(x, rowvar=False), np.cov(y, rowvar=False)
        d = x.mean(0) - y.mean(0)
        ref = d @ d + np.trace(s1 + s2) - 2 * np.trace(np.real(linalg.sqrtm(s1 @ s2)))
        assert M.frechet_distance_samples(x, y) == pytest.approx(ref, rel=1e-6, abs=1e-8)
        assert M.frechet_distance(x.mean(0), s1, y.mean(0), s2) == pytest.approx(ref, rel=1e-6, abs=1e-8)
        a, b = M.FeatureMoments(C), M.FeatureMoments(C)
        a.add(x[:2])
        a.add(x[2:])
        b.add(y)
        assert a.fid(b) == pytest.approx(ref, rel=1e-6, abs=1e-8)
    # past C vectors the rows are dropped and the covariance formula takes over, same number
    x, y = rng.normal(size=(8, 3)), rng.normal(size=(9, 3)) * 2
    a, b = M.FeatureMoments(3), M.FeatureMoments(3)
    a.add(x)
    b.add(y)
    assert a._rows is None and b._rows is None
    assert a.fid(b) == pytest.approx(M.frechet_distance_samples(x, y), rel=1e-9)


def _face_image():
    from skimage import data

    img = data.astronaut()  # a real face, offline
    return np.ascontiguousarray(img[0:220, 120:340])


def test_dlib_faces_on_a_real_face_and_a_shift():
    faces = M.DlibFaces()
    img = _face_image()
    r = faces(img)
    assert r is not None and r.landmarks.shape == (68, 2) and r.embedding.shape == (128,)
    # the same face moved by (6, 4) pixels: the landmarks move by the shift, the identity stays
    shifted = np.zeros_like(img)
    shifted[4:, 6:] = img[:-4, :-6]
    s = faces(shifted)
    assert s is not None
    d = M.keypoint_distance(s.landmarks, r.landmarks)
    assert d == pytest.approx(np.hypot(6, 4), abs=1.5)
    assert M.identity_distance(s.embedding, r.embedding) < 0.2  # dlib: < 0.6 is the same person
    assert M.identity_cosine(s.embedding, r.embedding) > 0.95
    # no face: None (the caller counts it)
    assert faces(np.zeros((128, 128, 3), np.uint8)) is None


def test_mediapipe_landmarks_for_akd():
    faces = M.DlibFaces(embed=False, landmarks="mediapipe")
    img = _face_image()
    r = faces(img)
    assert r is not None and r.landmarks.shape == (468, 2) and r.embedding is None
    shifted = np.zeros_like(img)
    shifted[4:, 6:] = img[:-4, :-6]
    s = faces(shifted)
    assert M.keypoint_distance(s.landmarks, r.landmarks) == pytest.approx(np.hypot(6, 4), abs=1.5)
    with pytest.raises(ValueError):
        M.DlibFaces(landmarks="fan")


def test_to_uint8():
    x = torch.tensor([-1.0, 0.0, 1.0, 3.0]).view(1, 1, 1, 4).expand(1, 4, 1, 4)
    got = M.to_uint8(x)
    assert got.shape == (1, 1, 4, 3) and got.dtype == np.uint8
    assert got[0, 0, :, 0].tolist() == [0, 128, 255, 255]
