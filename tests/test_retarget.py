"""Tracking and MeshRetargeter on analytic scenes with exact (oracle) flows."""

import warnings

import numpy as np
import pytest

from vfa.data.depthnorm import DepthNorm
from vfa.errors import InputError
from vfa.evaluation.retarget_eval import oracle_flow
from vfa.geometry.camera import frame_mesh
from vfa.geometry.mesh import Mesh
from vfa.retarget.controllers import controllers_from_points
from vfa.retarget.retarget import MeshRetargeter
from vfa.retarget.track import bilinear, invert_flow_at, track_controllers


def dome(n=61, slit=False):
    """A 16 cm wide height field facing +z (a dome: the "face"); with ``slit`` a 6 cm mouth slit
    at y = 0 (rows above and below not connected between x = -3 and +3 cm)."""
    xs = np.linspace(-0.08, 0.08, n)
    X, Y = np.meshgrid(xs, xs)
    Z = 0.03 * np.exp(-(X**2 + Y**2) / 0.004)
    V = np.c_[X.ravel(), Y.ravel(), Z.ravel()]
    idx = np.arange(n * n).reshape(n, n)
    F = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = idx[i, j], idx[i, j + 1], idx[i + 1, j], idx[i + 1, j + 1]
            F += [[a, d, b], [a, c, d]]
    F = np.array(F)
    if slit:
        mid = (n - 1) // 2
        inside = [idx[mid, j] for j in range(n) if abs(xs[j]) < 0.03 - 1e-9]
        V = np.concatenate([V, V[inside]])
        up = V[F].mean(1)[:, 1] > 0
        for k, v in enumerate(inside):
            sel = up & (F == v).any(1)
            F[sel] = np.where(F[sel] == v, n * n + k, F[sel])
    # the slit's two rims are coincident: Mesh.from_arrays would weld them, so build it directly
    return Mesh(vertices=V, faces=F) if slit else Mesh.from_arrays(V, F)


def grid_controllers(mesh, spacing=0.012, extra=()):
    g = np.arange(-0.066, 0.067, spacing)
    X, Y = np.meshgrid(g, g)
    pts = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]
    pts = np.concatenate([pts, np.asarray(extra, dtype=float).reshape(-1, 3)])
    pts[:, 2] = 0.03 * np.exp(-(pts[:, 0] ** 2 + pts[:, 1] ** 2) / 0.004) + 0.01
    return controllers_from_points(mesh, pts)


@pytest.fixture(scope="module")
def scene():
    mesh = dome()
    cam = frame_mesh(mesh.vertices, 128, 128, front=(0, 0, 1))
    ctrl = grid_controllers(mesh)
    rt = MeshRetargeter(mesh, cam, controllers=ctrl, cache_dir=None)
    return mesh, cam, ctrl, rt


# ---------------------------------------------------------------------- tracking primitives
def test_bilinear_matches_scipy_map_coordinates():
    from scipy.ndimage import map_coordinates

    rng = np.random.default_rng(0)
    img = rng.random((20, 30))
    uv = rng.random((100, 2)) * [29, 19]
    ref = map_coordinates(img, [uv[:, 1], uv[:, 0]], order=1)
    assert np.allclose(bilinear(img, uv), ref)
    img3 = rng.random((20, 30, 2))
    assert np.allclose(bilinear(img3, uv)[:, 1], map_coordinates(img3[..., 1], [uv[:, 1], uv[:, 0]], order=1))


