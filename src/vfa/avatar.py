"""What ``vfa animate`` computes once per avatar: the mesh in the internal frame, its render
cameras, the source RGBD frame ``S`` (the network's input) and the rigged retargeter.

Load and clean the mesh, detect its units and orientation (:mod:`vfa.geometry.orientation`),
frame it like a face crop, render ``S``, place the controllers and bind every vertex to its 10
nearest (geodesic) controllers (:class:`~vfa.retarget.retarget.MeshRetargeter`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from vfa.data.depthnorm import DepthNorm
from vfa.errors import InputError
from vfa.geometry.camera import Camera
from vfa.geometry.mesh import Mesh
from vfa.geometry.orientation import AvatarFrame
from vfa.retarget.retarget import MeshRetargeter

PREVIEW_SIZE = 256  # the preview's panels and the smallest retarget resolution, px

__all__ = ["PREVIEW_SIZE", "AvatarSetup", "setup_avatar"]


@dataclass
class AvatarSetup:
    """What is computed once per avatar (shapes: ``S`` = the network's size)."""

    mesh: Mesh  # internal frame: metres, up +Y, face towards +Z
    camera: Camera  # retarget camera (PREVIEW_SIZE or the network size, whichever is larger)
    net_camera: Camera  # the camera of the network's source frame
    source_color: np.ndarray  # (S,S,3) uint8 render of the avatar
    source_depth: np.ndarray  # (S,S) float32 metres, 0 = background
    depth_norm: DepthNorm  # the source render's depth normalisation
    retargeter: MeshRetargeter
    timings: dict = field(default_factory=dict)
    frame: AvatarFrame | None = None  # file -> internal (units, axes)
    file_mesh: Mesh | None = None  # the mesh as loaded, in the file's units and axes


def setup_avatar(mesh_path, net_size: int, opts) -> AvatarSetup:
    """Load, frame, render and rig the avatar at ``mesh_path`` for a network of ``net_size`` px.

    ``opts``: a :class:`vfa.pipeline.AnimateOptions` (``up``, ``front``, ``units``, ``yaw_deg``,
    ``pitch_deg``, ``controllers``, ``weights``, ``motion``, ``rig``)."""
    from vfa.geometry.camera import frame_mesh
    from vfa.geometry.mesh import load_mesh
    from vfa.geometry.render import Renderer
    from vfa.retarget.retarget import NETWORK_FILTERS

    t0 = time.perf_counter()
    file_mesh = load_mesh(mesh_path)
    frame, mesh = _internal_frame(file_mesh, opts, mesh_path)
    up = np.array([0.0, 1.0, 0.0])
    front = _front_with_view(_internal_front(mesh, opts), up, opts.yaw_deg, opts.pitch_deg)
    size = max(PREVIEW_SIZE, net_size)
    camera = frame_mesh(mesh.vertices, size, size, front=front, up=up, faces=mesh.faces)
    net_camera = camera.resized(net_size, net_size)
    src = Renderer(mesh).render(net_camera)
    if not src.mask.any():
        raise InputError("the avatar render is empty (is --front pointing away from the mesh?)", mesh_path)
    depth_norm = DepthNorm.from_reference(src.depth)
    t1 = time.perf_counter()
    controllers = _file_controllers(opts.controllers, file_mesh, frame)
    rig = {**(NETWORK_FILTERS if opts.motion == "vfa" else {}), **(opts.rig or {})}
    retargeter = MeshRetargeter(mesh, camera, controllers=controllers, weights=opts.weights,
                                depth_norm=depth_norm, **rig)
    t2 = time.perf_counter()
    return AvatarSetup(mesh, camera, net_camera, src.color, src.depth, depth_norm, retargeter,
                       {"load_render_s": t1 - t0, "rig_s": t2 - t1}, frame, file_mesh)


def _file_controllers(path, file_mesh: Mesh, frame: AvatarFrame):
    """``--controllers FILE`` (points in the file's frame) as controllers in the internal frame,
    or None (MediaPipe on the render places them)."""
    if path is None:
        return None
    from vfa.retarget.controllers import Controllers, controllers_from_file

    c = controllers_from_file(path, file_mesh)
    return Controllers(c.tri, c.bary, frame.to_internal(c.points), c.landmark)


def _internal_frame(file_mesh: Mesh, opts, mesh_path) -> tuple[AvatarFrame, Mesh]:
    """The avatar's units and orientation (:mod:`vfa.geometry.orientation`) and the mesh in the
    internal frame (metres, up +Y, face towards +Z); ``--up/--front/--units`` override."""
    from vfa.geometry.orientation import detect_avatar_frame, to_internal_mesh

    try:
        frame = detect_avatar_frame(file_mesh, up=opts.up, front=opts.front, units=opts.units)
    except ValueError as err:  # --up parallel to --front, a bad unit name
        raise InputError(str(err), mesh_path) from None
    return frame, to_internal_mesh(file_mesh, frame)


def _internal_front(mesh: Mesh, opts) -> np.ndarray:
    from vfa.geometry.orientation import internal_front

    return internal_front(mesh, front_given=opts.front is not None)


def _front_with_view(front: np.ndarray, up: np.ndarray, yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """Rotate the viewing direction ``(3,)`` by yaw (about ``up``) and pitch (about the side axis)."""
    side = np.cross(up, front)
    side /= np.linalg.norm(side)

    def rot(axis, deg):
        a = math.radians(deg)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K

    f = rot(side, -pitch_deg) @ rot(up, yaw_deg) @ front
    return f / np.linalg.norm(f)
