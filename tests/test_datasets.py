"""Training pairs: layout clips, generic RGBD folders (TUM scale), RGB-only videos, bad clips."""

from __future__ import annotations

import numpy as np
from frames import blob_frame
import pytest
import torch

from vfa.data import datasets as ds
from vfa.data import preprocess as pp
from vfa.data.depthnorm import DepthNorm
from vfa.errors import InputError


def make_layout_clip(root, split="train", person="p000", clip="c000", n=4, size=32):
    from vfa.data.layout import ClipWriter

    K = np.array([[size * 2.0, 0, (size - 1) / 2], [0, size * 2.0, (size - 1) / 2], [0, 0, 1]])
    with ClipWriter(root, split, person, clip, fps=25, K=K) as w:
        for i in range(n):
            w.write(*blob_frame(i / max(n - 1, 1), size))


def test_layout_pairs_shapes_determinism_and_depth_norm(tmp_path):
    make_layout_clip(tmp_path, n=5)
    make_layout_clip(tmp_path, person="p001", clip="c001", n=3)
    d = ds.PairDataset(tmp_path, size=32, pairs_per_clip=3, augment=False)
    assert len(d.clips) == 2 and len(d) == 6
    item = d[0]
    assert item["source"].shape == (4, 32, 32) and item["driving"].shape == (4, 32, 32)
    assert item["has_depth"].item() is True
    i, j = item["frames"].tolist()
    assert i != j
    # the same (epoch, index) gives the same pair; another epoch (usually) another one
    torch.testing.assert_close(d[0]["driving"], item["driving"])
    pairs = set()
    for e in range(6):
        d.set_epoch(e)
        pairs.add(tuple(d[0]["frames"].tolist()))
    assert len(pairs) > 1
    # RGB as x/127.5-1; depth through the clip's stored DepthNorm
    from vfa.data import layout

    ref = d.clips[0].ref
    f = layout.read_frames(ref, [i])[0]
    norm = DepthNorm.from_dict(layout.read_meta(ref)["depth_norm"])
    torch.testing.assert_close(item["source"][:3], torch.from_numpy(
        f.color.transpose(2, 0, 1).astype(np.float32) / 127.5 - 1))
    torch.testing.assert_close(item["source"][3], torch.from_numpy(norm.normalize(f.depth)).float())
    assert item["source"][3].min() == -1.0  # background value


def test_augmentation_flips_and_jitters_both_frames_alike(tmp_path):
    make_layout_clip(tmp_path, n=3)
    plain = ds.PairDataset(tmp_path, size=32, pairs_per_clip=1, augment=False)
    flip = ds.PairDataset(tmp_path, size=32, pairs_per_clip=1, augment=True, flip_p=1.0,
                          jitter=(0, 0, 0, 0))
    a, b = plain[0], flip[0]
    torch.testing.assert_close(b["source"], a["source"].flip(-1), atol=1e-6, rtol=0)
    torch.testing.assert_close(b["driving"], a["driving"].flip(-1), atol=1e-6, rtol=0)
    jit = ds.PairDataset(tmp_path, size=32, pairs_per_clip=1, augment=True, flip_p=0.0,
                         jitter=(0.3, 0.3, 0.3, 0.1))
    c = jit[0]
    bg = a["source"][3] <= -1 + 1e-6
    assert not torch.allclose(c["source"][:3], a["source"][:3])
    # background pixels untouched (black stays black), depth untouched, values in range
    assert bg.sum() > 100
    torch.testing.assert_close(c["source"][:3][:, bg], a["source"][:3][:, bg], atol=1e-6, rtol=0)
    torch.testing.assert_close(c["source"][3], a["source"][3])
    assert c["source"].min() >= -1 and c["source"].max() <= 1


def test_color_jitter_identity_and_gray_axis():
    x = torch.rand(2, 3, 5, 5) * 2 - 1
    torch.testing.assert_close(ds.color_jitter(x, None, 1, 1, 1, 0), x, atol=1e-6, rtol=0)
    gray = torch.full((1, 3, 4, 4), 0.2)
    # hue rotation and saturation leave grays alone
    torch.testing.assert_close(ds.color_jitter(gray, None, 1, 1, 0.5, 0.25), gray, atol=1e-5, rtol=0)


