"""Synthetic heads: an identity's refined, textured face with interior and expression rig.

>>> head = build_head(sample_identity(0, "train", 0), n_vertices=10000)
>>> expr, pose = talking_trajectory(60, seed=1)
>>> mesh = head.mesh(expr[10], pose[10])          # vfa.geometry.mesh.Mesh, head frame = world
>>> cam = head.camera(256)                        # fixed face-crop camera for a clip
>>> frame = head.render(cam, expr[10], pose[10])  # RenderResult (colour balanced)

Vertex layout of a head: ``[0, n_face)`` the face surface (vertices ``0..467`` are MediaPipe
landmarks ``0..467``), then the interior (eyeballs, sockets, mouth cavity, teeth). World
coordinates are the head frame at rest (metres, x right, y up, z out of the face); the head
pose moves the head in it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from vfa.synthetic.expressions import EXPRESSIONS, ExpressionRig, apply_pose
from vfa.synthetic.identity import (Identity, color_balance, identity_shape, identity_texture,
                                         sample_identity)
from vfa.synthetic.interior import Interior, atlas_with_strip, hole_loops
from vfa.synthetic.refine import refinement, split_for
from vfa.synthetic.template import N_LANDMARKS, face_template

DEFAULT_VERTICES = 10000
CROP_FILL = 0.8


@dataclass
class SyntheticHead:
    """A renderable head with ground truth. See the module docstring for the vertex layout.

    ``faces (F, 3)``, ``corner_uv (F, 3, 2)`` (glTF convention, v up) into ``texture``;
    ``n_face_vertices``, ``n_face_faces``: the face surface's share; ``rig`` drives the face;
    ``interior`` follows it.
    """

    identity: Identity
    rest_face: np.ndarray
    faces: np.ndarray
    corner_uv: np.ndarray
    texture: np.ndarray
    rig: ExpressionRig
    interior: Interior
    n_face_faces: int

    @property
    def n_face_vertices(self) -> int:
        return len(self.rest_face)

    @property
    def n_vertices(self) -> int:
        return self.n_face_vertices + self.interior.n_vertices

    @property
    def face_faces(self) -> np.ndarray:
        """Triangles ``(F_face, 3)`` of the face surface alone."""
        return self.faces[: self.n_face_faces]

    @property
    def landmark_vertex_ids(self) -> np.ndarray:
        """Vertex of each MediaPipe landmark 0..467 (the first 468 vertices)."""
        return np.arange(N_LANDMARKS)

    def vertices(self, expr=None, pose=None) -> np.ndarray:
        """All vertices ``(V, 3)`` float64 for ``expr (E,)`` and ``pose (6,)`` (None = rest)."""
        expr = np.zeros(len(EXPRESSIONS)) if expr is None else np.asarray(expr, dtype=np.float64)
        face = self.rig.deform(expr)
        jaw = self.rig.jaw_matrix(expr[EXPRESSIONS.index("jaw_open")])
        v = np.concatenate([face, self.interior.vertices(face, jaw)])
        return v if pose is None else apply_pose(v, pose)

    def mesh(self, expr=None, pose=None, vertices=None):
        """A :class:`vfa.geometry.mesh.Mesh` of the posed head (topology never changes)."""
        from vfa.geometry.mesh import Mesh

        v = self.vertices(expr, pose) if vertices is None else np.asarray(vertices, dtype=np.float64)
        return Mesh(vertices=v, faces=self.faces, corner_uv=self.corner_uv, texture=self.texture)

    def camera(self, size: int = 256, fill: float = CROP_FILL, fov_deg: float = 20.0):
        """The fixed face-crop camera (``size`` x ``size``, ``fov_deg`` wide) looking at the rest
        face along -z, the face filling ``fill`` of the image."""
        from vfa.geometry.camera import frame_mesh

        return frame_mesh(self.rest_face, width=size, height=size, front=(0.0, 0.0, 1.0),
                          fill=fill, fov_deg=fov_deg)

    def light(self):
        from vfa.geometry.render import Light

        idn = self.identity
        return Light(direction=tuple(idn.light_direction), ambient=idn.ambient, diffuse=idn.diffuse)

    def render(self, camera, expr=None, pose=None, vertices=None, light=None):
        """Render a frame: :class:`vfa.geometry.render.RenderResult` with the identity's colour
        balance applied to ``color`` (background black, depth 0 there). ``light``: a
        :class:`vfa.geometry.render.Light` instead of the identity's."""
        from vfa.geometry.render import Renderer

        res = Renderer(self.mesh(expr, pose, vertices)).render(camera, light=light or self.light())
        res.color = color_balance(res.color, self.identity)
        return res


