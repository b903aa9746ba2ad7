"""``vfa evaluate --cross`` (the paper's Table 2): video FID's 3D ResNeXt-101 in kenshohara's key
layout against a functional reference, video FID of a set with itself, the motion-transfer
measures on known landmark tracks, the pairing, and every user-facing error."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vfa.cli import main
from vfa.errors import InputError

TINY = dict(layers=(1, 1, 2, 1), cardinality=4, planes=(32, 64, 64, 96), stem=8, n_classes=5)


@pytest.fixture(autouse=True)
def _no_weight_env(monkeypatch):
    for k in ("VFA_LPIPS_WEIGHTS", "VFA_LPIPS_BACKBONE", "VFA_FID_WEIGHTS", "VFA_VIDEO_FID_WEIGHTS"):
        monkeypatch.delenv(k, raising=False)


# --------------------------------------------------------------------------------------------
# the network


def _public_keys(layers=(3, 4, 23, 3)) -> list[str]:
    """kenshohara's ResNeXt key names, written out from the repository's naming (no module of ours)."""
    bn = ("weight", "bias", "running_mean", "running_var")
    keys = ["conv1.weight"] + [f"bn1.{b}" for b in bn]
    for i, n in enumerate(layers, 1):
        for j in range(n):
            pre = f"layer{i}.{j}."
            for c in (1, 2, 3):
                keys += [pre + f"conv{c}.weight"] + [pre + f"bn{c}.{b}" for b in bn]
            if j == 0:
                keys += [pre + "downsample.0.weight"] + [pre + f"downsample.1.{b}" for b in bn]
    return keys + ["fc.weight", "fc.bias"]


def test_resnext101_has_the_public_keys_and_shapes():
    from vfa.evaluation.video_fid import ResNeXt3D

    with torch.device("meta"):
        net = ResNeXt3D()
    sd = {k: v for k, v in net.state_dict().items() if not k.endswith("num_batches_tracked")}
    assert sorted(sd) == sorted(_public_keys())
    # a few shapes of the Kinetics checkpoint (cardinality 32, expansion 2, 400 classes)
    assert sd["conv1.weight"].shape == (64, 3, 7, 7, 7)
    assert sd["layer1.0.conv1.weight"].shape == (128, 64, 1, 1, 1)
    assert sd["layer1.0.conv2.weight"].shape == (128, 4, 3, 3, 3)  # 32 groups of 4
    assert sd["layer1.0.downsample.0.weight"].shape == (256, 64, 1, 1, 1)
    assert sd["layer4.2.conv3.weight"].shape == (2048, 1024, 1, 1, 1)
    assert sd["fc.weight"].shape == (400, 2048)
    assert net.feature_dim == 2048


def _tiny_state(seed=0) -> dict:
    from vfa.evaluation.video_fid import ResNeXt3D

    g = torch.Generator().manual_seed(seed)
    sd = {}
    for k, v in ResNeXt3D(**TINY).state_dict().items():
        if k.endswith("num_batches_tracked"):
            continue  # the 2017 checkpoint predates them
        if k.endswith("running_var"):
            t = torch.rand(v.shape, generator=g) + 0.5
        elif k.endswith("running_mean") or k.endswith("bias"):
            t = torch.randn(v.shape, generator=g) * 0.1
        elif v.ndim == 1:  # bn weight
            t = torch.rand(v.shape, generator=g) + 0.5
        else:
            fan_in = v[0].numel()
            t = torch.randn(v.shape, generator=g) * (2.0 / fan_in) ** 0.5
        sd["module." + k] = t
    return sd


def _save_tiny(path, seed=0):
    """A checkpoint shaped like kenshohara's: ``{"epoch", "arch", "state_dict": module.-keys,
    "optimizer"}``."""
    torch.save({"epoch": 200, "arch": "resnext-101", "state_dict": _tiny_state(seed),
                "optimizer": {"state": {}, "param_groups": [{"lr": 0.1, "params": [0, 1]}]}}, path)
    return path


def _ref_features(sd: dict, x: torch.Tensor) -> torch.Tensor:
    """The tiny ResNeXt forward written out with functional ops from the state dict."""

    def bn(h, pre):
        return F.batch_norm(h, sd[pre + "running_mean"], sd[pre + "running_var"], sd[pre + "weight"],
                            sd[pre + "bias"], training=False, eps=1e-5)

    m = "module."
    h = F.relu(bn(F.conv3d(x, sd[m + "conv1.weight"], stride=(1, 2, 2), padding=3), m + "bn1."))
    h = F.max_pool3d(h, 3, 2, 1)
    for i, n in enumerate(TINY["layers"], 1):
        for j in range(n):
            p = f"{m}layer{i}.{j}."
            stride = 2 if (i > 1 and j == 0) else 1
            o = F.relu(bn(F.conv3d(h, sd[p + "conv1.weight"]), p + "bn1."))
            o = F.relu(bn(F.conv3d(o, sd[p + "conv2.weight"], stride=stride, padding=1,
                                   groups=TINY["cardinality"]), p + "bn2."))
            o = bn(F.conv3d(o, sd[p + "conv3.weight"]), p + "bn3.")
            sc = bn(F.conv3d(h, sd[p + "downsample.0.weight"], stride=stride), p + "downsample.1.") \
                if j == 0 else h
            h = F.relu(o + sc)
    return h.mean(dim=(2, 3, 4))


def test_tiny_checkpoint_loads_strictly_and_matches_the_reference(tmp_path):
    from vfa.evaluation.video_fid import MEAN_255, load_video_fid

    path = _save_tiny(tmp_path / "resnext-tiny.pth")
    net = load_video_fid(path, **TINY)
    sd = torch.load(path, weights_only=True)["state_dict"]
    own = {k: v for k, v in net.net.state_dict().items() if not k.endswith("num_batches_tracked")}
    assert sorted("module." + k for k in own) == sorted(sd)  # every key of the file, each used
    for k, v in own.items():
        assert torch.equal(v, sd["module." + k]), k
    g = torch.Generator().manual_seed(1)
    video = torch.rand(2, 16, 4, 112, 112, generator=g) * 2 - 1  # (B,T,C,H,W), RGB + depth
    feats = net(video)
    assert feats.shape == (2, 96 * 2)
    # independent: quantise to 0..255, subtract the mean, (B,3,T,H,W), the functional network
    x = ((video[:, :, :3] + 1) * 127.5).round().permute(0, 2, 1, 3, 4)
    x = x - torch.tensor(MEAN_255).view(1, 3, 1, 1, 1)
    want = _ref_features(sd, x)
    assert torch.allclose(feats, want, rtol=1e-4, atol=1e-4 * float(want.abs().max()))
    # 32 frames (the paper) through the same network: the average over time of a longer input
    assert net(torch.cat([video, video], 1)).shape == (2, 192)


def test_resize_to_112_is_bilinear_as_pil():
    from PIL import Image

    from vfa.evaluation.video_fid import MEAN_255, ResNeXt3D, VideoFIDNet

    with torch.device("meta"):
        net = ResNeXt3D(**TINY)
    v = VideoFIDNet(net)
    g = torch.Generator().manual_seed(2)
    img = (torch.rand(64, 64, 3, generator=g) * 255).round().to(torch.uint8)
    video = (img.permute(2, 0, 1).float() / 127.5 - 1)[None, None]  # (1,1,3,64,64)
    got = v.preprocess(video)[0, :, 0] + torch.tensor(MEAN_255).view(3, 1, 1)  # (3,112,112)
    pil = np.asarray(Image.fromarray(img.numpy()).resize((112, 112), Image.BILINEAR), np.float64)
    d = np.abs(got.permute(1, 2, 0).numpy() - pil)
    # PIL rounds (fixed point) to uint8: within one level; another sampling (align_corners=True,
    # nearest) would differ by tens of levels on this noise
    assert d.max() < 1.01 and d.mean() < 0.5


def test_video_fid_of_a_set_with_itself_is_zero(tmp_path):
    from vfa.evaluation.metrics import FeatureMoments
    from vfa.evaluation.video_fid import load_video_fid

    net = load_video_fid(_save_tiny(tmp_path / "r.pth"), **TINY)
    g = torch.Generator().manual_seed(3)
    a = net(torch.rand(4, 16, 3, 56, 56, generator=g) * 2 - 1)
    b = net(torch.rand(4, 16, 3, 56, 56, generator=g) * 0.5)
    ma, ma2, mb = FeatureMoments(192), FeatureMoments(192), FeatureMoments(192)
    ma.add(a)
    ma2.add(a)
    mb.add(b)
    assert ma.fid(ma2) == pytest.approx(0, abs=1e-6 * float(a.pow(2).sum()))
    assert ma.fid(mb) > 1e-3 * float(a.pow(2).sum())


def test_bad_weights_files_name_the_problem(tmp_path):
    from vfa.evaluation.video_fid import load_video_fid

    with pytest.raises(InputError, match="no such weights file"):
        load_video_fid(tmp_path / "missing.pth", **TINY)
    sd = _tiny_state()
    del sd["module.layer2.0.conv2.weight"]
    torch.save({"state_dict": sd}, tmp_path / "short.pth")
    with pytest.raises(InputError, match="lacks|lack 'module.layer2.0.conv2.weight'"):
        load_video_fid(tmp_path / "short.pth", **TINY)
    sd = _tiny_state()
    sd["module.fc.weight"] = torch.zeros(3, 3)
    torch.save({"state_dict": sd}, tmp_path / "shape.pth")
    with pytest.raises(InputError, match="'module.fc.weight' has shape"):
        load_video_fid(tmp_path / "shape.pth", **TINY)


# --------------------------------------------------------------------------------------------
# motion transfer


def _face(seed=0) -> np.ndarray:
    """68 plausible landmarks (pixels): eye corners 36/45 40 px apart, the rest jittered."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-20, 20, (68, 2)) + 50
    p[36], p[45] = (30.0, 40.0), (70.0, 40.0)
    return p


