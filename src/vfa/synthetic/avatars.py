"""Target avatars of other topologies, with the template's expressions transferred as ground truth.

Kinds (:data:`AVATAR_KINDS`):

- ``"remeshed"``: the template face remeshed from scratch (~3k vertices, none of them a landmark):
  jittered samples in a cylindrical unwrapping of the face, Delaunay-triangulated, holes kept;
- ``"dense"``: the same construction with 60k+ vertices;
- ``"stylised"``: a remeshed face pushed through a smooth caricature warp (big eyes and nose,
  wide forehead, small chin, ~1.5x expressions) with a non-skin, painted texture.

Every avatar vertex knows its surface point on the reference head (``ref_tri``, ``ref_bary``), and
its :class:`~vfa.synthetic.expressions.ExpressionRig` carries the reference's fields at those
points, so ``avatar.animate(expr, pose)`` is the ground-truth animation for any trajectory.

>>> av = make_avatar("remeshed")
>>> expr, pose = talking_trajectory(90, seed=5)
>>> gt = av.animate(expr)          # (T, V, 3) float32, head frame, avatar vertex order
>>> av.head.mesh().to_trimesh()    # or av.export("avatar.glb")
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np

from vfa.synthetic.expressions import EXPRESSIONS
from vfa.synthetic.interior import Interior, STRIP_PX, hole_loops
from vfa.synthetic.world import SyntheticHead, template_head

AVATAR_KINDS = ("remeshed", "dense", "stylised")
_DEFAULT_VERTICES = {"remeshed": 3000, "dense": 60000, "stylised": 8000}
_OPEN_POSE = {"jaw_open": 0.7}  # the pose the remesh is sampled in: every hole clearly open


@dataclass
class Avatar:
    """A target avatar: ``head`` (a :class:`SyntheticHead`: mesh, texture, rig, interior),
    ``kind``, and for each face-surface vertex its point on the reference head's face surface
    (``ref_tri (V_face,)`` into ``reference.face_faces``, ``ref_bary (V_face, 3)``)."""

    kind: str
    head: SyntheticHead
    reference: SyntheticHead
    ref_tri: np.ndarray
    ref_bary: np.ndarray

    @property
    def n_vertices(self) -> int:
        return self.head.n_vertices

    def vertices(self, expr=None, pose=None) -> np.ndarray:
        """``(V, 3)`` vertices for one frame (see :meth:`SyntheticHead.vertices`)."""
        return self.head.vertices(expr, pose)

    def animate(self, expr: np.ndarray, pose: np.ndarray | None = None) -> np.ndarray:
        """Ground-truth animation ``(T, V, 3) float32`` for ``expr (T, E)`` and ``pose (T, 6)``."""
        expr = np.asarray(expr, dtype=np.float64)
        if expr.ndim != 2 or expr.shape[1] != len(EXPRESSIONS):
            raise ValueError(f"expr should be (T, {len(EXPRESSIONS)}), got {expr.shape}")
        out = np.empty((len(expr), self.n_vertices, 3), dtype=np.float32)
        for t in range(len(expr)):
            out[t] = self.head.vertices(expr[t], None if pose is None else pose[t])
        return out

    def animate_clip(self, gt, with_pose: bool = False) -> np.ndarray:
        """Ground truth of this avatar driven like a synthetic clip: ``gt`` is the clip's
        ``gt/<clip>.npz`` path (or its loaded arrays); its expression track (and head pose when
        ``with_pose``) animates the avatar. Returns ``(T, V, 3) float32``."""
        import os

        arrays = np.load(gt) if isinstance(gt, (str, os.PathLike)) else gt
        names = [str(n) for n in arrays["expression_names"]]
        if names != list(EXPRESSIONS):
            raise ValueError(f"clip expressions {names} differ from this world's {list(EXPRESSIONS)}")
        pose = np.asarray(arrays["pose"], dtype=np.float64) if with_pose else None
        return self.animate(np.asarray(arrays["expression"], dtype=np.float64), pose)

    def export(self, path) -> None:
        """Write the rest avatar with its texture. ``.obj`` keeps the vertex order exactly (``v``
        lines in avatar order, per-corner ``vt``; ``texture.png`` and an ``.mtl`` beside it), so
        :meth:`animate` results line up with :func:`vfa.geometry.mesh.load_mesh`'s source order.
        Other suffixes (``.glb``, ``.ply``) go through trimesh with vertices split per corner."""
        from pathlib import Path

        from PIL import Image

        path = Path(path)
        h = self.head
        v = h.vertices()
        if path.suffix.lower() == ".obj":
            tex = path.with_name(path.stem + "_texture.png")
            mtl = path.with_suffix(".mtl")
            Image.fromarray(h.texture).save(tex)
            mtl.write_text(f"newmtl avatar\nKd 1 1 1\nmap_Kd {tex.name}\n")
            uv = h.corner_uv.reshape(-1, 2)
            f = h.faces + 1
            t = np.arange(1, 3 * len(h.faces) + 1).reshape(-1, 3)
            lines = [f"mtllib {mtl.name}", "usemtl avatar"]
            lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
            lines += [f"vt {a:.7g} {b:.7g}" for a, b in uv]
            lines += [f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc) in zip(f, t)]
            path.write_text("\n".join(lines) + "\n")
            return
        import trimesh

        tm = trimesh.Trimesh(v[h.faces].reshape(-1, 3), np.arange(3 * len(h.faces)).reshape(-1, 3),
                             process=False)
        tm.visual = trimesh.visual.TextureVisuals(uv=h.corner_uv.reshape(-1, 2),
                                                  image=Image.fromarray(h.texture))
        tm.export(path)


# ---------------------------------------------------------------------- sampling
def _cyl(p: np.ndarray) -> np.ndarray:
    """Cylindrical unwrapping (arc length around the head's y axis, height) ``(N, 2)``."""
    r = 0.09
    return np.stack([r * np.arctan2(p[:, 0], p[:, 2]), p[:, 1]], axis=1)


def _resample_loop(q: np.ndarray, loop: np.ndarray, h: float):
    """Points every ~h along a closed 2-D polyline: (edge index k, t) pairs on ``loop``."""
    pts = q[loop]
    seg = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    total = seg.sum()
    n = max(int(round(total / h)), 6)
    s = (np.arange(n) + 0.5) * total / n  # half a step off the loop vertices (landmarks)
    cum = np.concatenate([[0], np.cumsum(seg)])
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(loop) - 1)
    t = (s - cum[k]) / np.maximum(seg[k], 1e-12)
    return k, t


