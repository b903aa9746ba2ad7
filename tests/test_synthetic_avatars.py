"""Avatars of other topologies: their own triangulations, transferred expressions, GT animation."""

import numpy as np
import pytest
import trimesh

from vfa.synthetic.avatars import make_avatar
from vfa.synthetic.expressions import EXPRESSIONS, talking_trajectory
from vfa.synthetic.template import boundary_loops, face_template


def _frames():
    eye = np.eye(len(EXPRESSIONS))
    brow_lower = -eye[EXPRESSIONS.index("brow")]
    expr, _ = talking_trajectory(60, seed=4)
    return np.concatenate([eye, brow_lower[None], expr[::6]])


def transfer_error(avatar, reference=None, max_dist=1e-4, q=100):
    """Per frame, max distance (m) between an avatar vertex's motion and the reference face's
    motion at the corresponding surface point, found independently by closest point."""
    ref = avatar.reference if reference is None else reference
    ff = ref.face_faces
    tm = trimesh.Trimesh(ref.rest_face, ff, process=False)
    nf = avatar.head.n_face_vertices
    p = avatar.head.rest_face
    cp, dist, tri = trimesh.proximity.closest_point(tm, p)
    assert dist.max() < max_dist  # the avatar lies on the reference surface
    bary = trimesh.triangles.points_to_barycentric(tm.triangles[tri], cp)
    errors, motions = [], []
    for e in _frames():
        d_avatar = avatar.vertices(e)[:nf] - p
        moved = ref.vertices(e)[: ref.n_face_vertices]
        d_ref = np.einsum("nk,nkd->nd", bary, moved[ff[tri]]) - cp
        errors.append(np.percentile(np.linalg.norm(d_avatar - d_ref, axis=1), q))
        motions.append(np.linalg.norm(d_ref, axis=1).max())
    return np.array(errors), np.array(motions), ref.rig.face_width


def test_remeshed_avatar_is_a_new_triangulation_whose_motion_matches_the_template():
    av = make_avatar("remeshed")
    h = av.head
    assert 2500 < h.n_face_vertices < 3800
    # none of its vertices is a landmark
    lm = face_template("astronaut").vertices
    d = np.linalg.norm(h.rest_face[:, None, :] - lm[None, :, :], axis=2).min()
    assert d > 1e-5
    assert len(boundary_loops(h.face_faces)) == 4  # outer boundary, mouth, two eyes
    err, motion, width = transfer_error(av)
    print(f"remeshed: max transfer error {err.max() * 1000:.3f} mm (1% face width = {width * 10:.2f} mm), "
          f"max motion {motion.max() * 1000:.1f} mm")
    assert motion.max() > 0.02  # the frames do move the face
    assert err.max() < 0.01 * width
    # against a coarser, independently refined template (2k vertices; its surface differs from
    # the 10k reference by up to ~0.6 mm): most points still agree within 1 % of face width
    from vfa.synthetic.world import template_head

    err2, _, _ = transfer_error(av, template_head("astronaut", 2000), max_dist=0.001, q=99)
    print(f"remeshed vs 2k template: 99th percentile error {err2.max() * 1000:.3f} mm")
    assert err2.max() < 0.01 * width
    # GT animation is the rig, frame by frame, in the avatar's vertex order
    expr, pose = talking_trajectory(5, seed=9)
    gt = av.animate(expr, pose)
    assert gt.shape == (5, av.n_vertices, 3) and gt.dtype == np.float32
    np.testing.assert_allclose(gt[3], av.vertices(expr[3], pose[3]), atol=1e-6)


def test_stylised_avatar_has_exaggerated_proportions_and_a_non_skin_texture():
    av, base = make_avatar("stylised"), make_avatar("remeshed")
    r, b = av.head.rest_face, base.reference.rest_face
    assert av.head.n_face_vertices > 6000
    # bigger eye openings relative to the face width, narrower chin region, longer nose
    from vfa.synthetic.interior import hole_loops

    def eye_width(v, f):
        loops = hole_loops(v, f)
        return np.ptp(v[loops["eye_left"], 0])

    assert eye_width(r, av.head.face_faces) > 1.2 * eye_width(b, base.reference.face_faces)
    assert r[:, 2].max() > b[:, 2].max() + 0.008
    cam = av.head.camera(128)
    res = av.head.render(cam)
    skin = av.reference.render(av.reference.camera(128))
    greener = lambda c: (c[..., 1].astype(int) > c[..., 0]).mean()  # noqa: E731 skin is redder
    assert greener(res.color[res.mask]) > 0.4 and greener(skin.color[skin.mask]) < 0.05
    jaw = av.vertices(np.eye(len(EXPRESSIONS))[EXPRESSIONS.index("jaw_open")]) - av.vertices()
    assert jaw[:, 1].min() < -0.015  # it animates, with exaggerated motion


def test_avatar_openings_never_show_background():
    from test_synthetic_world import check_openings_and_interior

    e = np.zeros(len(EXPRESSIONS))
    e[EXPRESSIONS.index("jaw_open")] = 0.8
    for kind in ("remeshed", "stylised"):
        av = make_avatar(kind)
        for pose in (None, [20, -8, 0, 0, 0, 0]):
            check_openings_and_interior(av.head, e, pose, size=160)


@pytest.mark.slow
def test_dense_avatar_has_over_50k_vertices_and_matches_the_template():
    av = make_avatar("dense")
    assert av.head.n_face_vertices > 50000
    assert len(boundary_loops(av.head.face_faces)) == 4
    err, motion, width = transfer_error(av)
    print(f"dense: max transfer error {err.max() * 1000:.3f} mm over {av.n_vertices} vertices")
    assert err.max() < 0.01 * width


def test_avatar_export_keeps_vertex_order_and_texture(tmp_path):
    from vfa.geometry.mesh import load_mesh

    av = make_avatar("remeshed")
    av.export(tmp_path / "avatar.obj")
    m = load_mesh(tmp_path / "avatar.obj")
    assert m.texture is not None and m.corner_uv is not None
    np.testing.assert_allclose(m.source_vertices, av.vertices(), atol=1e-8)
    # GT in the avatar's order is the mesh's source order: cleaned vertex k <- source vertex
    src_of_clean = np.empty(m.n_vertices, dtype=np.int64)
    ok = m.source_index >= 0
    src_of_clean[m.source_index[ok]] = np.flatnonzero(ok)
    np.testing.assert_allclose(m.vertices, av.vertices()[src_of_clean], atol=1e-8)
    av.export(tmp_path / "avatar.glb")
    assert load_mesh(tmp_path / "avatar.glb").texture is not None


def test_avatar_animates_like_a_synthetic_clip(tmp_path):
    from vfa.synthetic.clips import plan_clips, write_clip

    ref = write_clip(tmp_path, plan_clips(1, 1, 1, 0)[0], seed=1, n_frames=3, size=64, n_vertices=2000)
    av = make_avatar("remeshed")
    gt = np.load(ref.gt_path)
    anim = av.animate_clip(ref.gt_path)
    np.testing.assert_allclose(anim, av.animate(gt["expression"]), atol=1e-6)
    posed = av.animate_clip(ref.gt_path, with_pose=True)
    assert np.abs(posed - anim).max() > 1e-3
