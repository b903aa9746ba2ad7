"""``vfa evaluate``: same-identity reconstruction on a tiny held-out synthetic world; any model with
the network's forward contract; every user-facing error one line + exit 2."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from torch import nn

from vfa.cli import main


@pytest.fixture(autouse=True)
def _no_weight_env(monkeypatch):
    for k in ("VFA_LPIPS_WEIGHTS", "VFA_LPIPS_BACKBONE", "VFA_FID_WEIGHTS"):
        monkeypatch.delenv(k, raising=False)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from vfa.synthetic.clips import synthesize

    root = tmp_path_factory.mktemp("evalworld")
    synthesize(root, people=2, clips_per_person=1, frames=6, size=64, seed=3, test_people=1,
               n_vertices=2000, progress=False, fps=3.0)
    return root


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    from vfa.animation.model import RGBDAnimator
    from vfa.animation.persist import save_model

    torch.manual_seed(0)
    return save_model(RGBDAnimator("tiny-64"), tmp_path_factory.mktemp("ck") / "tiny.safetensors")


class _Copy(nn.Module):
    """A model of the forward contract: returns the driving frame itself (``"oracle"``) or the
    source (``"source"``), with the identity flow."""

    def __init__(self, what: str, size: int = 64):
        super().__init__()
        self.what = what
        self.config = type("C", (), {"size": size})()
        self.calls = 0

    def forward(self, source, driving):
        from vfa.animation.layers import identity_grid

        self.calls += 1
        assert source.shape[0] == 1 and driving.ndim == 4
        out = driving.clone() if self.what == "oracle" else source.expand_as(driving).clone()
        flow = identity_grid(driving.shape[2], driving.shape[3]).expand(driving.shape[0], -1, -1, -1)
        return {"rgbd": out, "flow": flow}


def test_evaluate_cli_two_checkpoints(world, ckpt, tmp_path, capsys):
    out = tmp_path / "ev"
    rc = main(["evaluate", "--data", str(world), "--checkpoint", str(ckpt), "--checkpoint", str(ckpt),
               "--name", "a", "--name", "b", "--out", str(out), "--no-progress", "--max-frames", "4",
               "--still"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| a |" in printed and "| b |" in printed and "n/m (not measured): LPIPS" in printed
    assert "FID: no FID Inception weights given" in printed
    assert (out / "evaluation.md").read_text().strip() in printed
    from PIL import Image

    sheet = np.asarray(Image.open(out / "evaluation.png"))
    assert sheet.shape == (4 * 64, 4 * 2 * 64, 3)  # driving + 3 rows; 4 frames of color | depth
    rows = list(csv.DictReader((out / "evaluation.csv").open()))
    assert [r["model"] for r in rows] == ["a", "b", "still"]
    assert rows[0]["lpips"] == "" and rows[0]["fid"] == ""  # not measured: no number
    rep = json.loads((out / "evaluation.json").read_text())
    a, b, still = rep["rows"]
    assert still["flow_explained"] == pytest.approx(0, abs=1e-12) and still["frames"] == 4
    assert a["frames"] == 4 and a["depth_frames"] == 4  # one test clip, 4 of its 5 driving frames
    for k in ("l1", "depth_l1", "l_sm", "depth_l1_mm", "flow_epe_px", "flow_explained"):
        assert a[k] is not None and a[k] == pytest.approx(b[k]), k
    assert a["l1"] > 0 and a["flow_epe_px"] > 0
    assert rep["clips"][0]["clip"].startswith("test/") and rep["clips"][0]["ground_truth_flow"]
    # every frame accounted for by the face metrics
    assert a["face_frames"] + a["no_face_driving"] + a["no_face_reconstruction"] == a["frames"]
    assert rep["not_measured"]["lpips"].startswith("no LPIPS weights")


def test_model_agnostic_known_values(world):
    from vfa.data import layout
    from vfa.data.depthnorm import DepthNorm
    from vfa.data.preprocess import to_tensor
    from vfa.evaluation import metrics as M
    from vfa.evaluation.reconstruction import EvalOptions, evaluate_models

    from vfa.evaluation.reconstruction import StillModel

    oracle, source = _Copy("oracle"), _Copy("source")
    rep = evaluate_models({"oracle": oracle, "source": source, "still": StillModel(64)}, world,
                          EvalOptions(batch_size=2, akd_landmarks="mediapipe"), progress=False)
    o, s, still = rep["rows"]
    for k in ("l1", "depth_l1", "l_sm", "flow_epe_px", "akd"):
        assert still[k] == s[k], k
    assert o["frames"] == 5 and oracle.calls == 3  # frames 1..5 in batches of 2
    for k in ("l1", "depth_l1", "l_sm", "depth_l1_mm"):
        assert o[k] == 0, k
    if o["face_frames"]:
        assert o["akd"] == 0 and o["aed"] == 0 and o["csim"] == pytest.approx(1)
    # the source copy against a direct computation from the clip's frames
    ref, = layout.list_clips(world, "test")
    dn = DepthNorm.from_dict(layout.read_meta(ref)["depth_norm"])
    fr = layout.read_frames(ref, range(6))
    x = torch.stack([to_tensor(f.color, f.depth, dn) for f in fr])
    want = M.rgb_l1(x[:1].expand(5, -1, -1, -1), x[1:]).mean()
    assert s["l1"] == pytest.approx(float(want), rel=1e-6)
    want_d = (x[0, 3] - x[1:, 3]).abs().mean()
    assert s["depth_l1"] == pytest.approx(float(want_d), rel=1e-6)
    # identity flow explains no motion by definition; the driving copy changes nothing in it
    assert s["flow_explained"] == pytest.approx(0, abs=1e-12)
    assert o["flow_epe_px"] == pytest.approx(s["flow_epe_px"])


def _weights(tmp_path):
    from safetensors.torch import save_file

    from test_eval_networks import _alex_state, _fid_state, _lin_state
    from vfa.evaluation.lpips import BACKBONES

    save_file(_alex_state(), tmp_path / "alex_bb.safetensors")
    torch.save(_lin_state(BACKBONES["alex"]["channels"]), tmp_path / "alex.pth")
    torch.save(_fid_state(), tmp_path / "inception.pth")
    return ["--lpips-weights", str(tmp_path / "alex.pth"),
            "--lpips-backbone", str(tmp_path / "alex_bb.safetensors")], \
        ["--fid-weights", str(tmp_path / "inception.pth")]


def test_lpips_measured_when_weights_given(world, ckpt, tmp_path, capsys):
    lp, _ = _weights(tmp_path)
    out = tmp_path / "ev"
    rc = main(["evaluate", "--data", str(world), "--checkpoint", str(ckpt), "--out", str(out),
               "--no-progress", "--no-faces", "--still", *lp])
    assert rc == 0
    r, still = json.loads((out / "evaluation.json").read_text())["rows"]
    assert r["lpips"] > 0 and still["lpips"] > 0 and r["akd"] is None and r["fid"] is None
    printed = capsys.readouterr().out
    assert "AKD, AED, CSIM: face metrics turned off" in printed and "LPIPS:" not in printed


def test_fid_measured_when_weights_given(world, ckpt, tmp_path, monkeypatch):
    _, fid = _weights(tmp_path)
    monkeypatch.setenv("VFA_FID_WEIGHTS", fid[1])  # the documented environment variable
    out = tmp_path / "ev"
    assert main(["evaluate", "--data", str(world), "--checkpoint", str(ckpt), "--out", str(out),
                 "--no-progress", "--no-faces"]) == 0
    r, = json.loads((out / "evaluation.json").read_text())["rows"]
    assert r["fid"] > 0 and r["lpips"] is None


def _err(capsys, argv):
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("vfa: error: "), err
    return err[0]


def test_bad_input_one_line_exit_2(world, ckpt, tmp_path, capsys):
    base = ["evaluate", "--no-progress", "--out", str(tmp_path / "o")]
    e = _err(capsys, base + ["--data", str(tmp_path / "missing"), "--checkpoint", str(ckpt)])
    assert "missing: no such file or directory" in e
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no clip to evaluate" in _err(capsys, base + ["--data", str(empty), "--checkpoint", str(ckpt)])
    junk = tmp_path / "junk.safetensors"
    junk.write_text("not a checkpoint")
    e = _err(capsys, base + ["--data", str(world), "--checkpoint", str(junk)])
    assert "junk.safetensors" in e
    e = _err(capsys, base + ["--data", str(world), "--checkpoint", str(tmp_path / "none.pt")])
    assert "none.pt" in e
    e = _err(capsys, base + ["--data", str(world), "--checkpoint", str(ckpt), "--split", "val"])
    assert "no split 'val'" in e
    e = _err(capsys, base + ["--data", str(world), "--checkpoint", str(ckpt), "--lpips-weights", "x.pth"])
    assert "needs both" in e
    afile = tmp_path / "afile"
    afile.write_text("x")
    e = _err(capsys, ["evaluate", "--data", str(world), "--checkpoint", str(ckpt), "--out", str(afile)])
    assert "not a directory" in e
    e = _err(capsys, base + ["--data", str(world), "--checkpoint", str(ckpt), "--checkpoint", str(ckpt)])
    assert "same name" in e
    assert "nothing to evaluate" in _err(capsys, base + ["--data", str(world)])
    assert not (tmp_path / "o").exists()  # nothing half-written


def test_rgbd_folder_and_rgb_video(world, ckpt, tmp_path):
    """The other readers: an RGBD image folder (face found and cropped as for training) and a plain
    RGB video (no depth: the depth columns are not measured, with the reason)."""
    import av
    import cv2

    from vfa.data import layout
    from vfa.evaluation.reconstruction import EvalOptions, evaluate_models
    from vfa.animation.persist import load_pretrained

    ref, = layout.list_clips(world, "test")
    frames = layout.read_frames(ref, range(6))
    folder = tmp_path / "rgbd" / "clip"
    (folder / "color").mkdir(parents=True)
    (folder / "depth").mkdir()
    for i, f in enumerate(frames):  # 4x up: MediaPipe finds the face, as in a wide capture
        c = cv2.resize(f.color, (256, 256), interpolation=cv2.INTER_CUBIC)
        d = cv2.resize(np.round(f.depth * 1000).astype(np.uint16), (256, 256), interpolation=cv2.INTER_NEAREST)
        cv2.imwrite(str(folder / "color" / f"{i:05d}.png"), c[..., ::-1])
        cv2.imwrite(str(folder / "depth" / f"{i:05d}.png"), d)
    video = tmp_path / "rgb" / "clip.mp4"
    video.parent.mkdir()
    with av.open(str(video), "w") as c:
        s = c.add_stream("libx264", rate=3, options={"crf": "10"})
        s.width = s.height = 256
        s.pix_fmt = "yuv444p"
        for f in frames:
            img = cv2.resize(f.color, (256, 256), interpolation=cv2.INTER_CUBIC)
            for pkt in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    model = {"m": load_pretrained(ckpt)}
    rep = evaluate_models(model, tmp_path / "rgbd", EvalOptions(faces=False), progress=False)
    r, = rep["rows"]
    assert rep["clips"][0]["kind"] == "rgbd" and r["frames"] == 5 and r["depth_frames"] == 5
    assert r["l1"] > 0 and r["depth_l1"] > 0 and r["flow_epe_px"] is None
    assert "flow_epe_px" in rep["not_measured"]
    rep = evaluate_models(model, video, EvalOptions(faces=False), progress=False)
    r, = rep["rows"]
    assert rep["clips"][0]["kind"] == "video" and r["frames"] == 5 and r["depth_frames"] == 0
    assert r["l1"] > 0 and r["depth_l1"] is None
    assert rep["not_measured"]["depth_l1"] == "no clip with depth"
