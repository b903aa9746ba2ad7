"""`vfa prepare`: real captures become training clips, seen exactly as `vfa animate` sees them."""

import json
import re
from pathlib import Path

import numpy as np
import pytest


def _rgb_video(path, n=4, size=192, blank_at=()):
    """A plain RGB video of a rendered face (frames in ``blank_at`` are black: no face)."""
    import av

    from vfa.synthetic.world import template_head

    head = template_head("astronaut", 2000)
    cam = head.camera(size, fill=0.5)
    img = head.render(cam).color
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=15)
        s.width, s.height, s.pix_fmt = size, size, "yuv420p"
        for k in range(n):
            frame = np.zeros_like(img) if k in blank_at else img
            for pkt in s.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    return path


def test_rgb_video_becomes_a_layout_clip_as_animate_sees_it(tmp_path):
    from vfa.data import layout
    from vfa.data.datasets import PairDataset
    from vfa.data.prepare import prepare_clip
    from vfa.data.preprocess import ClipPreprocessor
    from vfa.data.rgbd_io import open_rgbd

    video = _rgb_video(tmp_path / "webcam.mp4", n=5, blank_at=(2,))
    r = prepare_clip(video, tmp_path / "world", person="real-a", clip="c000", size=64)
    assert r == {"frames": 4, "frames_without_face": 1, "depth": "estimated", "fps": 15.0}
    ref = layout.ClipRef(tmp_path / "world", "train", "real-a", "c000")
    meta = layout.read_meta(ref)
    assert meta["depth_source"] == "estimated" and meta["n_frames"] == 4 and meta["depth_norm"]
    # frame 0 of the clip is the crop vfa animate makes of the capture's first frame
    stream = open_rgbd(video)
    pre = ClipPreprocessor.for_stream(stream, 64)
    first = next(iter(stream))
    pre.fit(first.color, first.depth)
    color, depth, _ = pre(first.color, first.depth, first.K)
    got = layout.read_frames(ref, [0])[0]
    assert np.abs(got.color.astype(int) - color.astype(int)).mean() < 4  # H.264 in the clip
    face = depth > 0
    assert face.mean() > 0.2 and np.abs(got.depth[face] - depth[face]).max() < 0.0011  # whole mm
    # training reads it as a layout clip, beside another dataset root
    other = tmp_path / "other"
    prepare_clip(video, other, person="real-b", clip="c000", size=64, max_frames=2)
    data = PairDataset([tmp_path / "world", other], size=64, pairs_per_clip=2, augment=False)
    assert [c.kind for c in data.clips] == ["layout", "layout"] and [c.n_frames for c in data.clips] == [4, 2]
    item = data[0]
    assert item["has_depth"].item() and item["source"].shape == (4, 64, 64)


def test_prepare_cli_errors_are_one_line_and_write_nothing(tmp_path, capsys):
    from vfa.cli import main

    blank = _rgb_video(tmp_path / "blank.mp4", n=2, blank_at=(0, 1))
    out = tmp_path / "world"
    assert main(["prepare", str(blank), "--out", str(out)]) == 2
    err = re.split(r"[\r\n]", capsys.readouterr().err.strip())[-1]  # after the progress bar
    assert err.startswith("vfa: error: ") and "blank.mp4" in err and "depth is zero everywhere" in err
    assert not list(out.rglob("*.mp4")) and not list(out.rglob("*.json"))
    assert main(["prepare", str(tmp_path / "missing.mp4"), "--out", str(out)]) == 2
    assert "missing.mp4" in capsys.readouterr().err
    # several captures: a bad one is named, the others are still prepared, and the exit is 2
    good = _rgb_video(tmp_path / "good.mp4", n=2)
    assert main(["prepare", str(blank), str(good), "--out", str(out), "--size", "64"]) == 2
    cap = capsys.readouterr()
    assert "blank.mp4: depth is zero everywhere" in cap.err and "1 of 2 captures not prepared" in cap.err
    assert "good.mp4: 2 frames" in cap.out and (out / "train" / "real-good" / "meta" / "c000.json").is_file()


