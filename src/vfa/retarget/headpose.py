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

``refine="icp"`` (default): that landmark fit only starts a projective point-to-plane ICP
(:func:`vfa.geometry.icp.icp_point_to_plane`) of every reference-frame depth pixel of the rigid
upper face (:data:`ICP_REGIONS`: the upper forehead and the nose, drawn from the reference frame's
landmarks) against the frame's depth. A few landmarks jitter by a pixel from frame to frame and
some of them ride on the skin (the cheekbones lift in a smile): alone they make a still head
wobble by about half a degree; a thousand depth pixels of bone-backed skin do not
(``benchmarks/head_pose.py``). Where ICP finds too few pairs the landmark fit is kept (counted).

A frame where MediaPipe finds no face, or fewer than ``min_points`` skull points have depth, holds
the last pose (counted in ``stats``).
"""

from __future__ import annotations

import numpy as np

from vfa.retarget.rigid import STABLE_LANDMARKS, robust_rigid

__all__ = ["DepthHeadPose", "DrivingHeadTracker", "LastDetection", "ICP_REGIONS", "region_points"]

#: MediaPipe landmark loops bounding the skin that moves with the skull: the upper forehead (above
#: the brows' reach) and the nose from its bridge to the tip's top
ICP_REGIONS = {
    "upper_forehead": (10, 338, 297, 299, 151, 69, 67, 109),
    "nose": (168, 417, 351, 419, 248, 281, 5, 51, 3, 196, 122, 193),
}


def region_points(landmarks: np.ndarray, depth_m: np.ndarray, K, regions=tuple(ICP_REGIONS.values())) -> np.ndarray:
    """Camera-frame points ``(N,3)`` of the depth pixels (``depth_m (H,W)`` metres, 0 = none, ``K
    (3,3)``) inside any of the polygons that ``regions`` (loops of landmark ids) draw on
    ``landmarks (478, >=2)`` (pixels)."""
    from matplotlib.path import Path as Polygon

    from vfa.geometry.icp import backproject

    H, W = depth_m.shape
    v, u = np.mgrid[0:H, 0:W]
    pix = np.stack([u.ravel(), v.ravel()], 1)
    inside = np.zeros(H * W, dtype=bool)
    for loop in regions:
        inside |= Polygon(np.asarray(landmarks)[list(loop), :2]).contains_points(pix)
    inside = inside.reshape(H, W) & (np.asarray(depth_m) > 0)
    return backproject(depth_m, K)[inside]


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


class DrivingHeadTracker:
    """The performer's rigid head motion in the driving camera, relative to the reference frame
    (the first with a face and enough depth), from :data:`STABLE_LANDMARKS` lifted with the depth
    and, with ``refine="icp"``, refined by ICP on the upper face (module docstring).

    Args:
        detector: ``image -> (478, 3) | None`` (default: MediaPipe, once per image).
        min_points: fewest skull points with depth for a measurement.
        outlier_m: the robust landmark fit's noise floor (metres).
        landmarks: the landmark ids fitted.
        refine: ``"icp"`` or None (the landmark fit alone).
        min_icp_points: fewest reference depth pixels (and pairs per frame) for ICP.

    ``observe(color, depth_m, K) -> (R_c (3,3), t_c (3,))`` with ``X_t = R_c X_ref + t_c``, or None
    (no face, too little depth: counted in ``stats``). After the reference frame, ``reference`` is
    ``(X (L,3), ok (L,))``: its lifted landmarks (0 where without depth).
    """

    def __init__(self, detector=None, min_points: int = 8, outlier_m: float = 0.002,
                 landmarks=STABLE_LANDMARKS, refine: str | None = "icp", min_icp_points: int = 100):
        if refine not in (None, "icp"):
            raise ValueError(f"refine should be 'icp' or None, got {refine!r}")
        self.detect = detector or LastDetection()
        self.ids = np.asarray(landmarks, dtype=np.int64)
        self.min_points, self.outlier_m = int(min_points), float(outlier_m)
        self.refine, self.min_icp_points = refine, int(min_icp_points)
        self.reset()

    def reset(self) -> None:
        self.reference = None
        self._icp_ref = None
        self._inliers = []
        self.stats = {"frames": 0, "frames_held_no_face": 0, "frames_held_no_depth": 0, "mean_inliers": 0.0,
                      "frames_icp": 0, "frames_without_icp": 0}

    def _lift(self, color, depth_m, K):
        from vfa.retarget.landmarks import LandmarkRetargeter

        lm = self.detect(color)
        if lm is None:
            return None
        X = LandmarkRetargeter._lift(lm, np.asarray(depth_m, np.float64), np.asarray(K, np.float64))
        return X[self.ids]

    def observe(self, color: np.ndarray, depth_m: np.ndarray, K):
        """One driving frame (``color (H,W,3) uint8``, ``depth_m (H,W)`` metres with 0 = none,
        intrinsics ``K (3,3)``) -> ``(R_c, t_c)`` from the reference frame, or None."""
        self.stats["frames"] += 1
        X = self._lift(color, depth_m, K)
        if X is None:
            self.stats["frames_held_no_face"] += 1
            return None
        ok = np.isfinite(X).all(1)
        if self.reference is None:
            if ok.sum() < self.min_points:
                self.stats["frames_held_no_depth"] += 1
                return None
            self.reference = (np.where(ok[:, None], X, 0.0), ok)
            self._set_icp_reference(color, depth_m, K)
            return np.eye(3), np.zeros(3)
        X_ref, ok_ref = self.reference
        both = ok & ok_ref
        fit = robust_rigid(X_ref, X, both, min_scale=self.outlier_m) if both.sum() >= self.min_points else None
        if fit is None or (fit[2] > 0).sum() < self.min_points:
            self.stats["frames_held_no_depth"] += 1
            return None
        R_c, t_c, w = fit
        self._inliers.append(int((w > 0).sum()))
        self.stats["mean_inliers"] = float(np.mean(self._inliers))
        if self._icp_ref is not None:
            R_c, t_c = self._icp(R_c, t_c, depth_m, K)
        return R_c, t_c

    @property
    def reference_points(self) -> np.ndarray | None:
        """``(N,3)`` the reference frame's skull points with depth (driving camera, metres); None
        before the reference frame."""
        return None if self.reference is None else self.reference[0][self.reference[1]]

    def _set_icp_reference(self, color, depth_m, K) -> None:
        """The reference frame's upper-face depth pixels (None: ICP off or too few of them)."""
        self._icp_ref = None
        if self.refine != "icp" or depth_m is None:
            return
        lm = self.detect(color)
        if lm is None:
            return
        P = region_points(lm, np.asarray(depth_m, np.float64), np.asarray(K, np.float64))
        if len(P) >= self.min_icp_points:
            self._icp_ref = P

    def _icp(self, R_c, t_c, depth_m, K):
        """The landmark fit refined by ICP, or kept where ICP finds too few pairs (counted)."""
        from vfa.geometry.icp import icp_point_to_plane

        out = icp_point_to_plane(self._icp_ref, depth_m, K, R_c, t_c, min_points=self.min_icp_points)
        if out is None:
            self.stats["frames_without_icp"] += 1
            return R_c, t_c
        self.stats["frames_icp"] += 1
        return out[0], out[1]


