"""Projective point-to-plane ICP (vfa.geometry.icp) and its use for the head pose."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation


def _bumpy_head(R=np.eye(3), t=np.zeros(3)):
    """A bumpy ellipsoid (a head-sized blob, no symmetry ICP could slide along), moved by (R, t)."""
    import trimesh

    from vfa.geometry.mesh import Mesh

    s = trimesh.creation.icosphere(subdivisions=5)
    V = np.asarray(s.vertices, dtype=np.float64)
    r = 1 + 0.08 * np.sin(5 * V[:, 0]) * np.cos(4 * V[:, 1]) + 0.05 * np.sin(7 * V[:, 2] + 1)
    V = V * r[:, None] * np.array([0.075, 0.1, 0.06]) + np.array([0.0, 0.0, 0.5])
    c = np.array([0.0, 0.0, 0.5])
    V = (V - c) @ R.T + c + t
    return Mesh.from_arrays(V, np.asarray(s.faces))


def _depth(mesh, size=128):
    from vfa.geometry.camera import Camera
    from vfa.geometry.render import Renderer

    K = np.array([[300.0, 0, (size - 1) / 2], [0, 300.0, (size - 1) / 2], [0, 0, 1]])
    res = Renderer(mesh).render(Camera(K, size, size), shading="none")
    return res.depth.astype(np.float64), K


def test_backproject_and_normals_against_a_pixel_loop():
    from vfa.geometry.icp import backproject, depth_normals

    rng = np.random.default_rng(0)
    d = rng.uniform(0.4, 0.6, size=(7, 9))
    d[3, 4] = 0.0
    K = np.array([[200.0, 0, 4.2], [0, 210.0, 3.1], [0, 0, 1]])
    X = backproject(d, K)
    N, ok = depth_normals(X, d > 0)
    for v in range(7):
        for u in range(9):
            ray = np.linalg.inv(K) @ np.array([u, v, 1.0])
            assert np.allclose(X[v, u], ray * d[v, u])
            inner = 0 < u < 8 and 0 < v < 6
            nbrs_ok = inner and all(d[v + dv, u + du] > 0 for du, dv in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)))
            assert ok[v, u] == nbrs_ok
            if nbrs_ok:
                n = np.cross(X[v, u + 1] - X[v, u - 1], X[v + 1, u] - X[v - 1, u])
                n /= np.linalg.norm(n)
                n = -n if n[2] > 0 else n
                assert np.allclose(N[v, u], n)


def test_compiled_per_pixel_normal_equals_the_whole_frame_normals():
    """The compiled ICP computes normals only at the pixels it pairs: the same as depth_normals."""
    from vfa.geometry._kernels import _depth_normal
    from vfa.geometry.icp import backproject, depth_normals

    rng = np.random.default_rng(1)
    d = rng.uniform(0.4, 0.6, size=(12, 15))
    d[rng.random(d.shape) < 0.15] = 0.0  # holes
    K = np.array([[200.0, 0, 7.3], [0, 190.0, 5.6], [0, 0, 1]])
    N, ok = depth_normals(backproject(d, K), d > 0)
    out = np.zeros(3)
    assert 0 < ok.sum() < ok.size
    for v in range(12):
        for u in range(15):
            assert _depth_normal(d, K, v, u, out) == ok[v, u]
            if ok[v, u]:
                assert np.allclose(out, N[v, u], atol=1e-14)


def test_normals_of_a_plane_are_the_plane_normal():
    from vfa.geometry.icp import backproject, depth_normals

    K = np.array([[100.0, 0, 16], [0, 100.0, 16], [0, 0, 1]])
    n_true = np.array([0.3, -0.2, -1.0])
    n_true /= np.linalg.norm(n_true)
    v, u = np.mgrid[0:33, 0:33].astype(float)
    rays = np.stack([(u - 16) / 100, (v - 16) / 100, np.ones_like(u)], -1)
    d = 0.5 / -(rays @ n_true)  # the plane n . X = -0.5... through z = 0.5 on the axis
    N, ok = depth_normals(backproject(d * 1.0, K), np.ones_like(d, bool))
    assert ok[1:-1, 1:-1].all() and np.allclose(N[ok], n_true, atol=1e-9)


def test_rodrigues_against_scipy():
    from vfa.geometry.icp import rotation_from_rotvec

    for w in (np.zeros(3), np.array([0.3, -0.2, 0.9]), np.array([1e-9, 0, 0])):
        assert np.allclose(rotation_from_rotvec(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)


@pytest.mark.parametrize("angles,t", [((4.0, -3.0, 2.0), (0.004, -0.003, 0.01)), ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))])
def test_icp_recovers_a_rigid_motion_of_a_rendered_surface(angles, t):
    from vfa.geometry.icp import backproject, icp_point_to_plane

    R = Rotation.from_euler("yxz", angles, degrees=True).as_matrix()
    t = np.asarray(t)
    d0, K = _depth(_bumpy_head())
    d1, _ = _depth(_bumpy_head(R, t))
    P = backproject(d0, K)[d0 > 0]
    # about the camera origin: X1 = R (X0 - c) + c + t
    c = np.array([0.0, 0.0, 0.5])
    R_true, t_true = R, c + t - R @ c
    out = icp_point_to_plane(P, d1, K, np.eye(3), np.zeros(3), iters=30)
    assert out is not None
    R_est, t_est, n = out
    assert n > 0.5 * len(P)
    ang = np.degrees(Rotation.from_matrix(R_est @ R_true.T).magnitude())
    centre_err = np.linalg.norm((R_est @ c + t_est) - (R_true @ c + t_true))
    assert ang < 0.1 and centre_err < 3e-4
    # the plain starting guess is far worse, so the test measures ICP's work
    if any(angles):
        assert np.degrees(Rotation.from_matrix(R_true).magnitude()) > 10 * ang


def test_icp_ignores_a_patch_that_moved_on_its_own():
    """A bulge on part of the surface (skin moving over the bone) barely moves the fit."""
    from vfa.geometry.icp import backproject, icp_point_to_plane

    d0, K = _depth(_bumpy_head())
    d1 = d0.copy()
    H, W = d1.shape
    v, u = np.mgrid[0:H, 0:W]
    bulge = np.exp(-((u - 75) ** 2 + (v - 50) ** 2) / (2 * 8.0**2))
    d1 = np.where(d1 > 0, d1 - 0.006 * bulge, 0.0)  # 6 mm towards the camera
    P = backproject(d0, K)[d0 > 0]
    R, t, _ = icp_point_to_plane(P, d1, K, np.eye(3), np.zeros(3), iters=30)
    c = np.array([0.0, 0.0, 0.5])
    assert np.degrees(Rotation.from_matrix(R).magnitude()) < 0.15
    assert np.linalg.norm(R @ c + t - c) < 5e-4


def test_icp_gives_up_without_enough_pairs():
    from vfa.geometry.icp import icp_point_to_plane

    d0, K = _depth(_bumpy_head())
    P = np.array([[0.0, 0.0, 0.45]] * 10)
    assert icp_point_to_plane(P, d0, K, np.eye(3), np.zeros(3), min_points=30) is None
    assert icp_point_to_plane(np.zeros((0, 3)) + [0, 0, 0.5], np.zeros_like(d0), K, np.eye(3), np.zeros(3)) is None


def test_region_points_are_the_depth_pixels_inside_the_landmark_loops():
    from vfa.geometry.icp import backproject
    from vfa.retarget.headpose import region_points

    lm = np.zeros((478, 3))
    square = (10, 338, 297, 299)
    lm[list(square), :2] = [[1.5, 1.5], [5.5, 1.5], [5.5, 5.5], [1.5, 5.5]]  # pixels 2..5 inside
    d = np.full((10, 10), 0.5)
    d[3, 3] = 0.0  # a hole inside: left out
    K = np.array([[100.0, 0, 5], [0, 100.0, 5], [0, 0, 1]])
    P = region_points(lm, d, K, regions=(square,))
    X = backproject(d, K)
    want = [X[v, u] for v in range(2, 6) for u in range(2, 6) if (u, v) != (3, 3)]
    got = sorted(map(tuple, P))
    assert len(P) == len(want) and np.allclose(got, sorted(map(tuple, want)))


def test_compiled_icp_equals_the_numpy_reference():
    from vfa.geometry.icp import backproject, icp_point_to_plane, icp_point_to_plane_reference

    R = Rotation.from_euler("yxz", (3.0, 2.0, -1.0), degrees=True).as_matrix()
    d0, K = _depth(_bumpy_head())
    d1, _ = _depth(_bumpy_head(R, np.array([0.002, 0.001, -0.004])))
    d1[40:50, 60:70] = 0.0  # a hole
    P = backproject(d0, K)[d0 > 0]
    for iters in (1, 3, 30):
        a = icp_point_to_plane(P, d1, K, np.eye(3), np.zeros(3), iters=iters)
        b = icp_point_to_plane_reference(P, d1, K, np.eye(3), np.zeros(3), iters=iters)
        assert a[2] == b[2]
        assert np.allclose(a[0], b[0], atol=1e-10) and np.allclose(a[1], b[1], atol=1e-12)
    assert icp_point_to_plane(P[:5], d1, K, np.eye(3), np.zeros(3)) is None
