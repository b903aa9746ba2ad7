"""An avatar's units and orientation, detected rather than assumed.

Internally the pipeline works in one frame: **metres, up +Y, the face looking along +Z** (glTF's
convention). :func:`detect_avatar_frame` finds the similarity ``x_int = scale * R @ x_file`` that
takes a mesh file there; every output is mapped back with :meth:`AvatarFrame.to_file`, so
animations come out in the file's own units and axes.

**Units** (:func:`detect_units`, one rule for every command): the largest side of the mesh's
bounding box is a face's size when read in metres (0.05-1 m: kept as it is); else in centimetres,
millimetres or inches, whichever of those makes it a head's size (0.1-0.6 m), the nearest to
22 cm when two do; else (no unit fits: a normalised or arbitrary scale) it is scaled to 22 cm and
called ``unknown``. ``--units`` overrides.

**Orientation** (:func:`detect_orientation`): the mesh is rendered from the six axis directions
(only those within 60 degrees of the surface-normal direction for an open face mask, whose
inside would otherwise look like a face too), each render is turned by 0, 90, 180 and 270
degrees, and MediaPipe's face detector scores them; the upright face (eyes above the mouth) with
the best score gives front and up (upright twice over: by the detector's eye and mouth key
points and by the face mesh's landmarks, which follow the face's roll). The conventional frame (up +Y, front as estimated) wins ties
within 0.02. When no view shows a face the conventional frame is assumed and the report says so.
``--up`` / ``--front`` (file coordinates) override either or both.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

import numpy as np

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
TYPICAL_SIZE_M = 0.22
METRE_RANGE = (0.05, 1.0)
OTHER_RANGE = (0.1, 0.6)
_AXES = np.concatenate([np.eye(3), -np.eye(3)])
_AXIS_NAMES = ["+X", "+Y", "+Z", "-X", "-Y", "-Z"]
_DETECTOR = None
_LOCK = threading.Lock()


def axis_name(v) -> str:
    """'+Y' for a unit axis, else the rounded vector."""
    v = np.asarray(v, dtype=np.float64)
    for a, n in zip(_AXES, _AXIS_NAMES):
        if np.allclose(v, a, atol=1e-6):
            return n
    return ",".join(f"{x:.3f}" for x in v)


def detect_units(vertices, units: str | None = None) -> tuple[str, float]:
    """``(units, metres per file unit)`` of a head mesh ``(V,3)`` (see the module doc)."""
    V = np.asarray(vertices, dtype=np.float64)
    size = float((V.max(0) - V.min(0)).max())
    if units is not None:
        if units not in UNITS:
            raise ValueError(f"units must be one of {', '.join(UNITS)}, got {units!r}")
        return units, UNITS[units]
    if size <= 0:
        return "m", 1.0
    if METRE_RANGE[0] <= size <= METRE_RANGE[1]:
        return "m", 1.0
    fits = [(abs(math.log(size * f / TYPICAL_SIZE_M)), name, f) for name, f in UNITS.items()
            if name != "m" and OTHER_RANGE[0] <= size * f <= OTHER_RANGE[1]]
    if fits:
        _, name, f = min(fits)
        return name, f
    return "unknown", TYPICAL_SIZE_M / size


def frame_rotation(front, up) -> np.ndarray:
    """``R (3,3)`` with ``R @ front = +Z`` and ``R @ up`` in the +Y half of the YZ plane
    (``up`` is made perpendicular to ``front``)."""
    f = np.asarray(front, dtype=np.float64)
    f = f / np.linalg.norm(f)
    u = np.asarray(up, dtype=np.float64)
    u = u - np.dot(u, f) * f
    if np.linalg.norm(u) < 1e-9:
        raise ValueError("up and front are parallel")
    u = u / np.linalg.norm(u)
    x = np.cross(u, f)
    return np.stack([x, u, f])


@dataclass
class AvatarFrame:
    """``x_int = scale * R @ x_file``; the file's up and front are ``R.T @ (+Y)``, ``R.T @ (+Z)``."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    scale: float = 1.0
    units: str = "m"
    orientation: str = "assumed"  # 'detected', 'given', 'assumed' (no face in any view)
    score: float | None = None
    units_how: str = "detected"  # or 'given'
    candidates: list = field(default_factory=list)

    @property
    def is_identity(self) -> bool:
        return self.scale == 1.0 and np.array_equal(self.R, np.eye(3))

    @property
    def up(self) -> np.ndarray:
        return self.R[1].copy()

    @property
    def front(self) -> np.ndarray:
        return self.R[2].copy()

    def to_internal(self, X) -> np.ndarray:
        """File coordinates ``(..., 3)`` -> internal (metres, Y-up, facing +Z), float64."""
        X = np.asarray(X, dtype=np.float64)
        return X.copy() if self.is_identity else (X @ self.R.T) * self.scale

    def to_file(self, X) -> np.ndarray:
        """Internal coordinates ``(..., 3)`` -> the file's units and axes (dtype kept)."""
        X = np.asarray(X)
        if self.is_identity:
            return X
        return ((X.astype(np.float64) / self.scale) @ self.R).astype(X.dtype, copy=False)

    def describe(self) -> str:
        how = {"detected": "detected", "given": "given", "assumed": "assumed: no face found in any view"}
        u = "unknown units, scaled" if self.units == "unknown" else self.units
        return (f"avatar {u} (x{self.scale:g} to metres, {self.units_how}), up {axis_name(self.up)}, "
                f"front {axis_name(self.front)} ({how[self.orientation]})")

    def to_dict(self) -> dict:
        return {"units": self.units, "metres_per_unit": self.scale, "units_how": self.units_how,
                "up": [round(float(v), 6) for v in self.up],
                "front": [round(float(v), 6) for v in self.front],
                "up_axis": axis_name(self.up), "front_axis": axis_name(self.front),
                "orientation": self.orientation,
                "score": None if self.score is None else round(float(self.score), 4),
                "candidates": self.candidates,
                "rule": "x_internal = metres_per_unit * R @ x_file, R = [up x front; up; front]; "
                        "outputs are in the file's units and axes"}