def _edge_face(faces: np.ndarray) -> dict:
    e = {}
    for fi, f in enumerate(faces.tolist()):
        for j in range(3):
            e[(f[j], f[(j + 1) % 3])] = (fi, j)
    return e


def remesh_face(reference: SyntheticHead, n_vertices: int, seed: int = 0):
    """A new triangulation of ``reference``'s face surface with about ``n_vertices`` vertices.

    Returns ``(faces (F,3), ref_tri (V,), ref_bary (V,3))``: the new mesh's vertices are the
    points ``ref_bary`` on ``reference.face_faces[ref_tri]``.
    """
    from scipy.spatial import Delaunay, cKDTree

    from vfa.geometry.mesh import Mesh
    from vfa.geometry.render import Renderer

    if n_vertices < 200:
        raise ValueError(f"n_vertices must be >= 200, got {n_vertices}")
    rng = np.random.default_rng(seed)
    rf = reference.face_faces
    e = np.zeros(len(EXPRESSIONS))
    for k, val in _OPEN_POSE.items():
        e[EXPRESSIONS.index(k)] = val
    p_open = reference.rig.deform(e)
    q = _cyl(p_open)
    tri_q = q[rf]
    area = 0.5 * np.abs(np.cross(tri_q[:, 1] - tri_q[:, 0], tri_q[:, 2] - tri_q[:, 0])).sum()
    h = np.sqrt(2 * area / (np.sqrt(3) * n_vertices))

    # boundary samples: exact points on boundary edges
    loops = hole_loops(p_open, rf)
    ef = _edge_face(rf)
    b_tri, b_bary, b_q = [], [], []
    for key in ("outer", "mouth", "eye_right", "eye_left"):
        loop = loops[key]
        k, t = _resample_loop(q, loop, h)
        a, b = loop[k], loop[(k + 1) % len(loop)]
        for ai, bi, ti in zip(a, b, t):
            fi, j = ef[(int(ai), int(bi))]
            bary = np.zeros(3)
            bary[j], bary[(j + 1) % 3] = 1 - ti, ti
            b_tri.append(fi)
            b_bary.append(bary)
        b_q.append(q[a] * (1 - t[:, None]) + q[b] * t[:, None])
    b_tri, b_bary, b_q = np.array(b_tri), np.array(b_bary), np.concatenate(b_q)

    # interior samples: jittered hexagonal grid, located on the surface by rays from the axis
    lo, hi = q.min(0), q.max(0)
    ys = np.arange(lo[1], hi[1], h * np.sqrt(3) / 2)
    grid = []
    for r, y in enumerate(ys):
        xs = np.arange(lo[0] + (h / 2) * (r % 2), hi[0], h)
        grid.append(np.stack([xs, np.full_like(xs, y)], 1))
    grid = np.concatenate(grid) + rng.uniform(-0.2, 0.2, (sum(len(g) for g in grid), 2)) * h
    far = cKDTree(b_q).query(grid)[0] > 0.6 * h
    grid = grid[far]
    ren = Renderer(Mesh(vertices=p_open, faces=rf))

    def locate(qq):
        ang = qq[:, 0] / 0.09
        d = np.stack([np.sin(ang), np.zeros_like(ang), np.cos(ang)], 1)
        o = np.stack([np.zeros_like(ang), qq[:, 1], np.zeros_like(ang)], 1)
        tri, bary, _ = ren.cast(o, d)
        return tri, bary

    g_tri, g_bary = locate(grid)
    hit = g_tri >= 0
    grid, g_tri, g_bary = grid[hit], g_tri[hit], g_bary[hit]
    all_q = np.concatenate([b_q, grid])
    all_tri = np.concatenate([b_tri, g_tri])
    all_bary = np.concatenate([b_bary, g_bary])

    dl = Delaunay(all_q)
    faces = dl.simplices.astype(np.int64)
    cen = all_q[faces].mean(1)
    c_tri, _ = locate(cen)
    edge = np.linalg.norm(all_q[faces] - all_q[np.roll(faces, 1, axis=1)], axis=2).max(1)
    qa, qb, qc = (all_q[faces[:, k]] for k in range(3))
    area2 = np.abs(np.cross(qb - qa, qc - qa))
    keep = (c_tri >= 0) & (edge < 2.5 * h) & (area2 > 0.02 * h * h)
    faces = faces[keep]
    # orient consistently: counter-clockwise in the unwrapping, then one global flip so the
    # normals point out of the face like the reference's
    a, b, c = (all_q[faces[:, k]] for k in range(3))
    cw = np.cross(b - a, c - a) < 0
    faces[cw] = faces[cw][:, ::-1]
    p3 = np.einsum("nk,nkd->nd", all_bary, p_open[rf[all_tri]])
    n_new = np.cross(p3[faces[:, 1]] - p3[faces[:, 0]], p3[faces[:, 2]] - p3[faces[:, 0]]).sum(0)
    if n_new[2] < 0:
        faces = faces[:, ::-1].copy()
    faces = _manifold(faces)
    used = np.unique(faces)
    remap = np.full(len(all_q), -1)
    remap[used] = np.arange(len(used))
    return remap[faces], all_tri[used], all_bary[used]


