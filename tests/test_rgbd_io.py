"""Driving-video readers: the real Azure Kinect recording (skipped when absent), synthetic
Azure Kinect / Record3D / folder / clip inputs built here in the real formats, and every
user-facing error."""

from __future__ import annotations

import dataclasses
import io
import json
import struct
import tracemalloc
import zipfile
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from vfa.data import layout
from vfa.data.readers import azure_kinect as ak
from vfa.data.readers import record3d
from vfa.data.readers.matroska import read_attachments
from vfa.data.rgbd_io import MAX_LEADING_EMPTY, RGBDStream, open_rgbd
from vfa.errors import InputError

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "azure-kinect"
REAL_MKV = REAL / "recording.mkv"
needs_real = pytest.mark.skipif(not REAL_MKV.is_file(), reason="real Azure Kinect recording absent")


# ------------------------------------------------------------------------------------------
# synthetic Azure Kinect recordings, in the real container format


def calibration_dict(tilt_deg=5.0, baseline_m=0.032):
    """A calibration.json like the device's: normalised Brown-Conrady parameters, Rt from
    the depth camera (identity) into the color camera."""
    a = np.radians(tilt_deg)
    R = np.array([[1, 0, 0], [0, np.cos(a), np.sin(a)], [0, -np.sin(a), np.cos(a)]])

    def cam(loc, purpose, params, w, h, R, t, radius):
        return {"Intrinsics": {"ModelParameterCount": 14, "ModelParameters": params,
                               "ModelType": "CALIBRATION_LensDistortionModelBrownConrady"},
                "Location": loc, "Purpose": purpose, "MetricRadius": radius,
                "Rt": {"Rotation": list(np.ravel(R)), "Translation": list(t)},
                "SensorHeight": h, "SensorWidth": w}

    depth = cam("CALIBRATION_CameraLocationD0", "CALIBRATION_CameraPurposeDepth",
                [0.51, 0.515, 0.49, 0.49, 0.5, -0.02, -0.003, 0.85, 0.08, -0.01, 0, 0, -7e-5, 2e-5],
                1024, 1024, np.eye(3), [0, 0, 0], 1.74)
    color = cam("CALIBRATION_CameraLocationPV0", "CALIBRATION_CameraPurposePhotoVideo",
                [0.5, 0.505, 0.478, 0.637, 0.33, -2.49, 1.45, 0.21, -2.3, 1.38, 0, 0, -1.3e-4,
                 -1.6e-4], 4096, 3072, R, [-baseline_m, -0.002, 0.004], 0)
    return {"CalibrationInformation": {"Cameras": [depth, color]}}


def make_k4a_mkv(path, colors, depths, calib=None, depth_mode="NFOV_2X2BINNED",
                 color_mode="MJPG_720P", tags=True, attach=True, fps=30, skip_depth=()):
    """Write an Azure Kinect style .mkv: MJPEG color + b16g (big-endian) depth tracks with
    K4A tags and a calibration.json attachment. ``skip_depth``: captures without depth."""
    import av

    dh, dw = depths[0].shape
    ch, cw = colors[0].shape[:2]
    c = av.open(str(path), "w", format="matroska", options={"allow_raw_vfw": "1"})
    cs = c.add_stream("mjpeg", rate=Fraction(fps))
    cs.width, cs.height, cs.pix_fmt = cw, ch, "yuvj422p"
    ds = c.add_stream("rawvideo", rate=Fraction(fps))
    ds.width, ds.height, ds.pix_fmt = dw, dh, "gray16be"
    if tags:
        cs.metadata.update({"K4A_COLOR_TRACK": "1", "K4A_COLOR_MODE": color_mode})
        ds.metadata.update({"K4A_DEPTH_TRACK": "2", "K4A_DEPTH_MODE": depth_mode})
    if attach:
        c.add_attachment("calibration.json", "application/octet-stream",
                         json.dumps(calib or calibration_dict()).encode())
    for i, (rgb, mm) in enumerate(zip(colors, depths)):
        f = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        f.pts = i
        for p in cs.encode(f):
            c.mux(p)
        if i in skip_depth:
            continue
        f = av.VideoFrame.from_ndarray(mm.astype(np.uint16), format="gray16be")
        f.pts = i
        for p in ds.encode(f):
            c.mux(p)
    for s in (cs, ds):
        for p in s.encode():
            c.mux(p)
    c.close()
    # ffmpeg writes the raw track's BITMAPINFOHEADER with compression 0; set the FourCC the
    # Azure Kinect recorder writes ('b16g'), as in a real recording.
    data = bytearray(Path(path).read_bytes())
    i = data.find(struct.pack("<Ii", 40, dw))
    assert i > 0
    data[i + 16:i + 20] = b"b16g"
    Path(path).write_bytes(bytes(data))


