"""Camera: projection against the textbook pinhole formula, P / P^-1, grid coordinates, framing."""

import math

import numpy as np
import pytest
import torch

from vfa.geometry.camera import Camera, frame_mesh, grid_to_pixel, look_at, pixel_to_grid


def _random_rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _reference_project(K, R, t, X):
    """Slow and obvious: one point at a time, u = fx x/z + s y/z + cx, v = fy y/z + cy."""
    out = []
    for p in X:
        xc = R @ p + t
        out.append([K[0, 0] * xc[0] / xc[2] + K[0, 1] * xc[1] / xc[2] + K[0, 2],
                    K[1, 1] * xc[1] / xc[2] + K[1, 2], xc[2]])
    return np.array(out)


@pytest.mark.parametrize("seed", range(4))
def test_project_matches_reference_and_round_trips(seed):
    rng = np.random.default_rng(seed)
    K = np.array([[500.0 + 50 * seed, 0.3, 130.0], [0, 480.0, 120.0], [0, 0, 1]])
    R, t = _random_rotation(rng), rng.normal(size=3)
    cam = Camera(K, 256, 240, R=R, t=t)
    X = cam.camera_to_world(rng.uniform([-0.3, -0.3, 0.3], [0.3, 0.3, 2.0], size=(50, 3)))
    uvz = cam.project(X)
    np.testing.assert_allclose(uvz, _reference_project(K, R, t, X), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(cam.unproject(uvz[:, :2], uvz[:, 2]), X, atol=1e-12)
    # the 4x4 form: P [X,1] = [uz, vz, z, 1] and P^-1 undoes it (the paper's v = P^-1 (x, y, d, 1))
    h = np.c_[X, np.ones(len(X))] @ cam.P.T
    np.testing.assert_allclose(h[:, :2] / h[:, 2:3], uvz[:, :2], atol=1e-9)
    back = np.c_[uvz[:, :2] * uvz[:, 2:3], uvz[:, 2], np.ones(len(X))] @ cam.P_inv.T
    np.testing.assert_allclose(back[:, :3], X, atol=1e-12)
    np.testing.assert_allclose(cam.P @ cam.P_inv, np.eye(4), atol=1e-12)


def test_torch_inputs_keep_type_device_dtype():
    cam = Camera.from_fov(30, 64, 48, t=[0.1, 0, 0])
    X = torch.tensor([[0.0, 0.1, 1.0], [0.2, -0.1, 2.0]], dtype=torch.float64)
    uvz = cam.project(X)
    assert isinstance(uvz, torch.Tensor) and uvz.dtype == torch.float64
    np.testing.assert_allclose(uvz.numpy(), cam.project(X.numpy()), atol=1e-12)
    X32 = cam.unproject(uvz[:, :2].float(), uvz[:, 2].float())
    assert X32.dtype == torch.float32
    np.testing.assert_allclose(X32.numpy(), X.numpy(), atol=1e-5)


def test_from_fov_intrinsics():
    cam = Camera.from_fov(60, 200, 100)
    assert cam.K[1, 1] == pytest.approx(50 / math.tan(math.radians(30)))
    assert (cam.K[0, 2], cam.K[1, 2]) == (99.5, 49.5)  # centre of pixel centres 0..199
    assert cam.fov_deg == pytest.approx(60)


def test_pixel_grid_conversion_matches_grid_sample():
    W, H = 7, 5
    img = torch.arange(W * H, dtype=torch.float64).reshape(1, 1, H, W)
    uv = torch.tensor([[0.0, 0.0], [6.0, 4.0], [3.0, 2.0], [2.5, 1.0]], dtype=torch.float64)
    g = pixel_to_grid(uv, W, H)
    s = torch.nn.functional.grid_sample(img, g.view(1, 1, -1, 2), align_corners=False).ravel()
    expected = [img[0, 0, 0, 0], img[0, 0, 4, 6], img[0, 0, 2, 3], 0.5 * (img[0, 0, 1, 2] + img[0, 0, 1, 3])]
    np.testing.assert_allclose(s.numpy(), np.array(expected), atol=1e-12)
    np.testing.assert_allclose(grid_to_pixel(g, W, H).numpy(), uv.numpy(), atol=1e-12)


def test_resized_keeps_rays():
    cam = Camera.from_fov(40, 256, 256)
    small = cam.resized(128, 128)
    X = np.array([[0.05, -0.02, 0.6]])
    # pixel centre mapping: u_small = (u + 0.5) / 2 - 0.5
    np.testing.assert_allclose(small.project(X)[0, :2], (cam.project(X)[0, :2] + 0.5) / 2 - 0.5, atol=1e-12)


def test_look_at_conventions():
    R, t = look_at(eye=[0, 0, 1], target=[0, 0, 0], up=[0, 1, 0])
    cam = Camera.from_fov(30, 100, 100, R=R, t=t)
    c = cam.project(np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]))
    assert c[0, 0] == pytest.approx(49.5) and c[0, 1] == pytest.approx(49.5)
    assert c[1, 0] > 49.5  # world +x appears on the right
    assert c[2, 1] < 49.5  # world up appears at the top (smaller v)
    assert c[0, 2] == pytest.approx(1.0)


@pytest.mark.parametrize("front", [(0, 0, 1), (1, 0, 0), (0, 0.6, 0.8)])
def test_frame_mesh_centres_and_fills(front):
    rng = np.random.default_rng(0)
    V = rng.uniform([-0.07, -0.1, -0.05], [0.07, 0.1, 0.05], size=(500, 3)) + [0.3, -0.2, 1.0]
    cam = frame_mesh(V, 256, 256, front=front, fill=0.8)
    uv = cam.project(V)
    lo, hi = uv[:, :2].min(axis=0), uv[:, :2].max(axis=0)
    np.testing.assert_allclose((lo + hi) / 2, [127.5, 127.5], atol=1.0)
    assert max(hi - lo) / 256 == pytest.approx(0.8, abs=0.01)
    view_dir = cam.R[2]  # camera z in world
    assert np.dot(view_dir, np.asarray(front) / np.linalg.norm(front)) == pytest.approx(-1, abs=1e-9)


def test_frame_mesh_estimates_front_of_open_face():
    # a curved open sheet whose normals point to +x: the camera must look along -x
    u, v = np.meshgrid(np.linspace(-1, 1, 20), np.linspace(-1, 1, 20))
    V = np.stack([0.3 * (1 - u**2), v * 0.1, u * 0.07], axis=-1).reshape(-1, 3)
    idx = np.arange(400).reshape(20, 20)
    F = np.concatenate([np.stack([idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:]], -1).reshape(-1, 3),
                        np.stack([idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 3)])
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).sum(0)
    cam = frame_mesh(V, faces=F)
    assert np.dot(cam.R[2], n / np.linalg.norm(n)) == pytest.approx(-1, abs=1e-6)


@pytest.mark.parametrize("bad", [dict(K=np.eye(2)), dict(K=np.diag([-1.0, 1, 1])), dict(width=0),
                                 dict(R=np.diag([1.0, 1, -1]))])
def test_invalid_cameras_rejected(bad):
    args = dict(K=np.diag([100.0, 100, 1]), width=10, height=10)
    args.update(bad)
    with pytest.raises(ValueError):
        Camera(**args)


def test_dict_round_trip():
    cam = Camera.from_fov(25, 320, 240, R=look_at([0.2, 0.1, 1], [0, 0, 0])[0], t=[0, 0, 1])
    again = Camera.from_dict(cam.to_dict())
    np.testing.assert_array_equal(again.P, cam.P)
