"""Synthetic heads and clips: openings never show background, interior never pokes out, clips
on disk agree with their ground truth, are reproducible, resumable, and look like faces."""

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vfa.synthetic.clips import plan_clips, synthesize, write_clip
from vfa.synthetic.expressions import EXPRESSIONS
from vfa.synthetic.interior import hole_loops
from vfa.synthetic.world import build_head, sample_identity, template_head

SMALL = 2000  # face vertices for fast tests


def _expr(**kw):
    e = np.zeros(len(EXPRESSIONS))
    for k, v in kw.items():
        e[EXPRESSIONS.index(k)] = v
    return e


def _polygon_mask(uv, w, h):
    from matplotlib.path import Path as MPath

    yy, xx = np.mgrid[0:h, 0:w]
    inside = MPath(uv).contains_points(np.stack([xx.ravel(), yy.ravel()], 1), radius=-1.0)
    return inside.reshape(h, w)


def check_openings_and_interior(head, expr, pose, size=192):
    """Pixels inside the projected mouth/eye openings are foreground; the interior is never in
    front of the face surface. Returns the number of opening pixels checked."""
    from vfa.geometry.mesh import Mesh
    from vfa.geometry.render import Renderer

    cam = head.camera(size)
    v = head.vertices(expr, pose)
    full = Renderer(head.mesh(vertices=v)).render(cam)
    face_only = Renderer(Mesh(vertices=v[: head.n_face_vertices], faces=head.face_faces)).render(cam)
    loops = hole_loops(head.rest_face, head.face_faces)
    checked = 0
    for key in ("mouth", "eye_right", "eye_left"):
        uv = cam.project(v[loops[key]])[:, :2]
        inside = _polygon_mask(uv, size, size)
        checked += int(inside.sum())
        assert full.mask[inside].all(), f"background visible through the {key}"
    # where the face-only render sees the face's outside (not its back through an opening),
    # the full render must see that same face surface, never an interior part in front of it
    ff = head.face_faces
    fn = np.cross(v[ff[:, 1]] - v[ff[:, 0]], v[ff[:, 2]] - v[ff[:, 0]])
    hit = face_only.mask
    view = face_only.points_world()[hit] - cam.center
    front = np.zeros_like(hit)
    front[hit] = np.einsum("nd,nd->n", fn[face_only.tri_id[hit]], view) < 0
    interior_hit = full.tri_id >= head.n_face_faces
    in_front = front & interior_hit & (full.depth < face_only.depth - 1e-4)
    assert in_front.sum() == 0, f"interior pokes through the face at {in_front.sum()} pixels"
    return checked


@pytest.mark.parametrize("photo", ["astronaut", "grace_hopper"])
def test_openings_show_cavity_teeth_or_eyeballs_never_background(photo):
    head = template_head(photo, SMALL)
    n = 0
    for expr, pose in ((_expr(), None), (_expr(jaw_open=1.0), None),
                       (_expr(jaw_open=0.6, smile=1.0, brow=1.0), [25, -10, 5, 0, 0, 0]),
                       (_expr(jaw_open=0.4, pucker=1.0, blink_left=0.5), [-30, 12, -6, 0.01, 0, 0.03]),
                       (_expr(frown=1.0, lip_press=1.0, cheek_puff=1.0, brow=-1.0), [10, 5, 0, 0, 0, 0])):
        n += check_openings_and_interior(head, expr, pose)
    assert n > 500  # the openings cover a real number of pixels


def test_head_layout_and_identity_variation():
    a = build_head(sample_identity(0, "train", 0), SMALL)
    b = build_head(sample_identity(0, "test", 0), SMALL)
    assert a.n_face_vertices == 1790 and a.faces.shape[0] == len(a.corner_uv)
    rest = a.vertices()
    np.testing.assert_allclose(rest[: a.n_face_vertices], a.rest_face)
    # landmark vertices 0..467 of the refined head are the identity's template vertices
    from vfa.synthetic.identity import identity_shape

    np.testing.assert_allclose(a.rest_face[:468], identity_shape(a.identity), atol=1e-12)
    ca, cb = a.render(a.camera(128)), b.render(b.camera(128))
    assert ca.mask.mean() > 0.3 and cb.mask.mean() > 0.3
    ma, mb = ca.color[ca.mask].mean(0), cb.color[cb.mask].mean(0)
    assert np.abs(ma - mb).max() > 3  # appearance differs between identities


