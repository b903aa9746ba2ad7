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
    assert T == 2 + 1 + 5
    for m in ("network", "landmarks_clip", "oracle_clip", "rest"):
        assert set(e[m]["all"]) == {"mean_mm", "p95_mm", "mean_pct_face", "p95_pct_face"}
        assert np.isfinite(e[m]["all"]["mean_mm"])
        assert e[m]["upper_lip_open"]["mean_mm"] >= 0
        assert len(e[m]["per_frame_mean_mm"]) == T
    assert e["rest"]["neutral_frame_mm"] == 0.0  # the first frame is the rest pose
    assert (out / "network_vs_landmarks.png").stat().st_size > 0
    assert "network" in capsys.readouterr().out


def test_network_checkpoint_from_trainer_pt(tmp_path):
    """A trainer checkpoint (.pt) is converted to a model file Animator.from_pretrained reads."""
    import torch

    from vfa.animation.model import Animator, RGBDAnimator
    from vfa.evaluation.retarget_eval import network_checkpoint
    from vfa.training.trainer import CKPT_FORMAT

    m = RGBDAnimator("tiny-64")
    pt = tmp_path / "step-00000005.pt"
    torch.save({"format": CKPT_FORMAT, "step": 5, "model": m.state_dict(),
                "model_config": m.config.to_dict()}, pt)
    usable, info = network_checkpoint(pt, tmp_path / "work")
    assert info["step"] == 5 and info["size"] == 64
    a = Animator.from_pretrained(usable)
    sd = a.model.state_dict()
    assert all(torch.equal(sd[k], v) for k, v in m.state_dict().items())