def test_face_features_by_hand_and_invariances():
    from vfa.evaluation.motion_transfer import FEATURES, face_features

    p = _face()
    f = face_features(p)
    # by hand: the eye line is horizontal (roll 0), eye midpoint (50, 40), d = 40
    mid, d = np.array([50.0, 40.0]), 40.0
    want = {"roll": 0.0, "yaw": (p[30, 0] - mid[0]) / d, "pitch": (p[30, 1] - mid[1]) / d,
            "mouth_open": np.linalg.norm(p[62] - p[66]) / d,
            "mouth_width": np.linalg.norm(p[48] - p[54]) / d,
            "eye_open": sum(np.linalg.norm(p[a] - p[b]) for a, b in ((37, 41), (38, 40), (43, 47), (44, 46))) / 4 / d,
            "brow_raise": (p[36:48, 1].mean() - p[17:27, 1].mean()) / d}
    for k, name in enumerate(FEATURES):
        assert f[k] == pytest.approx(want[name], abs=1e-12), name
    # a similarity transform (shift, scale, in-plane turn by t) changes only the roll, by t
    t = 0.3
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    g = face_features(2.5 * p @ R.T + np.array([7.0, -3.0]))
    assert g[0] == pytest.approx(t, abs=1e-12)
    assert np.allclose(g[1:], f[1:], atol=1e-12)
    with pytest.raises(ValueError):
        face_features(p[:60])


