"""Landmark baseline: MediaPipe on the driving frames instead of the network's flow.

What a user could do without our network: detect the 478 FaceMesh landmarks on each driving
frame, take their motion relative to the first driving frame (transfer the change, not the face,
as LIA's relative motion does), scale it by the ratio of face sizes, and move each source
controller by the motion of its own landmark; the avatar is then blended exactly as
:class:`~vfa.retarget.retarget.MeshRetargeter` does (same weights, same renormalisation).

With the driving depth (RGBD video, as the network gets) each landmark is lifted to the driving
camera's 3D space (``K`` and the depth under it) and its 3D motion is used, scaled by the ratio of
the distances between the outer eye corners (landmarks 33-263) in metres. Without depth (or where it is missing under a landmark)
motion is measured in MediaPipe's image space: pixels ``(u, v)`` and its relative depth ``z`` (same
scale as ``u``), which is camera space up to scale when the driving face looks at its camera as the
avatar looks at its own; the scale is then the avatar's eye-corner distance (metres) over the
driving one (pixels, first frame). MediaPipe's ``z`` is relative to the face, so this RGB-only path
cannot see the head moving along the camera axis. Either way the driving camera's axes are taken
to be the avatar camera's.

:class:`EyelidDriver` reuses this measurement for ``vfa animate --eyes landmarks``: only the eye
region's motion relative to the eye corners, added to the network's (not in the paper).
"""

from __future__ import annotations

import warnings

import numpy as np

from vfa.geometry.skinning import blend
from vfa.retarget.controllers import detect_landmarks, lid_points

__all__ = ["LandmarkRetargeter", "EyelidDriver"]

_FACE_LEFT, _FACE_RIGHT = 33, 263  # outer eye corners: frontal, always on the surface


