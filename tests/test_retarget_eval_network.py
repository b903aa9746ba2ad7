"""The --checkpoint path of the retarget evaluation: a tiny untrained network drives a small avatar
end to end through ``vfa animate`` and the report carries the network and landmark rows."""

import json

import numpy as np
import pytest

pytest.importorskip("mediapipe")


def test_retarget_eval_network_report(tmp_path, capsys):
    from vfa.animation.model import RGBDAnimator
    from vfa.animation.persist import save_model
    from vfa.evaluation.retarget_eval import main

    ckpt = save_model(RGBDAnimator("tiny-64"), tmp_path / "tiny.safetensors", extra_metadata={"step": "7"})
    out = tmp_path / "eval"
    rc = main(["--out", str(out), "--checkpoint", str(ckpt), "--kinds", "remeshed", "--frames", "2",
               "--avatar-vertices", "600", "--skip-oracle", "--no-pose"])
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["network"]["checkpoint"]["step"] == 7
    assert rep["network"]["checkpoint"]["size"] == 64
    assert rep["network"]["driving"]["split"] == "test"
    e = rep["avatars"]["remeshed"]
    T = rep["network"]["driving"]["frames"]
    assert T == 2 + 1 + 5 + 3  # talking, neutral, mouth opening, blink
    assert rep["network"]["driving"]["blink_frames"] == [8, 9, 10]
    assert e["eyelid_vertices"] > 0
    for m in ("network", "network_head_network", "network_flow_only", "landmarks_clip", "oracle_clip", "rest"):
        assert set(e[m]["all"]) == {"mean_mm", "p95_mm", "mean_pct_face", "p95_pct_face"}
        assert np.isfinite(e[m]["all"]["mean_mm"])
        assert e[m]["upper_lip_open"]["mean_mm"] >= 0
        assert len(e[m]["per_frame_mean_mm"]) == T - 3  # the blink is scored on its own
        assert np.isfinite(e[m]["eyelids_blink"]["transfer"])
    assert e["rest"]["neutral_frame_mm"] == 0.0  # the first frame is the rest pose
    assert e["rest"]["eyelids_blink"]["transfer"] == 0.0
    assert e["rest"]["eyelids_blink"]["true_motion_mm"] > 1.0
    assert e["oracle_clip"]["eyelids_blink"]["transfer"] > 0.3  # the exact flow closes the lids
    assert (out / "network_vs_landmarks.png").stat().st_size > 0
    assert "network" in capsys.readouterr().out


def test_checkpoint_info_and_animator_read_a_trainer_pt(tmp_path):
    """A trainer checkpoint (.pt): its step and size are reported, and Animator.from_pretrained
    (the one loader) reads its weights bit for bit."""
    import torch

    from vfa.animation.inference import Animator
    from vfa.animation.model import RGBDAnimator
    from vfa.animation.persist import TRAIN_CHECKPOINT_FORMAT
    from vfa.evaluation.retarget_eval import checkpoint_info

    m = RGBDAnimator("tiny-64")
    pt = tmp_path / "step-00000005.pt"
    torch.save({"format": TRAIN_CHECKPOINT_FORMAT, "step": 5, "model": m.state_dict(),
                "model_config": m.config.to_dict()}, pt)
    info = checkpoint_info(pt)
    assert info["step"] == 5 and info["size"] == 64 and info["stage"] is None
    a = Animator.from_pretrained(pt)
    sd = a.model.state_dict()
    assert all(torch.equal(sd[k], v) for k, v in m.state_dict().items())


def test_eyelid_scores_numbers():
    from vfa.evaluation.retarget_eval import eyelid_scores

    rng = np.random.default_rng(0)
    gt = np.zeros((4, 6, 3))
    gt[1:] = rng.normal(size=(3, 6, 3)) * 1e-3
    lids, frames = np.array([1, 3, 4]), np.array([2, 3])
    full = eyelid_scores(gt, gt, lids, frames)
    assert full["transfer"] == pytest.approx(1.0) and full["mean_mm"] == 0.0
    still = eyelid_scores(np.broadcast_to(gt[:1], gt.shape), gt, lids, frames)
    assert still["transfer"] == 0.0
    g = gt[frames][:, lids]
    assert still["mean_mm"] == pytest.approx(np.linalg.norm(g, axis=-1).mean() * 1e3)
    assert still["true_motion_mm"] == pytest.approx(still["mean_mm"])
    half = eyelid_scores(gt * 0.5 + 0.01, gt, lids, frames)  # a constant offset does not count
    assert half["transfer"] == pytest.approx(0.5)


def test_write_driving_clip_with_a_look_frames_and_records_it(tmp_path):
    """write_driving_clip(look=...): the clip is framed by the look (its intrinsics are
    driving_camera's, not the plain face-crop camera's), renders differently from the plain clip,
    and records the look; without one, the plain camera as before."""
    from vfa.data.layout import read_meta
    from vfa.data.rgbd_io import open_rgbd
    from vfa.evaluation.retarget_eval import driving_camera, write_driving_clip
    from vfa.synthetic.expressions import EXPRESSIONS
    from vfa.synthetic.look import sample_look
    from vfa.synthetic.world import template_head

    head = template_head(n_vertices=2000)
    expr, pose = np.zeros((2, len(EXPRESSIONS))), np.zeros((2, 6))
    rng = np.random.default_rng(3)
    look = sample_look(rng)
    plain = write_driving_clip(tmp_path / "plain", head, expr, pose, 64, "c")
    looked = write_driving_clip(tmp_path / "look", head, expr, pose, 64, "c", look=look, rng=rng)
    np.testing.assert_allclose(read_meta(plain)["K"], head.camera(64).K)
    np.testing.assert_allclose(read_meta(looked)["K"], driving_camera(head, 64, look).K)
    assert not np.allclose(driving_camera(head, 64, look).K, head.camera(64).K)
    assert read_meta(looked)["synthetic"]["look"] == json.loads(json.dumps(look.to_dict()))
    assert "look" not in read_meta(plain)["synthetic"]
    a, b = next(iter(open_rgbd(plain.color_path))), next(iter(open_rgbd(looked.color_path)))
    assert not np.array_equal(a.color, b.color)