def test_track_agreement_known_values():
    from vfa.evaluation.motion_transfer import FEATURES, track_agreement

    rng = np.random.default_rng(0)
    drv = rng.normal(size=(12, 7))
    same = track_agreement(drv.copy(), drv)
    assert same["pose_err"] == 0 and same["expr_err"] == 0
    assert same["pose_corr"] == pytest.approx(1) and same["expr_corr"] == pytest.approx(1)
    # the mouth opened by 0.05 everywhere: that feature's error is the shift, the group's a quarter
    out = drv.copy()
    out[:, FEATURES.index("mouth_open")] += 0.05
    s = track_agreement(out, drv)
    assert s["per_feature"]["mouth_open"]["err"] == pytest.approx(0.05)
    assert s["expr_err"] == pytest.approx(0.05 / 4) and s["pose_err"] == 0
    assert s["expr_corr"] == pytest.approx(1)  # an offset still follows every change
    # roll off by 0.1 rad and yaw inverted
    out = drv.copy()
    out[:, 0] += 0.1
    out[:, 1] = -drv[:, 1]
    s = track_agreement(out, drv)
    want_yaw = np.abs(2 * drv[:, 1]).mean()
    assert s["pose_err"] == pytest.approx((0.1 + want_yaw) / 3)
    assert s["per_feature"]["yaw"]["corr"] == pytest.approx(-1)
    assert s["pose_corr"] == pytest.approx((1 - 1 + 1) / 3)
    # a still output follows nothing; a still driving track has nothing to follow
    still = track_agreement(np.repeat(drv[:1], 12, 0), drv)
    assert still["pose_corr"] == 0 and still["expr_corr"] == 0
    assert still["expr_err"] == pytest.approx(np.abs(drv[:, 3:] - drv[0, 3:]).mean())
    assert track_agreement(drv, np.repeat(drv[:1], 12, 0))["pose_corr"] is None
    assert track_agreement(np.zeros((0, 7)), np.zeros((0, 7)))["pose_err"] is None