class LandmarkRetargeter:
    """Drive ``retargeter``'s avatar from MediaPipe landmarks of driving frames.

    Args:
        retargeter: a built :class:`MeshRetargeter` (its controllers must come from MediaPipe).
        detector: callable ``image -> (478, 3) | None`` (default :func:`detect_landmarks`).
    """

    def __init__(self, retargeter, detector=None):
        self.rt = retargeter
        self.detect = detector or detect_landmarks
        c = retargeter.controllers
        self.has_landmark = c.landmark >= 0
        if not self.has_landmark.any():
            raise ValueError("the landmark baseline needs controllers that come from MediaPipe landmarks")
        # the avatar's eye-corner distance (metres), from MediaPipe on its own render
        from vfa.geometry.render import Renderer

        mesh = retargeter.mesh
        r = Renderer(mesh).render(retargeter.camera)
        lm = self.detect(r.color)
        if lm is None:  # a non-skin texture: the untextured geometry may still read as a face
            r = Renderer(mesh.untextured()).render(retargeter.camera)
            lm = self.detect(r.color)
        if lm is None:
            raise ValueError("MediaPipe finds no face on the avatar's render")
        self.avatar_landmarks = lm
        z = r.depth
        pts = []
        for i in (_FACE_LEFT, _FACE_RIGHT):
            u, v = np.clip(np.round(lm[i, :2]).astype(int), 0, [z.shape[1] - 1, z.shape[0] - 1])
            d = z[v, u] if z[v, u] > 0 else np.median(z[z > 0])
            pts.append(retargeter.camera.unproject(lm[i, :2], np.array(d)))
        self.face_width = float(np.linalg.norm(pts[1] - pts[0]))
        self.reset()

    def reset(self) -> None:
        self._ref = None
        self._ref3d = None
        self._last = None
        self.stats = {"frames": 0, "frames_fallback": 0}

    @staticmethod
    def _lift(lm: np.ndarray, depth_m: np.ndarray, K: np.ndarray):
        """Landmarks ``(N,3)`` -> driving-camera 3D ``(N,3)`` (NaN where no depth)."""
        from vfa.retarget.track import bilinear

        H, W = depth_m.shape
        uv = lm[:, :2]
        d = np.asarray(depth_m, dtype=np.float64)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
        z = bilinear(np.nan_to_num(d), uv)
        # all four depth samples must be foreground
        u0 = np.clip(np.floor(uv[:, 0]).astype(int), 0, W - 1)
        v0 = np.clip(np.floor(uv[:, 1]).astype(int), 0, H - 1)
        u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
        fg = (d[v0, u0] > 0) & (d[v0, u1] > 0) & (d[v1, u0] > 0) & (d[v1, u1] > 0)
        ok = inside & fg & np.isfinite(z)
        X = np.full((len(lm), 3), np.nan)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        X[ok] = np.stack([(uv[ok, 0] - cx) * z[ok] / fx, (uv[ok, 1] - cy) * z[ok] / fy, z[ok]], axis=1)
        return X

    def landmark_motion(self, color: np.ndarray, depth_m: np.ndarray | None = None, K=None):
        """Every landmark's motion since the first frame given, scaled to the avatar.

        color ``(H, W, 3) uint8``; optional ``depth_m (H, W)`` metres (0 = none) with its
        intrinsics ``K (3, 3)`` for the 3D path (module docstring). Returns ``(478, 3)`` float64
        metres in the avatar camera's axes, or None when MediaPipe finds no face. The first call
        (after :meth:`reset`) sets the reference frame and returns zeros.
        """
        lm = self.detect(color)
        if lm is None:
            return None
        X = None
        if depth_m is not None:
            if K is None:
                raise ValueError("the depth path needs the driving intrinsics K")
            X = self._lift(lm, depth_m, np.asarray(K, dtype=np.float64))
        if self._ref is None:
            self._ref = lm
            self._scale = self.face_width / max(np.linalg.norm(lm[_FACE_RIGHT, :2] - lm[_FACE_LEFT, :2]), 1e-9)
            if X is not None and np.isfinite(X[[_FACE_LEFT, _FACE_RIGHT]]).all():
                self._ref3d = X
                self._scale3d = self.face_width / max(np.linalg.norm(X[_FACE_RIGHT] - X[_FACE_LEFT]), 1e-9)
        delta = (lm - self._ref) * self._scale
        if X is not None and self._ref3d is not None:
            d3 = (X - self._ref3d) * self._scale3d
            ok3 = np.isfinite(d3).all(axis=1)
            delta[ok3] = d3[ok3]
        return delta

    def deform_cleaned(self, color: np.ndarray, depth_m: np.ndarray | None = None, K=None) -> np.ndarray:
        """One driving frame -> ``(V, 3)`` (cleaned order, float64).

        color ``(H, W, 3) uint8``; optional ``depth_m (H, W)`` metres (0 = none) with its
        intrinsics ``K (3, 3)`` for the 3D path (module docstring)."""
        self.stats["frames"] += 1
        rt = self.rt
        delta = self.landmark_motion(color, depth_m, K)
        if delta is None:
            self.stats["frames_fallback"] += 1
            warnings.warn("no face in the driving frame; keeping the previous frame", RuntimeWarning, stacklevel=2)
            return rt.mesh.vertices.copy() if self._last is None else self._last.copy()
        c = rt.controllers
        ids = np.where(self.has_landmark, c.landmark, 0)
        delta_world = lid_points(delta)[ids] @ rt.camera.R  # camera -> world: R^T applied to rows
        valid = self.has_landmark & rt.trackable
        out, _ = blend(rt.mesh.vertices, rt.skin, np.where(valid[:, None], delta_world, 0.0), valid)
        self._last = out
        return out

    def deform(self, color: np.ndarray, depth_m: np.ndarray | None = None, K=None) -> np.ndarray:
        """One driving frame -> ``(V_src, 3)`` float32 in the user's vertex order."""
        return self.rt.mesh.to_source_order(self.deform_cleaned(color, depth_m, K)).astype(np.float32)


