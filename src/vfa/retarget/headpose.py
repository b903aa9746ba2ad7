"""Rigid head motion measured from the driving depth (``vfa animate --head depth``; not in the paper).

Per driving frame, MediaPipe's landmarks on the skull (:data:`vfa.retarget.rigid.STABLE_LANDMARKS`:
nose, upper forehead, temples, cheekbones; none on the mouth, lids or brows) are lifted to 3D with
the driving depth and its intrinsics; a robust rigid fit (:func:`vfa.retarget.rigid.robust_rigid`:
RANSAC-like start, Tukey IRLS; landmarks without depth are left out) against the same points in the
reference (first) frame gives the head's rotation ``R_c`` and translation in the driving camera.

That motion is carried to the avatar through its render camera: as a rotation ``R_c`` about the
avatar's skull points (the avatar's controllers on the same landmarks, their centroid ``c_a``) and
the driving skull centroid's displacement ``Delta``, scaled by the ratio of the two faces' sizes
(RMS spread of the common skull points), then expressed in the avatar's world frame:
``R_w = R_a^T R_c R_a``, ``t_w = R_a^T (R_c (t_a - c_a) + c_a + s Delta - t_a)`` with the avatar
camera ``X_cam = R_a X + t_a``. The driving camera's axes are taken to be the avatar camera's (as
the landmark baseline does).

A frame where MediaPipe finds no face, or fewer than ``min_points`` skull points have depth, holds
the last pose (counted in ``stats``).
"""

from __future__ import annotations

import numpy as np

from vfa.retarget.rigid import STABLE_LANDMARKS, robust_rigid

__all__ = ["DepthHeadPose", "LastDetection"]


class LastDetection:
    """A landmark detector that remembers its last image (by identity), so that several users of
    the same driving frame (eyelids, head pose) run MediaPipe once."""

    def __init__(self, detector=None):
        from vfa.retarget.controllers import detect_landmarks

        self.detect = detector or detect_landmarks
        self._img = None
        self._out = None

    def __call__(self, image):
        if image is not self._img:
            self._img, self._out = image, self.detect(image)
        return self._out