def _scene(n=4, mode="NFOV_2X2BINNED"):
    (dw, dh) = ak.DEPTH_MODES[mode][2]
    depths, colors = [], []
    for i in range(n):
        mm = np.full((dh, dw), 1000, np.uint16)
        mm[100:180, 120:200] = 600 + 10 * i  # a near square
        depths.append(mm)
        rgb = np.zeros((720, 1280, 3), np.uint8)
        rgb[..., 0] = (40 * i) % 256
        rgb[200:400, 300:700] = 200
        colors.append(rgb)
    return colors, depths


@pytest.fixture(scope="module")
def k4a_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("k4a") / "synthetic.mkv"
    colors, depths = _scene(6)
    make_k4a_mkv(path, colors, depths)
    return path, colors, depths


# ------------------------------------------------------------------------------------------
# the real recording


@needs_real
def test_real_azure_tracks_modes_and_calibration():
    s = open_rgbd(REAL_MKV)
    assert isinstance(s, ak.AzureKinectStream)
    assert s.depth_mode == "NFOV_UNBINNED" and s.color_mode == "MJPG_720P"
    assert s.size == (1280, 720) and s.fps == 5
    d, c = s.calibration.depth, s.calibration.color
    # calibration.json: depth cx,cy,fx,fy = .51297,.51692,.49278,.49290 of 1024 px, crop (192,180)
    assert (d.width, d.height) == (640, 576)
    assert d.fx == pytest.approx(0.4927808940410614 * 1024, abs=1e-3)
    assert d.cx == pytest.approx(0.51296979188919067 * 1024 - 192 - 0.5, abs=1e-3)
    assert d.cy == pytest.approx(0.51692354679107666 * 1024 - 180 - 0.5, abs=1e-3)
    assert d.k[0] == pytest.approx(0.54793977737426758)
    assert d.p2 == pytest.approx(-7.2104157879948616e-5)  # stored as ..., p2, p1
    assert d.p1 == pytest.approx(2.0557534298859537e-5)
    # color: 4096x3072 sensor, 720P = binned 1280x960 cropped by 120 rows
    assert c.fx == pytest.approx(0.47796511650085449 * 1280, abs=1e-3)
    assert c.cy == pytest.approx(0.50661760568618774 * 960 - 120 - 0.5, abs=1e-3)
    np.testing.assert_allclose(s.K, c.K)
    np.testing.assert_allclose(s.calibration.t, [-0.032083429, -0.0022053730, 0.0038836927],
                               atol=1e-8)
    assert s.calibration.R[1, 2] == pytest.approx(0.0861603245139122)
    np.testing.assert_allclose(s.calibration.R @ s.calibration.R.T, np.eye(3), atol=1e-6)


@needs_real
def test_real_azure_depth_is_big_endian_millimetres():
    import av

    with av.open(str(REAL_MKV)) as c:
        stream = next(s for s in c.streams if "K4A_DEPTH_TRACK" in s.metadata)
        assert stream.codec_context.codec_tag == "b16g"
        raw = next(bytes(p) for p in c.demux(stream) if p.size)
        c.seek(0)
        pyav = next(c.decode(stream)).to_ndarray()
    be = ak.decode_depth_b16g(raw, 640, 576)
    le = np.frombuffer(raw, "<u2").reshape(576, 640)
    np.testing.assert_array_equal(be, pyav)  # FFmpeg also reads b16g as gray16be

    def roughness(x):
        both = (x[:, 1:] > 0) & (x[:, :-1] > 0)
        return np.median(np.abs(np.diff(x.astype(np.int64), axis=1))[both])

    assert roughness(be) <= 2 and roughness(le) >= 100  # BE: a smooth surface, LE: byte noise
    valid = be[be > 0]
    assert 0.4 < valid.size / be.size < 0.95
    assert 1000 < np.median(valid) < 2000  # a desk scene 1-2 m away, in millimetres
    assert be.max() < 10000


@needs_real
def test_real_azure_calibration_attachment():
    import av

    ours = read_attachments(REAL_MKV)
    assert set(ours) == {"calibration.json"}
    with av.open(str(REAL_MKV)) as c:
        att = next(s for s in c.streams if s.type == "attachment")
        if hasattr(att, "data"):
            assert att.data == ours["calibration.json"]
    shared = json.loads((REAL / "calibration.json").read_text())
    assert json.loads(ours["calibration.json"]) == shared


@needs_real
def test_real_azure_unproject_inverts_projection():
    s = open_rgbd(REAL_MKV)
    for cam in (s.calibration.depth, s.calibration.color):
        v, u = np.mgrid[0:cam.height:7, 0:cam.width:7].astype(np.float64)
        x, y, ok = cam.unproject(u, v)
        assert ok.mean() > 0.95
        pu, pv, pok = cam.project(np.stack([x, y, np.ones_like(x)], -1))
        err = np.hypot(pu - u, pv - v)[ok & pok]
        assert err.max() < 1e-3


