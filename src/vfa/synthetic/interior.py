"""What a camera sees through the face's openings: mouth cavity with teeth, eyeballs in sockets.

Built once from a rest face (any topology with a mouth hole and two eye holes), then evaluated
per frame from the *deformed* face: the mouth cavity and the eye sockets are closed bags whose
rims are the face's own hole vertices (no crack, whatever the expression), so a ray that enters
an opening always hits the cavity, a tooth or an eyeball, never the background. Eyeballs and
upper teeth are rigid with the head, lower teeth follow the jaw.

Colours come from a small atlas strip appended below the face texture
(:func:`atlas_with_strip`): an eye patch (sclera, iris, pupil), a cavity gradient and teeth.
All positions are in the head frame (metres, y up, z out of the face).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vfa.synthetic.template import boundary_loops

STRIP_PX = 128  # height of the atlas strip; patches are STRIP_PX squared
_EYE_PATCH, _CAVITY_PATCH, _TEETH_PATCH = 0, 1, 2
_EYE_THETA_MAX = np.radians(75.0)  # angular radius of the eye patch on the eyeball
_SOCKET_GAP_M = 0.0015
_CAVITY_DEPTH_M = np.array([0.003, 0.009, 0.02, 0.034, 0.045])
_CAVITY_SCALE_X = np.array([1.0, 1.02, 0.95, 0.75, 0.35])
_CAVITY_SCALE_Y = np.array([1.0, 1.1, 1.2, 1.0, 0.5])
_CAVITY_EXTRA_Y = np.array([0.0015, 0.006, 0.011, 0.01, 0.005])


def hole_loops(vertices: np.ndarray, faces: np.ndarray) -> dict[str, np.ndarray]:
    """Ordered boundary loops of a face mask in the head frame: ``outer``, ``mouth``,
    ``eye_right`` (image left, x < 0), ``eye_left``. Raises ValueError without 3 holes."""
    loops = sorted(boundary_loops(np.asarray(faces)), key=len, reverse=True)
    v = np.asarray(vertices)
    if len(loops) < 4:
        raise ValueError(f"a face needs an outer boundary and 3 holes, found {len(loops)} loops")
    outer = max(loops, key=lambda l: np.ptp(v[l, 0]))
    holes = [l for l in loops if l is not outer]
    # the three widest holes: mouth (lowest) and the eyes
    holes = sorted(holes, key=lambda l: np.ptp(v[l, 0]), reverse=True)[:3]
    holes = sorted(holes, key=lambda l: v[l, 1].mean())
    mouth, eyes = holes[0], sorted(holes[1:], key=lambda l: v[l, 0].mean())
    return {"outer": outer, "mouth": mouth, "eye_right": eyes[0], "eye_left": eyes[1]}


def split_loop(vertices: np.ndarray, faces: np.ndarray, loop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a hole ``loop`` at its leftmost and rightmost vertices into ``(upper, lower)``
    halves (each ordered from one corner to the other, corners included).

    Which half is upper is decided on the surface, not by the loop's own heights (closed lips
    overlap): the half whose geodesic neighbourhood (within 8 mm) lies higher is the upper one.
    """
    from vfa.geometry.geodesic import edge_distance_from

    v = np.asarray(vertices)
    loop = np.asarray(loop)
    m = len(loop)
    i0, i1 = int(np.argmin(v[loop, 0])), int(np.argmax(v[loop, 0]))
    seg_a = loop[[(i0 + k) % m for k in range((i1 - i0) % m + 1)]]
    seg_b = loop[[(i1 + k) % m for k in range((i0 - i1) % m + 1)]]
    da = edge_distance_from(v, faces, seg_a[1:-1])
    db = edge_distance_from(v, faces, seg_b[1:-1])
    ra = (da < 0.008) & (da < db)
    rb = (db < 0.008) & (db < da)
    if v[ra, 1].mean() >= v[rb, 1].mean():
        return seg_a, seg_b
    return seg_b, seg_a


