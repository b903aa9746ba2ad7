"""The synthetic face template, its refinement and its expression fields (pure geometry)."""

import itertools

import numpy as np
import pytest

from vfa.geometry.geodesic import edge_distance_from
from vfa.synthetic.expressions import EXPRESSIONS, ExpressionRig, TrajectoryConfig, talking_trajectory
from vfa.synthetic.identity import identity_shape, sample_identity
from vfa.synthetic.interior import split_loop
from vfa.synthetic.refine import build_refinement, split_for, vertex_count
from vfa.synthetic.template import (FACE_WIDTH_M, N_LANDMARKS, PHOTOS, boundary_loops,
                                         face_template, photo_landmarks, tesselation_triangles)


def _one_hot(name, value=1.0):
    e = np.zeros(len(EXPRESSIONS))
    e[EXPRESSIONS.index(name)] = value
    return e


def test_tesselation_drops_exactly_the_two_spurious_cliques():
    from mediapipe.python.solutions import face_mesh as fm

    tris = tesselation_triangles()
    assert tris.shape == (852, 3)
    assert tris.max() == N_LANDMARKS - 1
    edges = {tuple(sorted(e)) for e in fm.FACEMESH_TESSELATION}
    assert len(edges) == 1322
    # every kept triangle is a clique of the edge set, every edge is used, and no edge has > 2
    used = {tuple(sorted(e)) for t in tris.tolist() for e in itertools.combinations(t, 2)}
    assert used == edges
    keep = {tuple(t) for t in tris.tolist()}
    assert (49, 64, 129) not in keep and (279, 294, 358) not in keep


@pytest.mark.parametrize("photo", PHOTOS)
def test_template_is_metric_oriented_open_face(photo):
    t = face_template(photo)
    assert t.vertices.shape == (N_LANDMARKS, 3) and t.faces.shape == (852, 3)
    assert t.face_width == pytest.approx(FACE_WIDTH_M, rel=1e-9)
    # vertex i is landmark i: the similarity of the photo frame maps landmark i onto vertex i
    lm = photo_landmarks(photo)[:N_LANDMARKS]
    mapped = lm @ t.photo_to_head[:3, :3].T + t.photo_to_head[:3, 3]
    np.testing.assert_allclose(mapped, t.vertices, atol=1e-12)
    # consistent winding (each directed edge once) and normals out of the face (+z)
    e = np.concatenate([t.faces[:, [0, 1]], t.faces[:, [1, 2]], t.faces[:, [2, 0]]])
    assert len({tuple(x) for x in e.tolist()}) == len(e)
    v = t.vertices
    n = np.cross(v[t.faces[:, 1]] - v[t.faces[:, 0]], v[t.faces[:, 2]] - v[t.faces[:, 0]])
    assert (n[:, 2] > 0).mean() > 0.9
    # outer boundary + mouth + two eyes; the mouth is the inner lip loop
    assert len(boundary_loops(t.faces)) == 4
    assert {13, 14, 78, 308}.issubset(set(t.mouth.tolist()))
    assert {33, 133, 159, 145}.issubset(set(t.eye_right.tolist()))
    assert {263, 362, 386, 374}.issubset(set(t.eye_left.tolist()))
    # UVs are the landmark positions in the photo
    h, w = t.photo.shape[:2]
    np.testing.assert_allclose(t.uv * [w, h], lm[:, :2], atol=1e-9)
    # face about 14 cm wide, 15-20 cm tall, nose in front
    height = np.ptp(v[:, 1])
    assert 0.14 < height < 0.21
    assert np.argmax(v[:, 2]) in (1, 4, 5, 195, 197)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_refinement_interpolates_landmarks_and_reproduces_affine_maps(n):
    t = face_template("astronaut")
    r = build_refinement(t.faces, n)
    assert r.n_vertices == vertex_count(n)
    v = r.apply(t.vertices)
    np.testing.assert_allclose(v[:N_LANDMARKS], t.vertices, atol=1e-12)
    # rows sum to one: constants survive, so any similarity commutes with the smoothing
    np.testing.assert_allclose(r.apply(np.full((N_LANDMARKS, 2), 0.7)), 0.7, atol=1e-9)
    rot = np.linalg.qr(np.random.default_rng(n).normal(size=(3, 3)))[0]
    moved = r.apply(2.0 * t.vertices @ rot.T + [0.1, -0.2, 0.3])
    np.testing.assert_allclose(moved, 2.0 * v @ rot.T + [0.1, -0.2, 0.3], atol=1e-9)
    # the fine mesh covers the template: each fine vertex near its linear parent position
    lin = np.einsum("nk,nkd->nd", r.parent_bary, t.vertices[t.faces[r.parent_face]])
    assert np.linalg.norm(v - lin, axis=1).max() < 0.006
    assert len(boundary_loops(r.faces)) == 4


