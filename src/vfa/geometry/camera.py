"""Pinhole camera in the OpenCV convention (float64), projection as a 4x4 matrix, framing.

Conventions (DESIGN "Camera"):

* ``X_cam = R @ X_world + t``; camera x right, y down, z forward; metres.
* Pixel centres sit at integer coordinates: pixel ``(0, 0)`` covers ``u`` in ``[-0.5, 0.5)``.
* ``P`` is the 4x4 matrix with ``P @ [X_world, 1] = [u z, v z, z, 1]``, so the paper's
  ``v = P^-1 (x, y, d, 1)^T`` reads ``X = P_inv @ [u d, v d, d, 1]``.

All array functions accept numpy arrays or torch tensors and return the same kind, on the same
device and in the same dtype as the points they are given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _as_backend(matrix: np.ndarray, like):
    """``matrix`` as an array of the same library, device and dtype as ``like``."""
    if hasattr(like, "detach"):  # torch tensor
        import torch

        return torch.as_tensor(matrix, dtype=like.dtype, device=like.device)
    return np.asarray(matrix, dtype=np.result_type(like.dtype, np.float32))


def _rotation_or_identity(R) -> np.ndarray:
    R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError(f"R must be a finite (3, 3) rotation, got shape {R.shape}")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("R must be a proper rotation (orthonormal, det +1)")
    return R


@dataclass(frozen=True)
class Camera:
    """Pinhole camera: intrinsics ``K (3,3)`` in pixels, image ``width x height``, extrinsics R, t."""

    K: np.ndarray
    width: int
    height: int
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1 or np.any(K[2, :2] != 0):
            raise ValueError("K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        if int(self.width) < 1 or int(self.height) < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        t = np.zeros(3) if self.t is None else np.asarray(self.t, dtype=np.float64).reshape(-1)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError("t must be a finite 3-vector")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "R", _rotation_or_identity(self.R))
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_fov(cls, fov_deg: float, width: int, height: int, R=None, t=None) -> "Camera":
        """Square pixels, principal point at the image centre, vertical field of view ``fov_deg``."""
        if not 0 < fov_deg < 180:
            raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
        f = 0.5 * height / math.tan(math.radians(fov_deg) / 2)
        K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
        return cls(K, width, height, R=R, t=t)

    @classmethod
    def from_K(cls, K, width: int, height: int, R=None, t=None) -> "Camera":
        return cls(np.asarray(K, dtype=np.float64), width, height, R=R, t=t)

    # ------------------------------------------------------------------ matrices
    @property
    def extrinsic(self) -> np.ndarray:
        """(4,4) world -> camera."""
        E = np.eye(4)
        E[:3, :3] = self.R
        E[:3, 3] = self.t
        return E

    @property
    def P(self) -> np.ndarray:
        """(4,4) with ``P @ [X_world, 1] = [u z, v z, z, 1]``."""
        K4 = np.eye(4)
        K4[:3, :3] = self.K
        return K4 @ self.extrinsic

    @property
    def P_inv(self) -> np.ndarray:
        """(4,4) inverse of :attr:`P`: ``P_inv @ [u d, v d, d, 1] = [X_world, 1]``."""
        return np.linalg.inv(self.P)

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def fov_deg(self) -> float:
        """Vertical field of view in degrees."""
        return math.degrees(2 * math.atan(0.5 * self.height / self.K[1, 1]))

    # ------------------------------------------------------------------ points
    def world_to_camera(self, X):
        """World points ``(..., 3)`` -> camera coordinates ``(..., 3)``."""
        R, t = _as_backend(self.R, X), _as_backend(self.t, X)
        return X @ R.T + t

    def camera_to_world(self, Xc):
        """Camera coordinates ``(..., 3)`` -> world points ``(..., 3)``."""
        R, t = _as_backend(self.R, Xc), _as_backend(self.t, Xc)
        return (Xc - t) @ R

    def project(self, X):
        """World points ``(..., 3)`` -> ``(..., 3)`` holding pixel ``u, v`` and camera depth ``z``."""
        P = _as_backend(self.P, X)
        h = X @ P[:3, :3].T + P[:3, 3]
        z = h[..., 2:3]
        return _cat([h[..., :2] / z, z], like=X)

    def unproject(self, uv, z):
        """Pixels ``uv (..., 2)`` at camera depth ``z (...)`` -> world points ``(..., 3)``."""
        Pi = _as_backend(self.P_inv, uv)
        z = z[..., None]
        h = _cat([uv * z, z], like=uv)
        return h @ Pi[:3, :3].T + Pi[:3, 3]

    def rays(self):
        """Per-pixel rays for the whole image: origins ``(H*W, 3)`` and unit directions ``(H*W, 3)``
        in world coordinates, row-major (pixel ``(v, u)`` at index ``v * W + u``)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(np.float64)
        uv = np.stack([u.ravel(), v.ravel()], axis=-1)
        d_cam = np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1) @ np.linalg.inv(self.K).T
        d_world = d_cam @ self.R  # R^T applied to each row
        d_world /= np.linalg.norm(d_world, axis=1, keepdims=True)
        origins = np.broadcast_to(self.center, d_world.shape).copy()
        return origins, d_world

    # ------------------------------------------------------------------ variants / io
    def resized(self, width: int, height: int) -> "Camera":
        """The same camera for an image resampled to ``width x height`` (pixel centres kept)."""
        sx, sy = width / self.width, height / self.height
        S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
        return Camera(S @ self.K, width, height, R=self.R, t=self.t)

    def to_dict(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "P": self.P.tolist(),
            "P_inv": self.P_inv.tolist(),
            "convention": "opencv: x right, y down, z forward, metres; P @ [X,1] = [u z, v z, z, 1]",
        }

    @classmethod
    def from_dict(cls, data: dict) -> "Camera":
        return cls(
            np.asarray(data["K"], dtype=np.float64),
            int(data["width"]),
            int(data["height"]),
            R=np.asarray(data.get("R", np.eye(3)), dtype=np.float64),
            t=np.asarray(data.get("t", np.zeros(3)), dtype=np.float64),
        )