def _edge_alignment(color, depth, max_shift=6):
    """Mean color-gradient strength on depth discontinuities, per (dx, dy) shift."""
    from scipy import ndimage

    g = ndimage.generic_gradient_magnitude(color.astype(float).mean(-1), ndimage.sobel)
    e = ndimage.generic_gradient_magnitude(depth.astype(float), ndimage.sobel) > 0.4
    e &= ndimage.binary_erosion(depth > 0, iterations=3)
    ys, xs = np.nonzero(e)
    scores = {}
    for dy in range(-max_shift, max_shift + 1):
        for dx in range(-max_shift, max_shift + 1):
            yy = np.clip(ys + dy, 0, g.shape[0] - 1)
            xx = np.clip(xs + dx, 0, g.shape[1] - 1)
            scores[(dx, dy)] = g[yy, xx].mean()
    return scores


@needs_real
def test_real_azure_registration_aligns_depth_edges_with_color_edges():
    import av

    s = open_rgbd(REAL_MKV)
    frames = list(s)
    assert len(frames) == 1 and s.dropped == 0  # the recording holds one capture
    f = frames[0]
    assert f.color.shape == (720, 1280, 3) and f.depth.shape == (720, 1280)
    assert f.depth.dtype == np.float32 and 0.4 < (f.depth > 0).mean() < 0.8
    scores = _edge_alignment(f.color, f.depth)
    best = max(scores, key=scores.get)
    assert max(abs(best[0]), abs(best[1])) <= 1, best  # aligned to within a pixel
    # the same depth registered with the extrinsics inverted lands elsewhere
    with av.open(str(REAL_MKV)) as c:
        raw = next(bytes(p) for p in c.demux(c.streams[1]) if p.size)
    cal = s.calibration
    wrong = dataclasses.replace(cal, R=cal.R.T, t=-cal.R.T @ cal.t)
    bad = _edge_alignment(f.color, ak.DepthRegistration(wrong)(ak.decode_depth_b16g(raw, 640, 576)))
    assert max(bad.values()) < 0.6 * scores[best]


@needs_real
def test_real_azure_cut_before_its_first_capture(tmp_path):
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(REAL_MKV.read_bytes()[:80_000])  # header + calibration, no capture
    with pytest.raises(InputError, match="no readable frames"):
        list(open_rgbd(cut))


# ------------------------------------------------------------------------------------------
# synthetic Azure Kinect recordings


def test_k4a_registration_of_a_plane_matches_geometry():
    calib = ak.AzureCalibration.from_json(calibration_dict(), "NFOV_2X2BINNED", "720P")
    reg = ak.DepthRegistration(calib)
    d = calib.depth
    mm = np.full((d.height, d.width), 1000, np.uint16)
    out = reg(mm)
    c = calib.color
    # analytic: the plane z_depth = 1 m seen from the pinhole color camera
    v, u = np.mgrid[0:c.height, 0:c.width].astype(np.float64)
    r = np.stack([(u - c.cx) / c.fx, (v - c.cy) / c.fy, np.ones_like(u)], -1)
    Rt_t = calib.R.T @ calib.t
    s = (1.0 + Rt_t[2]) / (r @ calib.R)[..., 2]  # (R^T (s r - t))_z = 1
    valid = out > 0
    assert valid.mean() > 0.5
    from scipy import ndimage

    interior = ndimage.binary_erosion(valid, iterations=2)
    np.testing.assert_allclose(out[interior], s[interior], atol=1.0e-3)
    # (almost) no holes inside the covered area although depth has 2.4x fewer pixels per
    # axis, and more towards the edges of the wide-angle depth lens
    assert reg.footprint.min() == 3  # ceil(color fx 612 / binned depth fx 251) at the centre
    assert reg.splat > 3
    assert (ndimage.binary_fill_holes(valid) & ~valid).sum() < 1e-3 * valid.sum()


def test_k4a_near_square_lands_where_its_points_project():
    calib = ak.AzureCalibration.from_json(calibration_dict(), "NFOV_2X2BINNED", "720P")
    reg = ak.DepthRegistration(calib)
    d = calib.depth
    mm = np.full((d.height, d.width), 1000, np.uint16)
    mm[100:180, 120:200] = 600
    out = reg(mm)
    near = np.abs(out - 0.6) < 0.05
    # expected centre: unproject the square's centre pixel, move to color, project with K
    x, y, _ = d.unproject(np.array(159.5), np.array(139.5))
    X = np.array([x * 0.6, y * 0.6, 0.6]) @ calib.R.T + calib.t
    u, v, _ = calib.color.project(X, distort=False)
    ys, xs = np.nonzero(near)
    assert abs(xs.mean() - u) < 2.0 and abs(ys.mean() - v) < 2.0
    assert near.sum() > 0.8 * 80 * 80 * (calib.color.fx / d.fx) ** 2


