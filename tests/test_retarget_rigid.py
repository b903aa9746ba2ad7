"""Rigid fits (Kabsch, robust IRLS) against slow references, and the head factoring of MeshRetargeter."""

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from vfa.retarget.rigid import apply_rigid, invert_rigid, kabsch, robust_rigid, rotation_angle_deg


def _slow_rigid(P, Q, w):
    """Weighted least squares over a rotation vector and a translation, by a generic optimiser."""
    def cost(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        return (w * ((P @ R.T + x[3:] - Q) ** 2).sum(1)).sum()

    res = minimize(cost, np.zeros(6), method="BFGS", options={"gtol": 1e-12, "maxiter": 2000})
    return Rotation.from_rotvec(res.x[:3]).as_matrix(), res.x[3:], res.fun


def test_kabsch_exact_and_against_slow_reference():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(40, 3)) * 0.05
    R0 = Rotation.from_rotvec([0.2, -0.4, 0.1]).as_matrix()
    t0 = np.array([0.01, -0.02, 0.03])
    R, t = kabsch(P, apply_rigid(P, R0, t0))
    assert np.abs(R - R0).max() < 1e-12 and np.abs(t - t0).max() < 1e-12
    # noisy, weighted: the same optimum as a generic optimiser of the weighted cost
    Q = apply_rigid(P, R0, t0) + rng.normal(size=P.shape) * 0.003
    w = rng.uniform(0.1, 2.0, len(P))
    R, t = kabsch(P, Q, w)
    Rs, ts, fs = _slow_rigid(P, Q, w)
    f = (w * ((P @ R.T + t - Q) ** 2).sum(1)).sum()
    assert f <= fs * (1 + 1e-9)
    assert np.abs(R - Rs).max() < 1e-5 and np.abs(t - ts).max() < 1e-6
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_batched_kabsch_equals_kabsch():
    from vfa.retarget.rigid import _kabsch_batch

    rng = np.random.default_rng(5)
    P = rng.normal(size=(6, 4, 3))
    Q = rng.normal(size=(6, 4, 3))
    Rs, ts = _kabsch_batch(P, Q)
    for k in range(6):
        R, t = kabsch(P[k], Q[k])
        assert np.allclose(Rs[k], R) and np.allclose(ts[k], t)


def test_kabsch_never_reflects():
    rng = np.random.default_rng(1)
    P = rng.normal(size=(10, 3))
    Q = P * np.array([-1.0, 1.0, 1.0])  # a mirror image: the best proper rotation, not the mirror
    R, _ = kabsch(P, Q)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_invert_and_angle():
    R0 = Rotation.from_rotvec([0.0, 0.3, 0.0]).as_matrix()
    Ri, ti = invert_rigid(R0, np.array([1.0, 2.0, 3.0]))
    x = np.array([[0.1, 0.2, 0.3]])
    assert np.allclose(apply_rigid(apply_rigid(x, R0, [1.0, 2.0, 3.0]), Ri, ti), x)
    assert rotation_angle_deg(R0) == pytest.approx(np.degrees(0.3))


def test_robust_rigid_ignores_outliers_and_invalid_rows():
    rng = np.random.default_rng(2)
    P = rng.normal(size=(60, 3)) * 0.05
    R0 = Rotation.from_rotvec([0.1, 0.25, -0.05]).as_matrix()
    t0 = np.array([0.0, 0.01, -0.03])
    Q = apply_rigid(P, R0, t0) + rng.normal(size=P.shape) * 2e-4
    bad = rng.choice(60, 25, replace=False)  # 40 % far off (a wrong depth, a moving mouth)
    Q[bad] += rng.normal(size=(25, 3)) * 0.03
    Q[3] = np.nan
    valid = np.ones(60, bool)
    valid[5] = False
    R, t, w = robust_rigid(P, Q, valid, min_scale=1e-3)
    assert rotation_angle_deg(R @ R0.T) < 0.05 and np.linalg.norm(t - t0) < 3e-4
    assert w[3] == 0 and w[5] == 0 and (w[np.setdiff1d(bad, [3, 5])] < 0.05).mean() > 0.9
    R_ls, t_ls = kabsch(P[valid & np.isfinite(Q).all(1)], Q[valid & np.isfinite(Q).all(1)])
    assert rotation_angle_deg(R_ls @ R0.T) > 10 * rotation_angle_deg(R @ R0.T)  # plain LS is pulled off
    assert robust_rigid(P[:2], Q[:2]) is None