def test_invert_flow_against_root_finding():
    from scipy.optimize import fsolve

    H = W = 64

    def g(p):  # a smooth backward map: animated pixel -> source pixel
        return p + np.stack([2.5 * np.sin(p[..., 1] / 9.0) + 1.0, 1.5 * np.cos(p[..., 0] / 11.0) - 2.0], -1)

    v, u = np.mgrid[0:H, 0:W].astype(float)
    flow_px = g(np.stack([u, v], -1))
    rng = np.random.default_rng(1)
    q = rng.random((50, 2)) * 40 + 12
    p, res = invert_flow_at(flow_px, q, iters=50, tol_px=1e-4)
    for i in range(len(q)):
        ref = fsolve(lambda x: bilinear(flow_px, x[None])[0] - q[i], q[i])
        assert np.allclose(p[i], ref, atol=1e-3)
    assert np.all(res < 1e-3)
    assert np.all(np.linalg.norm(g(p) - q, axis=1) < 0.05)  # against the analytic map


def _invert_flow_vectorised(flow_px, q, iters=30, tol_px=0.01, grid=False):
    """The vectorised fixed-point iteration invert_flow_at ran before it was compiled: the
    reference for its per-point loop (same steps, NaN handling and final residual)."""
    q = np.asarray(q, dtype=np.float64)
    p = q.copy()
    H, W = flow_px.shape[:2]
    sc = np.array([W / 2.0, H / 2.0])

    def g(x):
        return (bilinear(flow_px, x) + 1.0) * sc - 0.5 if grid else bilinear(flow_px, x)

    res = np.full(len(q), np.inf)
    active = np.ones(len(q), dtype=bool)
    for _ in range(iters):
        idx = np.nonzero(active)[0]
        if len(idx) == 0:
            break
        r = q[idx] - g(p[idx])
        bad = ~np.isfinite(r).all(axis=1)
        r[bad] = 0.0
        res[idx] = np.where(bad, np.nan, np.linalg.norm(r, axis=1))
        p[idx] += r
        active[idx] = ~bad & (res[idx] > tol_px)
    inside = (p[:, 0] >= -0.5) & (p[:, 0] <= W - 0.5) & (p[:, 1] >= -0.5) & (p[:, 1] <= H - 0.5)
    return p, np.where(inside, np.linalg.norm(q - g(p), axis=1), np.inf)


@pytest.mark.parametrize("grid", [False, True])
def test_invert_flow_matches_the_vectorised_iteration(grid):
    from vfa.geometry.camera import pixel_to_grid

    H, W = 48, 40
    v, u = np.mgrid[0:H, 0:W].astype(float)
    src = np.stack([u + 3 * np.sin(v / 7) + 1, v + 2 * np.cos(u / 5) - 1.5], -1)
    src[30:36, 10:16] = np.nan  # no flow there
    src[5:9, 30:] += 25.0  # a fold the iteration cannot settle in
    flow = (pixel_to_grid(src, W, H) if grid else src).astype(np.float32)
    rng = np.random.default_rng(3)
    q = np.concatenate([rng.random((200, 2)) * [W + 10, H + 10] - 5, [[np.nan, 3.0], [np.inf, 2.0]]])
    for iters, tol in ((30, 0.01), (3, 1e-6)):
        p, res = invert_flow_at(flow, q, iters=iters, tol_px=tol, grid=grid)
        p_ref, res_ref = _invert_flow_vectorised(flow, q, iters=iters, tol_px=tol, grid=grid)
        assert np.array_equal(p, p_ref, equal_nan=True)
        assert np.allclose(res, res_ref, rtol=1e-12, atol=0, equal_nan=True)
        assert np.isinf(res).any() and np.isnan(res).any() and (res < 0.05).any() and (res > 1).any()


def test_track_drops_background_jump_outside_and_nan():
    H = W = 32
    cam = frame_mesh(np.array([[0, 0, 0], [0.1, 0.1, 0.05], [-0.1, -0.1, 0]]), W, H, front=(0, 0, 1))
    v, u = np.mgrid[0:H, 0:W].astype(float)
    flow_px = np.stack([u, v], -1)  # identity
    depth = np.full((H, W), 0.5)
    depth[:, :8] = 0.0  # background on the left
    depth[:, 20:] = 0.6  # a 10 cm step at u = 19.5
    depth[2, 28] = np.nan
    uv = np.array([[12.3, 10.7], [3.0, 5.0], [19.5, 4.0], [40.0, 3.0], [28.2, 2.2]])
    tr = track_controllers(flow_px, depth, cam, uv, max_depth_jump_m=0.01)
    assert tr.valid.tolist() == [True, False, False, False, False]
    assert tr.counts == {"outside": 1, "not_converged": 0, "background": 1, "depth_jump": 1, "nan": 1}
    # the tracked one: unprojected at its bilinear depth
    assert np.allclose(tr.positions[0], cam.unproject(uv[0], np.array(0.5)))