class EyelidDriver:
    """Eyelid motion from MediaPipe, for the avatar's eyelid controllers (``vfa animate --eyes landmarks``).

    Not in the paper. The bundled network hardly moves the eyelids (a blink comes through at about
    a tenth of its size), so this measures each eyelid landmark's motion *relative to its eye's
    corners* since the first frame (:meth:`LandmarkRetargeter.landmark_motion`, so it is scaled
    to the avatar and uses the driving depth when there is one) and adds it to the network's
    motion of the avatar controllers on those landmarks. Head motion cancels in the difference,
    so it stays the network's; only the opening and closing of the lids comes from the landmarks,
    and only across the image (the component along the camera axis is dropped: measured on the
    bundled clip it is depth noise and head turn, 5-15 mm, not the lids).

    The controllers so driven: those on the lids (:data:`vfa.retarget.controllers.UPPER_LIDS` /
    ``LOWER_LIDS``, set on the lid skin) and, with ``region > 0``, every MediaPipe controller
    within ``region`` eye widths (corner to corner, on the avatar's render) of an eye's centre, so
    the skin around the lids moves with them. Measured on the synthetic ground truth (fraction of
    a blink's eyelid motion carried, same-topology / remeshed avatar): flow alone 0.09 / 0.10,
    lids only 0.28 / 0.33, ``region=1`` 0.46 / 0.51 (1.5: no better, and worse elsewhere).

    ``offsets(color, depth_m, K) -> (offset (K_ctrl, 3) world metres, mask (K_ctrl,) bool)`` or
    None when no face is found.
    """

    def __init__(self, retargeter, detector=None, region: float = 1.0):
        from vfa.retarget.controllers import EYE_CORNERS, LOWER_LIDS, UPPER_LIDS

        self.rt = retargeter
        self.landmarks = LandmarkRetargeter(retargeter, detector)
        lm = retargeter.controllers.landmark
        self.mask = np.zeros(len(lm), dtype=bool)
        self.corners = np.zeros((len(lm), 2), dtype=np.int64)
        left = set(UPPER_LIDS[:7] + LOWER_LIDS[:7])  # the image-left eye's lids
        for k, i in enumerate(lm):
            if i in UPPER_LIDS or i in LOWER_LIDS:
                self.mask[k] = True
                self.corners[k] = EYE_CORNERS[0] if i in left else EYE_CORNERS[1]
        if region > 0:  # also the skin around the eyes: controllers near an eye's centre
            uv = self.landmarks.avatar_landmarks[:, :2]
            for corners in EYE_CORNERS:
                centre = uv[list(corners)].mean(0)
                width = np.linalg.norm(uv[corners[0]] - uv[corners[1]])
                near = (lm >= 0) & (np.linalg.norm(uv[np.maximum(lm, 0)] - centre, axis=1) < region * width)
                self.corners[near & ~self.mask] = corners
                self.mask |= near
        self.stats = {"frames": 0, "frames_without_face": 0, "eyelid_controllers": int(self.mask.sum())}

    def offsets(self, color: np.ndarray, depth_m: np.ndarray | None = None, K=None):
        """One driving frame (as :meth:`LandmarkRetargeter.landmark_motion`) -> ``(offset, mask)``
        or None; the first frame after construction is the reference (zero offsets)."""
        self.stats["frames"] += 1
        delta = self.landmarks.landmark_motion(color, depth_m, K)
        if delta is None:
            self.stats["frames_without_face"] += 1
            return None
        ids = np.where(self.mask, self.rt.controllers.landmark, 0)
        delta = lid_points(delta)  # measured where the lid controllers sit
        rel = delta[ids] - delta[self.corners].mean(axis=1)
        rel[:, 2] = 0.0  # lids move in the image plane; along the camera axis it is depth noise and head turn
        return np.where(self.mask[:, None], rel, 0.0) @ self.rt.camera.R, self.mask.copy()
