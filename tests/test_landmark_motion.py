"""The landmark motion term (not in the paper): a term of the motion magnitudes read from
MediaPipe's landmarks with the head's pose taken out."""

import dataclasses

import numpy as np
import pytest
import torch

from vfa.animation.landmark_motion import (FEATURE_DIM, N_LANDMARKS, LandmarkMotion, frame_landmarks,
                                           landmark_feature, landmark_features, similarity)


def _rotation(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _face(rng):
    return rng.uniform(0, 120, (N_LANDMARKS, 3))


def test_similarity_recovers_a_known_transform_and_is_least_squares():
    """Umeyama's fit returns the scale, rotation and translation that made Q from P exactly, and on
    noisy points no small change of its answer fits better."""
    rng = np.random.default_rng(0)
    P = rng.standard_normal((30, 3))
    R, s, t = _rotation(rng), 1.7, np.array([3.0, -2.0, 5.0])
    s2, R2, t2 = similarity(P, s * P @ R.T + t)
    assert s2 == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)
    assert np.linalg.det(R2) == pytest.approx(1.0)
    Q = s * P @ R.T + t + 0.05 * rng.standard_normal(P.shape)
    s2, R2, t2 = similarity(P, Q)

    def cost(s_, R_, t_):
        return ((s_ * P @ R_.T + t_ - Q) ** 2).sum()

    best = cost(s2, R2, t2)
    for _ in range(50):  # a nearby similarity: never better
        w = 1e-3 * rng.standard_normal(3)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        dR = np.eye(3) + K + K @ K / 2
        u, _, vt = np.linalg.svd(dR)
        assert cost(s2 * (1 + 1e-3 * rng.standard_normal()), u @ vt @ R2, t2 + 1e-3 * rng.standard_normal(3)) >= best
    with pytest.raises(ValueError, match="similarity"):
        similarity(P[:2], Q[:2])


def test_feature_ignores_the_pose_and_measures_the_change_in_face_sizes():
    """A driving frame that is the reference moved, turned and scaled has no feature; one whose
    non-skull landmarks moved has their change over the reference face's spread (computed by hand),
    whatever pose it was seen in; a frame without a face (NaN) has none."""
    from vfa.retarget.rigid import STABLE_LANDMARKS

    rng = np.random.default_rng(1)
    ref = _face(rng)
    R, s, t = _rotation(rng), 0.8, np.array([10.0, -4.0, 2.0])
    np.testing.assert_allclose(landmark_feature(ref, s * ref @ R.T + t), 0, atol=1e-5)
    st = np.asarray(STABLE_LANDMARKS)
    moved = ref.copy()
    mouth = np.setdiff1d(np.arange(N_LANDMARKS), st)[:40]
    moved[mouth] += rng.normal(0, 3, (40, 3))
    spread = np.sqrt(((ref[st] - ref[st].mean(0)) ** 2).sum(1).mean())
    want = ((moved - ref) / spread).reshape(-1)
    np.testing.assert_allclose(landmark_feature(ref, moved), want, atol=1e-5)
    np.testing.assert_allclose(landmark_feature(ref, s * moved @ R.T + t), want, atol=1e-5)
    gone = moved.copy()
    gone[0, 0] = np.nan
    assert landmark_feature(ref, gone) is None and landmark_feature(gone, moved) is None
    f, valid = landmark_features(ref[None], np.stack([moved, gone, ref]))
    assert f.shape == (3, FEATURE_DIM) and f.dtype == torch.float32
    assert valid.tolist() == [True, False, True]
    np.testing.assert_allclose(f[0].numpy(), want, atol=1e-5)
    assert float(f[1].abs().max()) == 0 and float(f[2].abs().max()) < 1e-5
    with pytest.raises(ValueError, match="landmarks"):
        landmark_feature(ref[:10], moved)
    with pytest.raises(ValueError, match="landmarks"):
        landmark_features(ref[None].repeat(2, 0), np.stack([moved] * 3))


def test_frame_landmarks_reads_network_frames_and_marks_missing_faces():
    """Frames in [-1, 1] reach the detector as uint8 RGB images (values checked); a frame without
    a face gives NaN rows."""
    seen = []

    def detector(img):
        seen.append(img)
        return None if len(seen) == 2 else np.full((N_LANDMARKS, 3), float(len(seen)))

    x = torch.zeros(2, 4, 16, 16)
    x[0, 0] = 1.0  # red
    x[1, 2] = -1.0
    lm = frame_landmarks(x, detector)
    assert lm.shape == (2, N_LANDMARKS, 3)
    assert (lm[0] == 1).all() and np.isnan(lm[1]).all()
    assert seen[0].dtype == np.uint8 and seen[0].shape == (16, 16, 3)
    assert seen[0][0, 0].tolist() == [255, 128, 128] and seen[1][0, 0].tolist() == [128, 128, 0]
    with pytest.raises(ValueError, match="frames"):
        frame_landmarks(torch.zeros(4, 16, 16), detector)


