"""Expressions as blend fields on the template surface, rigid head motion, talking trajectories.

An :class:`ExpressionRig` holds, for every vertex of a mesh, the fields of the expressions in
:data:`EXPRESSIONS`, all defined on the 468-vertex template from geodesic (edge-graph,
:func:`vfa.geometry.geodesic.edge_distance_from`) distances to facial features, so the mouth hole separates the lips: the upper lip never follows the jaw.

- linear fields ``disp (E_lin, V, 3)`` (metres at parameter 1): smile, frown, pucker, lip_press,
  brow (+1 raise, -1 lower), cheek_puff;
- the jaw: a rotation by ``jaw_open * JAW_MAX_DEG`` about a horizontal axis below the ears,
  blended per vertex by a harmonic weight ``jaw_weight (V,)`` (1 chin and lower lip, 0 upper lip
  and above);
- blinks: rotations of the upper lids about each eyeball's centre, per-vertex angle fields
  ``blink_angle (2, V)`` (radians at parameter 1), so the lid slides over the ball.

Fields built on the template move to a refined mesh with :meth:`ExpressionRig.refined` (the
refinement's smoothing operator) and to any other surface with :meth:`ExpressionRig.transferred`
(barycentric interpolation at corresponding surface points).

Parameters: ``expr (E,)`` in the order of :data:`EXPRESSIONS`; ``pose (6,)`` =
``(yaw, pitch, roll)`` in degrees and ``(tx, ty, tz)`` in metres, applied about the head-frame
origin (head frame: x right, y up, z out of the face).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from vfa.geometry.geodesic import edge_distance_from

EXPRESSIONS = ("jaw_open", "smile", "frown", "pucker", "lip_press", "brow", "blink_right",
               "blink_left", "cheek_puff")
#: Valid range of each expression parameter.
EXPRESSION_RANGE = {"jaw_open": (0.0, 1.0), "smile": (0.0, 1.0), "frown": (0.0, 1.0),
                    "pucker": (0.0, 1.0), "lip_press": (0.0, 1.0), "brow": (-1.0, 1.0),
                    "blink_right": (0.0, 1.0), "blink_left": (0.0, 1.0), "cheek_puff": (0.0, 1.0)}
LINEAR = ("smile", "frown", "pucker", "lip_press", "brow", "cheek_puff")
POSE_NAMES = ("yaw_deg", "pitch_deg", "roll_deg", "tx_m", "ty_m", "tz_m")
JAW_MAX_DEG = 20.0

# MediaPipe landmark ids
_MOUTH_CORNERS = (61, 291)  # image-left, image-right
_CHEEKS = (50, 280)
_BROWS = ((70, 63, 105, 66, 107), (300, 293, 334, 296, 336))
_NOSE_BASE = 2
_EAR_SIDES = (234, 454)
_CHIN = 152


def _graph(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """Symmetric edge-length adjacency ``(V, V)`` (the harmonic fields' uniform Laplacian)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    w = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    g = sp.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(len(vertices),) * 2).tocsr()
    return g.maximum(g.T)


def _harmonic(vertices, faces, fixed: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Uniform-Laplacian harmonic interpolation ``(V,)`` of ``values`` at vertex set ``fixed``."""
    n = len(vertices)
    g = _graph(vertices, faces)
    g.data[:] = 1.0
    lap = sp.diags(np.asarray(g.sum(1)).ravel()) - g
    free = np.setdiff1d(np.arange(n), fixed)
    out = np.zeros(n)
    out[fixed] = values
    if len(free):
        a = lap[free][:, free].tocsc()
        b = -lap[free][:, fixed] @ values
        out[free] = spla.spsolve(a, b)
    return out


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Head rotation (3,3): yaw about +y, pitch about +x (positive looks down), roll about +z."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return ry @ rx @ rz


def pose_matrix(pose) -> np.ndarray:
    """``pose (6,)`` (:data:`POSE_NAMES`) -> rigid transform (4,4) in the head frame."""
    pose = np.asarray(pose, dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = rotation(*pose[:3])
    m[:3, 3] = pose[3:6]
    return m


def _axis_rotation(axis_x_angle: np.ndarray, pts: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Rotate ``pts (N,3)`` about the x axis through ``centre`` by per-point angles ``(N,)``."""
    c, s = np.cos(axis_x_angle), np.sin(axis_x_angle)
    d = pts - centre
    y = c * d[:, 1] - s * d[:, 2]
    z = s * d[:, 1] + c * d[:, 2]
    return centre + np.stack([d[:, 0], y, z], axis=1)


@dataclass
class ExpressionRig:
    """Per-vertex expression fields of one mesh (see the module docstring).

    ``rest (V,3)``, ``disp (len(LINEAR), V, 3)``, ``jaw_weight (V,)``, ``blink_angle (2, V)``,
    ``jaw_pivot (3,)``, ``eye_centres (2, 3)``; ``face_width`` in metres (landmarks 234-454).
    """

    rest: np.ndarray
    disp: np.ndarray
    jaw_weight: np.ndarray
    blink_angle: np.ndarray
    jaw_pivot: np.ndarray
    eye_centres: np.ndarray
    face_width: float

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_template(cls, vertices: np.ndarray, faces: np.ndarray, loops: dict,
                      eye_centres: np.ndarray) -> "ExpressionRig":
        """Build the fields on a 468-vertex template shape ``vertices (468,3)`` (head frame)."""
        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
        n = len(v)
        width = float(np.linalg.norm(v[_EAR_SIDES[1]] - v[_EAR_SIDES[0]]))
        mouth = np.asarray(loops["mouth"])
        from vfa.synthetic.interior import split_loop

        upper, lower = split_loop(v, f, mouth)
        corners = [int(upper[0]), int(upper[-1])]
        if v[corners[0], 0] > v[corners[1], 0]:
            corners = corners[::-1]
        upper_in, lower_in = upper[1:-1], lower[1:-1]
        # the jaw weight is pinned away from the corners, which stretch like real lip corners
        upper_pin, lower_pin = upper[3:-3], lower[3:-3]
        d_mouth = edge_distance_from(v, f, mouth)
        d_upper = edge_distance_from(v, f, upper_in)
        d_lower = edge_distance_from(v, f, lower_in)
        mouth_c = v[mouth].mean(0)

        # jaw weight: 1 on the lower lip and chin, 0 on the upper lip and above the nose base
        y_nose = v[_NOSE_BASE, 1]
        outer = np.asarray(loops["outer"])
        below = outer[v[outer, 1] < mouth_c[1] - 0.01]
        above = np.flatnonzero(v[:, 1] > y_nose)
        fixed = np.unique(np.concatenate([lower_pin, below, upper_pin, above]))
        vals = np.isin(fixed, np.concatenate([lower_pin, below])).astype(np.float64)
        jaw_w = _smoothstep(_harmonic(v, f, fixed, vals))
        side_l, side_r = v[_EAR_SIDES[0]], v[_EAR_SIDES[1]]
        jaw_pivot = np.array([0.0, 0.5 * (side_l[1] + side_r[1]) - 0.01,
                              0.5 * (side_l[2] + side_r[2]) - 0.015])

        near_mouth = np.exp(-((d_mouth / (0.22 * width)) ** 2))
        disp = np.zeros((len(LINEAR), n, 3))
        # smile: corners up, out and back; cheeks up
        for k, c in enumerate(corners):
            sgn = -1.0 if k == 0 else 1.0
            g = np.exp(-((edge_distance_from(v, f, [c]) / (0.16 * width)) ** 2))
            disp[0] += g[:, None] * np.array([sgn * 0.008, 0.009, -0.004])
            disp[1] += g[:, None] * np.array([sgn * 0.002, -0.007, -0.001])
        for k, c in enumerate(_CHEEKS):
            g = np.exp(-((edge_distance_from(v, f, [c]) / (0.14 * width)) ** 2))
            disp[0] += g[:, None] * np.array([0.0, 0.003, 0.0015])
        # the chin-side lower lip stays put for frown except near the corners
        # pucker: lips forward and towards the mouth centre
        lips = np.exp(-((d_mouth / (0.11 * width)) ** 2))
        disp[2, :, 0] = -0.35 * (v[:, 0] - mouth_c[0]) * lips
        disp[2, :, 2] = 0.007 * lips
        disp[2, :, 1] = -0.15 * (v[:, 1] - mouth_c[1]) * lips
        # lip press: close the rest gap, then squeeze; upper lip down, lower lip up
        x_u, y_u = v[upper, 0], v[upper, 1]
        x_l, y_l = v[lower, 0], v[lower, 1]
        ou, ol = np.argsort(x_u), np.argsort(x_l)
        gap = np.interp(v[:, 0], x_u[ou], y_u[ou]) - np.interp(v[:, 0], x_l[ol], y_l[ol])
        gap = np.clip(gap, 0.0, None)
        w_up = np.exp(-((d_upper / (0.08 * width)) ** 2)) * (d_upper < d_lower)
        w_lo = np.exp(-((d_lower / (0.08 * width)) ** 2)) * (d_lower <= d_upper)
        corner_fade = np.clip(1 - np.abs(v[:, 0] - mouth_c[0]) / (0.5 * np.ptp(v[mouth, 0]) + 1e-9), 0, 1) ** 0.5
        disp[3, :, 1] = (-w_up * (0.5 * gap + 0.001) + w_lo * (0.5 * gap + 0.001)) * corner_fade
        disp[3, :, 2] = -0.0015 * (w_up + w_lo)
        # brow: raise (+1); -1 lowers and knits
        for k, ids in enumerate(_BROWS):
            g = np.exp(-((edge_distance_from(v, f, list(ids)) / (0.2 * width)) ** 2))
            sgn = 1.0 if k == 0 else -1.0
            disp[4] += g[:, None] * np.array([-sgn * 0.0006, 0.006, 0.0])
        # cheek puff: cheeks out along their normal, lips slightly pressed forward
        normals = _vertex_normals(v, f)
        for c in _CHEEKS:
            g = np.exp(-((edge_distance_from(v, f, [c]) / (0.2 * width)) ** 2))
            disp[5] += 0.007 * g[:, None] * normals
        disp[5, :, 2] += 0.002 * near_mouth
        del near_mouth

        # blink: upper lid rotates about the eyeball centre down to the lower lid
        blink = np.zeros((2, n))
        for k, key in enumerate(("eye_right", "eye_left")):
            loop = np.asarray(loops[key])
            c = eye_centres[k]
            up, lo = split_loop(v, f, loop)
            ang = lambda p: np.arctan2(p[:, 1] - c[1], p[:, 2] - c[2])  # noqa: E731
            o = np.argsort(v[lo, 0])
            lo_ang = np.interp(v[up, 0], v[lo, 0][o], ang(v[lo])[o])
            target = lo_ang + 0.15 * (ang(v[up]) - lo_ang)  # meet a little above the lower lid
            delta = ang(v[up]) - target  # rotating by +a about x lowers atan2(y, z) by a
            d_eye = edge_distance_from(v, f, loop)
            far = np.flatnonzero(d_eye > 0.16 * width)
            lid = up[1:-1]
            fixed = np.unique(np.concatenate([lid, lo, far]))
            vals = np.zeros(len(fixed))
            vals[np.searchsorted(fixed, lid)] = delta[1:-1]
            field = _harmonic(v, f, fixed, vals)
            # only the upper side of the eye moves
            field *= (v[:, 1] > c[1] - 0.002) | np.isin(np.arange(n), up)
            blink[k] = field
        return cls(rest=v, disp=disp, jaw_weight=jaw_w, blink_angle=blink, jaw_pivot=jaw_pivot,
                   eye_centres=np.asarray(eye_centres, dtype=np.float64), face_width=width)

    def refined(self, refinement, rest: np.ndarray) -> "ExpressionRig":
        """The same rig on a refined mesh: fields smoothed by ``refinement.apply``."""
        e = len(LINEAR)
        stacked = np.concatenate([self.disp.transpose(1, 0, 2).reshape(len(self.rest), -1),
                                  self.jaw_weight[:, None], self.blink_angle.T], axis=1)
        out = refinement.apply(stacked)
        disp = out[:, : 3 * e].reshape(-1, e, 3).transpose(1, 0, 2)
        return replace(self, rest=np.asarray(rest, dtype=np.float64), disp=disp,
                       jaw_weight=np.clip(out[:, 3 * e], 0, 1), blink_angle=out[:, 3 * e + 1:].T.copy())

    def transferred(self, faces: np.ndarray, tri: np.ndarray, bary: np.ndarray,
                    rest: np.ndarray, field_scale: float = 1.0, warp=None) -> "ExpressionRig":
        """Fields at surface points ``(tri (N,), bary (N,3))`` of this rig's mesh ``faces``,
        for a mesh whose rest vertices are ``rest (N,3)``. ``warp`` (callable on (M,3) points)
        maps this rig's space to the new mesh's (a stylisation); fields are pushed through it."""
        fv = np.asarray(faces)[tri]
        interp = lambda a: np.einsum("nk,nk...->n...", bary, a[fv])  # noqa: E731
        disp = np.stack([interp(d) for d in self.disp]) * field_scale
        pivot, eyes = self.jaw_pivot, self.eye_centres
        if warp is not None:
            src = interp(self.rest)
            base = warp(src)
            disp = np.stack([warp(src + d) - base for d in disp])
            pivot = warp(pivot[None])[0]
            eyes = warp(eyes)
        return ExpressionRig(rest=np.asarray(rest, dtype=np.float64), disp=disp,
                             jaw_weight=interp(self.jaw_weight), blink_angle=np.stack(
                                 [interp(b) for b in self.blink_angle]),
                             jaw_pivot=pivot, eye_centres=eyes, face_width=self.face_width)

    # ------------------------------------------------------------------ evaluation
    def jaw_matrix(self, jaw_open: float) -> np.ndarray:
        """Rigid transform (4,4) of the jaw (lower teeth) at ``jaw_open``."""
        a = np.radians(JAW_MAX_DEG) * float(jaw_open)
        r = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])  # chin down
        m = np.eye(4)
        m[:3, :3] = r
        m[:3, 3] = self.jaw_pivot - r @ self.jaw_pivot
        return m

    def deform(self, expr) -> np.ndarray:
        """Vertices ``(V,3)`` (head frame, no head pose) for expression parameters ``expr (E,)``."""
        expr = np.asarray(expr, dtype=np.float64)
        if expr.shape != (len(EXPRESSIONS),):
            raise ValueError(f"expr should have shape ({len(EXPRESSIONS)},), got {expr.shape}")
        p = dict(zip(EXPRESSIONS, expr))
        w = np.array([p[k] for k in LINEAR])
        v = self.rest + np.tensordot(w, self.disp, axes=1)
        for k, key in enumerate(("blink_right", "blink_left")):
            if p[key] != 0:
                ang = p[key] * self.blink_angle[k]
                moving = ang != 0
                v[moving] = _axis_rotation(ang[moving], v[moving], self.eye_centres[k])
        if p["jaw_open"] != 0:
            jm = self.jaw_matrix(p["jaw_open"])
            jawed = v @ jm[:3, :3].T + jm[:3, 3]
            v = v + self.jaw_weight[:, None] * (jawed - v)
        return v


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def apply_pose(vertices: np.ndarray, pose) -> np.ndarray:
    """Rigid head pose ``pose (6,)`` applied to ``vertices (..., 3)`` (head frame)."""
    m = pose_matrix(pose)
    return vertices @ m[:3, :3].T + m[:3, 3]