def _manifold(faces: np.ndarray) -> np.ndarray:
    """Drop triangles until every edge has at most 2 faces and no vertex is a bow-tie."""
    import trimesh

    for _ in range(5):
        e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
        _, inv, cnt = np.unique(e, axis=0, return_inverse=True, return_counts=True)
        bad_e = cnt[inv.ravel()].reshape(3, -1).T > 2
        faces = faces[~bad_e.any(1)]
        # drop isolated or dangling pieces: keep the largest connected component
        m = trimesh.Trimesh(np.zeros((faces.max() + 1, 3)), faces, process=False)
        comp = trimesh.graph.connected_components(m.face_adjacency, nodes=np.arange(len(faces)))
        big = max(comp, key=len)
        faces = faces[np.sort(big)]
        # bow-ties: a vertex whose incident faces form more than one fan
        bow = _bowtie_vertices(faces)
        if not len(bow):
            break
        faces = faces[~np.isin(faces, bow).any(1)]
    return faces


def _bowtie_vertices(faces: np.ndarray) -> np.ndarray:
    """Vertices whose incident faces form two or more fans (edge-manifold input).

    A fan of f faces around a vertex uses f edges through it when closed and f + 1 when open,
    so a vertex with (edges - faces) >= 2 has at least two open fans.
    """
    nv = int(faces.max()) + 1
    f_count = np.bincount(faces.ravel(), minlength=nv)
    e = np.unique(np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1), axis=0)
    e_count = np.bincount(e.ravel(), minlength=nv)
    return np.flatnonzero((e_count - f_count >= 2) & (f_count > 0))


