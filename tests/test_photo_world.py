"""A world from many photos: quality filter, split by person, randomised looks, expressive
trajectories, and the explained-motion scores of the held-out benchmark."""

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from vfa.synthetic import look as looks
from vfa.synthetic.expressions import (EXPRESSION_RANGE, EXPRESSIONS, TrajectoryConfig,
                                            talking_trajectory)
from vfa.synthetic.photos import check_photo, face_measures, group_people, split_photos, holdout_rank
from vfa.synthetic.template import load_photo, photo_landmarks
from vfa.evaluation import motion_scores as ms

FACES = Path(__file__).resolve().parents[2] / "shared" / "data" / "faces" / "images"


# ---------------------------------------------------------------------- photo filter and split
def test_bundled_photos_pass_the_filter():
    for name in ("astronaut", "grace_hopper"):
        c = check_photo(name, photo_landmarks(name))
        assert c.usable, c.reasons
        assert c.face_px > 80 and abs(c.yaw_deg) < 25 and c.mouth_open < 0.08 and c.eye_open > 0.15


def test_filter_names_each_problem():
    lm = photo_landmarks("astronaut").copy()
    assert check_photo("x.jpg", None).reasons == ("no face found",)
    small = lm.copy()
    small[:, :2] *= 0.2  # a face a fifth the size
    assert any("px wide" in r for r in check_photo("x.jpg", small).reasons)
    open_mouth = lm.copy()
    w = np.linalg.norm(lm[454] - lm[234])
    open_mouth[14, 1] += 0.2 * w  # lower inner lip far below the upper one
    assert any("mouth open" in r for r in check_photo("x.jpg", open_mouth).reasons)
    shut = lm.copy()
    shut[145] = shut[159]
    shut[374] = shut[386]
    assert any("eyes shut" in r for r in check_photo("x.jpg", shut).reasons)


def test_face_measures_see_a_turn():
    """Rotating the landmarks about the vertical axis by 40 degrees reads as a 40-degree yaw."""
    lm = photo_landmarks("astronaut").copy()
    m0 = face_measures(lm)
    c = lm.mean(0)
    a = np.radians(40)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    m1 = face_measures((lm - c) @ R.T + c)
    assert abs(abs(m1["yaw_deg"] - m0["yaw_deg"]) - 40) < 2
    assert any(r.startswith("turned") for r in check_photo("x", (lm - c) @ R.T + c).reasons)


def test_group_people_joins_close_embeddings_transitively():
    rng = np.random.default_rng(0)
    a, b = rng.normal(0, 1, 128), rng.normal(0, 1, 128)
    e = np.stack([a, b, a + 0.01, b + 0.02, a + 0.02])
    assert group_people(e).tolist() == [0, 1, 0, 1, 0]
    chain = np.stack([a, a + 0.5 / np.sqrt(128), a + 1.0 / np.sqrt(128)])  # steps of 0.5 < 0.6
    assert group_people(chain).tolist() == [0, 0, 0]
    assert len(group_people(np.zeros((0, 128)))) == 0


def test_holdout_rank_is_stable_and_by_name():
    assert holdout_rank("/a/b/photo.jpg") == holdout_rank("/elsewhere/photo.jpg")
    assert 0 <= holdout_rank("x.png") < 1 and holdout_rank("x.png") != holdout_rank("y.png")


def test_split_photos_by_person(tmp_path):
    """Two copies of one person never straddle the split; a faceless image is rejected with its
    reason; the split file lists both."""
    astro = load_photo("astronaut")
    Image.fromarray(astro).save(tmp_path / "astro_a.png")
    Image.fromarray(astro[:, ::-1]).save(tmp_path / "astro_b_mirrored.png")  # same person
    Image.fromarray(load_photo("grace_hopper")).save(tmp_path / "grace.jpg")
    Image.fromarray(np.full((200, 200, 3), 127, np.uint8)).save(tmp_path / "grey.png")
    (tmp_path / "notes.txt").write_text("not an image")
    s = split_photos(tmp_path, test_fraction=0.5, progress=False)
    names = lambda ps: sorted(Path(p).name for p in ps)  # noqa: E731
    assert names(s.train + s.test) == ["astro_a.png", "astro_b_mirrored.png", "grace.jpg"]
    astro_split = {Path(p).name: ("test" if p in s.test else "train") for p in s.train + s.test}
    assert astro_split["astro_a.png"] == astro_split["astro_b_mirrored.png"]
    assert s.test and s.train
    s.write(tmp_path / "photos.json")
    d = json.loads((tmp_path / "photos.json").read_text())
    assert d["rejected"] == {str(tmp_path / "grey.png"): ["no face found"]}
    assert d["people"][str(tmp_path / "astro_a.png")] == d["people"][str(tmp_path / "astro_b_mirrored.png")]