def test_landmark_motion_starts_at_zero_and_is_zero_without_change():
    """The term is 0 for a trained-from-zero module, for a zero feature whatever the weights, and
    where the feature is not valid; its gradient reaches the MLP."""
    torch.manual_seed(0)
    g = LandmarkMotion(20, 16)
    f = torch.randn(3, FEATURE_DIM)
    with torch.no_grad():
        assert float(g(f).abs().max()) == 0
    torch.nn.init.normal_(g.net[-1].weight)
    out = g(f, torch.tensor([True, False, True]))
    assert float(out[0].detach().abs().max()) > 0 and float(out[1].detach().abs().max()) == 0
    assert float(g(torch.zeros(2, FEATURE_DIM)).detach().abs().max()) < 1e-6
    out.sum().backward()
    assert g.net[0].weight.grad.abs().max() > 0
    with pytest.raises(ValueError, match="landmark feature"):
        g(torch.zeros(2, 10))


def test_model_adds_the_term_to_the_driving_magnitudes(tmp_path, monkeypatch):
    """With ``motion_landmarks`` the latent is ``z_S + D(A_D + g)`` (absolute) and ``z_S + D(A_D + g)
    - D(A_D0) + D(A_S)`` (relative), g the module's term of the driving frame against the source /
    the reference (computed by hand); landmarks found by MediaPipe in the forward are those passed
    in; the streaming session (reference: the first driving frame) gives the same frames and
    counts frames without a face; the config survives a save, a checkpoint without the module
    loads into it unchanged, and bad widths are refused."""
    from vfa.animation.config import ModelConfig
    from vfa.animation.inference import Animator
    from vfa.animation.model import RGBDAnimator
    from vfa.animation.persist import load_pretrained, save_model
    import vfa.retarget.controllers as controllers

    torch.manual_seed(0)
    base = RGBDAnimator("tiny-64").eval()
    cfg = dataclasses.replace(base.config, motion_landmarks=16)
    m = RGBDAnimator(cfg).eval()
    m.load_state_dict(base.state_dict(), strict=False)
    torch.nn.init.normal_(m.landmark_motion.net[-1].weight, std=0.5)
    rng = np.random.default_rng(2)
    face = _face(rng)
    s, d = torch.rand(1, 4, 64, 64) * 2 - 1, torch.rand(3, 4, 64, 64) * 2 - 1
    marks = {}  # a fake detector: each frame's landmarks keyed by its first pixel

    def lm_of(x):
        return face + rng.normal(0, 2, face.shape)

    for x in torch.cat([s, d]):
        img = ((x[:3].permute(1, 2, 0) + 1) * 127.5).round().clamp(0, 255).to(torch.uint8).numpy()
        marks[img.tobytes()] = lm_of(x)
    marks[list(marks)[-1]] = None  # the last driving frame: no face
    monkeypatch.setattr(controllers, "detect_landmarks", lambda img: marks[np.ascontiguousarray(img).tobytes()])
    lm_s, lm_d = frame_landmarks(s), frame_landmarks(d)
    with torch.no_grad():
        z_s, z_d = m.encoder(s)[0], m.encoder(d)[0]
        fc_s, fc_d = m.encoder.fc(z_s), m.encoder.fc(z_d)
        g_abs = m.landmark_motion(*landmark_features(lm_s, lm_d))
        assert float(g_abs[0].abs().max()) > 1e-3 and float(g_abs[2].abs().max()) == 0
        out = m(s, d)
        torch.testing.assert_close(out["latent"], z_s + m.motion(fc_d + g_abs))
        torch.testing.assert_close(m(s, d, landmarks=landmark_features(lm_s, lm_d))["latent"], out["latent"])
        g_rel = m.landmark_motion(*landmark_features(lm_d[:1], lm_d))
        rel = m(s, d, driving_ref=d[:1])
        want = z_s + m.motion(fc_d + g_rel) - m.motion(fc_d[:1]) + m.motion(fc_s)
        torch.testing.assert_close(rel["latent"], want)
        anim = Animator(m, device="cpu", batch_size=2)
        torch.testing.assert_close(anim.animate(s[0], d)[0], out["rgbd"].clamp(-1, 1), rtol=0, atol=1e-5)
        session = anim.session(s, "first")
        got = torch.cat([session.animate(d[:2])[0], session.animate(d[2:])[0]])
        torch.testing.assert_close(got, rel["rgbd"].clamp(-1, 1), rtol=0, atol=1e-5)
        assert session.landmark_misses == 1
        # vfa animate --expression network: the term held at zero, the frames of the model without it
        off = Animator(m, device="cpu", batch_size=2, landmark_motion=False)
        torch.testing.assert_close(off.animate(s[0], d, driving_ref=d[0])[0],
                                   Animator(base, device="cpu").animate(s[0], d, driving_ref=d[0])[0], rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="landmark_term"):
        m.compose_latent(z_s, fc_d)
    with pytest.raises(ValueError, match="landmark_term"):
        base.compose_latent(z_s, fc_d, landmark_term=g_abs)
    with pytest.raises(ValueError, match="no landmark motion term"):
        base(s, d, landmarks=landmark_features(lm_s, lm_d))
    save_model(m, tmp_path / "lm.safetensors")
    assert load_pretrained(tmp_path / "lm.safetensors").config.motion_landmarks == 16
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert "motion_landmarks" not in base.config.to_dict()
    save_model(base, tmp_path / "base.safetensors")
    grown = load_pretrained(tmp_path / "base.safetensors", cfg)
    assert grown.config == cfg and float(grown.landmark_motion.net[-1].weight.detach().abs().max()) == 0
    with pytest.raises(ValueError, match="motion_landmarks"):
        dataclasses.replace(base.config, motion_landmarks=-1)