def _tree_digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_files_and_resume(tmp_path):
    kw = dict(people=2, clips_per_person=1, frames=4, size=96, seed=11, n_vertices=SMALL, progress=False)
    r1 = synthesize(tmp_path / "a", **kw)
    r2 = synthesize(tmp_path / "b", **kw)
    assert r1 == r2 == {"written": 2, "skipped": 0, "clips": 2}
    da, db = _tree_digest(tmp_path / "a"), _tree_digest(tmp_path / "b")
    assert da == db and len(da) == 8
    assert any(k.startswith("train/") for k in da) and any(k.startswith("test/") for k in da)
    other = synthesize(tmp_path / "c", **{**kw, "seed": 12})
    assert other["written"] == 2
    assert _tree_digest(tmp_path / "c") != da
    # resume: a complete world is skipped; a removed clip is redone identically
    (tmp_path / "a" / "test" / "test000" / "color" / "c000.mp4").unlink()
    r3 = synthesize(tmp_path / "a", **kw)
    assert r3 == {"written": 1, "skipped": 1, "clips": 2}
    assert _tree_digest(tmp_path / "a") == db


def test_interrupted_clip_leaves_nothing_and_rerun_completes(tmp_path, monkeypatch):
    import vfa.synthetic.clips as clips_mod

    real = clips_mod.render_frames

    def dying(head, expr, pose, camera, *look):
        for t, frame in enumerate(real(head, expr, pose, camera, *look)):
            if t == 2:
                raise KeyboardInterrupt
            yield frame

    monkeypatch.setattr(clips_mod, "render_frames", dying)
    kw = dict(people=1, clips_per_person=2, frames=4, size=64, seed=3, n_vertices=SMALL, progress=False)
    with pytest.raises(KeyboardInterrupt):
        synthesize(tmp_path, **kw)
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []  # no half clip, no temporaries
    monkeypatch.setattr(clips_mod, "render_frames", real)
    assert synthesize(tmp_path, **kw) == {"written": 2, "skipped": 0, "clips": 2}


def test_depth_on_disk_equals_the_ground_truth_mesh_depth(tmp_path):
    import trimesh

    from vfa.data.layout import iter_clip, list_clips, read_meta

    spec = plan_clips(5, 1, 1, 0)[0]
    ref = write_clip(tmp_path, spec, seed=5, n_frames=5, size=128, n_vertices=SMALL)
    gt = np.load(ref.gt_path)
    meta = read_meta(ref)
    K, R, t = gt["camera_K"], gt["camera_R"], gt["camera_t"]
    np.testing.assert_allclose(meta["K"], K)
    assert gt["vertices"].shape == (5, len(gt["rest_vertices"]), 3)
    assert gt["expression"].shape == (5, len(EXPRESSIONS)) and gt["pose"].shape == (5, 6)
    assert list_clips(tmp_path) == [ref]
    h = w = 128
    vv, uu = np.mgrid[0:h, 0:w]
    rays_cam = np.stack([uu, vv, np.ones_like(uu)], -1).reshape(-1, 3) @ np.linalg.inv(K).T
    origin = -R.T @ t
    dirs = rays_cam @ R  # camera -> world (R^T d)
    n_fg = 0
    for k, frame in enumerate(iter_clip(ref)):
        # an independent ray cast (trimesh) against the stored GT mesh of this frame
        mesh = trimesh.Trimesh(gt["vertices"][k].astype(np.float64), gt["faces"], process=False)
        loc, ray, _ = mesh.ray.intersects_location(np.tile(origin, (len(dirs), 1)), dirs,
                                                   multiple_hits=False)
        z = np.zeros(h * w)
        z[ray] = (loc - origin) @ R[2]  # camera z of the hit
        z = z.reshape(h, w)
        both = (z > 0) & (frame.depth > 0)
        mismatch = (z > 0) != (frame.depth > 0)
        assert mismatch.mean() < 0.003  # silhouettes agree (a few grazing pixels)
        assert np.abs(frame.depth[both] - z[both]).max() <= 0.0005 + 2e-5  # whole millimetres
        n_fg += int(both.sum())
    assert n_fg > 5 * 0.25 * h * w