def atlas_with_strip(texture: np.ndarray, iris_rgb=(90, 60, 40), seed: int = 0) -> np.ndarray:
    """``texture (H, W, 3)`` with a :data:`STRIP_PX` strip of interior patches appended below.

    Returns ``(H + STRIP_PX, max(W, 3 * STRIP_PX), 3) uint8``.
    """
    h, w = texture.shape[:2]
    s = STRIP_PX
    out = np.zeros((h + s, max(w, 3 * s), 3), dtype=np.uint8)
    out[:h, :w] = texture
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float64)
    rng = np.random.default_rng(seed)
    # eye patch: radius in the patch is proportional to the angle from the gaze axis
    r = np.hypot(xx - s / 2 + 0.5, yy - s / 2 + 0.5) / (s / 2)
    ang = np.arctan2(yy - s / 2, xx - s / 2)
    iris_t = np.radians(27.0) / _EYE_THETA_MAX
    pupil_t = np.radians(11.0) / _EYE_THETA_MAX
    sclera = np.array([232.0, 226.0, 220.0]) * (1 - 0.18 * np.clip(r - 0.5, 0, 1))[..., None]
    sclera[..., 1:] *= (1 - 0.08 * np.clip(r - 0.6, 0, 1))[..., None]
    iris = np.asarray(iris_rgb, dtype=np.float64) * (0.75 + 0.35 * (r / iris_t))[..., None]
    iris *= (1 + 0.12 * np.sin(ang * 23 + rng.uniform(0, 6)))[..., None]
    eye = np.where((r < iris_t)[..., None], iris, sclera)
    eye = np.where((r < pupil_t)[..., None], np.array([12.0, 10.0, 10.0]), eye)
    ring = np.exp(-(((r - iris_t) / 0.02) ** 2))[..., None]
    eye = eye * (1 - 0.5 * ring)
    out[h:, 0:s] = np.clip(eye, 0, 255).astype(np.uint8)
    # cavity patch: x = depth into the mouth (0 at the lips), y = side (0 top .. 1 bottom)
    t, side = xx / (s - 1), yy / (s - 1)
    lip = np.array([120.0, 45.0, 50.0])
    deep = np.array([14.0, 5.0, 6.0])
    tongue = np.array([150.0, 70.0, 75.0]) * np.exp(-(((t - 0.45) / 0.3) ** 2))[..., None]
    cav = lip * np.exp(-t * 4)[..., None] + deep * (1 - np.exp(-t * 4))[..., None]
    cav = cav + tongue * np.clip((side - 0.6) / 0.4, 0, 1)[..., None] * 0.6
    out[h:, s:2 * s] = np.clip(cav, 0, 255).astype(np.uint8)
    # teeth patch: x along the arch, y from gum (0) to edge (1); 12 teeth with dark gaps
    u = xx / (s - 1)
    tooth_phase = np.abs(np.sin(np.pi * 8 * u))
    gap = np.clip(tooth_phase * 10, 0, 1)
    enamel = np.array([225.0, 218.0, 200.0]) * (0.8 + 0.2 * gap)[..., None]
    gum = np.array([170.0, 80.0, 85.0])
    g = np.clip((0.22 - yy / (s - 1)) / 0.08, 0, 1)[..., None]
    teeth = enamel * (1 - g) + gum * g
    teeth *= (0.75 + 0.25 * gap)[..., None]
    out[h:, 2 * s:3 * s] = np.clip(teeth, 0, 255).astype(np.uint8)
    return out


def _patch_uv(patch: int, x01: np.ndarray, y01: np.ndarray, atlas_hw: tuple[int, int]) -> np.ndarray:
    """Atlas UV (glTF convention: v up) of points ``(x01, y01)`` in [0,1]^2 of a strip patch."""
    h, w = atlas_hw
    s = STRIP_PX
    px = patch * s + 0.5 + np.clip(x01, 0, 1) * (s - 1)
    py = (h - s) + 0.5 + np.clip(y01, 0, 1) * (s - 1)
    return np.stack([px / w, 1.0 - py / h], axis=-1)