def _detector():
    global _DETECTOR
    if _DETECTOR is None:
        from mediapipe.python.solutions import face_detection

        _DETECTOR = face_detection.FaceDetection(model_selection=0, min_detection_confidence=0.2)
    return _DETECTOR


def upright_face_score(image: np.ndarray) -> float:
    """MediaPipe's face detection score on ``image (H,W,3) uint8`` RGB when the best face in it is
    upright (eyes above the mouth, eye line within 45 degrees of horizontal), else 0."""
    img = np.ascontiguousarray(image)
    with _LOCK:
        res = _detector().process(img)
    best = 0.0
    for det in res.detections or []:
        kp = det.location_data.relative_keypoints  # right eye, left eye, nose, mouth, ears
        if len(kp) < 4:
            continue
        eyes = np.array([[kp[0].x, kp[0].y], [kp[1].x, kp[1].y]])
        mouth = np.array([kp[3].x, kp[3].y])
        down = mouth - eyes.mean(0)  # eye centre to mouth: the face's down in the image
        if down[1] <= 0 or abs(math.degrees(math.atan2(down[0], down[1]))) > 45:
            continue
        best = max(best, float(det.score[0]))
    return best


def landmarks_upright(image: np.ndarray) -> bool:
    """MediaPipe's face mesh finds a face in ``image`` whose eye-to-mouth direction is within 45
    degrees of image-down (its landmarks follow the face's own roll, unlike the detector's)."""
    from vfa.retarget.controllers import detect_landmarks

    with _LOCK:
        lm = detect_landmarks(np.ascontiguousarray(image))
    if lm is None:
        return False
    down = lm[[13, 14], :2].mean(0) - lm[[33, 263], :2].mean(0)  # lips centre - eye corners' centre
    return down[1] > 0 and abs(math.degrees(math.atan2(down[0], down[1]))) <= 45


def _open_mask_front(vertices, faces) -> np.ndarray | None:
    """The summed area-weighted normal of an open face mask (unit), or None for a closed head."""
    V = np.asarray(vertices, dtype=np.float64)
    tri = V[np.asarray(faces)]
    a = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    total = np.linalg.norm(a, axis=1).sum()
    n = a.sum(0)
    if total > 0 and np.linalg.norm(n) > 0.2 * total:
        return n / np.linalg.norm(n)
    return None


def _base_up(front: np.ndarray) -> np.ndarray:
    """An axis perpendicular to the axis ``front``: +Y unless front is along Y, then -Z/+Z."""
    if abs(front[1]) < 0.5:
        return np.array([0.0, 1.0, 0.0])
    return np.array([0.0, 0.0, -1.0]) if front[1] > 0 else np.array([0.0, 0.0, 1.0])


def _up_for_roll(R_cam: np.ndarray, k: int) -> np.ndarray:
    """World direction of image-up after ``np.rot90(image, k)`` made the face upright."""
    d = np.array([0.0, -1.0])  # image up in the turned image
    for _ in range(k % 4):  # undo one counter-clockwise quarter turn: (a, b) -> (-b, a)
        d = np.array([-d[1], d[0]])
    return d[0] * R_cam[0] + d[1] * R_cam[1]


