"""Steadied driving frames for ``vfa animate --head depth`` (**not in the paper**).

With ``--head depth`` the head's rigid motion comes from the driving depth and the network's own
reading of it is factored out of the controllers' motion; the network only has to carry the
expression. But a head that moves in the frame still changes what the network sees, and it
answers with more than a rigid motion: a head 31 mm nearer the camera comes out 4-5 % larger on
the avatar's skull and its lower face a few mm further forward (``vfa.evaluation.retarget_eval``
with head motion). So each driving face crop is first steadied: the head's measured rigid motion
since the reference frame (:class:`vfa.retarget.headpose.DepthHeadPose`: skull landmarks lifted
with the depth, refined by ICP on the forehead and nose) is undone on the frame's color and
depth (:func:`warp_rgbd_rigid`), so the network sees the face where and as it was in the
reference frame, turns included, with only the expression changed. The motion comes from depth,
not from the landmarks' 2D positions, which an expression drags along (an open jaw, a smile's
cheekbones).

Only the network's input is steadied; the head pose, the eyelids and the preview read the frame
as it came.
"""

from __future__ import annotations

import numpy as np

__all__ = ["DrivingSteadier", "capped_motion", "motion_about", "rigid_lookup", "warp_rgbd_rigid"]


def rigid_lookup(K, R, t, ref_depth: np.ndarray):
    """Where each pixel of a steadied frame is looked up in the moved frame: ``(mu, mv)``, two
    ``(H,W) float32`` pixel maps (``cv2.remap``'s). Each pixel of the reference frame is lifted with
    ``ref_depth (H,W)`` metres (its median where that has none), moved by ``X -> R X + t`` (camera
    frame, intrinsics ``K (3,3)``, pixel centres at integers) and projected. Anything known per pixel
    of the moved frame (a flow, a mask) goes through the same maps as its image
    (:func:`warp_rgbd_rigid`)."""
    H, W = ref_depth.shape
    K = np.asarray(K, np.float64)
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    fg = ref_depth > 0
    z = np.where(fg, ref_depth, np.median(ref_depth[fg]) if fg.any() else 1.0).astype(np.float64)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    X = rays * z[..., None] @ R.T + t
    mu = (K[0, 0] * X[..., 0] / X[..., 2] + K[0, 2]).astype(np.float32)
    mv = (K[1, 1] * X[..., 1] / X[..., 2] + K[1, 2]).astype(np.float32)
    return mu, mv