# --------------------------------------------------------------------------------------------
# pairing and the command


def test_pairs_are_other_identities_and_deterministic():
    from vfa.evaluation.cross_identity import make_pairs

    ids = ["a", "a", "b", "c", "c", "c"]
    p = make_pairs(ids, pairs_per_source=2, seed=5)
    assert p == make_pairs(ids, pairs_per_source=2, seed=5)
    assert len(p) == 12 and all(ids[i] != ids[j] for i, j in p)
    assert [i for i, _ in p] == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5]
    assert len(set(p)) == len(p)  # without replacement per source
    assert make_pairs(ids, 1, seed=0, max_sources=2) == make_pairs(ids, 1, seed=0)[:2]
    assert len(make_pairs(["a", "b"], pairs_per_source=3)) == 2  # all the others when fewer
    with pytest.raises(InputError, match="at least 2 identities.*found 1 \\(a\\)"):
        make_pairs(["a", "a"])


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Two test identities, one clip each, 17 frames (16 driving frames: one video-FID clip)."""
    from vfa.synthetic.clips import synthesize

    root = tmp_path_factory.mktemp("crossworld")
    synthesize(root, people=2, clips_per_person=1, frames=17, size=64, seed=3, test_people=2,
               n_vertices=2000, progress=False, fps=3.0)
    return root


def test_cross_known_values_with_video_fid(world, tmp_path):
    """Through the whole evaluation: the driving copy's videos are the real set (each clip drives
    once), so its video FID is 0; it shows the driving pose and expression exactly; the still
    output keeps the source's identity exactly and follows no motion."""
    from vfa.evaluation.cross_identity import CrossOptions, DrivingCopy, StillModel, evaluate_cross
    from vfa.evaluation.video_fid import load_video_fid

    net = load_video_fid(_save_tiny(tmp_path / "r.pth"), **TINY)
    rep = evaluate_cross({"still": StillModel(64), "driving copy": DrivingCopy(64)}, world,
                         CrossOptions(batch_size=5), video_fid=net, progress=False)
    assert rep["identities"] == 2 and len(rep["pairs"]) == 2
    assert all(p["source_identity"] != p["driving_identity"] for p in rep["pairs"])
    still, drv = rep["rows"]
    assert still["frames"] == drv["frames"] == 32 and still["pairs"] == 2
    assert drv["video_fid_videos"] == 2 and drv["video_fid_real_videos"] == 2
    assert drv["video_fid"] == pytest.approx(0, abs=1e-6)
    assert still["video_fid"] > 0
    assert "video_fid" not in rep["not_measured"]
    assert drv["face_frames"] > 0 and still["face_frames"] > 0  # dlib finds these synthetic faces
    if drv["face_frames"]:
        assert drv["pose_err"] == 0 and drv["expr_err"] == 0 and drv["pose_corr"] == pytest.approx(1)
    if still["face_frames"]:
        assert still["csim_source"] == pytest.approx(1) and still["pose_corr"] == 0
        assert still["pose_err"] > 0
    for r in (still, drv):
        assert r["face_frames"] + r["no_face_output"] + r["no_face_driving"] == r["frames"]