def _atlas_uv(uv_img: np.ndarray, photo_hw: tuple[int, int], atlas_hw: tuple[int, int]) -> np.ndarray:
    """Photo UVs (v down, [0,1] of the photo) -> atlas UVs (glTF, v up)."""
    h, w = photo_hw
    ah, aw = atlas_hw
    return np.stack([uv_img[:, 0] * w / aw, 1.0 - uv_img[:, 1] * h / ah], axis=-1)


def build_head(identity: Identity, n_vertices: int = DEFAULT_VERTICES) -> SyntheticHead:
    """The head of ``identity`` with a face of about ``n_vertices`` vertices (see refine.py)."""
    return _build_head(identity, split_for(n_vertices))


@functools.lru_cache(maxsize=16)
def _build_head(identity: Identity, n_split: int) -> SyntheticHead:
    tpl = face_template(identity.photo)
    ref = refinement(n_split)
    shape = identity_shape(identity)
    rest = ref.apply(shape)
    uv = ref.apply(tpl.uv)
    photo_tex = identity_texture(identity)
    atlas = atlas_with_strip(photo_tex, iris_rgb=identity.iris_rgb)
    atlas_hw = atlas.shape[:2]
    loops = hole_loops(rest, ref.faces)
    interior = Interior(rest, ref.faces, atlas_hw, iris_centres=_iris_centres(tpl, shape), loops=loops)
    tloops = {"outer": tpl.outer, "mouth": tpl.mouth, "eye_right": tpl.eye_right, "eye_left": tpl.eye_left}
    rig = ExpressionRig.from_template(shape, tpl.faces, tloops,
                                      np.stack([e.centre for e in interior.eyes]))
    rig = rig.refined(ref, rest)
    faces = np.concatenate([ref.faces, interior.faces])
    corner_uv = np.concatenate([_atlas_uv(uv, photo_tex.shape[:2], atlas_hw)[ref.faces], interior.corner_uv])
    return SyntheticHead(identity=identity, rest_face=rest, faces=faces, corner_uv=corner_uv,
                         texture=atlas, rig=rig, interior=interior, n_face_faces=len(ref.faces))


def _iris_centres(tpl, shape: np.ndarray) -> np.ndarray:
    """Iris centres (landmarks 468 and 473) moved with the identity's shape change."""
    out = []
    for c, loop in ((tpl.iris[0], tpl.eye_right), (tpl.iris[5], tpl.eye_left)):
        out.append(c + (shape[loop] - tpl.vertices[loop]).mean(0))
    return np.stack(out)


def template_head(photo: str = "astronaut", n_vertices: int = DEFAULT_VERTICES) -> SyntheticHead:
    """The neutral head of a photo (a bundled name or a photo file): its own shape and colours, no
    identity variation."""
    from pathlib import Path

    from vfa.synthetic.template import is_bundled

    label = photo if is_bundled(photo) else "".join(c if c.isalnum() or c in "-_" else "_"
                                                      for c in Path(photo).stem)
    ident = Identity(name=f"template_{label}", photo=photo, shape_mix=0.0, scale_xyz=(1.0, 1.0, 1.0),
                     bumps=(), skin_gain=(1.0, 1.0, 1.0), white_balance=(1.0, 1.0, 1.0), gamma=1.0,
                     iris_rgb=(90, 60, 40), light_direction=(-0.3, -0.45, -1.0), ambient=0.4,
                     diffuse=0.6)
    return build_head(ident, n_vertices)


__all__ = ["SyntheticHead", "build_head", "template_head", "sample_identity", "DEFAULT_VERTICES"]
