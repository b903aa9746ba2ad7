"""Dataset-on-disk round trips: depth bit-exact, color within a stated tolerance, meta equal,
atomic writes (an interrupted writer leaves nothing), random access equal to streaming."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from vfa.data import layout
from vfa.data.depthnorm import DepthNorm
from vfa.data.layout import ClipRef, ClipWriter, iter_clip, list_clips, read_frames, read_meta
from vfa.errors import InputError

H = W = 64
K = layout.nominal_K(W, H)


def _frames(n, seed=0):
    """A face-like crop: smooth textured ellipse on black, depth a bump with mm steps."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    out = []
    for i in range(n):
        cx = W / 2 + 4 * np.sin(i / 3)
        inside = ((xx - cx) / 22) ** 2 + ((yy - H / 2) / 28) ** 2 < 1
        color = np.zeros((H, W, 3), np.uint8)
        tex = np.stack([120 + 60 * np.sin(xx / 5 + i / 4), 90 + 40 * np.cos(yy / 7),
                        70 + 30 * np.sin((xx + yy) / 9)], -1)
        color[inside] = np.clip(tex[inside], 0, 255).astype(np.uint8)
        depth = np.zeros((H, W), np.float32)
        bump = 0.62 - 0.03 * (1 - ((xx - cx) / 22) ** 2 - ((yy - H / 2) / 28) ** 2)
        depth[inside] = bump[inside] + rng.integers(0, 3, inside.sum()) * 1e-3
        out.append((color, depth))
    return out


def _write(root, frames, clip="c000", **kw):
    with ClipWriter(root, "train", "p000", clip, fps=kw.pop("fps", 25.0), K=K, **kw) as w:
        for c, d in frames:
            w.write(c, d)
    return w.ref