# ---------------------------------------------------------------------- MeshRetargeter
def test_identity_frame_gives_rest_exactly(scene):
    mesh, cam, _, rt = scene
    flow, depth = oracle_flow(mesh.vertices, mesh, cam)
    out = rt.deform(flow, depth)
    assert out.dtype == np.float32 and out.shape == mesh.source_vertices.shape
    assert np.abs(out - mesh.to_source_order(mesh.vertices)).max() < 1e-6


@pytest.mark.parametrize("blend_mode", ["translation", "rigid"])
def test_rigid_translation_is_reproduced(scene, blend_mode):
    mesh, cam, ctrl, _ = scene
    rt = MeshRetargeter(mesh, cam, controllers=ctrl, blend_mode=blend_mode, cache_dir=None)
    shift = np.array([0.004, -0.003, 0.01])
    gt = mesh.with_vertices(mesh.vertices + shift)
    flow, depth = oracle_flow(mesh.vertices, gt, cam)
    out = rt.deform_cleaned(flow, depth)
    err = np.linalg.norm(out - gt.vertices, axis=1)
    assert rt.trackable.mean() > 0.8
    assert err.max() < 3e-4, err.max()  # 0.3 mm (depth interpolation between pixel centres)


def test_dead_band_gates_each_controller_motion(scene):
    """``dead_band_rel``: a controller's displacement ``d`` is scaled by ``|d|^4 / (|d|^4 + b^4)``:
    half of it at the band, nearly all of it at three bands, nearly none at a third of one (the
    paper's blend of raw translations, ``head=None``, so a translation is all displacement)."""
    mesh, cam, ctrl, _ = scene
    band = 0.003
    extent = np.linalg.norm(ctrl.points.max(0) - ctrl.points.min(0))  # the face's size, not the mesh's
    rt = MeshRetargeter(mesh, cam, controllers=ctrl, head=None, dead_band_rel=band / extent, cache_dir=None)
    assert rt.dead_band == pytest.approx(band)
    direction = np.array([0.4, -0.3, 1.0]) / np.linalg.norm([0.4, -0.3, 1.0])
    for length, kept in ((band, 0.5), (3 * band, 81 / 82), (band / 3, 1 / 82)):
        gt = mesh.with_vertices(mesh.vertices + length * direction)
        flow, depth = oracle_flow(mesh.vertices, gt, cam)
        out = rt.deform_cleaned(flow, depth)
        err = np.linalg.norm(out - mesh.vertices - kept * length * direction, axis=1)
        assert np.median(err) < 1e-4 and err.max() < 4e-4, (length, np.median(err), err.max())


def test_dead_band_follows_the_face_not_the_mesh(scene):
    """A far part of the mesh without controllers (shoulders, hair) widens the mesh's size but not
    the gate: the band is relative to the controllers' extent."""
    from vfa.geometry.mesh import Mesh

    mesh, cam, ctrl, _ = scene
    n = len(mesh.vertices)
    far = np.array([[0.5, -0.6, -0.2], [0.52, -0.6, -0.2], [0.5, -0.58, -0.2]])
    big = Mesh(vertices=np.concatenate([mesh.vertices, far]),
               faces=np.concatenate([mesh.faces, [[n, n + 1, n + 2]]]))
    assert big.scale > 3 * mesh.scale
    a = MeshRetargeter(mesh, cam, controllers=ctrl, dead_band_rel=0.01, cache_dir=None)
    b = MeshRetargeter(big, cam, controllers=ctrl, dead_band_rel=0.01, cache_dir=None)
    assert a.dead_band == pytest.approx(b.dead_band) == pytest.approx(
        0.01 * np.linalg.norm(ctrl.points.max(0) - ctrl.points.min(0)))