# ---------------------------------------------------------------------- stylisation
def caricature_warp(reference: SyntheticHead):
    """A smooth, injective caricature map of head-frame points ``(N,3) -> (N,3)``."""
    eyes = reference.rig.eye_centres.copy()
    rest = reference.rest_face
    nose = rest[1].copy()
    chin = rest[152].copy()
    top = rest[:, 1].max()

    def warp(p):
        p = np.asarray(p, dtype=np.float64)
        out = p.copy()
        for c in eyes:  # big eyes: radial scale about each eye centre with a soft falloff
            d = p - c
            r2 = np.sum(d * d, axis=-1, keepdims=True)
            out += 0.45 * d * np.exp(-r2 / (2 * 0.018**2))
        d = p - nose  # long nose
        out[..., 2] += 0.012 * np.exp(-np.sum(d * d, -1) / (2 * 0.015**2))
        out[..., 1] -= 0.004 * np.exp(-np.sum(d * d, -1) / (2 * 0.015**2))
        # wide forehead, narrow chin
        t = np.clip((p[..., 1] - chin[1]) / (top - chin[1]), 0, 1)
        out[..., 0] *= 0.8 + 0.35 * t
        out[..., 1] *= 1.05
        return out

    return warp


def stylised_texture(hw: tuple[int, int], seed: int = 0) -> np.ndarray:
    """A painted, non-skin texture ``(H, W, 3) uint8``: teal scales with orange stripes."""
    h, w = hw
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    u, v = xx / w, yy / h
    base = np.array([40.0, 150.0, 140.0])
    stripe = np.array([235.0, 130.0, 40.0])
    s = 0.5 + 0.5 * np.sin(2 * np.pi * (v * 9 + 0.8 * np.sin(2 * np.pi * u * 2 + rng.uniform(0, 6))))
    s = np.clip((s - 0.72) / 0.1, 0, 1)[..., None]
    cells = np.abs(np.sin(np.pi * u * 60) * np.sin(np.pi * v * 60))[..., None]
    img = base * (0.8 + 0.25 * cells) * (1 - s) + stripe * s
    return np.clip(img, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------- construction
@functools.lru_cache(maxsize=8)
def make_avatar(kind: str = "remeshed", n_vertices: int | None = None, seed: int = 0,
                photo: str = "astronaut") -> Avatar:
    """Build (cached) a target avatar of ``kind`` (:data:`AVATAR_KINDS`) from ``photo``'s face."""
    if kind not in AVATAR_KINDS:
        raise ValueError(f"kind must be one of {AVATAR_KINDS}, got {kind!r}")
    n = _DEFAULT_VERTICES[kind] if n_vertices is None else int(n_vertices)
    ref = template_head(photo, 10000 if n < 20000 else 52000)
    faces, tri, bary = remesh_face(ref, n, seed=seed)
    rf = ref.face_faces
    rest = np.einsum("nk,nkd->nd", bary, ref.rest_face[rf[tri]])
    ref_uv = _vertex_uv(ref)
    uv = np.einsum("nk,nkd->nd", bary, ref_uv[rf[tri]])
    texture = ref.texture
    warp, scale = None, 1.0
    if kind == "stylised":
        warp = caricature_warp(ref)
        rest = warp(rest)
        scale = 1.5
        texture = texture.copy()
        ph = texture.shape[0] - STRIP_PX
        texture[:ph] = stylised_texture((ph, texture.shape[1]), seed)
    rig = ref.rig.transferred(rf, tri, bary, rest, field_scale=scale, warp=warp)
    loops = hole_loops(rest, faces)
    interior = Interior(rest, faces, texture.shape[:2], loops=loops)
    if kind == "stylised":  # lids slide over the (bigger) eyeballs of the avatar itself
        rig = replace(rig, eye_centres=np.stack([e.centre for e in interior.eyes]))
    head = SyntheticHead(identity=ref.identity, rest_face=rest,
                         faces=np.concatenate([faces, interior.faces]),
                         corner_uv=np.concatenate([uv[faces], interior.corner_uv]),
                         texture=texture, rig=rig, interior=interior, n_face_faces=len(faces))
    return Avatar(kind=kind, head=head, reference=ref, ref_tri=tri, ref_bary=bary)


def _vertex_uv(head: SyntheticHead) -> np.ndarray:
    """Per-vertex UV ``(V_face, 2)`` of a head's face surface (its corner UVs agree per vertex)."""
    uv = np.zeros((head.n_face_vertices, 2))
    ff = head.face_faces
    uv[ff.ravel()] = head.corner_uv[: len(ff)].reshape(-1, 2)
    return uv
