"""Controllers: MediaPipe FaceMesh landmarks on a render of the avatar, kept as surface points.

:func:`find_controllers` renders the avatar from its camera, runs MediaPipe FaceMesh
(``refine_landmarks=True``: 478 landmarks) on the render, and casts a ray through each landmark
pixel to get the exact surface point (triangle id + barycentrics). Filters (DESIGN "Controllers"):

* off the surface: the ray misses the mesh;
* on a depth discontinuity: the render depth around the landmark (3x3 pixels) touches background
  or varies by more than ``depth_jump_rel`` x mesh size;
* crowding: landmarks closer than ``min_spacing_px`` (in the camera's image) to one already kept
  are dropped, lips first, then irises, then the rest in landmark order.

When MediaPipe finds no face, :class:`vfa.errors.InputError` says how to proceed: another view
(``--yaw/--pitch``) or a landmarks file (``--controllers``), read by :func:`controllers_from_file`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vfa.errors import InputError

__all__ = [
    "Controllers",
    "detect_landmarks",
    "find_controllers",
    "controllers_from_points",
    "controllers_from_file",
    "lip_landmarks",
    "NO_FACE_HELP",
]

NO_FACE_HELP = (
    "MediaPipe found no face in the render of the avatar from this view; render it from another "
    "view with --yaw/--pitch (degrees), or give the controller positions with --controllers FILE "
    "(an (N,3) array of points on the mesh, .npy/.txt/.json)"
)


@dataclass
class Controllers:
    """K controllers on the surface of a mesh.

    tri ``(K,) int64`` triangle, bary ``(K,3) float64``, points ``(K,3) float64`` world positions,
    landmark ``(K,) int64`` MediaPipe landmark id (-1 when not from MediaPipe).
    """

    tri: np.ndarray
    bary: np.ndarray
    points: np.ndarray
    landmark: np.ndarray

    def __len__(self) -> int:
        return len(self.tri)

    def subset(self, keep) -> "Controllers":
        return Controllers(self.tri[keep], self.bary[keep], self.points[keep], self.landmark[keep])

    def save(self, path) -> None:
        from vfa.errors import atomic_path

        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, tri=self.tri, bary=self.bary, points=self.points, landmark=self.landmark)

    @classmethod
    def load(cls, path) -> "Controllers":
        with np.load(path) as z:
            return cls(z["tri"], z["bary"], z["points"], z["landmark"])


def lip_landmarks() -> np.ndarray:
    """MediaPipe landmark ids on the lips (FACEMESH_LIPS)."""
    from mediapipe.python.solutions import face_mesh_connections as c

    return np.array(sorted({i for e in c.FACEMESH_LIPS for i in e}), dtype=np.int64)


def _iris_landmarks() -> np.ndarray:
    from mediapipe.python.solutions import face_mesh_connections as c

    return np.array(sorted({i for e in c.FACEMESH_IRISES for i in e} | {468, 473}), dtype=np.int64)


_FACE_MESH = None


def detect_landmarks(image: np.ndarray) -> np.ndarray | None:
    """MediaPipe FaceMesh (refine, 478 landmarks) on ``image (H,W,3) uint8 RGB``.

    Returns ``(478, 3)`` float64: pixel ``u, v`` (pixel centres at integers) and MediaPipe's
    relative depth ``z`` (in pixels, scaled like ``u``), or None when no face is found.
    """
    global _FACE_MESH
    img = np.ascontiguousarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB image, got {img.shape} {img.dtype}")
    if _FACE_MESH is None:
        from mediapipe.python.solutions import face_mesh

        _FACE_MESH = face_mesh.FaceMesh(
            static_image_mode=True, max_num_faces=1, refine_landmarks=True, min_detection_confidence=0.5
        )
    res = _FACE_MESH.process(img)
    if not res.multi_face_landmarks:
        return None
    H, W = img.shape[:2]
    lm = res.multi_face_landmarks[0].landmark
    a = np.array([(p.x, p.y, p.z) for p in lm], dtype=np.float64)
    return np.stack([a[:, 0] * W - 0.5, a[:, 1] * H - 0.5, a[:, 2] * W], axis=1)


def _rays_through(camera, uv: np.ndarray):
    """World rays through pixels ``uv (N,2)``: origins and unit directions ``(N,3)``."""
    X = camera.unproject(uv, np.ones(len(uv)))
    o = np.broadcast_to(camera.center, X.shape).copy()
    d = X - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def find_controllers(
    mesh,
    camera,
    renderer=None,
    landmarks_px: np.ndarray | None = None,
    min_spacing_px: float = 10.0,
    depth_jump_rel: float = 0.05,
    detect_size: int = 512,
    return_report: bool = False,
):
    """Controllers of ``mesh`` seen by ``camera`` (see module docstring).

    Args:
        mesh: :class:`vfa.geometry.mesh.Mesh`; camera: :class:`vfa.geometry.camera.Camera`.
        renderer: a :class:`vfa.geometry.render.Renderer` of ``mesh`` to reuse (optional).
        landmarks_px: ``(N, 2)`` landmark pixels in ``camera``'s image instead of MediaPipe.
        min_spacing_px: crowding radius in ``camera``'s pixels (0 = keep all).
        depth_jump_rel: depth discontinuity threshold, fraction of the mesh's bounding-box diagonal.
        detect_size: MediaPipe runs on a render of at least this many pixels on the long side.
    Returns :class:`Controllers` (and a dict of filter counts when ``return_report``).
    Raises :class:`InputError` when no face is found or no controller survives.
    """
    from vfa.geometry.render import Renderer

    renderer = Renderer(mesh) if renderer is None else renderer
    scale = max(1.0, detect_size / max(camera.width, camera.height))
    det_cam = camera if scale == 1.0 else camera.resized(round(camera.width * scale), round(camera.height * scale))
    r = renderer.render(det_cam)
    if landmarks_px is None:
        lm = detect_landmarks(r.color)
        if lm is None and (mesh.texture is not None or mesh.vertex_colors is not None):
            # a non-skin texture (a stylised head): the bare geometry may still read as a face;
            # controllers are surface points, so either render gives valid ones
            r = Renderer(mesh.untextured()).render(det_cam)
            lm = detect_landmarks(r.color)
        if lm is None:
            raise InputError(NO_FACE_HELP, mesh.path)
        uv_det = lid_points(lm[:, :2])  # lid controllers on the lid skin, not the eyeball
        ids = np.arange(len(lm))
    else:
        uv = np.asarray(landmarks_px, dtype=np.float64).reshape(-1, 2)
        # camera pixels -> detection pixels (pixel centres kept, as Camera.resized)
        sx, sy = det_cam.width / camera.width, det_cam.height / camera.height
        uv_det = np.stack([(uv[:, 0] + 0.5) * sx - 0.5, (uv[:, 1] + 0.5) * sy - 0.5], axis=1)
        ids = np.full(len(uv), -1, dtype=np.int64)
    report = {"landmarks": len(uv_det)}
    Hd, Wd = r.depth.shape
    inside = (uv_det[:, 0] >= 0) & (uv_det[:, 0] <= Wd - 1) & (uv_det[:, 1] >= 0) & (uv_det[:, 1] <= Hd - 1)
    o, d = _rays_through(det_cam, uv_det)
    tri, bary, _ = renderer.cast(o, d)
    hit = inside & (tri >= 0)
    report["off_surface"] = int((~hit).sum())
    # depth discontinuity in the 3x3 neighbourhood of the landmark pixel
    ui = np.clip(np.round(uv_det[:, 0]).astype(int), 0, Wd - 1)
    vi = np.clip(np.round(uv_det[:, 1]).astype(int), 0, Hd - 1)
    win = []
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            win.append(r.depth[np.clip(vi + dv, 0, Hd - 1), np.clip(ui + du, 0, Wd - 1)])
    win = np.stack(win, axis=1).astype(np.float64)
    jump = (win <= 0).any(axis=1) | (win.max(1) - win.min(1) > depth_jump_rel * mesh.scale)
    bad_depth = hit & jump
    report["depth_discontinuity"] = int(bad_depth.sum())
    keep = hit & ~jump
    pts = np.einsum("kc,kcd->kd", bary, mesh.vertices[mesh.faces[np.maximum(tri, 0)]])
    # crowding, in the camera's pixels; lips and eyelids first, irises next, then the rest
    uv_cam = camera.project(pts)[:, :2]
    prio = np.zeros(len(uv_det))
    if landmarks_px is None:
        prio[:] = 2
        prio[_iris_landmarks()[_iris_landmarks() < len(prio)]] = 1
        prio[lip_landmarks()[lip_landmarks() < len(prio)]] = 0
        prio[eyelid_landmarks()[eyelid_landmarks() < len(prio)]] = 0
    order = [i for i in np.lexsort((np.arange(len(prio)), prio)) if keep[i]]
    kept = _crowding(uv_cam, order, ids, min_spacing_px)
    report["crowded"] = int(keep.sum()) - len(kept)
    kept = np.array(sorted(kept), dtype=np.int64)
    report["kept"] = len(kept)
    if len(kept) == 0:
        raise InputError("no usable controller on the avatar: " + NO_FACE_HELP, mesh.path)
    ctrl = Controllers(tri[kept].astype(np.int64), bary[kept], pts[kept], ids[kept].astype(np.int64))
    return (ctrl, report) if return_report else ctrl


# upper and lower lip (outer and inner contours, mouth corners counted with the upper lip)
UPPER_LIP = (61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291,
              78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308)
LOWER_LIP = (146, 91, 181, 84, 17, 314, 405, 321, 375, 95, 88, 178, 87, 14, 317, 402, 318, 324)
# eyelids (FaceMesh eye contours without the corners), and each eye's corners
UPPER_LIDS = (246, 161, 160, 159, 158, 157, 173, 466, 388, 387, 386, 385, 384, 398)
LOWER_LIDS = (7, 163, 144, 145, 153, 154, 155, 249, 390, 373, 374, 380, 381, 382)
EYE_CORNERS = ((33, 133), (263, 362))  # image-left eye (the person's right), image-right eye
# each lid-margin landmark's neighbour on the lid skin (FaceMesh rings Upper1 / Lower1), and how far
# towards it a lid controller sits: right on the margin a ray often hits the eyeball behind the lid
# (measured on the synthetic heads: most margin controllers did not move in a blink)
LID_SKIN = dict(zip(UPPER_LIDS + LOWER_LIDS,
                    (247, 30, 29, 27, 28, 56, 190, 467, 260, 259, 257, 258, 286, 414,
                     25, 110, 24, 23, 22, 26, 112, 255, 339, 254, 253, 252, 256, 341)))
LID_INSET = 0.3


def lid_points(uv: np.ndarray) -> np.ndarray:
    """Landmarks ``(478|468, D)`` with each lid-margin landmark moved :data:`LID_INSET` of the way
    towards its :data:`LID_SKIN` neighbour (a copy): where lid controllers sit and are measured."""
    out = np.array(uv, dtype=np.float64, copy=True)
    a = np.array(list(LID_SKIN))
    b = np.array(list(LID_SKIN.values()))
    out[a] = (1 - LID_INSET) * out[a] + LID_INSET * out[b]
    return out


def eyelid_landmarks() -> np.ndarray:
    """MediaPipe landmark ids on the upper and lower eyelids (corners excluded)."""
    return np.array(sorted(UPPER_LIDS + LOWER_LIDS), dtype=np.int64)


def _crowding(uv: np.ndarray, order, ids: np.ndarray, min_spacing_px: float) -> list[int]:
    """Greedy crowding filter in priority ``order``: keep a landmark when no kept one lies within
    ``min_spacing_px``. A lip (eyelid) landmark is only compared with kept landmarks of its own
    lip (lid) and of the rest of the face, so a closed mouth keeps controllers on both lips (the
    point of geodesic weights) and an eye on both lids."""
    if min_spacing_px <= 0:
        return list(order)
    group = np.zeros(len(uv), dtype=np.int64)  # 0 = face, 1/2 = upper/lower lip, 3/4 = upper/lower lids
    for g, members in ((1, UPPER_LIP), (2, LOWER_LIP), (3, UPPER_LIDS), (4, LOWER_LIDS)):
        group[np.isin(ids, members)] = g
    kept: list[int] = []
    for i in order:
        if kept:
            kk = np.array(kept)
            d = np.linalg.norm(uv[kk] - uv[i], axis=1)
            rel = d < min_spacing_px
            if group[i] > 0:
                rel &= (group[kk] == group[i]) | (group[kk] == 0)
            if rel.any():
                continue
        kept.append(i)
    return kept


def controllers_from_points(mesh, points: np.ndarray, landmark=None) -> Controllers:
    """Controllers at the surface points closest to ``points (N,3)`` (mesh units)."""
    import trimesh

    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) == 0 or not np.all(np.isfinite(P)):
        raise ValueError(f"controller points should be a finite (N, 3) array, got shape {P.shape}")
    tm = mesh.to_trimesh()
    closest, _, tri = trimesh.proximity.closest_point(tm, P)
    tri = np.asarray(tri, dtype=np.int64)
    bary = trimesh.triangles.points_to_barycentric(mesh.vertices[mesh.faces[tri]], closest)
    bary = np.clip(bary, 0, None)
    bary /= bary.sum(1, keepdims=True)
    pts = np.einsum("kc,kcd->kd", bary, mesh.vertices[mesh.faces[tri]])
    lm = np.full(len(P), -1, dtype=np.int64) if landmark is None else np.asarray(landmark, dtype=np.int64)
    return Controllers(tri, bary, pts, lm)


def controllers_from_file(path, mesh) -> Controllers:
    """Read controller points ``(N,3)`` in mesh units from ``.npy``, ``.npz`` (key ``points``),
    ``.txt``/``.csv`` (3 numbers a line) or ``.json`` (a list of [x, y, z]); snap them onto the
    surface. Raises :class:`InputError` for anything else."""
    path = Path(path)
    try:
        if path.suffix == ".npy":
            P = np.load(path)
        elif path.suffix == ".npz":
            with np.load(path) as z:
                P = z["points"]
        elif path.suffix in (".txt", ".csv"):
            P = np.loadtxt(path, delimiter="," if path.suffix == ".csv" else None, ndmin=2)
        elif path.suffix == ".json":
            data = json.loads(path.read_text())
            P = np.asarray(data["points"] if isinstance(data, dict) else data, dtype=np.float64)
        else:
            raise InputError("controllers file must be .npy, .npz, .txt, .csv or .json", path)
    except InputError:
        raise
    except (OSError, ValueError, KeyError) as e:
        raise InputError(f"cannot read controller points: {e}", path) from None
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) == 0:
        raise InputError(f"controller points should be an (N, 3) array, got shape {P.shape}", path)
    if not np.all(np.isfinite(P)):
        raise InputError("controller points contain NaN or infinite values", path)
    return controllers_from_points(mesh, P)