def _files(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def test_round_trip_depth_exact_color_close_meta_equal(tmp_path):
    frames = _frames(20)
    ref = _write(tmp_path, frames, extra_meta={"identity": 7, "source": "synthetic"})
    assert ref.exists()
    assert list_clips(tmp_path) == [ref]
    assert _files(tmp_path) == ["train/p000/color/c000.mp4", "train/p000/depth/c000.nut",
                                "train/p000/meta/c000.json"]
    meta = read_meta(ref)
    np.testing.assert_array_equal(meta["K"], K)
    assert meta["fps"] == 25.0 and meta["n_frames"] == 20
    assert (meta["width"], meta["height"]) == (W, H)
    assert meta["depth_scale_m"] == 0.001 and meta["identity"] == 7
    assert meta["source"] == "synthetic" and meta["has_gt"] is False
    assert meta["depth_norm"] == DepthNorm.from_reference(
        layout.mm_to_depth(layout.depth_to_mm(frames[0][1]))).to_dict()

    got = list(iter_clip(ref))
    assert len(got) == 20
    for i, (f, (c, d)) in enumerate(zip(got, frames)):
        assert f.index == i and f.time_s == pytest.approx(i / 25.0)
        assert f.depth.dtype == np.float32 and f.color.dtype == np.uint8
        np.testing.assert_array_equal(f.depth, layout.mm_to_depth(layout.depth_to_mm(d)))
        np.testing.assert_array_equal(layout.depth_to_mm(f.depth), layout.depth_to_mm(d))
        err = np.abs(f.color.astype(int) - c)
        # stated tolerance of the H.264 crf 10 yuv444p encoding (see vfa.data.layout)
        assert err.mean() < 1.5 and np.percentile(err, 99.9) <= 20 and err.max() <= 48, (
            err.mean(), np.percentile(err, 99.9), err.max())
        far_background = ~binary_dilation(d > 0, iterations=4)
        # black stays (nearly) black: 6 in isolated runs, 10 seen once in a full suite run
        assert f.color[far_background].max() <= 12
        np.testing.assert_array_equal(f.K, K)


def test_depth_norm_and_gt_are_stored(tmp_path):
    norm = DepthNorm(z0_m=0.6, half_range_m=0.2)
    verts = np.random.default_rng(1).normal(size=(3, 10, 3)).astype(np.float32)
    with ClipWriter(tmp_path, "val", "p1", "c1", fps=30, K=K, depth_norm=norm) as w:
        for c, d in _frames(3):
            w.write(c, d)
        w.write_gt(vertices=verts, faces=np.array([[0, 1, 2]]))
    ref = ClipRef(tmp_path, "val", "p1", "c1")
    assert read_meta(ref)["depth_norm"] == norm.to_dict()
    assert read_meta(ref)["has_gt"] is True
    with np.load(ref.gt_path) as gt:
        np.testing.assert_array_equal(gt["vertices"], verts)
        np.testing.assert_array_equal(gt["faces"], [[0, 1, 2]])
    assert list_clips(tmp_path, "val") == [ref] == list_clips(tmp_path)


def test_read_frames_matches_stream_any_order(tmp_path):
    frames = _frames(70)  # > 4 keyframe intervals, so seeking is exercised
    ref = _write(tmp_path, frames)
    stream = list(iter_clip(ref))
    for idx in ([0], [69], [5, 60], [60, 5, 5], [33, 34, 35, 2, 68, 17]):
        got = read_frames(ref, idx)
        assert [f.index for f in got] == idx
        for f, i in zip(got, idx):
            np.testing.assert_array_equal(f.color, stream[i].color)
            np.testing.assert_array_equal(f.depth, stream[i].depth)
            assert f.time_s == pytest.approx(i / 25.0)
    with pytest.raises(IndexError):
        read_frames(ref, [70])
    with pytest.raises(IndexError):
        read_frames(ref, [-1])


def test_fractional_fps_random_access(tmp_path):
    fps = 30000 / 1001
    ref = _write(tmp_path, _frames(40), fps=fps)
    stream = list(iter_clip(ref))
    for i, f in zip([39, 17, 18, 3], read_frames(ref, [39, 17, 18, 3])):
        np.testing.assert_array_equal(f.depth, stream[i].depth)
        np.testing.assert_array_equal(f.color, stream[i].color)
    assert read_meta(ref)["fps"] == fps


def test_exception_leaves_nothing(tmp_path):
    frames = _frames(5)
    with pytest.raises(RuntimeError, match="boom"):
        with ClipWriter(tmp_path, "train", "p000", "c000", fps=25, K=K) as w:
            for c, d in frames:
                w.write(c, d)
            w.write_gt(x=np.zeros(3))
            raise RuntimeError("boom")
    assert _files(tmp_path) == []
    assert not w.ref.exists()
    assert list_clips(tmp_path) == []


def test_landmarks_are_renamed_with_the_clip_and_checked(tmp_path):
    frames = _frames(3)
    with pytest.raises(RuntimeError, match="boom"):  # an exception after them leaves nothing
        with ClipWriter(tmp_path, "train", "p000", "c000", fps=25, K=K) as w:
            for c, d in frames:
                w.write(c, d)
            w.write_landmarks(np.zeros((3, 468, 3)))
            raise RuntimeError("boom")
    assert _files(tmp_path) == []
    with ClipWriter(tmp_path, "train", "p000", "c000", fps=25, K=K) as w:
        for c, d in frames:
            w.write(c, d)
        with pytest.raises(ValueError, match=r"landmarks should be \(3, 468, 3\), one per frame written, got \(2, 468, 3\)"):
            w.write_landmarks(np.zeros((2, 468, 3)))
        w.write_landmarks(np.arange(3 * 468 * 3).reshape(3, 468, 3))
    with np.load(w.ref.landmarks_path) as f:
        np.testing.assert_array_equal(f["landmarks"], np.arange(3 * 468 * 3, dtype=np.float32).reshape(3, 468, 3))
    _write(tmp_path, _frames(2))  # a rewrite without landmarks drops the older ones
    assert w.ref.exists() and not w.ref.landmarks_path.exists()
    assert not [p for p in tmp_path.rglob(".*")]


def test_no_frames_is_an_error_and_leaves_nothing(tmp_path):
    with pytest.raises(ValueError, match="no frames"):
        with ClipWriter(tmp_path, "train", "p000", "c000", fps=25, K=K):
            pass
    assert _files(tmp_path) == []


def test_failed_overwrite_keeps_old_clip_and_success_replaces_it(tmp_path):
    old = _write(tmp_path, _frames(4))
    with pytest.raises(KeyboardInterrupt):
        with ClipWriter(tmp_path, "train", "p000", "c000", fps=25, K=K) as w:
            w.write(*_frames(1)[0])
            raise KeyboardInterrupt
    assert old.exists() and read_meta(old)["n_frames"] == 4
    assert len(list(iter_clip(old))) == 4
    # a successful rewrite replaces it, and drops the stale gt of the older version
    with ClipWriter(tmp_path, "train", "p000", "c000", fps=25, K=K) as w:
        w.write_gt(a=np.ones(2))
        for c, d in _frames(2):
            w.write(c, d)
    assert old.gt_path.exists()
    _write(tmp_path, _frames(3))
    assert read_meta(old)["n_frames"] == 3 and not old.gt_path.exists()
    assert len(list(iter_clip(old))) == 3
    assert not [p for p in tmp_path.rglob(".*")]


def test_killed_writer_is_resumable(tmp_path):
    """A writer killed without cleanup leaves hidden temporaries and maybe depth/meta but no
    color: not listed, not complete; the next writer removes the temporaries."""
    ref = ClipRef(tmp_path, "train", "p000", "c000")
    for p in (ref.depth_path, ref.meta_path):
        p.parent.mkdir(parents=True, exist_ok=True)
    (ref.depth_path.parent / ".c000.nut.123.deadbeef.tmp").write_bytes(b"partial")
    (ref.meta_path.parent / ".c000.json.123.deadbeef.tmp").write_text("{}")
    ref.meta_path.write_text(json.dumps({"K": K.tolist(), "fps": 25, "n_frames": 9}))
    assert not ref.exists() and list_clips(tmp_path) == []
    _write(tmp_path, _frames(2))
    assert ref.exists() and read_meta(ref)["n_frames"] == 2
    assert not [p for p in tmp_path.rglob(".*")]


def test_writer_validates_inputs(tmp_path):
    c, d = _frames(1)[0]
    with pytest.raises(ValueError, match="fps"):
        ClipWriter(tmp_path, "train", "p", "c", fps=0, K=K)
    with pytest.raises(ValueError, match="K should be"):
        ClipWriter(tmp_path, "train", "p", "c", fps=25, K=np.eye(2))
    with pytest.raises(ValueError, match="standard meta keys"):
        ClipWriter(tmp_path, "train", "p", "c", fps=25, K=K, extra_meta={"fps": 3})
    with pytest.raises(ValueError, match="clip should be"):
        ClipWriter(tmp_path, "train", "p", "../x", fps=25, K=K)
    bad = [
        ((c.astype(np.float32), d), "color should be"),
        ((c, d[:-1]), "depth should be"),
        ((c, -d), "depth should be in"),
        ((c, d.astype(np.uint16)), "depth should be"),
    ]
    for (cc, dd), msg in bad:
        with pytest.raises(ValueError, match=msg):
            with ClipWriter(tmp_path, "train", "p", "c", fps=25, K=K) as w:
                w.write(cc, dd)
    with pytest.raises(ValueError, match="earlier frames"):
        with ClipWriter(tmp_path, "train", "p", "c", fps=25, K=K) as w:
            w.write(c, d)
            w.write(c[:32, :32], d[:32, :32])
    assert _files(tmp_path) == []


def test_nan_depth_is_stored_as_background(tmp_path):
    c, d = _frames(1)[0]
    d = d.copy()
    d[H // 2, W // 2] = np.nan
    ref = _write(tmp_path, [(c, d)])
    (f,) = iter_clip(ref)
    assert f.depth[H // 2, W // 2] == 0


def test_truncated_depth_stops_at_last_good_frame(tmp_path):
    ref = _write(tmp_path, _frames(30))
    data = ref.depth_path.read_bytes()
    ref.depth_path.write_bytes(data[: len(data) // 2])
    with pytest.warns(UserWarning, match="truncated|corrupt"):
        got = list(iter_clip(ref))
    assert 0 < len(got) < 30
    full = _frames(30)
    for f in got:  # what was read is correct
        np.testing.assert_array_equal(layout.depth_to_mm(f.depth),
                                      layout.depth_to_mm(full[f.index][1]))


def test_unreadable_files_are_input_errors(tmp_path):
    ref = _write(tmp_path, _frames(2))
    ref.color_path.write_bytes(b"not a video at all")
    with pytest.raises(InputError, match="not a readable video") as e:
        list(iter_clip(ref))
    assert str(ref.color_path) in str(e.value)
    with pytest.raises(InputError, match="not a readable video"):
        read_frames(ref, [0])
    ref.meta_path.write_text("{broken")
    with pytest.raises(InputError, match="unreadable clip metadata"):
        read_meta(ref)
    with pytest.raises(InputError, match="not a directory"):
        list_clips(tmp_path / "nope")
    with pytest.raises(InputError, match="no split"):
        list_clips(tmp_path, "test")


def test_clip_without_meta_reads_like_mmface4d(tmp_path):
    frames = _frames(6)
    ref = _write(tmp_path, frames, fps=30)
    ref.meta_path.unlink()
    assert list_clips(tmp_path) == [ref]
    meta = read_meta(ref)
    assert meta["K_source"] == "nominal" and meta["fps"] == 30
    assert (meta["width"], meta["height"]) == (W, H)
    got = list(iter_clip(ref))
    assert len(got) == 6
    expected = layout.mm_to_depth(layout.depth_to_mm(frames[3][1]))
    np.testing.assert_array_equal(got[3].depth, expected)
    np.testing.assert_array_equal(read_frames(ref, [4])[0].depth, got[4].depth)


def test_mismatched_frame_counts_without_meta_warn(tmp_path):
    """MMFace4D-style clip (no meta) whose color has more frames than its depth."""
    long_ref = _write(tmp_path, _frames(10), clip="long")
    short_ref = _write(tmp_path, _frames(6), clip="short")
    long_ref.depth_path.write_bytes(short_ref.depth_path.read_bytes())
    long_ref.meta_path.unlink()
    with pytest.warns(UserWarning, match="depth video ends after 6 frames but the color video"):
        assert len(list(iter_clip(long_ref))) == 6