def warp_rgbd_rigid(color: np.ndarray, depth: np.ndarray, K, R, t, ref_depth: np.ndarray, lookup=None):
    """``color (H,W,3) uint8`` and ``depth (H,W)`` metres (0 = none) of a head moved by ``X -> R X + t``
    (camera frame, intrinsics ``K (3,3)``, pixel centres at integers) since the reference frame,
    shown as if it had not moved. Each output pixel is lifted with the reference frame's depth
    ``ref_depth (H,W)`` (its median where that has none), moved by the motion and looked up in
    this frame (color bilinear, depth nearest: never a blend of a face's depth and the
    background's 0, which stays 0); the point found there is moved back and its depth kept.
    Geometry that the expression changed since the reference frame is lifted with the reference's
    depth: a small error, the motion times that change. ``lookup``: :func:`rigid_lookup`'s maps
    for these arguments when the caller has them."""
    import cv2

    K = np.asarray(K, np.float64)
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    mu, mv = lookup if lookup is not None else rigid_lookup(K, R, t, ref_depth)
    c = cv2.remap(color, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    d = cv2.remap(np.asarray(depth, np.float32), mu, mv, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                  borderValue=0).astype(np.float64)
    # the point found at (mu, mv), lifted with its own depth and moved back: R^T (X - t)
    Xc = np.stack([(mu - K[0, 2]) / K[0, 0], (mv - K[1, 2]) / K[1, 1], np.ones_like(mu)], -1) * d[..., None]
    zr = ((Xc - t) @ R)[..., 2]
    return c, np.where(d > 0, zr, 0).astype(np.float32)


def motion_about(R, t, centre):
    """``X -> R X + t`` as a turn about ``centre (3,)`` and a move of it: ``(rotvec (3,) radians,
    centre_move (3,))``, the parts :func:`capped_motion` puts back together."""
    from scipy.spatial.transform import Rotation

    R, c = np.asarray(R, np.float64), np.asarray(centre, np.float64)
    return Rotation.from_matrix(R).as_rotvec(), R @ c + np.asarray(t, np.float64) - c


def capped_motion(rotvec, centre_move, centre, max_turn_rad: float | None):
    """The rigid motion ``(R (3,3), t (3,), capped)`` that turns by ``rotvec (3,)`` (radians) about
    ``centre (3,)`` and moves it by ``centre_move (3,)``, the turn shortened to ``max_turn_rad``
    about the same axis where it is larger (None: not); ``capped`` says whether it was."""
    from scipy.spatial.transform import Rotation

    rotvec = np.asarray(rotvec, np.float64)
    turn = float(np.linalg.norm(rotvec))
    capped = max_turn_rad is not None and turn > max_turn_rad
    if capped:
        rotvec = rotvec * (max_turn_rad / turn)
    R = Rotation.from_rotvec(rotvec).as_matrix()
    c = np.asarray(centre, np.float64)
    return R, c + np.asarray(centre_move, np.float64) - R @ c, capped


class DrivingSteadier:
    """Steadies one clip's face crops onto its reference frame (module docstring).

    ``__call__(color, depth, K, motion, points)``: ``color (H,W,3) uint8``, ``depth (H,W)`` metres,
    the crop's intrinsics ``K (3,3)``, the head's rigid motion ``motion = (R, t)`` since the
    reference frame in this camera (``X -> R X + t``; None: not measured) and the reference frame's
    skull points ``points (N,3)`` (metres, camera frame; their centroid is where the motion's
    translation is measured) -> ``(color, depth)`` steadied. The first frame steadied is taken as
    the reference (its depth lifts the later ones); a frame without a motion, points or depth
    comes back unchanged (counted in ``stats``).

    ``max_turn_deg``: a turn beyond this is undone only up to it (about the same axis; the move in
    full): warping a frame by a large turn with the first frame's depth draws the face wrongly
    (a real video turning 50 degrees came out with two noses); None: no cap.

    ``dead_band = (degrees, metres)``: a backlash on the rotation and on the skull centroid's move:
    the steadying follows the measured motion only by what exceeds the band, so the frames of a
    still head (whose measured position wobbles by a millimetre or so) come back unchanged, not
    resampled by a fraction of a pixel (without the band a still head's mean error on the two-face
    world rose by 0.05-0.15 mm).
    """

    def __init__(self, dead_band: tuple = (0.1, 0.002), max_turn_deg: float | None = 10.0):
        self.band_rad, self.band_m = np.radians(float(dead_band[0])), float(dead_band[1])
        self.max_turn = None if max_turn_deg is None else np.radians(float(max_turn_deg))
        self.stats = {"frames": 0, "frames_unsteadied": 0, "frames_steadied": 0, "frames_turn_capped": 0}
        self._ref_depth = None
        self._held = (np.zeros(3), np.zeros(3))  # (rotation vector, centroid move) followed so far

    def __call__(self, color: np.ndarray, depth: np.ndarray | None, K, motion, points):
        self.stats["frames"] += 1
        if motion is None or points is None or len(points) == 0 or depth is None:
            self.stats["frames_unsteadied"] += 1
            return color, depth
        if self._ref_depth is None:
            self._ref_depth = np.asarray(depth, np.float32).copy()
        c = np.asarray(points, np.float64).mean(0)
        rv, delta = motion_about(*motion, c)
        hr, ht = self._held
        dr, dt = rv - hr, delta - ht
        nr, nt = float(np.linalg.norm(dr)), float(np.linalg.norm(dt))
        if nr > self.band_rad:
            hr = hr + dr * (1 - self.band_rad / nr)
        if nt > self.band_m:
            ht = ht + dt * (1 - self.band_m / nt)
        self._held = (hr, ht)
        if max(np.abs(hr).max(), np.abs(ht).max()) < 1e-12:  # nothing to undo: not resampled
            return color, depth
        self.stats["frames_steadied"] += 1
        Rh, th, capped = capped_motion(hr, ht, c, self.max_turn)
        self.stats["frames_turn_capped"] += int(capped)
        return warp_rgbd_rigid(color, depth, K, Rh, th, self._ref_depth)