def test_trainer_trains_the_landmark_term_from_the_pairs_landmarks(tmp_path, tiny_world, monkeypatch):
    """``overrides={"motion_landmarks": H}`` with ``train_only=["landmark_motion."]``: the dataset adds
    each pair's landmarks (found once per frame), the generator stage's steps move only the
    landmark term's weights, and the distillation stage runs on the same pairs; ``--init`` from
    that checkpoint without the override keeps the term."""
    import vfa.retarget.controllers as controllers
    from vfa.data.datasets import PairDataset
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer

    calls = []

    def detector(img):  # a face whose mouth follows the image's mean colour
        calls.append(1)
        lm = np.random.default_rng(0).uniform(0, 64, (N_LANDMARKS, 3))
        lm[:40] += float(img.mean()) / 10
        return lm

    monkeypatch.setattr(controllers, "detect_landmarks", detector)
    ds = PairDataset(tiny_world, 64, pairs_per_clip=4, landmarks=True, seed=0)
    item = ds[0]
    assert item["landmarks"].shape == (2, N_LANDMARKS, 3) and item["landmarks"].dtype == torch.float32
    n = len(calls)
    again = ds[0]  # the same pair again: found once
    assert len(calls) == n and torch.equal(again["landmarks"], item["landmarks"])
    cfg = TrainConfig.of(model="tiny-64", overrides={"motion_landmarks": 8}, data=str(tiny_world), steps=2,
                         batch_size=2, lambda_vgg=0.0, image_every=0, pairs_per_clip=4,
                         train_only=["landmark_motion."], num_workers=0)
    tr = Trainer(cfg, out_dir=tmp_path / "runs")
    tr.setup(dry_run=True)
    before = {k: p.detach().clone() for k, p in tr.model.named_parameters()}
    tr = Trainer(cfg, out_dir=tmp_path / "runs")
    res = tr.run()
    moved = {k for k, p in tr.model.named_parameters() if not torch.equal(p.detach(), before[k])}
    assert moved and all(k.startswith("landmark_motion.") for k in moved)
    assert "landmark_motion.net.4.weight" in moved
    flow = TrainConfig.of(model="tiny-64", overrides={"motion_landmarks": 8}, data=str(tiny_world), steps=1,
                          batch_size=2, lambda_vgg=0.0, image_every=0, pairs_per_clip=4, stage="flow",
                          init=str(res["checkpoint"]), num_workers=0)
    Trainer(flow, out_dir=tmp_path / "flow").run()
    # --init from a checkpoint with the term, no overrides: the term is kept (and the pairs' landmarks found)
    plain = TrainConfig.of(model="tiny-64", data=str(tiny_world), steps=1, batch_size=2, lambda_vgg=0.0,
                           image_every=0, pairs_per_clip=4, init=str(res["checkpoint"]), num_workers=0)
    kept = Trainer(plain, out_dir=tmp_path / "kept")
    kept.setup(dry_run=True)
    assert kept.model_config.motion_landmarks == 8 and kept.dataset.landmarks
    torch.testing.assert_close(kept.model.landmark_motion.net[-1].weight, tr.model.landmark_motion.net[-1].weight)