def test_bad_clips_are_skipped_with_a_warning(tmp_path, capsys):
    make_layout_clip(tmp_path, clip="good", n=3)
    make_layout_clip(tmp_path, clip="nodepth", n=3)
    (tmp_path / "train/p000/depth/nodepth.nut").unlink()
    make_layout_clip(tmp_path, clip="broken", n=3)
    (tmp_path / "train/p000/color/broken.mp4").write_bytes(b"not a video at all")
    make_layout_clip(tmp_path, clip="short", n=3)
    make_layout_clip(tmp_path / "other", clip="short", n=2)  # 2-frame depth for a 3-frame clip
    (tmp_path / "other/train/p000/depth/short.nut").replace(tmp_path / "train/p000/depth/short.nut")
    d = ds.PairDataset(tmp_path, size=32, pairs_per_clip=2, augment=False)
    err = capsys.readouterr().err
    assert [c.name for c in d.clips] == ["train/p000/good"]
    assert "nodepth.mp4" in err and "depth video missing" in err
    assert "broken.mp4" in err
    assert "short.nut" in err and "3 color frames but 2 depth frames" in err
    assert len(d.skipped) == 3


def test_clip_failing_mid_epoch_is_skipped(tmp_path, capsys):
    make_layout_clip(tmp_path, clip="a", n=3)
    make_layout_clip(tmp_path, clip="b", n=3)
    d = ds.PairDataset(tmp_path, size=32, pairs_per_clip=2, augment=False)
    (tmp_path / "train/p000/depth/a.nut").write_bytes(b"garbage")
    item = d[0]  # index 0 belongs to clip a: drawn from b instead
    assert item["clip"] == 1
    assert "skipping clip mid-epoch" in capsys.readouterr().err


def test_empty_dataset_fails_at_start(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no usable training clip"):
        ds.PairDataset(tmp_path / "empty", size=32)
    with pytest.raises(InputError, match="not found"):
        ds.PairDataset(tmp_path / "missing", size=32)


def _write_rgbd_folder(d, n, units_per_m, names):
    import cv2

    (d / "rgb").mkdir(parents=True)
    (d / "depth").mkdir()
    for k in range(n):
        c, z = blob_frame(k / max(n - 1, 1), 32)
        cv2.imwrite(str(d / "rgb" / f"{names[0](k)}.png"), c[..., ::-1])
        cv2.imwrite(str(d / "depth" / f"{names[1](k)}.png"),
                    np.round(z * units_per_m).astype(np.uint16))


def test_rgbd_folder_tum_scale_and_timestamp_pairing(tmp_path):
    d = tmp_path / "tum_clip"
    # TUM names: timestamps, depth 7 ms after color; 5000 units per metre
    _write_rgbd_folder(d, 4, 5000, (lambda k: f"{100 + k * 0.1:.6f}",
                                    lambda k: f"{100.007 + k * 0.1:.6f}"))
    data = ds.PairDataset(d, size=32, depth_scale_m=1 / 5000, crop_face=False,
                          remove_background=True, pairs_per_clip=2, augment=False)
    clip = data.clips[0]
    assert clip.kind == "rgbd" and clip.n_frames == 4
    (c, z), = ds.read_clip_frames(clip, [2])
    _, z_ref = blob_frame(2 / 3, 32)
    np.testing.assert_allclose(z, z_ref, atol=1 / 5000)
    assert data[0]["has_depth"].item() is True
    # the wrong scale (mm: the default for a folder without meta.json or TUM's rgb.txt/depth.txt)
    # puts the face 5x further away: the numbers say so
    mm = ds.find_clips(d, "rgbd", None)[0][0]
    assert mm.folder.depth_scale_m == 0.001
    (_, z_mm), = ds.read_clip_frames(mm, [2])
    assert z_mm.max() == pytest.approx(z.max() * 5, rel=1e-3)


def test_rgbd_folder_mismatched_counts_skipped(tmp_path, capsys):
    d = tmp_path / "clips"
    _write_rgbd_folder(d / "ok", 3, 1000, (str, str))
    _write_rgbd_folder(d / "bad", 3, 1000, (str, lambda k: f"d{k}"))
    (d / "bad" / "depth" / "d2.png").unlink()
    data = ds.PairDataset(d, size=32, crop_face=False, pairs_per_clip=1, augment=False)
    assert [c.name for c in data.clips] == [str(d / "ok")]
    assert "3 color images but 2 depth images" in capsys.readouterr().err  # the reader vfa animate uses


def test_rgb_only_video_has_no_depth(tmp_path):
    import av

    path = tmp_path / "vox" / "id0001.mp4"
    path.parent.mkdir()
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=25)
        s.width = s.height = 32
        s.pix_fmt = "yuv420p"
        for k in range(4):
            f = av.VideoFrame.from_ndarray(blob_frame(k / 3)[0], format="rgb24")
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    data = ds.PairDataset(tmp_path / "vox", size=32, crop_face=False, pairs_per_clip=2,
                          augment=False)
    assert data.clips[0].kind == "video" and data.clips[0].n_frames == 4
    item = data[1]
    assert item["has_depth"].item() is False
    assert torch.all(item["source"][3] == -1)
    # steadied pairs need the head's motion and depth: an RGB video's pairs never are
    data = ds.PairDataset(tmp_path / "vox", size=32, crop_face=False, pairs_per_clip=2, augment=False,
                          steady_pairs=1.0)
    assert not any(data[i]["steadied"].item() for i in range(len(data)))