# ---------------------------------------------------------------------- trajectories
@dataclass(frozen=True)
class TrajectoryConfig:
    """Ranges of a talking trajectory. Angles in degrees, translations in metres."""

    fps: float = 30.0
    yaw_deg: float = 14.0
    pitch_deg: float = 7.0
    roll_deg: float = 5.0
    txy_m: float = 0.01
    tz_m: float = 0.03
    speech_fraction: float = 0.75
    blink_interval_s: tuple = (2.0, 6.0)  # seconds between blinks, drawn uniformly
    #: expressive events per second (0 = none): 1-3 random expressions rise together to a random
    #: strength and fall, wide and rare combinations beyond talking; a blink event is both eyes
    #: or a wink of one (the rig's only one-sided motion: its other expressions are symmetric)
    expressive_per_s: float = 0.0
    #: ``"talking"`` (the default: speech, slow affect, blinks, expressive events) or ``"single"``:
    #: a neutral face making one expression at a time (jaw, smile, frown, pucker, lip press, brows
    #: up or down, a blink or wink, cheek puff), each rising from neutral to a random strength and
    #: falling back before the next, as a performer's isolated expressions come; the head as above
    style: str = "talking"


#: the values of :attr:`TrajectoryConfig.style`
TRAJECTORY_STYLES = ("talking", "single")
#: what an expressive or single event draws from: every expression, ``blink_right`` standing for
#: an event of the eyes (a blink or a wink, :func:`_add_event`)
_EVENT_NAMES = tuple(k for k in EXPRESSIONS if k != "blink_left")