class DepthHeadPose:
    """Head pose of the driving frames relative to the first one, in ``retargeter``'s avatar world.

    Args:
        retargeter: a built :class:`~vfa.retarget.retarget.MeshRetargeter` whose controllers come
            from MediaPipe (landmark ids; at least ``min_points`` on the skull).
        detector: ``image -> (478, 3) | None`` (default :func:`vfa.retarget.controllers.detect_landmarks`).
        min_points: fewest skull points with depth for a measurement.
        outlier_m: the robust fit's noise floor (metres in the driving camera).
        dead_band: ``(degrees, metres)``: backlash on the measured motion (driving camera): the
            pose follows the fit only by what exceeds this rotation / skull-centroid move from the
            pose it holds, so a still head stays still; None = off.

    ``observe(color, depth_m, K) -> (R (3,3), t (3,))`` world rigid motion of the avatar from rest.
    """

    def __init__(self, retargeter, detector=None, min_points: int = 8, outlier_m: float = 0.002,
                 landmarks=STABLE_LANDMARKS, dead_band: tuple | None = None):
        self.rt = retargeter
        self.detect = detector or LastDetection()
        c = retargeter.controllers
        self._ids = np.asarray(landmarks, dtype=np.int64)  # fitted on the driving frames
        stable = np.isin(c.landmark, self._ids)
        if stable.sum() < min_points:
            raise ValueError(f"--head depth needs at least {min_points} controllers on MediaPipe's skull "
                             f"landmarks, this avatar has {int(stable.sum())}")
        cam = retargeter.camera
        self._R_a, self._t_a = np.asarray(cam.R, np.float64), np.asarray(cam.t, np.float64)
        # the avatar's skull points (its controllers on those landmarks), in its camera's frame
        pos = {int(i): j for j, i in enumerate(self._ids)}
        self._common = np.array([pos[int(i)] for i in c.landmark[stable]], dtype=np.int64)
        self._avatar_cam = c.points[stable].astype(np.float64) @ self._R_a.T + self._t_a  # (S, 3)
        self.min_points, self.outlier_m = int(min_points), float(outlier_m)
        self.dead_band = dead_band
        self.reset()

    def reset(self) -> None:
        self._ref = None
        self._pose = (np.eye(3), np.zeros(3))
        self._held = (np.eye(3), np.zeros(3))  # dead band: the (R_c, delta) followed so far
        self.stats = {"frames": 0, "frames_held_no_face": 0, "frames_held_no_depth": 0, "mean_inliers": 0.0}
        self._inliers = []

    def _lift(self, color, depth_m, K):
        from vfa.retarget.landmarks import LandmarkRetargeter

        lm = self.detect(color)
        if lm is None:
            return None
        X = LandmarkRetargeter._lift(lm, np.asarray(depth_m, np.float64), np.asarray(K, np.float64))
        return X[self._ids]

    def observe(self, color: np.ndarray, depth_m: np.ndarray, K) -> tuple[np.ndarray, np.ndarray]:
        """One driving frame (``color (H,W,3) uint8``, ``depth_m (H,W)`` metres with 0 = none,
        intrinsics ``K (3,3)``) -> the avatar's world ``(R, t)`` from rest. The first frame with a
        face and enough depth is the reference (identity)."""
        self.stats["frames"] += 1
        X = self._lift(color, depth_m, K)
        if X is None:
            self.stats["frames_held_no_face"] += 1
            return self._pose
        ok = np.isfinite(X).all(1)
        if self._ref is None:
            if ok.sum() < self.min_points:
                self.stats["frames_held_no_depth"] += 1
                return self._pose
            self._set_reference(X, ok)
            return self._pose
        both = ok & self._ref_ok
        fit = None
        if both.sum() >= self.min_points:
            fit = robust_rigid(self._ref, X, both, min_scale=self.outlier_m)
        if fit is None or (fit[2] > 0).sum() < self.min_points:
            self.stats["frames_held_no_depth"] += 1
            return self._pose
        R_c, t_c, w = fit
        self._inliers.append(int((w > 0).sum()))
        self.stats["mean_inliers"] = float(np.mean(self._inliers))
        delta = R_c @ self._c_d + t_c - self._c_d  # the driving skull centroid's displacement
        if self.dead_band is not None:
            R_c, delta = self._backlash(R_c, delta)
        R_a, t_a, c_a = self._R_a, self._t_a, self._c_a
        R_w = R_a.T @ R_c @ R_a
        t_w = R_a.T @ (R_c @ (t_a - c_a) + c_a + self.scale * delta - t_a)
        self._pose = (R_w, t_w)
        return self._pose

    def _backlash(self, R_c: np.ndarray, delta: np.ndarray):
        """Move the held ``(R, delta)`` towards the measured one by what exceeds the dead band."""
        from scipy.spatial.transform import Rotation

        band_rad, band_m = np.radians(self.dead_band[0]), float(self.dead_band[1])
        R_h, d_h = self._held
        rv = Rotation.from_matrix(R_c @ R_h.T).as_rotvec()
        ang = float(np.linalg.norm(rv))
        if ang > band_rad:
            R_h = Rotation.from_rotvec(rv * (1 - band_rad / ang)).as_matrix() @ R_h
        dd = delta - d_h
        n = float(np.linalg.norm(dd))
        if n > band_m:
            d_h = d_h + dd * (1 - band_m / n)
        self._held = (R_h, d_h)
        return R_h, d_h

    def _set_reference(self, X, ok):
        self._ref, self._ref_ok = np.where(ok[:, None], X, 0.0), ok
        both = ok[self._common]
        A, D = self._avatar_cam[both], X[self._common[both]]
        spread = lambda P: np.sqrt(((P - P.mean(0)) ** 2).sum(1).mean())  # noqa: E731
        self.scale = float(spread(A) / max(spread(D), 1e-12))
        self._c_d = D.mean(0)
        self._c_a = A.mean(0)