def test_k4a_stream_reads_all_captures(k4a_file):
    path, colors, depths = k4a_file
    s = open_rgbd(path)
    assert s.fps == 30 and s.size == (1280, 720) and s.depth_mode == "NFOV_2X2BINNED"
    with pytest.raises(TypeError):
        len(s)
    frames = list(s)
    assert [f.index for f in frames] == list(range(6))
    np.testing.assert_allclose([f.time_s for f in frames], np.arange(6) / 30, atol=2e-3)
    for f, rgb in zip(frames, colors):
        # undistorted color: the centre is barely moved, MJPEG is lossy
        assert abs(int(f.color[360, 640, 0]) - int(rgb[360, 640, 0])) <= 12
        near = f.depth[(f.depth > 0.5) & (f.depth < 0.7)]
        assert near.size > 1000
    assert np.median(frames[3].depth[(frames[3].depth > 0) & (frames[3].depth < 0.8)]) == \
        pytest.approx(0.63, abs=0.01)
    # undistort=False keeps the raw color image
    raw = next(iter(open_rgbd(path, undistort=False)))
    assert np.abs(raw.color.astype(int) - colors[0]).mean() < 3


def test_k4a_streaming_memory_is_flat(tmp_path):
    peaks = []
    for n in (3, 12):
        colors, depths = _scene(n)
        path = tmp_path / f"m{n}.mkv"
        make_k4a_mkv(path, colors, depths)
        del colors, depths
        s = open_rgbd(path)
        tracemalloc.start()
        count = sum(1 for _ in s)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        assert count == n
    assert peaks[1] < 1.3 * peaks[0]


def test_k4a_capture_without_depth_is_dropped(tmp_path):
    colors, depths = _scene(5)
    path = tmp_path / "drop.mkv"
    make_k4a_mkv(path, colors, depths, skip_depth={2})
    s = open_rgbd(path)
    frames = list(s)
    assert len(frames) == 4 and s.dropped == 1
    np.testing.assert_allclose([f.time_s for f in frames], np.array([0, 1, 3, 4]) / 30, atol=2e-3)


def test_k4a_truncated_stops_at_last_good_frame(tmp_path):
    colors, depths = _scene(12)
    path = tmp_path / "full.mkv"
    make_k4a_mkv(path, colors, depths)
    data = path.read_bytes()
    for frac in (0.5, 0.83):
        cut = tmp_path / "cut.mkv"
        cut.write_bytes(data[: int(len(data) * frac)])
        with pytest.warns(UserWarning, match="corrupt or truncated"):
            frames = list(open_rgbd(cut))
        assert 0 < len(frames) < 12
        for f in frames:  # what was read is right
            assert f.depth[(f.depth > 0) & (f.depth < 0.8)].size > 1000


def test_k4a_bad_inputs(tmp_path):
    colors, depths = _scene(1)
    notk4a = tmp_path / "plain.mkv"
    make_k4a_mkv(notk4a, colors, depths, tags=False)
    with pytest.raises(InputError, match="no track tagged K4A_COLOR_TRACK and K4A_DEPTH_TRACK"):
        open_rgbd(notk4a)
    nocal = tmp_path / "nocal.mkv"
    make_k4a_mkv(nocal, colors, depths, attach=False)
    with pytest.raises(InputError, match="no calibration.json attachment") as e:
        open_rgbd(nocal)
    assert str(nocal) in str(e.value) and "\n" not in str(e.value)
    wrongmode = tmp_path / "wrongmode.mkv"
    make_k4a_mkv(wrongmode, colors, depths, depth_mode="NFOV_UNBINNED")
    with pytest.raises(InputError, match="does not match depth mode"):
        open_rgbd(wrongmode)
    text = tmp_path / "notes.mkv"
    text.write_text("hello, not a video\n")
    with pytest.raises(InputError, match="not a readable Matroska file"):
        open_rgbd(text)
    badcal = tmp_path / "badcal.mkv"
    make_k4a_mkv(badcal, colors, depths, calib={"CalibrationInformation": {"Cameras": []}})
    with pytest.raises(InputError, match="unreadable Azure Kinect calibration"):
        open_rgbd(badcal)


def test_k4a_all_zero_depth_is_an_input_error(tmp_path):
    colors, depths = _scene(3)
    path = tmp_path / "zero.mkv"
    make_k4a_mkv(path, colors, [np.zeros_like(d) for d in depths])
    with pytest.raises(InputError, match="depth is zero everywhere"):
        list(open_rgbd(path))


def test_calibration_mode_tables_and_legacy_16_9():
    cal = calibration_dict()
    for mode, (_, _, out) in ak.DEPTH_MODES.items():
        c = ak.AzureCalibration.from_json(cal, mode, "1080P")
        assert (c.depth.width, c.depth.height) == out
        assert (c.color.width, c.color.height) == (1920, 1080)
    # a legacy 16:9 color calibration gives the same 720P camera as its 4:3 equivalent
    legacy = json.loads(json.dumps(cal))
    cam = legacy["CalibrationInformation"]["Cameras"][1]
    p = cam["Intrinsics"]["ModelParameters"]
    p[1] = (p[1] * 3072 - 384) / 2304
    p[3] = p[3] * 3072 / 2304
    cam["SensorHeight"] = 2304
    a = ak.AzureCalibration.from_json(cal, "WFOV_UNBINNED", "720P").color
    b = ak.AzureCalibration.from_json(legacy, "WFOV_UNBINNED", "720P").color
    assert (a.fx, a.fy, a.cx, a.cy) == pytest.approx((b.fx, b.fy, b.cx, b.cy))
    with pytest.raises(InputError, match="unsupported Azure Kinect depth mode"):
        ak.AzureCalibration.from_json(cal, "NOPE", "720P")
    with pytest.raises(InputError, match="unsupported lens model"):
        bad = json.loads(json.dumps(cal))
        bad["CalibrationInformation"]["Cameras"][0]["Intrinsics"]["ModelType"] = "Theta"
        ak.AzureCalibration.from_json(bad, "NFOV_UNBINNED", "720P")