def test_refinement_densities_and_smoothness():
    assert [vertex_count(split_for(k)) for k in (2000, 10000, 50000)] == [1790, 10868, 52028]
    t = face_template("grace_hopper")
    coarse_r, fine_r = build_refinement(t.faces, 1), build_refinement(t.faces, 5)
    # dihedral angles: the smoothed mesh bends less across an edge than the polygonal template
    def max_bend(v, f):
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        import trimesh

        m = trimesh.Trimesh(v, f, process=False)
        adj = m.face_adjacency
        return np.degrees(np.arccos(np.clip(np.einsum("nd,nd->n", n[adj[:, 0]], n[adj[:, 1]]), -1, 1)))

    b0 = max_bend(coarse_r.apply(t.vertices), coarse_r.faces)
    b1 = max_bend(fine_r.apply(t.vertices), fine_r.faces)
    assert np.percentile(b1, 95) < 0.5 * np.percentile(b0, 95)


@pytest.mark.parametrize("photo", PHOTOS)
def test_inner_lips_far_apart_on_the_surface_close_in_space(photo):
    import potpourri3d as pp3d

    t = face_template(photo)
    r = build_refinement(t.faces, 2)
    v = r.apply(t.vertices)
    upper, lower = split_loop(t.vertices, t.faces, t.mouth)
    assert 13 in upper and 14 in lower
    solver = pp3d.MeshHeatMethodDistanceSolver(v, r.faces)
    for up, lo in ((13, 14), (82, 87), (312, 317)):
        geo = solver.compute_distance(up)[lo]
        euc = np.linalg.norm(v[up] - v[lo])
        print(f"{photo}: lip {up}-{lo} euclidean {euc * 1000:.1f} mm, geodesic {geo * 1000:.1f} mm")
        assert euc < 0.02  # the lips touch or nearly (astronaut smiles with parted lips)
        assert geo > 0.02 and geo > 2.0 * euc  # around a mouth corner


def _template_rig(photo="astronaut"):
    from vfa.synthetic.interior import Interior

    t = face_template(photo)
    loops = {"outer": t.outer, "mouth": t.mouth, "eye_right": t.eye_right, "eye_left": t.eye_left}
    inter = Interior(t.vertices, t.faces, (640, 512), loops=loops)
    return t, ExpressionRig.from_template(t.vertices, t.faces, loops,
                                          np.stack([e.centre for e in inter.eyes]))


def test_expressions_are_local_plausible_and_the_upper_lip_stays():
    t, rig = _template_rig("grace_hopper")
    rest = rig.deform(np.zeros(len(EXPRESSIONS)))
    np.testing.assert_allclose(rest, t.vertices)
    jaw = rig.deform(_one_hot("jaw_open")) - rest
    assert jaw[14, 1] < -0.01 and jaw[152, 1] < -0.015  # lower lip and chin drop
    assert np.linalg.norm(jaw[13]) < 0.001  # the upper lip does not follow the jaw
    assert np.abs(jaw[[1, 4, 10, 33, 263]]).max() < 1e-6  # nose, forehead, eyes do not move
    smile = rig.deform(_one_hot("smile")) - rest
    assert smile[61, 1] > 0.004 and smile[291, 1] > 0.004 and smile[61, 0] < 0 < smile[291, 0]
    frown = rig.deform(_one_hot("frown")) - rest
    assert frown[61, 1] < -0.003 and frown[291, 1] < -0.003
    pucker = rig.deform(_one_hot("pucker")) - rest
    assert pucker[0, 2] > 0.004 and pucker[61, 0] > 0 > pucker[291, 0]
    brow = rig.deform(_one_hot("brow")) - rest
    brow_lo = rig.deform(_one_hot("brow", -1.0)) - rest
    assert brow[105, 1] > 0.003 and brow_lo[105, 1] < -0.003 and np.abs(brow[152]).max() < 1e-4
    puff = rig.deform(_one_hot("cheek_puff")) - rest
    assert np.linalg.norm(puff[50]) > 0.005 and np.linalg.norm(puff[10]) < 0.001
    for name in EXPRESSIONS:  # smooth: neighbouring vertices move alike; bounded magnitude
        d = rig.deform(_one_hot(name)) - rest
        e = np.concatenate([t.faces[:, [0, 1]], t.faces[:, [1, 2]]])
        rel = np.linalg.norm(d[e[:, 0]] - d[e[:, 1]], axis=1) / np.linalg.norm(
            t.vertices[e[:, 0]] - t.vertices[e[:, 1]], axis=1)
        assert np.linalg.norm(d, axis=1).max() < 0.045, name
        assert np.percentile(rel, 99) < 1.5, name  # strain; lip corners stretch most