def test_preprocess_background_removal_crop_and_K():
    color = np.full((40, 60, 3), 200, np.uint8)
    depth = np.full((40, 60), 2.0, np.float32)  # wall at 2 m
    depth[10:30, 20:40] = 0.7  # face at 0.7 m
    c, z = pp.remove_background(color, depth, 0.7)
    assert np.all(z[depth == 2.0] == 0) and np.all(c[depth == 2.0] == 0)
    assert np.all(z[10:30, 20:40] == np.float32(0.7))
    box = pp.CropBox(15, 5, 30)
    crop = pp.crop(np.arange(40 * 60).reshape(40, 60), box)
    assert crop[0, 0] == 5 * 60 + 15 and crop.shape == (30, 30)
    assert pp.crop(np.ones((4, 4)), pp.CropBox(-2, -2, 4))[:2].sum() == 0  # padded
    K = np.array([[50.0, 0, 29.5], [0, 50.0, 19.5], [0, 0, 1]])
    K2 = pp.crop_K(K, box, 60, 60, 40)
    # a 3D point projects to the same place before and after crop+resize
    X = np.array([0.05, -0.02, 0.7])
    u, v = (K @ X)[:2] / X[2]
    u2, v2 = (K2 @ X)[:2] / X[2]
    assert u2 == pytest.approx(((u - 15) + 0.5) * 2 - 0.5)
    assert v2 == pytest.approx(((v - 5) + 0.5) * 2 - 0.5)
    zr = pp.resize_depth(depth, 20)
    assert set(np.unique(zr)) <= {np.float32(0.7), np.float32(2.0)}  # never blended


def test_face_crop_on_a_real_photo():
    skimage_data = pytest.importorskip("skimage.data")
    img = skimage_data.astronaut()
    lm = pp.detect_face_landmarks(img)
    assert lm is not None and lm.shape == (468, 2)
    prep = pp.ClipPreprocessor(64, crop_face=True).fit(img, None)
    box = prep.box
    # the astronaut's face is around x 160..240, y 60..160 in the 512x512 photo
    assert 100 < box.x0 + box.side / 2 < 260 and 40 < box.y0 + box.side / 2 < 160
    t = prep.tensor(img, None)
    assert t.shape == (4, 64, 64) and torch.all(t[3] == -1)


def test_fomm_style_frame_folders_named_like_videos(tmp_path, capsys):
    import cv2

    d = tmp_path / "vox-png" / "train" / "id10001#abc#001.mp4"  # a directory of frames
    d.mkdir(parents=True)
    for k in range(3):
        cv2.imwrite(str(d / f"{k:07d}.png"), blob_frame(k / 2)[0][..., ::-1])
    data = ds.PairDataset(tmp_path / "vox-png", size=32, crop_face=False, pairs_per_clip=1,
                          augment=False)
    assert [(c.kind, c.n_frames) for c in data.clips] == [("video", 3)]
    assert data.skipped == [] and "skipping" not in capsys.readouterr().err
    assert data[0]["has_depth"].item() is False