def _sphere(n_lat: int, n_lon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit UV sphere around +z: vertices ``(V,3)``, faces, polar angle per vertex."""
    th = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    v = np.concatenate([[[0, 0, 1.0]], v, [[0, 0, -1.0]]])
    faces = []
    top, bot = 0, len(v) - 1
    idx = lambda i, j: 1 + i * n_lon + (j % n_lon)  # noqa: E731
    for j in range(n_lon):
        faces.append((top, idx(0, j), idx(0, j + 1)))
        faces.append((bot, idx(n_lat - 2, j + 1), idx(n_lat - 2, j)))
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a, b, c, d = idx(i, j), idx(i, j + 1), idx(i + 1, j), idx(i + 1, j + 1)
            faces += [(a, c, b), (b, c, d)]
    theta = np.arccos(np.clip(v[:, 2], -1, 1))
    return v, np.array(faces, dtype=np.int64), theta


def _frame_from_axis(axis: np.ndarray) -> np.ndarray:
    """Rotation (3,3) whose third column is ``axis`` (columns: e1, e2, axis), e1 ~ head x."""
    a = axis / np.linalg.norm(axis)
    e1 = np.array([1.0, 0.0, 0.0]) - a[0] * a
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    return np.stack([e1, e2, a], axis=1)


@dataclass
class _Eye:
    centre: np.ndarray
    radius: float
    loop: np.ndarray
    gaze: np.ndarray


class Interior:
    """Mouth cavity, teeth and eyeballs for one rest face.

    ``Interior(rest_vertices (V,3), faces (F,3), iris_centres (2,3) | None, atlas_hw (H,W))``.
    The interior adds ``n_vertices`` vertices after the face's V; ``faces`` index the
    concatenation ``[face vertices; interior vertices]``; ``corner_uv (F_int, 3, 2)`` point into
    the atlas strip. ``vertices(face_vertices, jaw)`` gives the interior vertices of a frame.
    """

    def __init__(self, rest_vertices: np.ndarray, faces: np.ndarray, atlas_hw: tuple[int, int],
                 iris_centres: np.ndarray | None = None, loops: dict | None = None,
                 teeth: bool = True, eye_resolution: tuple[int, int] = (18, 32)):
        rest = np.asarray(rest_vertices, dtype=np.float64)
        self.n_face_vertices = len(rest)
        self.atlas_hw = atlas_hw
        loops = hole_loops(rest, faces) if loops is None else loops
        self.mouth = np.asarray(loops["mouth"])
        self._lips = split_loop(rest, faces, self.mouth)
        parts_f, parts_uv = [], []
        self._builders = []
        offset = [self.n_face_vertices]

        def add(n_new, f, uv, builder):
            parts_f.append(np.asarray(f, dtype=np.int64))
            parts_uv.append(uv)
            self._builders.append((offset[0], n_new, builder))
            offset[0] += n_new

        # --- eyes: eyeball spheres + socket bags
        unit, sf, stheta = _sphere(*eye_resolution)
        self.eyes = []
        for key, k in (("eye_right", 0), ("eye_left", 1)):
            loop = np.asarray(loops[key])
            eye = self._fit_eye(rest, loop, None if iris_centres is None else iris_centres[k])
            self.eyes.append(eye)
            rot = _frame_from_axis(eye.gaze)
            ball = eye.centre + eye.radius * unit @ rot.T
            x01 = 0.5 + 0.5 * (stheta / _EYE_THETA_MAX) * (unit[:, 0] / np.maximum(np.sin(stheta), 1e-9))
            y01 = 0.5 - 0.5 * (stheta / _EYE_THETA_MAX) * (unit[:, 1] / np.maximum(np.sin(stheta), 1e-9))
            x01 = np.where(stheta > _EYE_THETA_MAX, 0.5 + 0.49 * np.cos(np.arctan2(unit[:, 1], unit[:, 0])), x01)
            y01 = np.where(stheta > _EYE_THETA_MAX, 0.5 - 0.49 * np.sin(np.arctan2(unit[:, 1], unit[:, 0])), y01)
            vuv = _patch_uv(_EYE_PATCH, x01, y01, atlas_hw)
            base = offset[0]
            add(len(ball), sf + base, vuv[sf], (lambda fv, jaw, b=ball: b))
            sock_f, sock_uv, n_sock, build = self._socket(eye, loop, offset[0])
            add(n_sock, sock_f, sock_uv, build)

        # --- mouth cavity bag
        cav_f, cav_uv, n_cav, build = self._cavity(rest, self.mouth, offset[0])
        add(n_cav, cav_f, cav_uv, build)
        # --- teeth
        if teeth:
            for upper in (True, False):
                tf, tuv, n_t, build = self._teeth(rest, self.mouth, offset[0], upper)
                add(n_t, tf, tuv, build)
        self.n_vertices = offset[0] - self.n_face_vertices
        self.faces = np.concatenate(parts_f)
        self.corner_uv = np.concatenate(parts_uv)

    # ------------------------------------------------------------------ evaluation
    def vertices(self, face_vertices: np.ndarray, jaw: np.ndarray | None = None) -> np.ndarray:
        """Interior vertices ``(n_vertices, 3)`` for deformed ``face_vertices (V, 3)`` (head frame,
        before the rigid head pose) and the jaw's rigid transform ``jaw (4, 4)`` (None = rest)."""
        fv = np.asarray(face_vertices, dtype=np.float64)
        jaw = np.eye(4) if jaw is None else np.asarray(jaw, dtype=np.float64)
        out = np.empty((self.n_vertices, 3))
        for start, n, builder in self._builders:
            out[start - self.n_face_vertices:start - self.n_face_vertices + n] = builder(fv, jaw)
        return out

    # ------------------------------------------------------------------ parts
    @staticmethod
    def _fit_eye(rest: np.ndarray, loop: np.ndarray, iris: np.ndarray | None) -> _Eye:
        p = rest[loop]
        c = p.mean(0)
        gaze = np.array([0.0, 0.0, 1.0])
        if iris is not None:  # centre the ball behind the photo's iris
            c = np.array([iris[0], iris[1], c[2]])
        d_xy = np.linalg.norm((p - c)[:, :2], axis=1)
        radius = float(d_xy.max() * 0.92 + 0.0025)
        # place the centre so every lid vertex lies at least 0.5 mm outside the ball
        need = (radius + 0.0005) ** 2 - d_xy**2
        cz = np.min(p[:, 2] - np.sqrt(np.clip(need, 0, None)))
        centre = np.array([c[0], c[1], cz])
        return _Eye(centre=centre, radius=radius, loop=loop, gaze=gaze)

    def _socket(self, eye: _Eye, loop: np.ndarray, base: int):
        """A bag from the lid loop around the back of the eyeball (radius + gap)."""
        m = len(loop)
        n_rings = 6
        rad = eye.radius + _SOCKET_GAP_M
        n = eye.gaze
        idx = lambda j, i: base + j * m + (i % m)  # noqa: E731  ring j = 0..n_rings-1
        cap = base + n_rings * m
        f = []
        for i in range(m):
            a, b = loop[i], loop[(i + 1) % m]
            f += [(a, idx(0, i + 1), b), (a, idx(0, i), idx(0, i + 1))]
            for j in range(n_rings - 1):
                f += [(idx(j, i), idx(j + 1, i + 1), idx(j, i + 1)),
                      (idx(j, i), idx(j + 1, i), idx(j + 1, i + 1))]
            f.append((idx(n_rings - 1, i), cap, idx(n_rings - 1, i + 1)))
        f = np.array(f, dtype=np.int64)
        uv_dark = _patch_uv(_CAVITY_PATCH, np.array(0.55), np.array(0.2), self.atlas_hw)
        uv = np.broadcast_to(uv_dark, f.shape + (2,)).copy()
        alphas = np.linspace(0, 1, n_rings + 1)[1:]

        def build(fv, jaw, loop=loop, eye=eye):
            d = fv[loop] - eye.centre
            dn = d / np.linalg.norm(d, axis=1, keepdims=True)
            th = np.arccos(np.clip(dn @ n, -1, 1))
            e = dn - (dn @ n)[:, None] * n
            e /= np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)
            th_j = th[None, :] + (np.pi * 0.97 - th[None, :]) * alphas[:, None]  # (J, m)
            ring = eye.centre + rad * (np.cos(th_j)[..., None] * n + np.sin(th_j)[..., None] * e[None])
            return np.concatenate([ring.reshape(-1, 3), [eye.centre - n * rad]])

        return f, uv, n_rings * m + 1, build

    def _cavity(self, rest: np.ndarray, loop: np.ndarray, base: int):
        m = len(loop)
        # side: +1 on the upper lip .. -1 on the lower lip, 0 at the corners
        upper, lower = self._lips
        side = np.zeros(m)
        pos = {int(q): k for k, q in enumerate(loop)}
        for seg, sgn in ((upper, 1.0), (lower, -1.0)):
            s = np.sin(np.linspace(0, np.pi, len(seg)))
            for q, val in zip(seg, s):
                side[pos[int(q)]] = sgn * val if abs(sgn * val) > abs(side[pos[int(q)]]) else side[pos[int(q)]]
        n_rings = len(_CAVITY_DEPTH_M)
        idx = lambda j, i: base + j * m + (i % m)  # noqa: E731
        cap = base + n_rings * m
        f, uvs = [], []
        y01 = 0.5 - 0.5 * side
        tj = np.concatenate([[0.0], _CAVITY_DEPTH_M / _CAVITY_DEPTH_M[-1], [1.0]])
        for i in range(m):
            a, b = loop[i], loop[(i + 1) % m]
            i1 = (i + 1) % m
            f += [(a, idx(0, i + 1), b), (a, idx(0, i), idx(0, i + 1))]
            uvs += [((0, i), (1, i1), (0, i1)), ((0, i), (1, i), (1, i1))]
            for j in range(n_rings - 1):
                f += [(idx(j, i), idx(j + 1, i + 1), idx(j, i + 1)),
                      (idx(j, i), idx(j + 1, i), idx(j + 1, i + 1))]
                uvs += [((j + 1, i), (j + 2, i1), (j + 1, i1)), ((j + 1, i), (j + 2, i), (j + 2, i1))]
            f.append((idx(n_rings - 1, i), cap, idx(n_rings - 1, i + 1)))
            uvs.append(((n_rings, i), (n_rings + 1, i), (n_rings, i1)))
        uvs = np.array(uvs)  # (F, 3, 2): (ring, loop index)
        uv = _patch_uv(_CAVITY_PATCH, tj[uvs[..., 0]], y01[uvs[..., 1]], self.atlas_hw)
        f = np.array(f, dtype=np.int64)

        def build(fv, jaw, loop=loop, side=side):
            q = fv[loop]
            centre = q.mean(0)
            rel = q - centre
            ring = (centre[None, None, :]
                    + rel[None] * np.stack([_CAVITY_SCALE_X[:, None] * np.ones(m),
                                            _CAVITY_SCALE_Y[:, None] * np.ones(m),
                                            np.ones((n_rings, m))], -1))
            ring[..., 1] += _CAVITY_EXTRA_Y[:, None] * side[None]
            ring[..., 2] -= _CAVITY_DEPTH_M[:, None]
            back = centre - np.array([0.0, 0.0, _CAVITY_DEPTH_M[-1] + 0.006])
            return np.concatenate([ring.reshape(-1, 3), [back]])

        return f, uv, n_rings * m + 1, build

    def _teeth(self, rest: np.ndarray, loop: np.ndarray, base: int, upper: bool):
        arcs = [rest[seg][np.argsort(rest[seg][:, 0])] for seg in self._lips[::-1]]  # lower, upper
        arc = arcs[1] if upper else arcs[0]
        width = arc[-1, 0] - arc[0, 0]
        n_cols = 25
        xs = np.linspace(arc[0, 0] + 0.2 * width, arc[-1, 0] - 0.2 * width, n_cols)
        up_y = np.interp(xs, arcs[1][:, 0], arcs[1][:, 1])
        lo_y = np.interp(xs, arcs[0][:, 0], arcs[0][:, 1])
        lip_z = np.interp(xs, arc[:, 0], arc[:, 2])
        mid_y = 0.5 * (up_y + lo_y)
        xn = (xs - xs.mean()) / (0.5 * (xs[-1] - xs[0]))
        z = lip_z - 0.004 - 0.006 * xn**2 - (0.0 if upper else 0.0015)  # the arch curves back
        if upper:
            top, bottom = up_y + 0.006, np.minimum(mid_y, up_y - 0.0025)
        else:
            top, bottom = np.maximum(mid_y, lo_y + 0.0015), lo_y - 0.006
        rows = np.stack([np.stack([xs, top, z], -1), np.stack([xs, bottom, z + 0.0005], -1)])  # (2, n, 3)
        verts = rows.reshape(-1, 3)
        f, uvs = [], []
        for i in range(n_cols - 1):
            a, b, c, d = i, i + 1, n_cols + i, n_cols + i + 1
            f += [(a, c, b), (b, c, d)]
            uvs += [(a, c, b), (b, c, d)]
        f = np.array(f, dtype=np.int64) + base
        uvs = np.array(uvs)
        col = (uvs % n_cols) / (n_cols - 1)
        row = uvs // n_cols
        edge = row if upper else 1 - row  # 0 = gum side
        uv = _patch_uv(_TEETH_PATCH, col, 0.05 + 0.95 * edge, self.atlas_hw)

        if upper:
            def build(fv, jaw, v=verts):
                return v
        else:
            def build(fv, jaw, v=verts):
                return v @ jaw[:3, :3].T + jaw[:3, 3]
        return f, uv, len(verts), build
