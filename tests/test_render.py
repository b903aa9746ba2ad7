"""Renderer against analytic surfaces and an independent ray caster."""

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from PIL import Image

from vfa.geometry.camera import Camera, look_at
from vfa.geometry.mesh import Mesh, load_mesh
from vfa.geometry.render import Light, Renderer, render, sample_texture


def _grid_plane(n, size, z_of_xy, uv=False):
    """An n x n grid over [-size, size]^2 with z = z_of_xy(x, y); per-vertex uv in [0, 1]."""
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    x, y = (u - 0.5) * 2 * size, (v - 0.5) * 2 * size  # camera convention: y down
    V = np.stack([x, y, z_of_xy(x, y)], -1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    F = np.concatenate([np.stack([idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:]], -1).reshape(-1, 3),
                        np.stack([idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 3)])
    UV = np.stack([u, 1 - v], -1).reshape(-1, 2) if uv else None
    return V, F, UV


@pytest.mark.parametrize("size", [(64, 48), (256, 256)])
def test_plane_depth_matches_analytic(size):
    W, H = size
    n, d0 = np.array([0.2, -0.3, 1.0]), 0.8  # plane n . X = d0 (camera at origin)
    V, F, _ = _grid_plane(5, 2.0, lambda x, y: (d0 - n[0] * x - n[1] * y) / n[2])
    cam = Camera.from_fov(40, W, H)
    res = render(Mesh.from_arrays(V, F), cam)
    assert res.mask.all()
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(cam.K).T  # camera-space, z = 1
    z_true = d0 / (rays @ n)
    np.testing.assert_allclose(res.depth, z_true, rtol=1e-3)  # the 0.1 % bound
    assert np.abs(res.depth / z_true - 1).max() < 1e-6  # in fact float32-exact


def test_sphere_depth_matches_analytic():
    c, r = np.array([0.02, -0.01, 0.6]), 0.1
    s = trimesh.creation.icosphere(subdivisions=5, radius=r)
    R, t = look_at([0.3, 0.2, 0.0], c)  # an oblique camera with extrinsics
    cam = Camera.from_fov(30, 128, 128, R=R, t=t)
    res = render(Mesh.from_arrays(s.vertices + c, s.faces), cam)
    o, d = cam.rays()
    oc = o - c
    b = np.einsum("nd,nd->n", d, oc)
    disc = b**2 - (np.einsum("nd,nd->n", oc, oc) - r**2)
    hit = disc > 0
    t_hit = -b - np.sqrt(np.where(hit, disc, 0))
    z_true = ((o + t_hit[:, None] * d) @ cam.R.T + cam.t)[:, 2].reshape(128, 128)
    hit = hit.reshape(128, 128)
    both = hit & res.mask
    assert both.sum() > 0.15 * 128 * 128
    np.testing.assert_allclose(res.depth[both], z_true[both], rtol=1e-3)
    # silhouettes agree except where the polygon approximation shaves the rim
    assert (hit ^ res.mask).sum() < 0.01 * hit.sum()
    # background is exactly 0, ids -1
    assert (res.depth[~res.mask] == 0).all() and (res.tri_id[~res.mask] == -1).all()


def test_ids_and_barycentrics_reproduce_hits_of_independent_caster():
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    s.vertices += np.random.default_rng(0).normal(scale=0.004, size=s.vertices.shape)  # bumpy
    s.vertices += [0, 0, 0.5]
    mesh = Mesh.from_arrays(s.vertices, s.faces)
    cam = Camera.from_fov(30, 48, 48)
    res = render(mesh, cam)
    pts = res.points_world()
    o, d = cam.rays()
    # trimesh's pure-numpy ray caster is the slow reference (first hit per ray)
    ref = trimesh.ray.ray_triangle.RayMeshIntersector(s)
    loc, ray_idx, tri_idx = ref.intersects_location(o, d, multiple_hits=True)
    dist = np.einsum("nd,nd->n", loc - o[ray_idx], d[ray_idx])
    first = {}
    for k in np.argsort(dist)[::-1]:
        first[ray_idx[k]] = (tri_idx[k], loc[k])
    mask = res.mask.ravel()
    assert set(np.nonzero(mask)[0]) == set(first)
    flat_pts, flat_tri = pts.reshape(-1, 3), res.tri_id.ravel()
    for ray, (tri, loc_ref) in first.items():
        np.testing.assert_allclose(flat_pts[ray], loc_ref, atol=1e-7)
        if flat_tri[ray] != tri:  # a ray through a shared edge may report either triangle
            assert np.linalg.norm(flat_pts[ray] - loc_ref) < 1e-9
    # the points lie on their camera rays, at the rendered depth
    uvz = cam.project(flat_pts[mask])
    v, u = np.divmod(np.nonzero(mask)[0], 48)
    np.testing.assert_allclose(uvz[:, 0], u, atol=1e-6)
    np.testing.assert_allclose(uvz[:, 1], v, atol=1e-6)
    np.testing.assert_allclose(uvz[:, 2], res.depth.ravel()[mask], rtol=1e-6)
    np.testing.assert_allclose(res.bary.sum(-1)[res.mask], 1, atol=1e-6)


def test_texture_lookup_and_lambert_shading():
    tex = np.zeros((4, 4, 3), np.uint8)
    tex[:2, :2] = [255, 0, 0]  # top-left quadrant red (v up: uv in [0,.5]x[.5,1])
    tex[:2, 2:] = [0, 255, 0]
    tex[2:, :2] = [0, 0, 255]
    tex[2:, 2:] = [255, 255, 255]
    V, F, UV = _grid_plane(3, 0.1, lambda x, y: np.full_like(x, 1.0), uv=True)
    mesh = Mesh.from_arrays(V, F, corner_uv=UV, texture=tex)
    cam = Camera.from_fov(5.0, 64, 64)  # sees about +-0.044 m: the centre region of the plane
    flat = render(mesh, cam, shading="none")
    # nearest-texel regions away from the bilinear blend at the centre
    assert tuple(flat.color[8, 8]) == (255, 0, 0) and tuple(flat.color[8, 56]) == (0, 255, 0)
    assert tuple(flat.color[56, 8]) == (0, 0, 255) and tuple(flat.color[56, 56]) == (255, 255, 255)
    lit = render(mesh, cam, light=Light(direction=(0, 0, -1), ambient=0.2, diffuse=0.5))
    np.testing.assert_allclose(lit.color[56, 56], [178, 178, 178], atol=1)  # 255 * 0.7
    side = render(mesh, cam, light=Light(direction=(1, 0, 0), ambient=0.2, diffuse=0.5))
    np.testing.assert_allclose(side.color[56, 56], [51, 51, 51], atol=1)  # only ambient
    np.testing.assert_allclose(lit.normal[lit.mask], np.tile([0, 0, -1], (lit.mask.sum(), 1)), atol=1e-6)


def test_sample_texture_bilinear_reference():
    rng = np.random.default_rng(1)
    tex = rng.integers(0, 255, (5, 7, 3)).astype(np.uint8)
    uv = rng.uniform(0.15, 0.85, (20, 2))
    out = sample_texture(tex, uv)
    for (u, v), got in zip(uv, out):
        x, y = u * 7 - 0.5, (1 - v) * 5 - 0.5
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        ref = sum(tex[yy, xx].astype(float) * wx * wy
                  for xx, wx in ((x0, 1 - fx), (x0 + 1, fx)) for yy, wy in ((y0, 1 - fy), (y0 + 1, fy)))
        np.testing.assert_allclose(got, ref, atol=1e-9)


def test_vertex_colors_interpolated():
    V = np.array([[-1, -1, 2], [1, -1, 2], [0, 1, 2]], float)
    mesh = Mesh.from_arrays(V, [[0, 1, 2]], vertex_colors=[[255, 0, 0], [0, 255, 0], [0, 0, 255]])
    res = render(mesh, Camera.from_fov(60, 32, 32), shading="none")
    c = res.color[res.mask].astype(float)
    expected = res.bary[res.mask] @ np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], float)
    np.testing.assert_allclose(c, expected, atol=0.51)