def test_cross_cli(world, tmp_path, capsys):
    from vfa.animation.model import RGBDAnimator
    from vfa.animation.persist import save_model

    torch.manual_seed(0)
    ck = save_model(RGBDAnimator("tiny-64"), tmp_path / "tiny.safetensors")
    out = tmp_path / "ev"
    (out).mkdir()
    (out / "evaluation.md").write_text("Table 1 of an earlier run\n")
    rc = main(["evaluate", "--cross", "--data", str(world), "--checkpoint", str(ck), "--name", "vfa",
               "--still", "--out", str(out), "--no-progress", "--max-frames", "4", "--no-faces"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| vfa |" in printed and "| still |" in printed and "| driving copy |" in printed
    assert "video FID: no video-FID ResNeXt-101 weights given" in printed
    assert (out / "cross_identity.md").read_text().strip() in printed
    assert (out / "evaluation.md").read_text() == "Table 1 of an earlier run\n"  # left alone
    rep = json.loads((out / "cross_identity.json").read_text())
    assert [r["model"] for r in rep["rows"]] == ["vfa", "still", "driving copy"]
    assert rep["rows"][0]["frames"] == 8 and rep["rows"][0]["video_fid"] is None
    assert (out / "cross_identity.csv").read_text().splitlines()[1].startswith("vfa,,")
    from PIL import Image

    sheet = np.asarray(Image.open(out / "cross_identity.png"))
    assert sheet.shape == (5 * 64, 4 * 2 * 64, 3)  # source, driving, 3 models; 4 frames


def _err(capsys, argv):
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("vfa: error: "), err
    return err[0]


def test_cross_errors_one_line_exit_2(world, tmp_path, capsys):
    from vfa.synthetic.clips import synthesize

    base = ["evaluate", "--cross", "--no-progress", "--out", str(tmp_path / "o"), "--still"]
    e = _err(capsys, base + ["--data", str(world), "--video-fid-weights", str(tmp_path / "none.pth")])
    assert "none.pth: no such weights file" in e
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a torch file")
    assert "junk.pth" in _err(capsys, base + ["--data", str(world), "--video-fid-weights", str(junk)])
    wrong = _save_tiny(tmp_path / "tiny.pth")  # a ResNeXt, but not ResNeXt-101's shapes
    e = _err(capsys, base + ["--data", str(world), "--video-fid-weights", str(wrong)])
    assert "tiny.pth" in e and "has shape" in e
    one = tmp_path / "one"
    synthesize(one, people=1, clips_per_person=2, frames=3, size=64, seed=1, test_people=1,
               n_vertices=1000, progress=False, fps=3.0)
    e = _err(capsys, base + ["--data", str(one)])
    assert "at least 2 identities" in e and "found 1" in e
    e = _err(capsys, ["evaluate", "--cross", "--no-progress", "--out", str(tmp_path / "o"), "--data",
                      str(world)])
    assert "nothing to evaluate" in e
    assert not (tmp_path / "o").exists()
