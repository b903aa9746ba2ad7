"""Third-party log lines (MediaPipe, TFLite, absl/glog) stay off the terminal unless --verbose;
error messages arrive whole (a wrong-config checkpoint names what does not fit)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
import trimesh

from vfa.quiet import is_noise

ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _vfa(*args):
    return subprocess.run([sys.executable, "-m", "vfa.cli", *map(str, args)], capture_output=True,
                          text=True, env=ENV, timeout=300)


def _driving():
    from vfa.commands.demo import demo_paths

    avatar, driving = demo_paths()
    if driving is None:
        pytest.skip("no bundled demo data")
    return avatar, driving


def test_noise_patterns():
    for line in [b"INFO: Created TensorFlow Lite XNNPACK delegate for CPU.",
                 b"WARNING: All log messages before absl::InitializeLog() is called are written to STDERR",
                 b"W0000 00:00:1797438311.938528   15398 inference_feedback_manager.cc:114] Feedback manager",
                 b"I1216 16:20:01.123456  1234 gl_context.cc:357] GL version: 3.2",
                 b"E0000 00:00:1797438311.9   7 face_landmarker_graph.cc:174] Sets FaceBlendshapesGraph"]:
        assert is_noise(line), line
    for line in [b"vfa: error: x.obj: no such file", b"animate:  25%|##  | 1/4",
                 b"UserWarning: animation.glb holds the first 600 of 900 frames", b"Traceback (most recent"]:
        assert not is_noise(line), line


def test_no_face_error_is_the_only_line_unless_verbose(tmp_path):
    _, driving = _driving()
    ball = tmp_path / "ball.ply"
    trimesh.creation.icosphere(subdivisions=3, radius=0.1).export(ball)
    args = ["animate", "--avatar", ball, "--driving", driving, "--out", tmp_path / "out", "--motion", "landmarks"]
    quiet = _vfa(*args)
    assert quiet.returncode == 2
    lines = quiet.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"vfa: error: {ball}: MediaPipe found no face"), quiet.stderr
    loud = _vfa(*args, "--verbose")
    assert loud.returncode == 2
    assert any(is_noise(l.encode()) for l in loud.stderr.splitlines()), loud.stderr  # MediaPipe's own lines
    assert loud.stderr.strip().splitlines()[-1] == lines[0]


def test_filter_forwards_everything_else_in_order(tmp_path):
    code = ("import os, sys\n"
            "from vfa.quiet import native_stderr_filtered\n"
            "with native_stderr_filtered():\n"
            "    os.write(2, b'W0000 00:00:17.5   9 x.cc:1] noise\\nkeep 1\\n')\n"
            "    print('keep 2', file=sys.stderr)\n"
            "    os.write(2, b'INFO: Created TensorFlow Lite XNNPACK delegate for CPU.\\nkeep 3\\n')\n"
            "print('after', file=sys.stderr)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=60)
    assert res.returncode == 0
    lines = res.stderr.splitlines()
    assert sorted(lines[:-1]) == ["keep 1", "keep 2", "keep 3"] and lines[-1] == "after", res.stderr


def test_wrong_config_checkpoint_message_is_whole(tmp_path):
    from vfa.animation.model import RGBDAnimator

    avatar, driving = _driving()
    torch.manual_seed(0)
    tiny = RGBDAnimator("tiny-64")
    cfg = tiny.config.to_dict()
    cfg["motion_dim"] += 1
    ck = tmp_path / "step-00000001.pt"
    torch.save({"format": "vfa-train-checkpoint", "step": 1, "model": tiny.state_dict(), "model_config": cfg}, ck)
    res = _vfa("animate", "--avatar", avatar, "--driving", driving, "--out", tmp_path / "o", "--checkpoint", ck)
    assert res.returncode == 2
    (line,) = res.stderr.strip().splitlines()
    assert line.startswith(f"vfa: error: {ck}: the weights do not fit the checkpoint's model config (")
    assert "3 shape mismatches (checkpoint vs config): encoder.fc.2.weight (8, 32) vs (9, 32)" in line
    assert "motion.weight (32, 8) vs (32, 9)" in line and line.endswith(")")