def test_prepare_cli_writes_and_reports(tmp_path, capsys):
    from vfa.cli import main

    video = _rgb_video(tmp_path / "take 1.mp4", n=3)
    out = tmp_path / "world"
    assert main(["prepare", str(video), "--out", str(out), "--size", "64", "--stride", "2"]) == 0
    line = capsys.readouterr().out
    assert "2 frames (0 without a face left out), depth estimated, 7.5 fps" in line
    meta = json.loads((out / "train" / "real-take_1" / "meta" / "c000.json").read_text())
    assert meta["fps"] == pytest.approx(7.5) and meta["prepared_from"].endswith("take 1.mp4")


def test_prepared_clip_keeps_its_face_mesh_for_the_flow_term(tmp_path):
    """The clip stores MediaPipe's mesh of each written frame; with ``landmark_flows`` the flow
    term gets its flow (a still face: the identity on the face), without it none."""
    from vfa.data import layout
    from vfa.data.datasets import PairDataset
    from vfa.data.prepare import prepare_clip
    from vfa.data.preprocess import detect_face_landmarks
    from vfa.geometry.camera import grid_to_pixel

    video = _rgb_video(tmp_path / "still.mp4", n=4, blank_at=(1,))
    prepare_clip(video, tmp_path / "world", person="real-a", clip="c000", size=64)
    ref = layout.ClipRef(tmp_path / "world", "train", "real-a", "c000")
    with np.load(ref.landmarks_path) as f:
        lm = f["landmarks"]
    assert lm.shape == (3, 468, 3) and lm.dtype == np.float32  # the frame without a face is left out
    first = layout.read_frames(ref, [0])[0]
    np.testing.assert_allclose(lm[0, :, :2], detect_face_landmarks(first.color), atol=1.5)  # H.264
    item = PairDataset(tmp_path / "world", 64, pairs_per_clip=1, flow_targets=True, augment=False,
                       landmark_flows=True)[0]
    m = item["flow_valid"].numpy()
    assert m.mean() > 0.15
    v, u = np.nonzero(m)
    moved = np.linalg.norm(grid_to_pixel(item["flow"].numpy()[v, u].astype(np.float64), 64, 64)
                           - np.stack([u, v], 1), axis=1)
    assert np.median(moved) < 0.5  # MediaPipe's jitter between frames of one still face
    assert not PairDataset(tmp_path / "world", 64, pairs_per_clip=1, flow_targets=True)[0]["flow_valid"].any()


def test_trainer_flow_term_on_prepared_captures(tmp_path):
    """``landmark_flows`` gives a prepared capture (no ground truth) a flow term in training."""
    from vfa.data.prepare import prepare_clip
    from vfa.training.config import TrainConfig
    from vfa.training.trainer import Trainer

    video = _rgb_video(tmp_path / "still.mp4", n=3)
    prepare_clip(video, tmp_path / "world", person="real-a", clip="c000", size=64)
    logs = {}
    for on in (False, True):
        cfg = TrainConfig.of(model="tiny-64", data=str(tmp_path / "world"), steps=1, batch_size=2,
                             lambda_flow=2.0, landmark_flows=on, lambda_vgg=0.0, log_every=1,
                             image_every=0, pairs_per_clip=2)
        res = Trainer(cfg, out_dir=tmp_path / f"runs{on}").run()
        lines = (Path(res["run_dir"]) / "log.jsonl").read_text().splitlines()
        logs[on] = [json.loads(line) for line in lines if "loss/flow" in line]
    assert float(logs[True][-1]["loss/flow"]) > 0  # the still face's flow, against the network's
    assert not logs[False] or float(logs[False][-1]["loss/flow"]) == 0
