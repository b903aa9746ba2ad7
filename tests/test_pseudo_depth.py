"""Estimated depth for plain RGB video: MediaPipe's face mesh lifted to metres and rendered."""

import numpy as np
import pytest

from vfa.data import pseudo_depth as pd
from vfa.synthetic.template import face_template


def _camera_face(z0=0.6, f=500.0, W=320, H=320):
    """The astronaut template placed ``z0`` m in front of a camera (x right, y down), its
    pixels, and MediaPipe-style landmarks: pixels, z in pixels relative to the face."""
    t = face_template("astronaut")
    V = t.vertices * [1, -1, -1]  # head frame (y up, z out) -> camera frame (y down, z forward)
    V = V - V.mean(0) + [0, 0, z0]
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    uv = V[:, :2] / V[:, 2:] * f + [W / 2, H / 2]
    width_px = np.linalg.norm(uv[454] - uv[234])
    s = np.linalg.norm(V[454] - V[234]) / width_px  # metres per pixel at the face
    lm = np.concatenate([uv, ((V[:, 2] - V[:, 2].mean()) / s)[:, None]], axis=1)
    return V, lm, K, (W, H)


def test_landmarks_lift_back_to_the_face():
    """With the true face width, lifting recovers the face in metres to within a few mm
    (the remaining error is MediaPipe-style z being measured at the face's mean depth)."""
    V, lm, K, _ = _camera_face()
    width = float(np.linalg.norm(V[454] - V[234]))
    P = pd.landmarks_to_camera(lm, K, face_width_m=width)
    err = np.linalg.norm(P - V, axis=1)
    assert err.mean() < 0.003 and err.max() < 0.008
    # a wrong width scales the face and its distance together: same pixels, same relief shape
    P2 = pd.landmarks_to_camera(lm, K, face_width_m=2 * width)
    assert np.allclose(P2[:, :2] / P2[:, 2:], P[:, :2] / P[:, 2:], atol=1e-9)
    assert P2[:, 2].mean() == pytest.approx(2 * P[:, 2].mean(), rel=1e-6)
    with pytest.raises(ValueError, match="no width"):
        pd.landmarks_to_camera(np.zeros((478, 3)), K)


def test_face_depth_renders_the_mesh_with_closed_openings():
    V, lm, K, size = _camera_face()
    width = float(np.linalg.norm(V[454] - V[234]))
    d = pd.face_depth(lm, K, size, face_width_m=width)
    P = pd.landmarks_to_camera(lm, K, face_width_m=width)
    assert d.shape == (size[1], size[0]) and d.dtype == np.float32
    assert d[0, 0] == 0 and d[-1, -1] == 0  # off the face
    nose = np.round(lm[1, :2]).astype(int)
    assert d[nose[1], nose[0]] == pytest.approx(P[1, 2], abs=0.003)
    t = face_template("astronaut")
    for loop in (t.mouth, t.eye_right, t.eye_left):  # the openings are closed, behind the rim
        c = np.round(lm[loop, :2].mean(0)).astype(int)
        assert d[c[1], c[0]] > P[loop, 2].min() - 0.001
    fg = d > 0
    ys, xs = np.nonzero(fg)
    assert xs.min() >= lm[:468, 0].min() - 2 and xs.max() <= lm[:468, 0].max() + 2


def test_face_depth_off_image_is_empty():
    V, lm, K, size = _camera_face()
    lm = lm.copy()
    lm[:, 0] += 5000  # the whole face right of the image
    assert not pd.face_depth(lm, K, size).any()


def test_rgb_video_stream_estimates_depth(tmp_path):
    """An .mp4 with no depth beside it opens as an RGB video whose frames carry estimated depth
    on the face, flagged as estimated."""
    import av

    from vfa.data.rgbd_io import open_rgbd
    from vfa.synthetic.world import template_head

    head = template_head("astronaut", 2000)
    cam = head.camera(192, fill=0.5)
    path = tmp_path / "webcam.mp4"
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=15)
        s.width, s.height, s.pix_fmt = 192, 192, "yuv420p"
        for _ in range(3):
            img = head.render(cam).color
            for pkt in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    stream = open_rgbd(path)
    assert stream.depth_estimated and "estimated" in stream.format_name
    assert stream.size == (192, 192) and stream.fps == 15
    frames = list(stream)
    assert len(frames) == 3
    true = head.render(cam).depth
    est = frames[0].depth
    both = (est > 0) & (true > 0)
    assert both.sum() > 0.6 * (true > 0).sum()  # the estimate covers most of the face
    assert (est[true == 0] > 0).mean() < 0.2
    # relief: depth differences over the face agree with the truth to within ~1 cm
    rel = (est[both] - np.median(est[both])) - (true[both] - np.median(true[both]))
    assert np.abs(rel).mean() < 0.01


def test_animate_crop_scale_is_range_checked(capsys):
    from vfa.cli import main

    with pytest.raises(SystemExit) as e:
        main(["animate", "--avatar", "a.obj", "--driving", "d.mp4", "--out", "o", "--crop-scale", "9"])
    assert e.value.code == 2 and "must be between 1 and 4" in capsys.readouterr().err