def detect_orientation(mesh, up=None, front=None, size: int = 256):
    """``(R, how, score, candidates)``: the rotation taking ``mesh`` (file frame) to up +Y and face
    +Z (see the module doc). ``up`` / ``front`` (file coordinates) fix either or both."""
    from vfa.geometry.camera import estimate_front, frame_mesh
    from vfa.geometry.render import Renderer

    if up is not None and front is not None:
        return frame_rotation(front, up), "given", None, []
    V, F = mesh.vertices, mesh.faces
    est = estimate_front(V, F)
    if front is not None:
        fronts = [np.asarray(front, dtype=np.float64) / np.linalg.norm(front)]
    else:
        fronts = list(_AXES)
        mask_front = _open_mask_front(V, F)
        if mask_front is not None:
            fronts = [f for f in fronts if np.dot(f, mask_front) > 0.5] or fronts
        if up is not None:
            u = np.asarray(up, dtype=np.float64)
            fronts = [f for f in fronts if abs(np.dot(f, u)) < 0.5 * np.linalg.norm(u)] or fronts
    legacy_up = np.array([0.0, 1.0, 0.0]) if up is None else np.asarray(up, dtype=np.float64)
    candidates = []
    for variant in (mesh, mesh.untextured()):  # textured first; bare geometry when no face shows
        renderer = Renderer(variant)
        for f in fronts:
            base = _base_up(f) if up is None else np.asarray(up, dtype=np.float64)
            cam = frame_mesh(V, size, size, front=f, up=base, faces=F)
            img = renderer.render(cam).color
            for k in ((0, 1, 2, 3) if up is None else (0,)):
                turned = np.ascontiguousarray(np.rot90(img, k))
                s = upright_face_score(turned)
                if s <= 0 or not landmarks_upright(turned):
                    continue
                u = _up_for_roll(cam.R, k)
                u = np.round(u, 9) if front is None else u
                conventional = np.dot(u, legacy_up) > 0.99 and np.dot(f, est) > 0.99
                candidates.append({"front": axis_name(f), "up": axis_name(u), "score": round(s, 4),
                                   "rank": s + (0.02 if conventional else 0.0), "_f": f, "_u": u})
        if candidates:
            break
    if not candidates:
        f = est if front is None else fronts[0]
        return frame_rotation(f, legacy_up if abs(np.dot(legacy_up, f)) < 0.99 else _base_up(f)), \
            "assumed", None, []
    best = max(candidates, key=lambda c: c["rank"])
    f = best["_f"]
    if front is None and np.dot(f, est) > 0.99:
        f = est  # keep the estimated front's exact direction (it may be off-axis by a few degrees)
    public = [{k: v for k, v in c.items() if not k.startswith("_") and k != "rank"}
              for c in sorted(candidates, key=lambda c: -c["rank"])]
    return frame_rotation(f, best["_u"]), ("detected" if front is None or up is None else "given"), \
        best["score"], public


def detect_avatar_frame(mesh, up=None, front=None, units: str | None = None,
                        orient: bool = True) -> AvatarFrame:
    """Units and orientation of ``mesh`` (a :class:`~vfa.geometry.mesh.Mesh` as loaded);
    ``orient=False`` keeps the axes (units only)."""
    unit, scale = detect_units(mesh.vertices, units)
    frame = AvatarFrame(scale=scale, units=unit, units_how="given" if units else "detected")
    if orient:
        R, how, score, cands = detect_orientation(mesh, up=up, front=front)
        frame.R, frame.orientation, frame.score, frame.candidates = R, how, score, cands
    return frame


def to_internal_mesh(mesh, frame: AvatarFrame):
    """``mesh`` with vertices (and source vertices) in the internal frame."""
    from dataclasses import replace

    if frame.is_identity:
        return mesh
    return replace(mesh, vertices=frame.to_internal(mesh.vertices),
                   source_vertices=frame.to_internal(mesh.source_vertices))


def internal_front(mesh, front_given: bool = False) -> np.ndarray:
    """The viewing direction for a mesh in the internal frame: +Z, or the surface-normal estimate
    (:func:`~vfa.geometry.camera.estimate_front`) when it is within 60 degrees of +Z (an open face
    mask turned a little) and the front was not given."""
    from vfa.geometry.camera import estimate_front

    z = np.array([0.0, 0.0, 1.0])
    if front_given:
        return z
    est = estimate_front(mesh.vertices, mesh.faces)
    est = est / np.linalg.norm(est)
    return est if np.dot(est, z) > 0.5 else z