class DepthHeadPose:
    """Head pose of the driving frames relative to the first one, in ``retargeter``'s avatar world.

    Args:
        retargeter: a built :class:`~vfa.retarget.retarget.MeshRetargeter` whose controllers come
            from MediaPipe (landmark ids; at least ``min_points`` on the skull).
        detector: ``image -> (478, 3) | None`` (default :func:`vfa.retarget.controllers.detect_landmarks`).
        min_points: fewest skull points with depth for a measurement.
        dead_band: ``(degrees, metres)``: backlash on the measured motion (driving camera): the
            pose follows the fit only by what exceeds this rotation / skull-centroid move from the
            pose it holds, so a still head stays still; None = off.
        tracker: further options of the :class:`DrivingHeadTracker` that measures the motion
            (``refine``, ``outlier_m``, ``landmarks``, ``min_icp_points``).

    ``observe(color, depth_m, K) -> (R (3,3), t (3,))`` world rigid motion of the avatar from rest;
    ``driving_motion``: the same pose in the driving camera (``X -> R X + t`` on the reference
    frame's points, after the dead band).
    """

    def __init__(self, retargeter, detector=None, min_points: int = 8, dead_band: tuple | None = None,
                 **tracker):
        self.rt = retargeter
        self.tracker = DrivingHeadTracker(detector, min_points=min_points, **tracker)
        c = retargeter.controllers
        ids = self.tracker.ids  # fitted on the driving frames
        stable = np.isin(c.landmark, ids)
        if stable.sum() < min_points:
            raise ValueError(f"--head depth needs at least {min_points} controllers on MediaPipe's skull "
                             f"landmarks, this avatar has {int(stable.sum())}")
        cam = retargeter.camera
        self._R_a, self._t_a = np.asarray(cam.R, np.float64), np.asarray(cam.t, np.float64)
        # the avatar's skull points (its controllers on those landmarks), in its camera's frame
        pos = {int(i): j for j, i in enumerate(ids)}
        self._common = np.array([pos[int(i)] for i in c.landmark[stable]], dtype=np.int64)
        self._avatar_cam = c.points[stable].astype(np.float64) @ self._R_a.T + self._t_a  # (S, 3)
        self.dead_band = dead_band
        self.reset()

    @property
    def reference_points(self) -> np.ndarray | None:
        """:attr:`DrivingHeadTracker.reference_points`: where :attr:`driving_motion` is measured from."""
        return self.tracker.reference_points

    @property
    def stats(self) -> dict:
        """The tracker's counts, and ``size_ratio`` (the avatar's skull size over the performer's, by
        which the head's translation is scaled) once the reference frame is measured."""
        return {**self.tracker.stats, **({"size_ratio": self.scale} if self._mapped else {})}

    def reset(self) -> None:
        self.tracker.reset()
        self._pose = (np.eye(3), np.zeros(3))
        self._held = (np.eye(3), np.zeros(3))  # dead band: the (R_c, delta) followed so far
        self._mapped = False
        self.driving_motion = (np.eye(3), np.zeros(3))  # the last pose in the driving camera: X -> R X + t

    def observe(self, color: np.ndarray, depth_m: np.ndarray, K) -> tuple[np.ndarray, np.ndarray]:
        """One driving frame (``color (H,W,3) uint8``, ``depth_m (H,W)`` metres with 0 = none,
        intrinsics ``K (3,3)``) -> the avatar's world ``(R, t)`` from rest; a frame the tracker
        cannot measure holds the last pose."""
        motion = self.tracker.observe(color, depth_m, K)
        if motion is None:
            return self._pose
        if not self._mapped:
            self._set_reference(*self.tracker.reference)
            return self._pose
        R_c, t_c = motion
        delta = R_c @ self._c_d + t_c - self._c_d  # the driving skull centroid's displacement
        if self.dead_band is not None:
            R_c, delta = self._backlash(R_c, delta)
        self.driving_motion = (R_c, self._c_d + delta - R_c @ self._c_d)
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
        """The avatar-to-driving scale and the two skull centroids, from the reference landmarks."""
        self._mapped = True
        both = ok[self._common]
        A, D = self._avatar_cam[both], X[self._common[both]]
        spread = lambda P: np.sqrt(((P - P.mean(0)) ** 2).sum(1).mean())  # noqa: E731
        self.scale = float(spread(A) / max(spread(D), 1e-12))
        self._c_d = D.mean(0)
        self._c_a = A.mean(0)