#: Names of the entries of :func:`motion_code`: every expression, then the pose.
MOTION_CODE_NAMES = EXPRESSIONS + POSE_NAMES
#: Pose units of :func:`motion_code`: the default trajectory's ranges (degrees, metres).
POSE_CODE_UNITS = (14.0, 7.0, 5.0, 0.01, 0.01, 0.03)


def motion_code(expr, pose, mirror: bool = False) -> np.ndarray:
    """The ground-truth motion of frames as one vector per frame, for supervising motion codes.

    ``expr (..., E)`` as is (parameters of order 1) and ``pose (..., 6)`` divided by
    :data:`POSE_CODE_UNITS`, concatenated: ``(..., E + 6)`` float32 in the order of
    :data:`MOTION_CODE_NAMES`. ``mirror=True`` gives the code of the horizontally flipped image
    (the head mirrored in its x = 0 plane): the blinks swap sides and yaw, roll and tx change sign.
    """
    expr = np.asarray(expr, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    if expr.shape[-1] != len(EXPRESSIONS) or pose.shape[-1] != len(POSE_NAMES):
        raise ValueError(f"expected expr (..., {len(EXPRESSIONS)}) and pose (..., {len(POSE_NAMES)}), "
                         f"got {expr.shape} and {pose.shape}")
    pose = pose / np.asarray(POSE_CODE_UNITS)
    if mirror:
        r, l = EXPRESSIONS.index("blink_right"), EXPRESSIONS.index("blink_left")
        expr = expr.copy()
        expr[..., [r, l]] = expr[..., [l, r]]
        pose = pose * np.array([-1.0, 1.0, -1.0, -1.0, 1.0, 1.0])
    return np.concatenate([expr, pose], axis=-1).astype(np.float32)


def _smooth_noise(rng, n: int, fps: float, hz: float, std: float) -> np.ndarray:
    """Gaussian-filtered white noise ``(n,)``, correlation time ~ 1/hz, unit std scaled."""
    from scipy.ndimage import gaussian_filter1d

    sigma = max(fps / (2 * np.pi * hz), 0.5)
    pad = int(4 * sigma) + 1
    x = gaussian_filter1d(rng.standard_normal(n + 2 * pad), sigma)[pad:pad + n]
    # normalise by the filter's theoretical std, not the sample's, so short clips stay small
    theo = 1.0 / np.sqrt(2 * np.sqrt(np.pi) * sigma)
    return x / theo * std


def _pulse(t: np.ndarray, t0: float, dur: float, rise: float = 0.4) -> np.ndarray:
    """A smooth bump starting at t0 lasting dur seconds (peak at rise * dur)."""
    x = (t - t0) / dur
    up = np.clip(x / rise, 0, 1)
    down = np.clip((1 - x) / (1 - rise), 0, 1)
    y = np.where(x < rise, up, down)
    y = np.where((x < 0) | (x > 1), 0.0, y)
    return 0.5 - 0.5 * np.cos(np.pi * y)


def _add_event(e: dict, k: str, bump: np.ndarray, rng) -> None:
    """Add the curve ``bump`` to expression ``k`` of ``e`` in place; ``k == "blink_right"`` stands
    for an event of the eyes: a blink of both (a third of the draws) or a wink of either eye."""
    if k == "blink_right":
        side = rng.random()
        e["blink_right"] += bump * (1.0 if side < 0.66 else 0.0)
        e["blink_left"] += bump * (1.0 if side < 0.33 or side >= 0.66 else 0.0)
    else:
        e[k] += bump


def _expressive_events(e: dict, t: np.ndarray, dur: float, rng, rate: float) -> None:
    """Add :attr:`TrajectoryConfig.expressive_per_s` events to the expression curves ``e`` in place
    and clip every curve to :data:`EXPRESSION_RANGE`."""
    names = list(_EVENT_NAMES)
    for _ in range(rng.poisson(dur * rate)):
        t0, length = rng.uniform(-0.3, dur), rng.uniform(0.5, 1.6)
        for k in rng.choice(names, size=int(rng.integers(1, 4)), replace=False):
            amp = rng.uniform(0.4, 1.0)
            if k == "brow":
                amp *= rng.choice([-1.0, 1.0])
            _add_event(e, k, amp * _pulse(t, t0 + rng.uniform(0, 0.15), length, rng.uniform(0.2, 0.5)), rng)
    for k, (lo, hi) in EXPRESSION_RANGE.items():
        e[k] = np.clip(e[k], lo, hi)
    e["lip_press"] *= 1 - e["jaw_open"]
    e["cheek_puff"] *= 1 - e["jaw_open"]


def _single_expressions(e: dict, t: np.ndarray, dur: float, rng) -> None:
    """:attr:`TrajectoryConfig.style` ``"single"``: one expression at a time on the zero curves
    ``e`` (in place), each a pulse of 0.5-1.4 s (a blink of both eyes or a wink 0.2-0.6 s) from
    neutral to a strength of 0.4-1.0 (brows up or down), 0.2-0.6 s of neutral between them, the
    first starting within 0.3 s of the clip's start or before it."""
    time = rng.uniform(-0.5, 0.3)
    while time < dur:
        k = _EVENT_NAMES[int(rng.integers(len(_EVENT_NAMES)))]
        length = rng.uniform(0.2, 0.6) if k == "blink_right" else rng.uniform(0.5, 1.4)
        amp = rng.uniform(0.4, 1.0)
        if k == "brow":
            amp *= rng.choice([-1.0, 1.0])
        _add_event(e, k, amp * _pulse(t, time, length, rng.uniform(0.3, 0.6)), rng)
        time += length + rng.uniform(0.2, 0.6)
    for k, (lo, hi) in EXPRESSION_RANGE.items():
        e[k] = np.clip(e[k], lo, hi)


def check_style(style: str) -> None:
    """Raise ``ValueError`` unless ``style`` is one of :data:`TRAJECTORY_STYLES`."""
    if style not in TRAJECTORY_STYLES:
        raise ValueError(f"style should be one of {TRAJECTORY_STYLES}, got {style!r}")


def talking_trajectory(n_frames: int, seed: int, config: TrajectoryConfig = TrajectoryConfig()):
    """Seeded smooth trajectory that looks like talking.

    Returns ``expr (T, E)`` (order :data:`EXPRESSIONS`, within :data:`EXPRESSION_RANGE`) and
    ``pose (T, 6)`` (:data:`POSE_NAMES`). Syllables open the jaw at ~4-5 Hz in phrases separated by
    pauses, bilabials press the lips, some vowels pucker; smiles, frowns and brows drift slowly
    with emphasis events; blinks every 2-6 s; the head nods and turns smoothly and moves along
    the camera axis.
    """
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    check_style(config.style)
    rng = np.random.default_rng(seed)
    fps = config.fps
    t = np.arange(n_frames) / fps
    dur = n_frames / fps
    e = {k: np.zeros(n_frames) for k in EXPRESSIONS}
    # phrases and syllables
    time = rng.uniform(-0.5, 0.3)
    while time < dur:
        speaking = rng.random() < config.speech_fraction
        length = rng.uniform(0.8, 2.5) if speaking else rng.uniform(0.25, 0.8)
        if speaking:
            s = time
            while s < time + length:
                d = rng.uniform(0.16, 0.3)
                amp = rng.uniform(0.1, 0.55)
                e["jaw_open"] += amp * _pulse(t, s, d * 1.3)
                r = rng.random()
                if r < 0.18:  # bilabial: lips press before the syllable opens
                    e["lip_press"] += rng.uniform(0.5, 1.0) * _pulse(t, s - 0.06, 0.14, 0.5)
                elif r < 0.33:  # rounded vowel
                    e["pucker"] += rng.uniform(0.3, 0.8) * _pulse(t, s, d * 1.4)
                s += d
        time += length
    e["jaw_open"] = np.clip(e["jaw_open"], 0, 1)
    e["lip_press"] = np.clip(e["lip_press"] * (1 - e["jaw_open"]), 0, 1)
    e["pucker"] = np.clip(e["pucker"], 0, 1)
    # slow affect: smile / frown / brow drift plus emphasis events
    mood = _smooth_noise(rng, n_frames, fps, 0.15, 0.3) + rng.normal(0.05, 0.25)
    e["smile"] = np.clip(mood, 0, 1) * rng.uniform(0.4, 0.9)
    e["frown"] = np.clip(-mood, 0, 1) * rng.uniform(0.3, 0.8)
    e["brow"] = np.clip(_smooth_noise(rng, n_frames, fps, 0.3, 0.35), -1, 1)
    for _ in range(rng.poisson(dur / 3.0)):
        e["brow"] += rng.choice([-0.6, 0.8]) * _pulse(t, rng.uniform(-0.5, dur), rng.uniform(0.4, 1.0))
    e["brow"] = np.clip(e["brow"], -1, 1)
    for _ in range(rng.poisson(dur / 12.0)):
        e["cheek_puff"] += rng.uniform(0.5, 1.0) * _pulse(t, rng.uniform(-0.5, dur), rng.uniform(0.6, 1.2))
    e["cheek_puff"] = np.clip(e["cheek_puff"] * (1 - e["jaw_open"]), 0, 1)
    # blinks
    b = rng.uniform(-1.0, 2.0)
    while b < dur:
        d = rng.uniform(0.12, 0.22)
        amp = rng.uniform(0.85, 1.0)
        e["blink_right"] += amp * _pulse(t, b, d, 0.35)
        e["blink_left"] += amp * _pulse(t, b + rng.uniform(-0.01, 0.01), d, 0.35)
        b += rng.uniform(*config.blink_interval_s)
    for k in ("blink_right", "blink_left"):
        e[k] = np.clip(e[k], 0, 1)
    expr = np.stack([e[k] for k in EXPRESSIONS], axis=1)
    # head motion
    pose = np.stack([
        _smooth_noise(rng, n_frames, fps, 0.25, config.yaw_deg / 2) + rng.uniform(-0.5, 0.5) * config.yaw_deg,
        _smooth_noise(rng, n_frames, fps, 0.4, config.pitch_deg / 2) + rng.uniform(-0.4, 0.4) * config.pitch_deg,
        _smooth_noise(rng, n_frames, fps, 0.25, config.roll_deg / 2) + rng.uniform(-0.4, 0.4) * config.roll_deg,
        _smooth_noise(rng, n_frames, fps, 0.2, config.txy_m / 2),
        _smooth_noise(rng, n_frames, fps, 0.2, config.txy_m / 2),
        _smooth_noise(rng, n_frames, fps, 0.15, config.tz_m / 2) + rng.uniform(-0.5, 0.5) * config.tz_m,
    ], axis=1)
    lim = np.array([config.yaw_deg, config.pitch_deg, config.roll_deg, config.txy_m, config.txy_m,
                    config.tz_m]) * 1.6
    pose = np.where(lim > 0, lim * np.tanh(pose / np.where(lim > 0, lim, 1.0)), 0.0)  # a range 0: still
    if config.style == "single":  # drawn after the rest: the head moves as a talking clip's would
        e = {k: np.zeros(n_frames) for k in EXPRESSIONS}
        _single_expressions(e, t, dur, rng)
        return np.stack([e[k] for k in EXPRESSIONS], axis=1), pose
    if config.expressive_per_s > 0:  # drawn last: the rest of the trajectory stays as without them
        _expressive_events(e, t, dur, rng, config.expressive_per_s)
        expr = np.stack([e[k] for k in EXPRESSIONS], axis=1)
    return expr, pose