def test_synth_photos_cli_errors(tmp_path, capsys):
    from vfa.cli import main

    assert main(["synth", "--out", str(tmp_path / "w"), "--photos", str(tmp_path / "missing")]) == 2
    assert "not a folder of photos" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["synth", "--out", str(tmp_path / "w"), "--photos", str(empty)]) == 2
    assert "no usable face photo" in capsys.readouterr().err


@pytest.mark.skipif(not FACES.is_dir(), reason="../shared/data/faces is not here")
def test_real_photos_folder_filters_and_splits():
    """On the project's real photos most faces pass, rejected ones say why, and no person is on
    both sides."""
    s = split_photos(FACES, progress=False)
    assert len(s.train) >= 20 and len(s.test) >= 4
    assert not set(s.train) & set(s.test)
    test_people = {s.people[p] for p in s.test}
    assert not any(s.people[p] in test_people for p in s.train)
    assert all(c.reasons for c in s.checks if c.path not in s.people)


def test_world_from_photo_files(tmp_path):
    """An identity from a photo file renders as a face with the photo's texture, and clips of a
    photo world record the photo and the look."""
    from vfa.data.layout import ClipRef
    from vfa.synthetic.clips import synthesize
    from vfa.synthetic.photos import PhotoSplit

    photos = tmp_path / "photos"
    photos.mkdir()
    for name in ("astronaut", "grace_hopper"):
        Image.fromarray(load_photo(name)).save(photos / f"{name}.png")
    split = PhotoSplit(train=[str(photos / "astronaut.png")], test=[str(photos / "grace_hopper.png")],
                       checks=[], people={})
    res = synthesize(tmp_path / "w", people=2, clips_per_person=1, frames=3, size=64, seed=1,
                     test_people=1, n_vertices=2000, progress=False, photos=split, randomize=True)
    assert res["written"] == 2
    assert json.loads((tmp_path / "w" / "photos.json").read_text())["test"] == split.test
    meta = json.loads(ClipRef(tmp_path / "w", "test", "test000", "c000").meta_path.read_text())
    assert meta["synthetic"]["identity"]["photo"] == split.test[0]
    assert 0.6 < meta["synthetic"]["look"]["fill"] < 0.9
    with np.load(ClipRef(tmp_path / "w", "train", "train000", "c000").gt_path) as z:
        assert z["vertices"].shape[0] == 3


# ---------------------------------------------------------------------- randomised look
def _plane_depth(H=64, W=64, f=80.0, z0=0.5, slope=0.0):
    """Exact depth of the plane z = z0 + slope * X seen by a pinhole camera."""
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    u = np.arange(W)[None, :].repeat(H, 0)
    x = (u - K[0, 2]) / f  # X = x z  ->  z = z0 / (1 - slope x)
    return z0 / (1 - slope * x), K


def test_surface_cosine_of_planes():
    z, K = _plane_depth()
    cos = looks.surface_cosine(z, K)
    # a fronto-parallel plane: the cosine is the ray's angle to the optical axis
    u, v = 40, 20
    ray = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
    assert cos[v, u] == pytest.approx(1 / np.linalg.norm(ray), abs=1e-6)
    z2, K = _plane_depth(f=400.0, slope=3.0)  # tilted: normal (-3, 0, 1)/sqrt(10)
    cos2 = looks.surface_cosine(z2, K)
    X = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0]) * z2[v, u]
    n = np.array([-3.0, 0.0, 1.0]) / np.sqrt(10)
    assert cos2[v, u] == pytest.approx(abs(n @ (-X / np.linalg.norm(X))), abs=1e-6)
    assert (cos[0] == 0).all() and (cos[:, -1] == 0).all()  # borders have no neighbours