def test_mediapipe_finds_a_face_in_rendered_frames(tmp_path):
    synthesize(tmp_path, people=2, clips_per_person=1, frames=12, size=256, seed=2,
               n_vertices=SMALL, progress=False)
    found, total = _detections(tmp_path)
    rate = found / total
    print(f"MediaPipe face detection rate: {found}/{total} = {rate:.1%}")
    assert total == 24 and rate >= 0.95


@pytest.mark.slow
def test_mediapipe_detection_rate_over_a_larger_world(tmp_path):
    synthesize(tmp_path, people=6, clips_per_person=2, frames=30, size=256, seed=21, progress=False)
    found, total = _detections(tmp_path)
    print(f"MediaPipe face detection rate: {found}/{total} = {found / total:.1%}")
    assert found / total >= 0.95


@pytest.mark.parametrize("args, message", [
    (["--people", "0"], "between 1 and"),
    (["--frames", "-3"], "between 1 and"),
    (["--size", "255"], "must be even"),
    (["--size", "abc"], "expected an integer"),
    (["--people", "2", "--test-people", "3"], "cannot exceed"),
    (["--blink-every", "3", "1"], "--blink-every needs"),
    (["--blink-every", "0.1", "1"], "--blink-every needs"),
    (["--expressive-per-s", "-1"], "between 0 and 10"),
    (["--expressive-per-s", "many"], "expected a number"),
    (["--head-motion", "-0.5"], "between 0 and 10"),
    (["--expressions", "smiling"], "invalid choice"),
])
def test_cli_rejects_out_of_range_arguments(tmp_path, args, message):
    proc = subprocess.run([sys.executable, "-m", "vfa.cli", "synth", "--out", str(tmp_path / "o"), *args],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()


def test_cli_writes_a_world_with_progress(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "vfa.cli", "synth", "--out", str(tmp_path), "--people", "1",
                           "--clips-per-person", "1", "--frames", "2", "--size", "64", "--seed", "1",
                           "--vertices", "2000"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "vfa synth" in proc.stderr  # tqdm bar
    assert "1 clips written" in proc.stdout
    assert (tmp_path / "train" / "train000" / "gt" / "c000.npz").is_file()


def _detections(root):
    """(frames where MediaPipe finds a face, frames) over every clip under ``root``."""
    from mediapipe.python.solutions import face_mesh as fm

    from vfa.data.layout import iter_clip, list_clips

    found = total = 0
    with fm.FaceMesh(static_image_mode=True, max_num_faces=1) as det:
        for ref in list_clips(root):
            for frame in iter_clip(ref):
                total += 1
                found += det.process(frame.color).multi_face_landmarks is not None
    return found, total


def test_expressive_rate_reaches_the_written_clips(tmp_path):
    """``synthesize(expressive_per_s=...)`` (``vfa synth --expressive-per-s``): the clips' ground
    truth carries the events; the default world is unchanged by the option's existence."""
    kw = dict(people=1, clips_per_person=1, frames=30, size=64, seed=3, test_people=0, n_vertices=2000,
              progress=False, fps=10.0)
    synthesize(tmp_path / "plain", **kw)
    synthesize(tmp_path / "lively", expressive_per_s=3.0, **kw)
    synthesize(tmp_path / "zero", expressive_per_s=0.0, **kw)

    def expr(world):
        with np.load(next((tmp_path / world).glob("*/*/gt/*.npz"))) as g:
            return g["expression"]

    assert np.array_equal(expr("plain"), expr("zero"))
    change = lambda e: (e.max(0) - e.min(0)).sum()  # noqa: E731
    assert change(expr("lively")) > change(expr("plain")) + 0.5
    with pytest.raises(ValueError, match="expressive_per_s"):
        synthesize(tmp_path / "bad", expressive_per_s=-1.0, **kw)


def test_head_motion_zero_keeps_the_head_still_and_the_expressions(tmp_path):
    """``synthesize(head_motion=0)`` (``vfa synth --head-motion 0``): every frame's pose is zero,
    the expressions are those of the default world frame for frame, and half the motion halves the
    pose (tanh's limit scales with it); a negative factor is refused."""
    kw = dict(people=1, clips_per_person=1, frames=30, size=64, seed=3, test_people=0, n_vertices=2000,
              progress=False, fps=10.0, randomize=True)
    for name, f in (("plain", None), ("still", 0.0), ("half", 0.5)):
        synthesize(tmp_path / name, head_motion=f, **kw)

    def gt(world):
        with np.load(next((tmp_path / world).glob("*/*/gt/*.npz"))) as g:
            return g["expression"], g["pose"]

    (e0, p0), (e1, p1), (e2, p2) = gt("plain"), gt("still"), gt("half")
    assert np.abs(p0).max() > 1.0 and not np.any(p1)
    np.testing.assert_array_equal(e0, e1)
    np.testing.assert_allclose(p2, 0.5 * p0, rtol=1e-6, atol=1e-9)
    with pytest.raises(ValueError, match="head_motion"):
        synthesize(tmp_path / "bad", head_motion=-1.0, **kw)


def test_single_expressions_come_one_at_a_time_from_neutral(tmp_path):
    """``TrajectoryConfig(style="single")`` (``vfa synth --expressions single``): at most one
    expression moves in any frame (a blink's two eyes count as one), every one of them comes in
    some clip, each returns to neutral before the next starts, and the head moves exactly as a
    talking clip of the same seed; the style reaches the world's clips and an unknown one is
    refused."""
    from vfa.synthetic.expressions import EXPRESSIONS, TrajectoryConfig, talking_trajectory

    groups = [[EXPRESSIONS.index(k)] for k in EXPRESSIONS if not k.startswith("blink")]
    groups.append([EXPRESSIONS.index("blink_right"), EXPRESSIONS.index("blink_left")])
    seen = set()
    for seed in range(40):
        e, p = talking_trajectory(60, seed, TrajectoryConfig(fps=10.0, style="single"))
        active = np.stack([np.abs(e[:, g]).max(1) > 0 for g in groups], axis=1)  # (T, groups)
        assert active.sum(1).max() <= 1
        which = np.where(active.any(1), active.argmax(1), -1)
        change = np.nonzero((which[1:] != which[:-1]) & (which[1:] >= 0) & (which[:-1] >= 0))[0]
        assert len(change) == 0  # one expression never turns into another without neutral between
        seen |= set(which[which >= 0].tolist())
        assert np.all(e >= -1) and np.all(e <= 1)
        np.testing.assert_array_equal(p, talking_trajectory(60, seed, TrajectoryConfig(fps=10.0))[1])
    assert seen == set(range(len(groups)))
    with pytest.raises(ValueError, match="style"):
        talking_trajectory(10, 0, TrajectoryConfig(style="smiling"))
    kw = dict(people=1, clips_per_person=1, frames=20, size=64, seed=3, test_people=0, n_vertices=2000,
              progress=False, fps=10.0)
    synthesize(tmp_path / "single", style="single", **kw)
    meta = json.loads(next((tmp_path / "single").glob("*/*/meta/*.json")).read_text())
    assert meta["synthetic"]["trajectory"]["style"] == "single"
    with np.load(next((tmp_path / "single").glob("*/*/gt/*.npz"))) as g:
        assert (np.abs(g["expression"]) > 0).sum(1).max() <= 2
    with pytest.raises(ValueError, match="style"):
        synthesize(tmp_path / "bad", style="smiling", **kw)