def test_lip_press_closes_the_parted_lips_and_blink_closes_the_eye():
    t, rig = _template_rig("astronaut")
    rest = t.vertices
    gap0 = rest[13, 1] - rest[14, 1]
    assert gap0 > 0.005  # parted in the photo
    pressed = rig.deform(_one_hot("lip_press"))
    assert abs(pressed[13, 1] - pressed[14, 1]) < 0.25 * gap0
    for name, loop, up, lo in (("blink_right", t.eye_right, 159, 145), ("blink_left", t.eye_left, 386, 374)):
        closed = rig.deform(_one_hot(name))
        assert abs(closed[up, 1] - closed[lo, 1]) < 0.25 * abs(rest[up, 1] - rest[lo, 1])
        # the lid slides over the eyeball: its distance to the ball centre is kept
        c = rig.eye_centres[0 if name == "blink_right" else 1]
        assert np.linalg.norm(closed[up] - c) == pytest.approx(np.linalg.norm(rest[up] - c), rel=1e-9)


def test_blink_interval_sets_how_often_the_eyes_close():
    def blinks(cfg):
        b = talking_trajectory(600, seed=3, config=cfg)[0][:, EXPRESSIONS.index("blink_left")]
        return int(((b[1:] > 0.5) & (b[:-1] <= 0.5)).sum())  # closings in 20 s

    default, frequent = blinks(TrajectoryConfig()), blinks(TrajectoryConfig(blink_interval_s=(0.5, 1.0)))
    assert 2 <= default <= 11  # every 2-6 s
    assert 18 <= frequent <= 41  # every 0.5-1 s (a blink itself lasts up to 0.22 s)


def test_talking_trajectory_is_seeded_smooth_and_speech_like():
    fps = 30.0
    e1, p1 = talking_trajectory(300, seed=7)
    e2, p2 = talking_trajectory(300, seed=7)
    e3, _ = talking_trajectory(300, seed=8)
    np.testing.assert_array_equal(e1, e2)
    np.testing.assert_array_equal(p1, p2)
    assert not np.allclose(e1, e3)
    from vfa.synthetic.expressions import EXPRESSION_RANGE

    for k, name in enumerate(EXPRESSIONS):
        lo, hi = EXPRESSION_RANGE[name]
        assert lo <= e1[:, k].min() and e1[:, k].max() <= hi
    jaw = e1[:, EXPRESSIONS.index("jaw_open")]
    assert jaw.max() > 0.2
    # syllable rhythm: most of the jaw's varying energy at 2-8 Hz, little above 10 Hz
    spec = np.abs(np.fft.rfft(jaw - jaw.mean())) ** 2
    f = np.fft.rfftfreq(len(jaw), 1 / fps)
    assert spec[(f > 1.5) & (f < 8)].sum() > 0.4 * spec[f > 0.2].sum()
    assert spec[f > 10].sum() < 0.05 * spec.sum()
    blink = e1[:, EXPRESSIONS.index("blink_right")]
    assert (blink > 0.8).any()  # 10 s has blinks
    # head motion: smooth, within the configured ranges, moving along the camera axis too
    cfg = TrajectoryConfig()
    assert np.abs(np.diff(p1[:, :3], axis=0)).max() < 1.5  # degrees per frame
    assert np.abs(p1[:, 0]).max() <= 1.6 * cfg.yaw_deg
    assert np.ptp(p1[:, 5]) > 0.005


def test_identities_vary_and_splits_are_disjoint():
    a, b = sample_identity(0, "train", 0), sample_identity(0, "train", 1)
    assert a == sample_identity(0, "train", 0)
    assert a.photo != b.photo
    test = [sample_identity(0, "test", i).name for i in range(3)]
    train = [sample_identity(0, "train", i).name for i in range(3)]
    assert not set(test) & set(train)
    shapes = [identity_shape(sample_identity(0, "train", i)) for i in (0, 2)]  # same photo
    assert np.abs(shapes[0] - shapes[1]).max() > 0.002
    for s in shapes:
        width = np.linalg.norm(s[454] - s[234])
        assert 0.12 < width < 0.16
    d = edge_distance_from(shapes[0], face_template("astronaut").faces, [1])
    assert np.isfinite(d).all()