def test_sensor_depth_noise_holes_and_mm():
    rng = np.random.default_rng(0)
    z, K = _plane_depth(H=128, W=128, z0=1.0)
    z[:, :10] = 0  # background
    lk = looks.ClipLook(fill=0.8, fov_deg=20, light_direction=(0, 0, -1.0), ambient=0.4, diffuse=0.6,
                        light_rgb=(1, 1, 1), contrast=1, pixel_noise=0, depth_noise_m_at_1m=0.003,
                        grazing_cos=0.0, edge_drop=1.0)
    d = looks.sensor_depth(z, K, lk, rng)
    assert d.dtype == np.float32 and (d[:, :10] == 0).all()
    inner = d[5:-5, 15:-5]
    assert np.allclose(inner * 1000, np.round(inner * 1000), atol=1e-3)  # millimetres
    assert np.std(inner - z[5:-5, 15:-5]) == pytest.approx(0.003, rel=0.1)
    assert (d[:, 10] == 0).all()  # the silhouette edge is dropped (edge_drop 1)
    steep = looks.ClipLook(**{**lk.to_dict(), "grazing_cos": 0.5, "depth_noise_m_at_1m": 0.0, "edge_drop": 0.0})
    z2, K2 = _plane_depth(H=64, W=64, f=400.0, slope=4.0)  # seen at about 76 degrees: cosine about 0.24
    assert (looks.sensor_depth(z2, K2, steep, rng)[2:-2, 2:-2] == 0).all()


def test_depth_edges_marks_jumps_and_silhouettes():
    z = np.zeros((8, 8))
    z[2:6, 2:6] = 0.5
    z[2:6, 4:6] = 0.6  # a 10 cm step
    e = looks.depth_edges(z)
    assert e[2, 2] and e[3, 3] and e[3, 4] and not e[0, 0]
    assert not looks.depth_edges(np.full((5, 5), 0.5))[2, 2]


def test_look_color_keeps_background_black():
    rng = np.random.default_rng(1)
    lk = looks.sample_look(rng)
    img = np.full((16, 16, 3), 128, np.uint8)
    mask = np.zeros((16, 16), bool)
    mask[4:12, 4:12] = True
    out = looks.look_color(img, lk, mask, rng)
    assert (out[~mask] == 0).all() and out[mask].mean() > 60


# ---------------------------------------------------------------------- expressive trajectories
def test_expressive_events_widen_expressions_within_range():
    base = TrajectoryConfig(fps=30)
    e0, p0 = talking_trajectory(600, 3, base)
    e1, p1 = talking_trajectory(600, 3, TrajectoryConfig(fps=30, expressive_per_s=1.0))
    assert np.array_equal(p0, p1)  # the head's motion is drawn first, the events after
    for k, (lo, hi) in EXPRESSION_RANGE.items():
        i = EXPRESSIONS.index(k)
        assert lo <= e1[:, i].min() and e1[:, i].max() <= hi
    assert (e1.max(0) >= e0.max(0) - 1e-12).sum() >= len(EXPRESSIONS) - 1
    wink = np.abs(e1[:, EXPRESSIONS.index("blink_right")] - e1[:, EXPRESSIONS.index("blink_left")]).max()
    assert wink > 0.3  # one eye without the other
    assert np.array_equal(e0, talking_trajectory(600, 3, base)[0])  # default stream unchanged