def test_any_resolution_and_renderer_reuse():
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    r = Renderer(Mesh.from_arrays(s.vertices + [0, 0, 0.5], s.faces))
    small = r.render(Camera.from_fov(30, 40, 30))
    big = r.render(Camera.from_fov(30, 400, 300))
    assert small.color.shape == (30, 40, 3) and big.depth.shape == (300, 400)
    assert small.mask.mean() == pytest.approx(big.mask.mean(), abs=0.02)


def _write_textured_obj(tmp_path):
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    uv = np.c_[0.5 + np.arctan2(s.vertices[:, 0], s.vertices[:, 2]) / (2 * np.pi),
               0.5 + np.arcsin(np.clip(s.vertices[:, 1] / 0.1, -1, 1)) / np.pi]
    img = np.zeros((64, 64, 3), np.uint8)
    img[:32] = [250, 40, 40]  # upper half of the texture (v > 0.5): red; lower: blue
    img[32:] = [40, 40, 250]
    s.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(img))
    s.export(tmp_path / "ball.obj")
    s.export(tmp_path / "ball.glb")
    return tmp_path / "ball.obj", tmp_path / "ball.glb"


@pytest.mark.parametrize("which", [0, 1])
def test_cli_render_outputs_unproject_onto_surface(tmp_path, which):
    path = _write_textured_obj(tmp_path)[which]
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "vfa.cli", "render", str(path), "--out", str(out),
                           "--size", "96"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    color = np.array(Image.open(out / "color.png"))
    depth = np.array(Image.open(out / "depth.png"))
    meta = json.loads((out / "camera.json").read_text())
    assert color.shape == (96, 96, 3) and depth.dtype == np.uint16
    cam = Camera.from_dict(meta)
    v, u = np.nonzero(depth)
    X = cam.unproject(np.c_[u, v].astype(float), depth[v, u] * meta["depth_scale_m"])
    mesh = load_mesh(path)
    dist = np.abs(np.linalg.norm(X - mesh.vertices.mean(0), axis=1) - 0.1)
    assert np.median(dist) < 0.0006 and dist.max() < 0.002  # mm rounding + polygon sag
    # upright: world up (red texture half) at the top of the image
    top, bottom = color[20, 48].astype(int), color[76, 48].astype(int)
    assert top[0] > top[2] and bottom[2] > bottom[0]
    np.testing.assert_allclose(np.array(meta["P"]) @ np.array(meta["P_inv"]), np.eye(4), atol=1e-9)
