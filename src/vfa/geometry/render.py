"""CPU RGBD renderer: embree ray casting (``embreex``) with float64 hit refinement.

One primary ray per pixel centre. Embree finds the first triangle; the hit is then recomputed
in float64 (Moller-Trumbore against that triangle), so depth and barycentrics are exact up to
float64 rounding even though embree itself works in float32. Outputs per pixel: color (texture
or vertex colors, Lambert shading with a configurable light), metric depth (camera z, 0 =
background), triangle id, barycentrics and the camera-space normal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vfa.geometry.camera import Camera
from vfa.geometry.mesh import Mesh


@dataclass(frozen=True)
class Light:
    """Directional light. ``direction``: camera-space unit vector from the surface towards the
    light (the default comes from above-left of the camera). Shading = ambient + diffuse * n.l."""

    direction: tuple[float, float, float] = (-0.3, -0.45, -1.0)
    ambient: float = 0.35
    diffuse: float = 0.65

    def unit(self) -> np.ndarray:
        d = np.asarray(self.direction, dtype=np.float64)
        n = np.linalg.norm(d)
        if not np.isfinite(n) or n == 0:
            raise ValueError("light direction must be a non-zero finite vector")
        return d / n


@dataclass
class RenderResult:
    """Per-pixel render outputs for an ``H x W`` image.

    color ``(H,W,3) uint8``; depth ``(H,W) float32`` metres (camera z, 0 = background);
    tri_id ``(H,W) int64`` (-1 = background); bary ``(H,W,3) float32`` (weights of the triangle's
    three corners); normal ``(H,W,3) float32`` camera-space unit normal facing the camera;
    mask ``(H,W) bool``.
    """

    color: np.ndarray
    depth: np.ndarray
    tri_id: np.ndarray
    bary: np.ndarray
    normal: np.ndarray
    mask: np.ndarray
    camera: Camera
    mesh: Mesh

    def points_world(self) -> np.ndarray:
        """``(H,W,3) float64`` surface points from tri_id + bary (NaN on background)."""
        out = np.full(self.tri_id.shape + (3,), np.nan)
        m = self.mask
        tri = self.mesh.vertices[self.mesh.faces[self.tri_id[m]]]
        out[m] = np.einsum("nk,nkd->nd", self.bary[m].astype(np.float64), tri)
        return out


class Renderer:
    """Renders one mesh from many cameras; the embree scene is built once.

    ``Renderer(mesh).render(camera)``; for a deformed mesh build a new Renderer (embree builds its
    BVH in milliseconds) or call :func:`render`.
    """

    def __init__(self, mesh: Mesh):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.mesh = mesh
        V = mesh.vertices
        self._origin = V.mean(axis=0)
        self._scale = 1.0 / max(mesh.scale, 1e-12)
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(
            scene=self._scene,
            vertices=((V - self._origin) * self._scale).astype(np.float32),
            indices=mesh.faces.astype(np.int32),
        )
        self._vertex_normals = None

    @property
    def vertex_normals(self) -> np.ndarray:
        if self._vertex_normals is None:
            self._vertex_normals = self.mesh.vertex_normals()
        return self._vertex_normals

    def cast(self, origins: np.ndarray, directions: np.ndarray):
        """First hits of rays ``(N,3)``: triangle ids ``(N,)`` (-1 = miss), barycentrics ``(N,3)``
        float64 and ray parameters ``t (N,)`` float64 (distance for unit directions)."""
        o = ((origins - self._origin) * self._scale).astype(np.float32)
        d = directions.astype(np.float32)
        tri = np.asarray(self._scene.run(o, d), dtype=np.int64)
        tri[tri < 0] = -1
        hit = tri >= 0
        bary = np.zeros((len(tri), 3))
        t = np.full(len(tri), np.inf)
        if hit.any():
            b, th = _moller_trumbore(self.mesh.vertices[self.mesh.faces[tri[hit]]], origins[hit], directions[hit])
            bary[hit], t[hit] = b, th
        return tri, bary, t

    def render(
        self,
        camera: Camera,
        light: Light | None = None,
        background=(0, 0, 0),
        shading: str = "smooth",
    ) -> RenderResult:
        """Render ``camera``'s image of the mesh. ``shading``: 'smooth' (interpolated vertex
        normals), 'flat' (face normals) or 'none' (unlit albedo)."""
        if shading not in ("smooth", "flat", "none"):
            raise ValueError(f"shading must be 'smooth', 'flat' or 'none', got {shading!r}")
        light = Light() if light is None else light
        H, W = camera.height, camera.width
        origins, dirs = camera.rays()
        tri, bary, _ = self.cast(origins, dirs)
        mask = tri >= 0
        idx = np.nonzero(mask)[0]
        faces = self.mesh.faces[tri[idx]]
        b = bary[idx]

        # depth: camera z of the exact float64 hit point
        pts = np.einsum("nk,nkd->nd", b, self.mesh.vertices[faces])
        z = camera.world_to_camera(pts)[:, 2]

        # normals in camera space, oriented towards the camera (two-sided)
        if shading == "flat" or shading == "none":
            n_world = self.mesh.face_normals()[tri[idx]]
        else:
            n_world = np.einsum("nk,nkd->nd", b, self.vertex_normals[faces])
        n_cam = n_world @ camera.R.T
        n_cam /= np.maximum(np.linalg.norm(n_cam, axis=1, keepdims=True), 1e-300)
        view = dirs[idx] @ camera.R.T  # camera-space ray direction
        flip = np.einsum("nd,nd->n", n_cam, view) > 0
        n_cam[flip] *= -1

        albedo = self._albedo(tri[idx], b)
        if shading == "none":
            shade = np.ones(len(idx))
        else:
            shade = light.ambient + light.diffuse * np.clip(n_cam @ light.unit(), 0, None)
        rgb = np.clip(albedo * shade[:, None], 0, 255)

        color = np.empty((H * W, 3), dtype=np.uint8)
        color[:] = np.asarray(background, dtype=np.uint8)
        color[idx] = np.round(rgb).astype(np.uint8)
        depth = np.zeros(H * W, dtype=np.float32)
        depth[idx] = z
        normal = np.zeros((H * W, 3), dtype=np.float32)
        normal[idx] = n_cam
        bary_img = np.zeros((H * W, 3), dtype=np.float32)
        bary_img[idx] = b
        return RenderResult(
            color=color.reshape(H, W, 3),
            depth=depth.reshape(H, W),
            tri_id=tri.reshape(H, W),
            bary=bary_img.reshape(H, W, 3),
            normal=normal.reshape(H, W, 3),
            mask=mask.reshape(H, W),
            camera=camera,
            mesh=self.mesh,
        )

    def _albedo(self, tri: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """``(N,3)`` float RGB in 0..255 at hits on triangles ``tri`` with barycentrics ``bary``."""
        m = self.mesh
        if m.texture is not None and m.corner_uv is not None:
            uv = np.einsum("nk,nkd->nd", bary, m.corner_uv[tri])
            return sample_texture(m.texture, uv)
        if m.vertex_colors is not None:
            return np.einsum("nk,nkd->nd", bary, m.vertex_colors[m.faces[tri]].astype(np.float64))
        return np.full((len(tri), 3), 200.0)


def render(mesh: Mesh, camera: Camera, light: Light | None = None, background=(0, 0, 0),
           shading: str = "smooth") -> RenderResult:
    """One-off render; see :class:`Renderer`."""
    return Renderer(mesh).render(camera, light=light, background=background, shading=shading)


def sample_texture(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``texture (H,W,3)`` at ``uv (N,2)`` (glTF/OBJ convention: v up, repeat
    wrapping) -> ``(N,3)`` float64."""
    h, w = texture.shape[:2]
    u = np.mod(uv[:, 0], 1.0) * w - 0.5
    v = (1.0 - np.mod(uv[:, 1], 1.0)) * h - 0.5
    x0, y0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fx, fy = (u - x0)[:, None], (v - y0)[:, None]
    x0c, x1c = np.mod(x0, w), np.mod(x0 + 1, w)
    y0c, y1c = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    t = texture.astype(np.float64)
    top = t[y0c, x0c] * (1 - fx) + t[y0c, x1c] * fx
    bot = t[y1c, x0c] * (1 - fx) + t[y1c, x1c] * fx
    return top * (1 - fy) + bot * fy


def _moller_trumbore(tri: np.ndarray, o: np.ndarray, d: np.ndarray):
    """Exact float64 ray/triangle intersection for known hits.

    tri ``(N,3,3)``, origins/directions ``(N,3)`` -> barycentrics ``(N,3)`` (clipped to the
    triangle), ray parameter ``t (N,)``.
    """
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("nd,nd->n", e1, p)
    det = np.where(np.abs(det) < 1e-300, 1e-300, det)
    s = o - tri[:, 0]
    b1 = np.einsum("nd,nd->n", s, p) / det
    q = np.cross(s, e1)
    b2 = np.einsum("nd,nd->n", d, q) / det
    t = np.einsum("nd,nd->n", e2, q) / det
    bary = np.stack([1 - b1 - b2, b1, b2], axis=1)
    bary = np.clip(bary, 0, 1)
    bary /= bary.sum(axis=1, keepdims=True)
    return bary, t