def test_geodesic_keeps_upper_lip_still_when_mouth_opens():
    """The paper's ablation in miniature: lower lip moves down, upper lip stays."""
    mesh = dome(n=81, slit=True)
    cam = frame_mesh(mesh.vertices, 160, 160, front=(0, 0, 1))
    lips = [[x, y, 0] for x in (-0.02, -0.01, 0.0, 0.01, 0.02) for y in (0.004, -0.004)]
    ctrl = grid_controllers(mesh, spacing=0.02, extra=lips)
    V = mesh.vertices
    below = (V[:, 1] < 0) | ((np.abs(V[:, 1]) < 1e-9) & (np.arange(len(V)) < 81 * 81))
    # jaw: everything below the slit moves down, fading out with distance from the mouth
    fall = np.exp(-(V[:, 0] ** 2) / 0.002) * np.exp(-(V[:, 1] ** 2) / 0.004)
    gt_v = V.copy()
    gt_v[below & (np.abs(V[:, 0]) < 0.03 + 1e-9), 1] -= 0.008 * fall[below & (np.abs(V[:, 0]) < 0.03 + 1e-9)]
    gt = mesh.with_vertices(gt_v)
    flow, depth = oracle_flow(V, gt, cam)
    upper = (V[:, 1] > 0) & (V[:, 1] < 0.0025) & (np.abs(V[:, 0]) < 0.025)  # upper lip rim
    err = {}
    for w in ("geodesic", "euclidean"):
        rt = MeshRetargeter(mesh, cam, controllers=ctrl, weights=w, cache_dir=None)
        out = rt.deform_cleaned(flow, depth)
        err[w] = np.linalg.norm(out - gt_v, axis=1)[upper].mean()
    # measured: geodesic 0.09 mm, Euclidean 0.24 mm (the rim follows the lower lip)
    assert err["geodesic"] < 0.15e-3
    assert err["euclidean"] > 2 * err["geodesic"]


def test_bad_input_shapes_and_nans(scene):
    mesh, cam, ctrl, _ = scene
    rt = MeshRetargeter(mesh, cam, controllers=ctrl, cache_dir=None)
    flow, depth = oracle_flow(mesh.vertices, mesh, cam)
    with pytest.raises(InputError, match="flow should be"):
        rt.deform(flow[:-1], depth)
    with pytest.raises(InputError, match="depth should be"):
        rt.deform(flow, depth[None, :-1])
    with pytest.raises(InputError, match="numeric"):
        rt.deform(np.full(flow.shape, "x"), depth)
    # batch-of-one and torch inputs are accepted
    torch = pytest.importorskip("torch")
    out = rt.deform(torch.from_numpy(flow)[None], torch.from_numpy(depth)[None, None])
    assert np.isfinite(out).all()
    # NaN depth under some controllers: they are dropped and counted, the output stays finite
    d2 = depth.copy()
    d2[:, :64] = np.nan
    rt.reset()
    out = rt.deform(flow, d2)
    assert np.isfinite(out).all() and rt.stats["dropped_nan"] > 0
    # all-NaN flow: a counted fallback to the previous frame, or an error when strict
    rt.reset()
    good = rt.deform(flow, depth)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        out = rt.deform(np.full_like(flow, np.nan), depth)
    assert rt.stats["frames_fallback"] == 1 and any("previous frame" in str(x.message) for x in w)
    assert np.array_equal(out, good)
    strict = MeshRetargeter(mesh, cam, controllers=ctrl, strict=True, cache_dir=None)
    with pytest.raises(InputError, match="could be tracked"):
        strict.deform(np.full_like(flow, np.nan), depth)


