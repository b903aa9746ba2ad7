"""Frame preprocessing shared by training and inference: face crop, background removal by depth,
per-clip depth normalisation, and the conversion to network tensors.

One :class:`ClipPreprocessor` per clip: :meth:`ClipPreprocessor.fit` looks at the clip's reference
frame once (MediaPipe face box, face depth, :class:`~vfa.data.depthnorm.DepthNorm`) and every frame
of the clip then goes through the same fixed crop, depth window and depth map, so motion between
frames (including along the camera axis) survives preprocessing.

Steps, in order, per frame:

1. **Crop** (optional): a square box around the face found by MediaPipe FaceMesh on the reference
   frame, ``crop_scale`` (default :data:`CROP_SCALE`) times the landmark box's larger side,
   centred on it and shifted up by ``crop_shift_y`` (default 0) of the side; parts outside the
   image are padded black / depth 0. ``K`` follows the crop and resize. The default frames a
   face as the training clips do (the synthetic world's face crops: the landmark box is 75 % of
   the crop and centred in it; measured with MediaPipe on its clips), so the network sees at
   run time the view it was trained on.
2. **Background removal** (frames with depth): pixels with no depth, nearer than
   ``z_face - front_m`` or farther than ``z_face + behind_m`` become black with depth 0
   (``z_face``: median depth inside the reference face box).
3. **Resize** to ``size x size``: color with area averaging, depth with nearest neighbour (never
   mixing a face depth with the background's 0).
4. **Tensor**: ``(4, H, W)`` float32 in [-1, 1], RGB as ``x / 127.5 - 1`` and depth through the
   clip's ``DepthNorm``; RGB-only frames get the background value in the depth channel.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from vfa.data.depthnorm import DepthNorm

#: the crop side over the face landmarks' box side that frames a face like a training clip
CROP_SCALE = 1.34
_MP_LOCK = threading.Lock()
_MP_FACE_MESH = None


@dataclass(frozen=True)
class CropBox:
    """Square crop ``[x0, x0 + side) x [y0, y0 + side)`` in pixels of the original image."""

    x0: int
    y0: int
    side: int

    def to_dict(self) -> dict:
        return {"x0": self.x0, "y0": self.y0, "side": self.side}


def _face_mesh():
    global _MP_FACE_MESH
    if _MP_FACE_MESH is None:
        from mediapipe.python.solutions import face_mesh

        _MP_FACE_MESH = face_mesh.FaceMesh(static_image_mode=True, max_num_faces=1,
                                           refine_landmarks=False, min_detection_confidence=0.3)
    return _MP_FACE_MESH


def mesh_landmarks(result, width: int, height: int) -> np.ndarray | None:
    """The first face of a MediaPipe FaceMesh ``result`` as ``(N, 3)`` float64 pixels (u, v; z in
    pixels of the width), N = 468 or 478 (refined); None when it found no face."""
    if not result.multi_face_landmarks:
        return None
    lm = result.multi_face_landmarks[0].landmark
    return np.array([[p.x * width, p.y * height, p.z * width] for p in lm], dtype=np.float64)


def detect_face_landmarks(color: np.ndarray, with_z: bool = False) -> np.ndarray | None:
    """MediaPipe FaceMesh on ``color (H,W,3) uint8`` RGB -> ``(468, 2)`` pixel (u, v), or None.

    ``with_z``: ``(468, 3)``, the third column MediaPipe's relative depth in pixels of the width
    (what :func:`vfa.data.pseudo_depth.landmarks_to_camera` lifts to metres).
    """
    color = np.ascontiguousarray(color)
    with _MP_LOCK:
        res = _face_mesh().process(color)
    h, w = color.shape[:2]
    lm = mesh_landmarks(res, w, h)
    if lm is None:
        return None
    return lm[:468] if with_z else lm[:468, :2]


def face_crop_box(landmarks: np.ndarray, scale: float = CROP_SCALE, shift_y: float = 0.0) -> CropBox:
    """Square box around ``landmarks (N,2)``: ``scale`` x the larger side, centre moved up by
    ``shift_y`` x side (foreheads are under-covered by the landmarks)."""
    lo, hi = landmarks.min(0), landmarks.max(0)
    side = float(max(hi - lo)) * scale
    cx, cy = (lo + hi) / 2
    cy -= shift_y * side
    side_i = max(int(round(side)), 2)
    return CropBox(int(round(cx - side_i / 2)), int(round(cy - side_i / 2)), side_i)


def crop(image: np.ndarray, box: CropBox) -> np.ndarray:
    """``image (H,W,...)`` -> ``(side, side, ...)``, zero-padded where the box leaves the image."""
    H, W = image.shape[:2]
    out = np.zeros((box.side, box.side) + image.shape[2:], dtype=image.dtype)
    x0, y0 = max(box.x0, 0), max(box.y0, 0)
    x1, y1 = min(box.x0 + box.side, W), min(box.y0 + box.side, H)
    if x1 > x0 and y1 > y0:
        out[y0 - box.y0:y1 - box.y0, x0 - box.x0:x1 - box.x0] = image[y0:y1, x0:x1]
    return out


def resize_color(color: np.ndarray, size: int) -> np.ndarray:
    """``(H,W,3) uint8 -> (size,size,3) uint8`` (area averaging down, bilinear up)."""
    import cv2

    if color.shape[:2] == (size, size):
        return color
    interp = cv2.INTER_AREA if color.shape[0] > size else cv2.INTER_LINEAR
    return cv2.resize(color, (size, size), interpolation=interp)


def resize_depth(depth: np.ndarray, size: int) -> np.ndarray:
    """``(H,W) float32 metres -> (size,size)`` by nearest neighbour (pixel centres)."""
    H, W = depth.shape
    if (H, W) == (size, size):
        return depth
    ys = np.minimum(((np.arange(size) + 0.5) * H / size).astype(np.int64), H - 1)
    xs = np.minimum(((np.arange(size) + 0.5) * W / size).astype(np.int64), W - 1)
    return depth[ys[:, None], xs[None, :]]


def crop_K(K: np.ndarray, box: CropBox | None, size: int, width: int, height: int) -> np.ndarray:
    """Intrinsics after cropping to ``box`` (None: whole image) and resizing to ``size``."""
    K = np.asarray(K, dtype=np.float64).copy()
    if box is not None:
        K[0, 2] -= box.x0
        K[1, 2] -= box.y0
        width = height = box.side
    sx, sy = size / width, size / height
    K[0] *= sx
    K[1] *= sy
    # pixel centres at integer coordinates: c' = (c + 0.5) * s - 0.5
    K[0, 2] += 0.5 * sx - 0.5
    K[1, 2] += 0.5 * sy - 0.5
    return K


def remove_background(color: np.ndarray, depth: np.ndarray, z_face_m: float,
                      front_m: float = 0.5, behind_m: float = 0.25):
    """Black color and depth 0 outside ``(z_face - front, z_face + behind)`` and where depth is 0.

    ``color (H,W,3) uint8``, ``depth (H,W) float32`` metres -> new ``(color, depth)``.
    """
    keep = (depth > 0) & (depth > z_face_m - front_m) & (depth < z_face_m + behind_m)
    return color * keep[..., None].astype(color.dtype), np.where(keep, depth, 0).astype(np.float32)


def to_tensor(color: np.ndarray, depth: np.ndarray | None, depth_norm: DepthNorm | None):
    """``color (H,W,3) uint8``, ``depth (H,W)`` metres or None -> torch ``(4,H,W)`` float32."""
    import torch

    rgb = color.astype(np.float32).transpose(2, 0, 1) / 127.5 - 1.0
    if depth is None or depth_norm is None:
        bg = DepthNorm.background if depth_norm is None else depth_norm.background
        d = np.full((1,) + color.shape[:2], bg, dtype=np.float32)
    else:
        d = depth_norm.normalize(depth.astype(np.float32))[None].astype(np.float32)
    return torch.from_numpy(np.concatenate([rgb, d], 0))


@dataclass
class ClipPreprocessor:
    """Per-clip preprocessing (module docstring). Call :meth:`fit` on the reference frame first.

    ``size``: output side in pixels; ``crop_face``: find and crop the face (False: frames are
    already face crops, only resized); ``remove_bg``: background removal by depth;
    ``depth_norm``: fix the clip's depth map instead of deriving it from the reference frame.
    """

    size: int
    crop_face: bool = True
    remove_bg: bool = True
    crop_scale: float = CROP_SCALE
    crop_shift_y: float = 0.0
    front_m: float = 0.5
    behind_m: float = 0.25
    half_range_m: float = 0.15
    depth_norm: DepthNorm | None = None
    box: CropBox | None = field(default=None)
    z_face_m: float | None = None
    fitted: bool = False

    @classmethod
    def for_clip(cls, size: int, layout_meta: dict | None, has_depth: bool, crop_face: bool | None = None,
                 remove_bg: bool | None = None, crop_scale: float | None = None) -> "ClipPreprocessor":
        """The one preprocessing rule, for training (:class:`vfa.data.datasets.PairDataset`) and
        use (``vfa animate``) alike.

        A dataset-layout clip (``layout_meta``: its ``meta/<clip>.json``) is a face crop already
        and carries its depth map: no crop, no background removal, the stored ``depth_norm``. Any
        other clip: crop the face (at ``crop_scale``, default :data:`CROP_SCALE`) and, when it has
        depth, remove the background by depth. ``crop_face`` / ``remove_bg`` override the rule.
        """
        is_layout = layout_meta is not None
        norm = None
        if is_layout and layout_meta.get("depth_norm"):
            norm = DepthNorm.from_dict(layout_meta["depth_norm"])
        crop = (not is_layout) if crop_face is None else crop_face
        rmbg = (not is_layout and has_depth) if remove_bg is None else remove_bg
        scale = {} if crop_scale is None else {"crop_scale": float(crop_scale)}
        return cls(size=size, crop_face=crop, remove_bg=rmbg, depth_norm=norm, **scale)

    @classmethod
    def for_stream(cls, stream, size: int, crop_face: bool | None = None,
                   crop_scale: float | None = None) -> "ClipPreprocessor":
        """:meth:`for_clip` for a driving stream (:func:`vfa.data.rgbd_io.open_rgbd`; every
        stream has depth, measured or estimated)."""
        return cls.for_clip(size, stream.layout_meta, has_depth=True, crop_face=crop_face, crop_scale=crop_scale)

    def fit(self, color: np.ndarray, depth: np.ndarray | None) -> "ClipPreprocessor":
        """Fix crop box, face depth and depth map from the reference frame.

        Raises ``ValueError`` when ``crop_face`` is on and no face is found, or when the frame has
        depth but none of it is foreground.
        """
        H, W = color.shape[:2]
        face_region = None
        if self.crop_face:
            lm = detect_face_landmarks(color)
            if lm is None:
                raise ValueError("no face found in the reference frame")
            self.box = face_crop_box(lm, self.crop_scale, self.crop_shift_y)
            lo, hi = lm.min(0).astype(int), lm.max(0).astype(int)
            face_region = (slice(max(lo[1], 0), min(hi[1] + 1, H)),
                           slice(max(lo[0], 0), min(hi[0] + 1, W)))
        if depth is not None:
            region = depth[face_region] if face_region is not None else depth
            fg = region[region > 0]
            if fg.size == 0:
                fg = depth[depth > 0]
            if fg.size == 0:
                raise ValueError("the reference frame has no depth (all zero)")
            self.z_face_m = float(np.median(fg))
            if self.depth_norm is None:
                c, d = self._geometry(color, depth)
                self.depth_norm = DepthNorm.from_reference(d, half_range_m=self.half_range_m)
        self.fitted = True
        return self

    def _geometry(self, color, depth):
        if self.box is not None:
            color = crop(color, self.box)
            depth = None if depth is None else crop(depth, self.box)
        if depth is not None and self.remove_bg and self.z_face_m is not None:
            color, depth = remove_background(color, depth, self.z_face_m, self.front_m,
                                             self.behind_m)
        color = resize_color(color, self.size)
        depth = None if depth is None else resize_depth(depth, self.size)
        return color, depth

    def __call__(self, color: np.ndarray, depth: np.ndarray | None, K: np.ndarray | None = None):
        """One frame -> ``(color (S,S,3) uint8, depth (S,S) float32 m or None, K (3,3) or None)``."""
        if not self.fitted:
            raise RuntimeError("ClipPreprocessor.fit must be called on the reference frame first")
        H, W = color.shape[:2]
        c, d = self._geometry(color, depth)
        K2 = None if K is None else crop_K(K, self.box, self.size, W, H)
        return c, d, K2

    def tensor(self, color: np.ndarray, depth: np.ndarray | None):
        """One frame -> network tensor ``(4, S, S)`` float32 in [-1, 1]."""
        c, d, _ = self(color, depth)
        return to_tensor(c, d, self.depth_norm if d is not None else None)


def dlib_models_dir():
    """``face_recognition_models``' folder of dlib model files (shape predictors, the 128-d face
    embedding), found without importing the package (its ``__init__`` needs ``pkg_resources``)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError("face_recognition_models is not installed (pip install "
                                  "face_recognition_models)")
    return Path(spec.submodule_search_locations[0]) / "models"