def _cat(parts, like):
    if hasattr(like, "detach"):
        import torch

        return torch.cat(parts, dim=-1)
    return np.concatenate(parts, axis=-1)


# ---------------------------------------------------------------------- grid_sample coordinates
def pixel_to_grid(uv, width: int, height: int):
    """Pixels ``(..., 2)`` -> ``grid_sample`` coordinates (``align_corners=False``) ``(..., 2)``."""
    scale = _as_backend(np.array([2.0 / width, 2.0 / height]), uv)
    return (uv + 0.5) * scale - 1.0


def grid_to_pixel(g, width: int, height: int):
    """``grid_sample`` coordinates (``align_corners=False``) ``(..., 2)`` -> pixels ``(..., 2)``."""
    scale = _as_backend(np.array([width / 2.0, height / 2.0]), g)
    return (g + 1.0) * scale - 0.5


# ---------------------------------------------------------------------- framing
def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV extrinsics ``(R, t)`` of a camera at ``eye`` looking at ``target``; ``up`` is the world
    direction that appears upwards in the image."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(-up, z)  # image y points along -up; x = y cross z (right-handed)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("up is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def estimate_front(vertices: np.ndarray, faces: np.ndarray | None = None) -> np.ndarray:
    """Unit direction a head mesh ``(V,3)`` looks towards (world coordinates).

    An open face mask (a scan, a MediaPipe-like mesh) has surface normals that agree: their
    area-weighted sum points out of the face. A closed head has a near-zero sum; then the glTF /
    common DCC convention is used (face looking along +Z, up +Y). A direction within about 25
    degrees of a coordinate axis is snapped to it.
    """
    front = np.array([0.0, 0.0, 1.0])
    if faces is not None and len(faces):
        V = np.asarray(vertices, dtype=np.float64)
        tri = V[np.asarray(faces)]
        area_vec = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        total = np.linalg.norm(area_vec, axis=1).sum()
        n = area_vec.sum(axis=0)
        if total > 0 and np.linalg.norm(n) > 0.2 * total:
            front = n / np.linalg.norm(n)
    k = int(np.argmax(np.abs(front)))
    if abs(front[k]) > 0.9:
        front = np.eye(3)[k] * np.sign(front[k])
    return front


def frame_mesh(
    vertices,
    width: int = 256,
    height: int = 256,
    front=None,
    up=(0.0, 1.0, 0.0),
    fov_deg: float = 20.0,
    fill: float = 0.85,
    faces=None,
) -> Camera:
    """A camera that sees the mesh ``(V,3)`` from its front, centred, filling the image like a
    face crop: the mesh's extent across the view covers ``fill`` of the image's shorter side.

    ``front``: the direction the face looks towards (unit 3-vector, world); estimated when None.
    The camera sits on the ray ``centre + front * distance`` and looks back at the centre.
    """
    V = np.asarray(vertices, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) == 0:
        raise ValueError("vertices must be a non-empty (V, 3) array")
    if not 0 < fill <= 1.5:
        raise ValueError(f"fill must be in (0, 1.5], got {fill}")
    front = estimate_front(V, faces) if front is None else np.asarray(front, dtype=np.float64)
    front = front / np.linalg.norm(front)
    up = np.asarray(up, dtype=np.float64)
    if abs(np.dot(up, front)) > 0.99:  # looking along up: pick another up
        up = np.array([0.0, 0.0, -1.0]) if abs(front[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    center = 0.5 * (V.min(axis=0) + V.max(axis=0))
    # Iterate: distance from the projected extent (two passes handle perspective well).
    cam = None
    distance = 3.0 * np.linalg.norm(V.max(axis=0) - V.min(axis=0)) + 1e-9
    for _ in range(3):
        R, t = look_at(center + front * distance, center, up)
        cam = Camera.from_fov(fov_deg, width, height, R=R, t=t)
        uvz = cam.project(V)
        if np.any(uvz[:, 2] <= 0):
            distance *= 2
            continue
        # re-centre on the projected bounding box
        lo, hi = uvz[:, :2].min(axis=0), uvz[:, :2].max(axis=0)
        mid_px = 0.5 * (lo + hi)
        z_mid = float(np.median(uvz[:, 2]))
        shift = cam.unproject(mid_px, np.array(z_mid)) - cam.unproject(
            np.array([cam.K[0, 2], cam.K[1, 2]]), np.array(z_mid)
        )
        center = center + shift
        extent = max((hi - lo)[0] / width, (hi - lo)[1] / height)
        distance *= extent / fill
    R, t = look_at(center + front * distance, center, up)
    return Camera.from_fov(fov_deg, width, height, R=R, t=t)