def test_normalised_depth_gives_the_same_result(scene):
    mesh, cam, ctrl, _ = scene
    shift = np.array([0.0, 0.002, 0.005])
    flow, depth = oracle_flow(mesh.vertices, mesh.with_vertices(mesh.vertices + shift), cam)
    dn = DepthNorm.from_reference(depth)
    a = MeshRetargeter(mesh, cam, controllers=ctrl, cache_dir=None).deform(flow, depth)
    b = MeshRetargeter(mesh, cam, controllers=ctrl, depth_norm=dn, cache_dir=None).deform(flow, dn.normalize(depth))
    assert np.abs(a - b).max() < 1e-5


def test_temporal_filter(scene):
    mesh, cam, ctrl, _ = scene
    rt = MeshRetargeter(mesh, cam, controllers=ctrl, temporal_alpha=0.5, cache_dir=None)
    f0, d0 = oracle_flow(mesh.vertices, mesh, cam)
    shift = np.array([0.0, 0.0, 0.01])
    f1, d1 = oracle_flow(mesh.vertices, mesh.with_vertices(mesh.vertices + shift), cam)
    rt.deform(f0, d0)
    half = rt.deform_cleaned(f1, d1)
    disp = (half - mesh.vertices)[:, 2]
    assert np.median(disp) == pytest.approx(0.005, abs=3e-4)


def test_output_in_user_vertex_order():
    base = dome(n=31)
    V, F = base.vertices, base.faces
    # user's file: vertex 0 unreferenced, then the mesh reversed, faces remapped
    perm = np.arange(len(V))[::-1]
    Vu = np.concatenate([[[9.0, 9.0, 9.0]], V[perm]])
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(V))
    Fu = inv[F] + 1
    mesh = Mesh.from_arrays(Vu, Fu)
    cam = frame_mesh(mesh.vertices, 96, 96, front=(0, 0, 1))
    rt = MeshRetargeter(mesh, cam, controllers=grid_controllers(mesh, spacing=0.02), cache_dir=None)
    shift = np.array([0.002, 0.0, 0.0])
    flow, depth = oracle_flow(mesh.vertices, mesh.with_vertices(mesh.vertices + shift), cam)
    out = rt.deform(flow, depth)
    assert out.shape == Vu.shape
    assert np.allclose(out[0], [9, 9, 9])  # dropped vertex keeps its loaded position
    assert np.abs(out[1:] - (Vu[1:] + shift)).max() < 3e-4


def test_constructor_validation(scene):
    mesh, cam, ctrl, _ = scene
    with pytest.raises(ValueError, match="weights"):
        MeshRetargeter(mesh, cam, controllers=ctrl, weights="cosine")
    with pytest.raises(ValueError, match="blend_mode"):
        MeshRetargeter(mesh, cam, controllers=ctrl, blend_mode="dq")
    with pytest.raises(ValueError, match="temporal_alpha"):
        MeshRetargeter(mesh, cam, controllers=ctrl, temporal_alpha=0)


def test_regression_inverse_landing_on_hidden_surface_is_dropped(scene):
    """Regression: the backward flow is not injective where the animated frame shows surface that
    the source hides (inside an opening mouth); the inverse then lands there and reads a depth
    several cm off (seen as an 8 mm upper-lip error in the synthetic-world evaluation). Such a
    controller disagrees with its geodesic neighbours and is dropped as an outlier."""
    mesh, cam, ctrl, _ = scene
    shift = np.array([0.002, 0.0, 0.0])
    gt = mesh.with_vertices(mesh.vertices + shift)
    flow, depth = oracle_flow(mesh.vertices, gt, cam)
    rt = MeshRetargeter(mesh, cam, controllers=ctrl, cache_dir=None)
    j = int(np.argmin(np.linalg.norm(rt.source_uv - 64, axis=1)))  # a controller near the centre
    p = rt.track(flow, depth).pixels[j]
    bad = depth.copy()
    u, v = np.round(p).astype(int)
    bad[v - 3:v + 4, u - 3:u + 4] += 0.04  # a flat patch 4 cm deeper under it: no depth jump
    out = rt.deform_cleaned(flow, bad)
    assert rt.stats["dropped_outlier"] == 1
    near = np.linalg.norm(mesh.vertices - ctrl.points[j], axis=1) < 0.01
    assert np.linalg.norm(out - gt.vertices, axis=1)[near].max() < 3e-4
    off = MeshRetargeter(mesh, cam, controllers=ctrl, outlier_rel=None, cache_dir=None)
    out_off = off.deform_cleaned(flow, bad)
    assert np.linalg.norm(out_off - gt.vertices, axis=1)[near].max() > 5e-3  # the test can fail