# ------------------------------------------------------------------------------------------
# EBML attachments parser


def _vint(n, length=None):
    length = length or next(k for k in range(1, 9) if n < (1 << (7 * k)) - 1)
    return ((1 << (7 * length)) | n).to_bytes(length, "big")


def _el(eid: int, payload: bytes, unknown=False) -> bytes:
    size = b"\x01\xff\xff\xff\xff\xff\xff\xff" if unknown else _vint(len(payload))
    return eid.to_bytes((eid.bit_length() + 7) // 8, "big") + size + payload


def test_ebml_attachments_parser(tmp_path):
    att = _el(0x61A7, _el(0x466E, b"calibration.json") + _el(0x4660, b"application/json")
              + _el(0x465C, b'{"a": 1}'))
    att2 = _el(0x61A7, _el(0x466E, b"other.bin") + _el(0x465C, bytes(range(256)) * 3))
    seg = (_el(0x114D9B74, b"\x00" * 10) + _el(0x1941A469, att + att2)
           + _el(0x1F43B675, b"\x00" * 50))
    head = _el(0x1A45DFA3, _el(0x4282, b"matroska"))
    p = tmp_path / "a.mkv"
    p.write_bytes(head + _el(0x18538067, seg))
    assert read_attachments(p) == {"calibration.json": b'{"a": 1}',
                                   "other.bin": bytes(range(256)) * 3}
    # a live-written file: Segment and Cluster of unknown size
    p.write_bytes(head + _el(0x18538067, _el(0x1941A469, att) + _el(0x1F43B675, b"\0" * 9,
                                                                     unknown=True), unknown=True))
    assert read_attachments(p) == {"calibration.json": b'{"a": 1}'}
    # cut inside the attachment's data
    full = head + _el(0x18538067, _el(0x1941A469, att2))
    p.write_bytes(full[:-100])
    with pytest.raises(InputError, match="attachment is truncated"):
        read_attachments(p)
    p.write_bytes(b"RIFF....WAVEfmt ")
    with pytest.raises(InputError, match="not a Matroska/EBML file"):
        read_attachments(p)


def test_ebml_parser_agrees_with_pyav_on_written_file(k4a_file):
    import av

    path, _, _ = k4a_file
    ours = read_attachments(path)
    assert json.loads(ours["calibration.json"]) == calibration_dict()
    with av.open(str(path)) as c:
        att = next(s for s in c.streams if s.type == "attachment")
        if hasattr(att, "data"):
            assert att.data == ours["calibration.json"]


# ------------------------------------------------------------------------------------------
# Record3D


def _jpeg(rgb):
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def make_r3d(path, n=3, compress=True, conf=True, w=64, h=48, dw=32, dh=24, timestamps=True,
             drop_depth=None):
    if compress:
        import lzfse
    K = np.array([[50.0, 0, 31.5], [0, 51.0, 23.5], [0, 0, 1]])
    meta = {"w": w, "h": h, "dw": dw, "dh": dh, "fps": 60, "K": list(K.T.ravel()),
            "cameraType": 0, "poses": [[0, 0, 0, 1, 0, 0, 0]] * n}
    if timestamps:
        meta["frameTimestamps"] = [100.0 + i / 60 for i in range(n)]
    depths = []
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("metadata", json.dumps(meta))
        for i in range(n):
            rgb = np.zeros((h, w, 3), np.uint8)
            rgb[:, :, 1] = 100 + 20 * i
            zf.writestr(f"rgbd/{i}.jpg", _jpeg(rgb))
            d = np.full((dh, dw), 0.4 + 0.01 * i, np.float32)
            d[0, 0] = np.nan
            depths.append(d)
            c = np.full((dh, dw), 2, np.uint8)
            c[5, 5] = 0
            if drop_depth != i:
                blob = d.tobytes()
                zf.writestr(f"rgbd/{i}.depth", lzfse.compress(blob) if compress else blob)
            if conf:
                blob = c.tobytes()
                zf.writestr(f"rgbd/{i}.conf", lzfse.compress(blob) if compress else blob)
    return K, depths


try:
    import lzfse  # noqa: F401

    HAVE_LZFSE = True
except ImportError:
    HAVE_LZFSE = False
needs_lzfse = pytest.mark.skipif(not HAVE_LZFSE, reason="lzfse not installed")


@pytest.mark.parametrize("compress", [pytest.param(True, marks=needs_lzfse), False])
def test_record3d_round_trip(tmp_path, compress):
    p = tmp_path / "cap.r3d"
    K, depths = make_r3d(p, compress=compress)
    s = open_rgbd(p)
    assert isinstance(s, record3d.Record3DStream)
    assert s.fps == 60 and s.size == (64, 48) and len(s) == 3
    np.testing.assert_allclose(s.K, K)  # metadata K is column-major
    frames = list(s)
    assert len(frames) == 3
    for i, f in enumerate(frames):
        assert f.depth.shape == (48, 64)
        assert f.depth[0, 0] == 0 and f.depth[1, 1] == 0  # NaN -> 0 (upsampled 2x2 block)
        assert f.depth[10, 10] == 0  # confidence 0 at depth pixel (5, 5)
        assert f.depth[20, 30] == pytest.approx(0.4 + 0.01 * i)
        assert abs(int(f.color[20, 30, 1]) - (100 + 20 * i)) <= 3
        assert f.time_s == pytest.approx(i / 60)
    keep_all = list(open_rgbd(p, min_confidence=0))
    assert keep_all[0].depth[10, 10] > 0


@needs_lzfse
def test_record3d_without_lzfse_reads_raw_and_explains_compressed(tmp_path, monkeypatch):
    monkeypatch.setattr(record3d, "_lzfse", lambda: None)
    raw = tmp_path / "raw.r3d"
    make_r3d(raw, compress=False)
    assert len(list(open_rgbd(raw))) == 3
    packed = tmp_path / "packed.r3d"
    make_r3d(packed, compress=True)
    with pytest.raises(InputError, match=r"LZFSE-compressed; install the 'lzfse' package"):
        list(open_rgbd(packed))


@needs_lzfse
def test_record3d_bad_inputs(tmp_path):
    p = tmp_path / "x.r3d"
    p.write_bytes(b"definitely not a zip")
    with pytest.raises(InputError, match="not a readable Record3D file"):
        open_rgbd(p)
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("rgbd/0.jpg", b"")
    with pytest.raises(InputError, match="no 'metadata' entry"):
        open_rgbd(p)
    make_r3d(p, drop_depth=1)
    with pytest.raises(InputError, match="3 color images but 2 depth maps"):
        open_rgbd(p)
    # a corrupt depth entry part-way: stop at the last good frame
    make_r3d(p, n=4, compress=True)
    with zipfile.ZipFile(p) as zf:
        entries = {n: zf.read(n) for n in zf.namelist()}
    entries["rgbd/2.depth"] = b"\x00garbage" * 3
    with zipfile.ZipFile(p, "w") as zf:
        for n, b in entries.items():
            zf.writestr(n, b)
    with pytest.warns(UserWarning, match="corrupt or truncated after 2 frames"):
        assert len(list(open_rgbd(p))) == 2


# ------------------------------------------------------------------------------------------
# image folders


def _write_folder(root, n=4, color_dir="rgb", depth_ext=".png", units_per_m=1000.0,
                  stems=None, meta=None, depth_stems=None):
    import cv2

    (root / color_dir).mkdir(parents=True)
    (root / "depth").mkdir()
    stems = stems or [f"{i:04d}" for i in range(n)]
    depth_stems = depth_stems or stems
    truth = []
    for i, st in enumerate(stems):
        rgb = np.zeros((24, 32, 3), np.uint8)
        rgb[..., 2] = 10 * i
        rgb[4:8, 4:8] = (255, 0, 0)
        cv2.imwrite(str(root / color_dir / f"{st}.png"), rgb[..., ::-1])
    for i, st in enumerate(depth_stems):
        z = np.full((24, 32), 0.5 + 0.1 * i, np.float32)
        z[0] = 0
        truth.append(z)
        if depth_ext == ".exr":
            import os

            os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")
            cv2.imwrite(str(root / "depth" / f"{st}.exr"), z)
        else:
            units = np.rint(z * units_per_m).astype(np.uint16)
            cv2.imwrite(str(root / "depth" / f"{st}.png"), units)
    if meta is not None:
        (root / "meta.json").write_text(json.dumps(meta))
    return truth


def test_folder_png_millimetres_with_meta(tmp_path):
    K = [[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]
    truth = _write_folder(tmp_path, meta={"K": K, "fps": 15})
    s = open_rgbd(tmp_path)
    assert s.fps == 15 and s.size == (32, 24) and len(s) == 4 and s.depth_scale_m == 0.001
    frames = list(s)
    for i, f in enumerate(frames):
        np.testing.assert_allclose(f.depth, truth[i], atol=1e-6)
        assert tuple(f.color[5, 5]) == (255, 0, 0) and f.color[20, 20, 2] == 10 * i
        np.testing.assert_array_equal(f.K, K)
        assert f.time_s == pytest.approx(i / 15)


def test_folder_tum_scale_option_detection_and_association(tmp_path):
    a = tmp_path / "a"
    truth = _write_folder(a, color_dir="color", units_per_m=5000,
                          meta={"fx": 30, "fy": 30, "cx": 16, "cy": 12})
    first = next(iter(open_rgbd(a, depth_units_per_m=5000)))
    np.testing.assert_allclose(first.depth, truth[0], atol=1e-6)
    assert open_rgbd(a).depth_scale_m == 0.001  # without the option: mm
    # a TUM folder (rgb.txt, depth.txt; timestamp names; unequal counts): 1/5000 and
    # association with the nearest depth image within 20 ms
    b = tmp_path / "b"
    stems = ["1305031102.175304", "1305031102.211214", "1305031102.243211", "1305031102.275326"]
    dst = ["1305031102.160407", "1305031102.215330", "1305031102.250000", "1305031102.290000",
           "1305031103.500000"]
    truth = _write_folder(b, stems=stems, depth_stems=dst, units_per_m=5000,
                          meta={"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5})
    (b / "rgb.txt").write_text("# color\n")
    (b / "depth.txt").write_text("# depth\n")
    s = open_rgbd(b)
    assert s.depth_scale_m == pytest.approx(1 / 5000) and len(s) == 4
    frames = list(s)
    for f, k in zip(frames, [0, 1, 2, 3]):  # 15, 4, 7, 15 ms apart; the last depth unused
        np.testing.assert_allclose(f.depth, truth[k], atol=1e-6)
    np.testing.assert_allclose([f.time_s for f in frames],
                               [0, 0.03591, 0.067907, 0.100022], atol=1e-5)
    # one color image without depth near it is dropped
    c = tmp_path / "c"
    _write_folder(c, stems=stems, depth_stems=dst[:2] + ["1305031102.400000"] + dst[3:],
                  meta={"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5})
    assert len(open_rgbd(c)) == 3


def test_folder_exr_metres(tmp_path):
    truth = _write_folder(tmp_path, depth_ext=".exr", meta={"fx": 30, "fy": 30, "cx": 16, "cy": 12})
    s = open_rgbd(tmp_path)
    assert s.depth_scale_m == 1.0
    for f, z in zip(s, truth):
        np.testing.assert_array_equal(f.depth, z)


def test_folder_bad_inputs(tmp_path):
    import cv2

    a = tmp_path / "a"
    _write_folder(a)
    (a / "depth" / "0003.png").unlink()
    with pytest.raises(InputError, match="4 color images but 3 depth images"):
        open_rgbd(a)
    b = tmp_path / "b"
    _write_folder(b, meta={"fx": 30, "fy": 30, "cx": 16, "cy": 12})
    cv2.imwrite(str(b / "depth" / "0000.png"), np.zeros((10, 10), np.uint16))
    with pytest.raises(InputError, match="depth is 10x10 but color 0000.png is 32x24") as e:
        open_rgbd(b)
    assert "0000.png" in str(e.value)
    cv2.imwrite(str(b / "depth" / "0000.png"), np.zeros((24, 32), np.uint8))
    with pytest.raises(InputError, match="8-bit depth image"):
        open_rgbd(b)
    c = tmp_path / "c"
    _write_folder(c, meta={"fx": 30, "fy": 30, "cx": 16, "cy": 12})
    (c / "rgb" / "0000.png").write_bytes(b"\x89PNG broken")
    with pytest.raises(InputError, match="not a readable image") as e:
        open_rgbd(c)
    assert str(e.value).startswith(str(c / "rgb" / "0000.png"))
    _write_folder(c2 := tmp_path / "c2", meta={"fx": 30, "fy": 30, "cx": 16, "cy": 12})
    c = c2
    (c / "rgb" / "0002.png").write_bytes(b"\x89PNG broken")
    with pytest.warns(UserWarning, match="corrupt or truncated after 2 frames"):
        assert len(list(open_rgbd(c))) == 2
    d = tmp_path / "d"
    _write_folder(d)
    with pytest.warns(UserWarning, match="no intrinsics"):
        open_rgbd(d)
    (d / "meta.json").write_text("{not json")
    with pytest.raises(InputError, match="unreadable JSON"):
        open_rgbd(d)
    e_ = tmp_path / "e"
    (e_ / "pictures").mkdir(parents=True)
    with pytest.raises(InputError, match="not an RGBD folder"):
        open_rgbd(e_)


def test_leading_empty_depth_frames_are_kept_and_all_zero_is_an_error(tmp_path):
    import cv2

    a = tmp_path / "a"
    _write_folder(a, n=5, meta={"fx": 30, "fy": 30, "cx": 16, "cy": 12})
    for st in ("0000", "0001"):
        cv2.imwrite(str(a / "depth" / f"{st}.png"), np.zeros((24, 32), np.uint16))
    frames = list(open_rgbd(a))
    assert [f.index for f in frames] == [0, 1, 2, 3, 4] and not frames[0].depth.any()
    b = tmp_path / "b"
    _write_folder(b, n=3, meta={"fx": 30, "fy": 30, "cx": 16, "cy": 12})
    for st in ("0000", "0001", "0002"):
        cv2.imwrite(str(b / "depth" / f"{st}.png"), np.zeros((24, 32), np.uint16))
    yielded = []
    with pytest.raises(InputError, match=r"depth is zero everywhere \(3 frames"):
        for f in open_rgbd(b):
            yielded.append(f)
    assert yielded == []  # raised before any frame was handed out


class _Synthetic(RGBDStream):
    def __init__(self, n, zero=False):
        self.path, self.fps, self.size = Path("synthetic"), 30.0, (64, 48)
        self.K, self.n_frames = np.eye(3), n
        self.zero = zero

    def _raw(self):
        for i in range(self.n_frames):
            yield (np.full((48, 64, 3), i % 255, np.uint8),
                   np.full((48, 64), 0.0 if self.zero else 1.0, np.float32), None)


def test_long_all_zero_depth_fails_after_the_limit():
    with pytest.raises(InputError, match=f"first {MAX_LEADING_EMPTY} frames"):
        list(_Synthetic(1000, zero=True))


def test_streaming_memory_does_not_grow_with_length(tmp_path):
    def peak(n):
        tracemalloc.start()
        for f in _Synthetic(n):
            pass
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top

    assert peak(400) < 1.5 * peak(40) + 100_000
    # the same for a dataset clip read through open_rgbd
    rng = np.random.default_rng(0)

    def clip(n, name):
        with layout.ClipWriter(tmp_path, "s", "p", name, 25, layout.nominal_K(64, 64)) as w:
            for _ in range(n):
                w.write(rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
                        np.full((64, 64), 0.7, np.float32))
        return w.ref.color_path

    def clip_peak(path):
        tracemalloc.start()
        for f in open_rgbd(path):
            pass
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top

    short, long_ = clip(20, "short"), clip(200, "long")
    assert clip_peak(long_) < 1.5 * clip_peak(short) + 200_000


# ------------------------------------------------------------------------------------------
# dataset clips / MMFace4D and dispatch


def test_clip_paths_open_as_streams(tmp_path):
    rng = np.random.default_rng(0)
    K = layout.nominal_K(32, 32)
    with layout.ClipWriter(tmp_path, "test", "p1", "c1", 25, K) as w:
        for i in range(5):
            w.write(rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
                    np.full((32, 32), 0.5 + 0.01 * i, np.float32))
    ref = w.ref
    for p in (ref.color_path, ref.depth_path, ref.meta_path, ref):
        s = open_rgbd(p)
        assert len(s) == 5 and s.fps == 25 and s.size == (32, 32)
        frames = list(s)
        np.testing.assert_array_equal(frames[3].depth, layout.mm_to_depth(np.full((32, 32), 530)))
        np.testing.assert_array_equal(frames[0].K, K)


def test_clip_bad_inputs(tmp_path):
    rgb_only = tmp_path / "x" / "color" / "c.mp4"
    rgb_only.parent.mkdir(parents=True)
    rgb_only.write_bytes(b"")
    # an RGB-only video is read with estimated depth (test_pseudo_depth.py); an empty one is not a video
    with pytest.raises(InputError, match="not a readable video"):
        open_rgbd(rgb_only)
    other = tmp_path / "movie.mp4"
    other.write_bytes(b"")
    with pytest.raises(InputError, match="not a readable video"):
        open_rgbd(other)
    # mismatched color/depth sizes
    K = layout.nominal_K(32, 32)
    with layout.ClipWriter(tmp_path, "s", "p", "a", 25, K) as w:
        w.write(np.zeros((32, 32, 3), np.uint8), np.full((32, 32), 0.5, np.float32))
    with layout.ClipWriter(tmp_path, "s", "p", "b", 25, K) as w2:
        w2.write(np.zeros((16, 16, 3), np.uint8), np.full((16, 16), 0.5, np.float32))
    w.ref.depth_path.write_bytes(w2.ref.depth_path.read_bytes())
    with pytest.raises(InputError, match="color is 32x32 but depth is 16x16"):
        open_rgbd(w.ref.color_path)


def test_dispatch_errors(tmp_path):
    with pytest.raises(InputError, match="no such file or directory"):
        open_rgbd(tmp_path / "missing.mkv")
    p = tmp_path / "clip.xyz"
    p.write_bytes(b"RIFF")
    with pytest.raises(InputError, match=r"unsupported driving video type '\.xyz'") as e:
        open_rgbd(p)
    assert str(e.value).startswith(str(p)) and "\n" not in str(e.value)
    avi = tmp_path / "clip.avi"  # a video suffix: opened as a plain RGB video, refused if unreadable
    avi.write_bytes(b"RIFF")
    with pytest.raises(InputError, match="not a readable video") as e:
        open_rgbd(avi)
    assert str(e.value).startswith(str(avi)) and "\n" not in str(e.value)
