"""Did the motion arrive? Head pose and expression of an output frame against its driving frame, from
dlib's 68 landmarks (the iBUG 300-W layout; 0-based indices below), with no downloaded weights.

Per face, :func:`face_features` first removes what says nothing about motion: translation, scale
(the inter-ocular distance ``d = |p36 - p45|``, outer eye corners) and in-plane rotation (the eye
line's angle, which is itself kept as the roll). In that canonical frame (eye midpoint at the
origin, the eye line along +x, units of ``d``) it reads

- **head pose** (3 numbers): ``roll``, the eye line's angle in radians (for small angles the
  vertical displacement of the eye corners in units of ``d``, so on the scale of the others);
  ``yaw``, the nose tip's (p30) horizontal offset from the eye midpoint; ``pitch``, the nose tip's
  vertical distance below the eye line. Yaw and pitch are 2D proxies (they grow monotonically with
  the turn for one face; a face's own proportions offset them);
- **expression** (4 numbers): ``mouth_open`` ``|p62 - p66|`` (inner lips), ``mouth_width``
  ``|p48 - p54|``, ``eye_open`` the mean of the lid gaps ``(|p37-p41| + |p38-p40| + |p43-p47| +
  |p44-p46|) / 4``, ``brow_raise`` the mean height of the brows (p17-p26) above the mean of the eye
  points (p36-p47).

Over a track of frames (``(T,7)`` features of the output and of the driving frames, the frames where
dlib found both faces), :func:`track_agreement` gives

- ``pose_err`` / ``expr_err``: the mean over frames and over the group's features of ``|f_out -
  f_drv|`` (absolute agreement: 0 when the output shows the driving frame's pose and expression;
  a face's own proportions, an identity trait, add an offset no model should copy);
- ``pose_corr`` / ``expr_corr``: the mean over the group's features of the Pearson correlation over
  time of the output's feature with the driving's (1: the output follows every change the driving
  makes, whatever its offset and amplitude; 0: it does not follow). A feature that does not vary in
  the driving track carries no motion and is left out; one that varies there but is constant in the
  output counts 0 (an output that stands still follows nothing).

These are this project's definitions (not the paper's, which measures Table 2 with video FID only).
"""

from __future__ import annotations

import numpy as np

__all__ = ["POSE", "EXPRESSION", "FEATURES", "face_features", "track_agreement"]

POSE = ("roll", "yaw", "pitch")
EXPRESSION = ("mouth_open", "mouth_width", "eye_open", "brow_raise")
FEATURES = POSE + EXPRESSION

_EPS_STD = 1e-9


def face_features(landmarks: np.ndarray) -> np.ndarray:
    """``landmarks (68,2)`` pixels (x right, y down) -> ``(7,)`` float64 in :data:`FEATURES` order
    (module docstring). Raises ValueError for another shape or coincident eye corners."""
    p = np.asarray(landmarks, np.float64)
    if p.shape != (68, 2):
        raise ValueError(f"expected dlib's (68,2) landmarks, got {p.shape}")
    left, right = p[36], p[45]
    v = right - left
    d = float(np.hypot(*v))
    if d < 1e-9:
        raise ValueError("eye corners coincide")
    roll = float(np.arctan2(v[1], v[0]))
    c, s = np.cos(roll), np.sin(roll)
    R = np.array([[c, s], [-s, c]])  # rotates the eye line onto +x
    q = (p - (left + right) / 2) @ R.T / d
    dist = lambda i, j: float(np.hypot(*(q[i] - q[j])))  # noqa: E731
    mouth_open = dist(62, 66)
    mouth_width = dist(48, 54)
    eye_open = (dist(37, 41) + dist(38, 40) + dist(43, 47) + dist(44, 46)) / 4
    brow_raise = float(q[36:48, 1].mean() - q[17:27, 1].mean())  # y down: brows have smaller y
    return np.array([roll, q[30, 0], q[30, 1], mouth_open, mouth_width, eye_open, brow_raise])


def _corr(a: np.ndarray, b: np.ndarray) -> float | None:
    """Pearson correlation of ``a (T,)`` (output) with ``b (T,)`` (driving); None when ``b`` is
    constant (nothing to follow), 0 when only ``a`` is."""
    sb = b.std()
    if len(b) < 2 or sb <= _EPS_STD:
        return None
    sa = a.std()
    if sa <= _EPS_STD:
        return 0.0
    return float(((a - a.mean()) * (b - b.mean())).mean() / (sa * sb))


def track_agreement(out: np.ndarray, drv: np.ndarray) -> dict:
    """``out (T,7)``, ``drv (T,7)`` feature tracks (:func:`face_features`, the same frames) ->
    ``{"pose_err", "expr_err", "pose_corr", "expr_corr", "per_feature": {name: {"err", "corr"}}}``
    (module docstring); a correlation is None when no feature of its group varies in ``drv``, every
    value None when ``T == 0``."""
    out, drv = np.asarray(out, np.float64), np.asarray(drv, np.float64)
    if out.shape != drv.shape or out.ndim != 2 or out.shape[1] != len(FEATURES):
        raise ValueError(f"expected two (T,{len(FEATURES)}) tracks, got {out.shape} and {drv.shape}")
    res: dict = {"per_feature": {}}
    if len(out) == 0:
        res.update(pose_err=None, expr_err=None, pose_corr=None, expr_corr=None)
        return res
    err = np.abs(out - drv).mean(0)
    corr = [_corr(out[:, k], drv[:, k]) for k in range(len(FEATURES))]
    for k, name in enumerate(FEATURES):
        res["per_feature"][name] = {"err": float(err[k]), "corr": corr[k]}
    for group, names in (("pose", POSE), ("expr", EXPRESSION)):
        ks = [FEATURES.index(n) for n in names]
        res[f"{group}_err"] = float(err[ks].mean())
        cs = [corr[k] for k in ks if corr[k] is not None]
        res[f"{group}_corr"] = float(np.mean(cs)) if cs else None
    return res