def test_oracle_flow_of_a_shifted_plane_is_a_constant_offset():
    xs = np.linspace(-0.05, 0.05, 11)
    X, Y = np.meshgrid(xs, xs)
    V = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]
    idx = np.arange(121).reshape(11, 11)
    F = np.array([[idx[i, j], idx[i + 1, j + 1], idx[i, j + 1]] for i in range(10) for j in range(10)]
                 + [[idx[i, j], idx[i + 1, j], idx[i + 1, j + 1]] for i in range(10) for j in range(10)])
    mesh = Mesh.from_arrays(V, F)
    cam = frame_mesh(mesh.vertices, 64, 64, front=(0, 0, 1))
    shift = np.array([0.01, 0.0, 0.0])
    flow, depth = oracle_flow(mesh.vertices, mesh.with_vertices(mesh.vertices + shift), cam)
    from vfa.geometry.camera import grid_to_pixel

    src = grid_to_pixel(flow.astype(np.float64), 64, 64)
    m = depth > 0
    z = cam.world_to_camera(mesh.vertices)[0, 2]
    du = cam.K[0, 0] * 0.01 / z  # the plane faces the camera: a uniform image shift
    v, u = np.mgrid[0:64, 0:64]
    sign = np.sign(cam.project(shift[None] + mesh.vertices[:1])[0, 0] - cam.project(mesh.vertices[:1])[0, 0])
    assert np.allclose(src[m][:, 0], u[m] - sign * du, atol=1e-4)
    assert np.allclose(src[m][:, 1], v[m], atol=1e-4)
    assert np.allclose(src[~m][:, 0], u[~m]) and np.allclose(depth[m], z, atol=1e-6)


def test_rebase_cancels_a_biased_reference_and_reset_undoes_it(scene):
    """A network that renders the reference frame 1 cm too far (a depth bias) must not push the
    avatar back: after rebase() on its reference output, only changes from it move the mesh."""
    mesh, cam, ctrl, _ = scene
    rt = MeshRetargeter(mesh, cam, controllers=ctrl, cache_dir=None)
    bias = np.array([0.0, 0.0, 0.01])
    ref_flow, ref_depth = oracle_flow(mesh.vertices, mesh.with_vertices(mesh.vertices + bias), cam)
    biased = rt.deform_cleaned(ref_flow, ref_depth)
    assert np.linalg.norm(biased - mesh.vertices, axis=1).mean() > 0.008  # the bias shows
    assert rt.rebase(ref_flow, ref_depth) > 0.8 * len(ctrl)
    np.testing.assert_allclose(rt.deform_cleaned(ref_flow, ref_depth), mesh.vertices, atol=1e-9)
    shift = np.array([0.004, -0.003, 0.0])  # then the performer moves: that motion comes through
    f2, d2 = oracle_flow(mesh.vertices, mesh.with_vertices(mesh.vertices + bias + shift), cam)
    err = np.linalg.norm(rt.deform_cleaned(f2, d2) - (mesh.vertices + shift), axis=1)
    assert np.median(err) < 5e-4, np.median(err)
    rt.reset()
    np.testing.assert_allclose(rt.deform_cleaned(ref_flow, ref_depth), biased, atol=1e-9)