# ---------------------------------------------------------------------- explained-motion scores
def _rot(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_kabsch_recovers_a_rigid_transform_and_is_optimal():
    rng = np.random.default_rng(0)
    A = rng.normal(0, 0.05, (50, 3))
    R0 = _rot(0.7) @ np.array([[1, 0, 0], [0, np.cos(0.3), -np.sin(0.3)], [0, np.sin(0.3), np.cos(0.3)]])
    B = A @ R0.T + np.array([0.01, -0.02, 0.3])
    R, t = ms.kabsch(A, B)
    assert np.allclose(R, R0, atol=1e-10) and np.allclose(A @ R.T + t, B, atol=1e-12)
    Bn = B + rng.normal(0, 0.003, B.shape)
    R, t = ms.kabsch(A, Bn)
    best = np.sum((A @ R.T + t - Bn) ** 2)
    for _ in range(50):  # no nearby rigid transform does better (slow reference)
        dR = _rot(rng.normal(0, 0.01)) @ R
        dt = t + rng.normal(0, 0.001, 3)
        assert np.sum((A @ dR.T + dt - Bn) ** 2) >= best - 1e-12
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_explained_scores_known_cases():
    rng = np.random.default_rng(2)
    rest = rng.normal(0, 0.05, (40, 3))
    T = 6
    gt = np.stack([rest @ _rot(0.05 * t).T + [0, 0, 0.004 * t] for t in range(T)])
    bump = np.zeros_like(rest)
    bump[:10, 2] = 0.005  # ten vertices deform by 5 mm from frame 1 on
    gt[1:] += bump @ np.eye(3)
    still = np.broadcast_to(gt[0], gt.shape)
    assert ms.explained_with_pose(gt, gt) == 1.0
    assert ms.explained_with_pose(still, gt) == 0.0
    assert ms.explained_with_pose(gt + (gt - still), gt) == pytest.approx(0.0)  # twice the motion
    # the rigid motion alone: perfect on pose, nothing of the deformation
    rigid = np.stack([rest @ _rot(0.05 * t).T + [0, 0, 0.004 * t] for t in range(T)])
    assert ms.explained_deforming(rigid, gt) == pytest.approx(0.0, abs=0.05)
    assert ms.explained_expression(gt, gt) == pytest.approx(1.0)
    half = np.stack([rest + 0.5 * (bump if t else 0) for t in range(T)])  # half the bump, no pose
    assert ms.explained_deforming(half, gt) == pytest.approx(0.5, abs=0.05)
    m = ms.deforming_mask(gt)
    assert not m[0].any() and m[1:, :10].all() and not m[1:, 10:].any()
    assert np.isnan(ms.explained_deforming(still, still))
    s = ms.motion_scores(half, gt, frames=[0, 3])
    assert s["deforming_vertex_frames"] == 10


def test_heldout_sequence_segments():
    from vfa.evaluation.heldout import SEGMENT_FRAMES, SEGMENTS, heldout_sequence

    expr, pose, seg = heldout_sequence(talk_frames=10)
    assert len(expr) == 1 + SEGMENT_FRAMES * len(SEGMENTS) + 10 and (expr[0] == 0).all()
    jaw = EXPRESSIONS.index("jaw_open")
    assert expr[seg["jaw"], jaw].max() == pytest.approx(0.8, abs=0.02)
    assert (expr[seg["smile"], jaw] == 0).all() and (pose == 0).all()
    _, pose2, _ = heldout_sequence(talk_frames=10, with_pose=True)
    assert (pose2[0] == 0).all() and np.abs(pose2[:, 5]).max() > 0.005


def test_synth_photos_cli_resumes_with_its_split(tmp_path, capsys):
    """A second `vfa synth --photos` into the same world keeps the split it started with, even
    when the folder has changed since."""
    from vfa.cli import main

    photos = tmp_path / "photos"
    photos.mkdir()
    for name in ("astronaut", "grace_hopper"):
        Image.fromarray(load_photo(name)).save(photos / f"{name}.png")
    args = ["synth", "--out", str(tmp_path / "w"), "--photos", str(photos), "--people", "2",
            "--test-people", "1", "--clips-per-person", "1", "--frames", "2", "--size", "32",
            "--vertices", "2000", "--quiet"]
    assert main(args) == 0
    first = json.loads((tmp_path / "w" / "photos.json").read_text())
    assert len(first["train"]) == 1 and len(first["test"]) == 1
    Image.fromarray(load_photo("astronaut")[:, ::-1]).save(photos / "another.png")
    assert main(args + ["--clips-per-person", "2"]) == 0
    out = capsys.readouterr().out
    assert "resuming with the photo split" in out and "2 clips written" in out
    assert json.loads((tmp_path / "w" / "photos.json").read_text()) == first


def test_shards_write_the_world_between_them(tmp_path):
    from vfa.synthetic.clips import synthesize

    kw = dict(people=3, clips_per_person=1, frames=2, size=32, seed=2, test_people=1, n_vertices=2000,
              progress=False)
    a = synthesize(tmp_path, shard=(0, 2), **kw)
    b = synthesize(tmp_path, shard=(1, 2), **kw)
    assert (a["written"], b["written"]) == (2, 1)
    assert synthesize(tmp_path, **kw) == {"written": 0, "skipped": 3, "clips": 3}
    with pytest.raises(ValueError, match="shard"):
        synthesize(tmp_path, shard=(2, 2), **kw)


def test_heldout_network_options_reach_the_network_run_alone():
    """``heldout_people.py --set/--rt``: the network's run takes them over the benchmark's own
    fields (``--set flow=generator`` too); the landmark baseline's cached run never sees them."""
    from vfa.evaluation.heldout import animate_options

    extra = {"flow": "generator", "smooth_frames": 0.0, "rig": {"one_euro": [1.0, 50.0]}}
    net = animate_options("network", "ck.safetensors", network_options=extra, flow="dense", head="depth",
                          batch_size=4, crop_scale=None)
    assert (net.motion, net.eyes, net.flow, net.head, net.smooth_frames) == ("vfa", "network", "generator", "depth", 0.0)
    assert net.rig == {"one_euro": [1.0, 50.0]} and net.checkpoint == "ck.safetensors" and not net.preview
    lm = animate_options("landmarks", "ck.safetensors", network_options=extra, flow="dense", head="depth",
                         batch_size=4, crop_scale=None)
    assert (lm.motion, lm.flow, lm.rig, lm.smooth_frames) == ("landmarks", "dense", None, 1.0)