def test_retargeter_keeps_a_rotating_head_rigid():
    """An oracle rotation of the dome: blending translations bends it, the head factoring does not."""
    from test_retarget import dome, grid_controllers

    from vfa.evaluation.retarget_eval import oracle_flow
    from vfa.geometry.camera import frame_mesh
    from vfa.retarget.retarget import MeshRetargeter

    mesh = dome()
    cam = frame_mesh(mesh.vertices, 128, 128, front=(0, 0, 1))
    ctrl = grid_controllers(mesh)
    R0 = Rotation.from_euler("yx", [8.0, -5.0], degrees=True).as_matrix()
    c = mesh.vertices.mean(0)
    gt = (mesh.vertices - c) @ R0.T + c + np.array([0.002, 0.0, 0.006])
    flow, depth = oracle_flow(mesh.vertices, mesh.with_vertices(gt), cam)
    err = {}
    for head in (None, "controllers"):
        rt = MeshRetargeter(mesh, cam, controllers=ctrl, cache_dir=None, head=head)
        out = rt.deform_cleaned(flow, depth)
        inner = np.linalg.norm(mesh.vertices[:, :2], axis=1) < 0.05
        err[head] = np.linalg.norm(out - gt, axis=1)[inner].mean()
    assert err["controllers"] < 2e-4, err  # 0.2 mm: depth interpolation only
    assert err[None] > 2 * err["controllers"], err
    assert rotation_angle_deg(rt.last_head[0] @ R0.T) < 0.3
    # a given head pose replaces the measured one
    out = rt.deform_cleaned(flow, depth, head_pose=(np.eye(3), np.zeros(3)))
    assert np.linalg.norm(out - gt, axis=1).mean() > 3e-3
    with pytest.raises(ValueError):
        MeshRetargeter(mesh, cam, controllers=ctrl, cache_dir=None, head="skull")


def test_a_part_without_controllers_moves_rigidly():
    """A small plate behind the dome (its own component, no controller on it, like teeth): under a
    non-rigid motion of the dome it follows the best rigid fit of its nearest controllers, exactly
    rigid; blended per vertex it bends."""
    from test_retarget import dome, grid_controllers

    from vfa.evaluation.retarget_eval import oracle_flow
    from vfa.evaluation.surface import rigidity_errors
    from vfa.geometry.camera import frame_mesh
    from vfa.geometry.mesh import Mesh
    from vfa.retarget.retarget import MeshRetargeter

    d = dome()
    g = np.linspace(-0.02, 0.02, 6)
    X, Y = np.meshgrid(g, g)
    plate = np.c_[X.ravel(), Y.ravel() - 0.02, np.full(X.size, -0.02)]
    idx = np.arange(36).reshape(6, 6) + d.n_vertices
    pf = np.array([[idx[i, j], idx[i, j + 1], idx[i + 1, j + 1]] for i in range(5) for j in range(5)]
                  + [[idx[i, j], idx[i + 1, j + 1], idx[i + 1, j]] for i in range(5) for j in range(5)])
    mesh = Mesh.from_arrays(np.concatenate([d.vertices, plate]), np.concatenate([d.faces, pf]))
    cam = frame_mesh(mesh.vertices, 128, 128, front=(0, 0, 1))
    ctrl = grid_controllers(d)
    V = mesh.vertices
    # a jaw-like bend: the lower half rotates about a horizontal axis, the upper half stays
    ang = np.radians(6.0) * np.clip(-V[:, 1] / 0.05, 0, 1)
    gt = V.copy()
    gt[:, 1] = V[:, 1] * np.cos(ang) - V[:, 2] * np.sin(ang)
    gt[:, 2] = V[:, 1] * np.sin(ang) + V[:, 2] * np.cos(ang)
    flow, depth = oracle_flow(V, mesh.with_vertices(gt), cam)
    plate_v = np.flatnonzero(mesh.component_labels != mesh.component_labels[0])
    assert len(plate_v) == 36
    out = {}
    for rp in (True, False):
        rt = MeshRetargeter(mesh, cam, controllers=ctrl, cache_dir=None, rigid_parts=rp)
        out[rp] = rt.deform_cleaned(flow, depth)
    rig = {rp: rigidity_errors(o[None], V, plate_v)[0] for rp, o in out.items()}
    assert rig[True] < 1e-9 and rig[False] > 1e-5, rig
    # the plate is driven by its nearest controller and that one's geodesic neighbours, weights normalised
    verts, cidx, w = MeshRetargeter(mesh, cam, controllers=ctrl, cache_dir=None)._rigid_parts[0]
    assert np.array_equal(np.sort(verts), plate_v) and 3 <= len(cidx) <= 11 and np.isclose(w.sum(), 1)
