"""Mesh loading and cleaning that never loses the user's vertex order.

``load_mesh`` reads OBJ, PLY, GLB/GLTF, STL and OFF through trimesh, then cleans: quads are
triangulated, vertices at the same position are merged, degenerate faces (repeated indices or
zero area) and unreferenced vertices are dropped. Texture coordinates are kept per face corner
(``corner_uv (F,3,2)``) so merging vertices along UV seams loses nothing.

The user's vertices ("source" vertices: the ``v`` lines of an OBJ, the vertex list of a PLY/OFF,
the accessors of a glTF in node order, the corners of an STL) are remembered with
``source_index``: for each source vertex, the index of the cleaned vertex it became (-1 if it was
dropped). :meth:`Mesh.to_source_order` turns any ``(..., V, 3)`` result back into the user's order,
which point caches and morph targets rely on.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from vfa.errors import InputError

SUPPORTED_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")


@dataclass
class Mesh:
    """A cleaned triangle mesh.

    Attributes:
        vertices: ``(V, 3)`` float64 positions.
        faces: ``(F, 3)`` int64 vertex indices, counter-clockwise seen from outside.
        corner_uv: ``(F, 3, 2)`` float64 texture coordinates per face corner, or None.
        texture: ``(H, W, 3)`` uint8 RGB texture image, or None.
        vertex_colors: ``(V, 3)`` uint8 RGB, or None.
        source_index: ``(V_src,)`` int64, cleaned index of each user vertex (-1 = dropped).
        source_vertices: ``(V_src, 3)`` float64, the user's vertices as loaded.
        path: the file it came from, if any.
    """

    vertices: np.ndarray
    faces: np.ndarray
    corner_uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    source_index: np.ndarray | None = None
    source_vertices: np.ndarray | None = None
    path: str | None = None
    _labels: np.ndarray | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        if self.source_index is None:
            self.source_index = np.arange(len(self.vertices), dtype=np.int64)
        if self.source_vertices is None:
            self.source_vertices = np.asarray(self.vertices, dtype=np.float64).copy()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_arrays(
        cls,
        vertices,
        faces,
        corner_uv=None,
        texture=None,
        vertex_colors=None,
        path: str | None = None,
        merge_tol: float | None = None,
    ) -> "Mesh":
        """Validate and clean raw arrays (same cleaning as :func:`load_mesh`).

        ``faces`` may be ``(F, 3)`` triangles or ``(F, 4)`` quads (split along 0-2).
        ``corner_uv`` is ``(F, 3|4, 2)`` per corner or ``(V, 2)`` per vertex.
        Raises :class:`InputError` (naming ``path``) for unusable input.
        """
        V = np.asarray(vertices, dtype=np.float64)
        F = np.asarray(faces)
        if V.ndim != 2 or V.shape[1] != 3:
            raise InputError(f"vertices should be a (V, 3) array, got shape {V.shape}", path)
        if len(V) == 0:
            raise InputError("the mesh is empty (no vertices)", path)
        if F.size == 0:
            raise InputError("the mesh has no faces (a point cloud?): a surface mesh is needed", path)
        if F.ndim != 2 or F.shape[1] not in (3, 4):
            raise InputError(f"faces should be an (F, 3) or (F, 4) array, got shape {F.shape}", path)
        if not np.issubdtype(F.dtype, np.integer):
            if not np.all(np.isfinite(F)) or np.any(F != np.round(F)):
                raise InputError("face indices are not integers", path)
        F = F.astype(np.int64)
        if not np.all(np.isfinite(V)):
            bad = int((~np.isfinite(V)).any(axis=1).sum())
            raise InputError(f"{bad} vertices have NaN or infinite coordinates", path)
        if F.min() < 0 or F.max() >= len(V):
            raise InputError(
                f"face indices out of range: found {F.min()}..{F.max()} for {len(V)} vertices", path
            )
        uv = None if corner_uv is None else np.asarray(corner_uv, dtype=np.float64)
        if uv is not None:
            if uv.ndim == 2 and uv.shape == (len(V), 2):
                uv = uv[F]
            elif uv.shape != F.shape + (2,):
                raise InputError(f"texture coordinates have shape {uv.shape}, expected (V, 2)", path)
        vc = None if vertex_colors is None else np.asarray(vertex_colors)
        if vc is not None:
            if vc.shape[0] != len(V) or vc.ndim != 2 or vc.shape[1] not in (3, 4):
                raise InputError(f"vertex colors have shape {vc.shape}, expected (V, 3)", path)
            if vc.dtype != np.uint8:
                vc = np.clip(vc * (255.0 if vc.max() <= 1.0 else 1.0), 0, 255).round()
            vc = vc[:, :3].astype(np.uint8)
        if texture is not None:
            texture = np.asarray(texture)
            if texture.ndim == 2:
                texture = np.repeat(texture[..., None], 3, axis=2)
            texture = np.ascontiguousarray(texture[..., :3]).astype(np.uint8)
        if F.shape[1] == 4:  # quads -> two triangles each
            F = np.concatenate([F[:, [0, 1, 2]], F[:, [0, 2, 3]]])
            if uv is not None:
                uv = np.concatenate([uv[:, [0, 1, 2]], uv[:, [0, 2, 3]]])
        return _clean(V, F, uv, texture, vc, path, merge_tol)

    # ------------------------------------------------------------------ derived
    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def component_labels(self) -> np.ndarray:
        """``(V,)`` int64 connected-component label of each vertex (0 = largest component)."""
        if self._labels is None:
            self._labels = connected_components(len(self.vertices), self.faces)
        return self._labels

    @property
    def n_components(self) -> int:
        return int(self.component_labels.max()) + 1

    @property
    def scale(self) -> float:
        """Diagonal of the bounding box (mesh units)."""
        return float(np.linalg.norm(self.vertices.max(axis=0) - self.vertices.min(axis=0)))

    def face_normals(self) -> np.ndarray:
        """``(F, 3)`` unit face normals."""
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def vertex_normals(self, vertices: np.ndarray | None = None) -> np.ndarray:
        """``(V, 3)`` unit area-weighted vertex normals (of ``vertices`` if given)."""
        V = self.vertices if vertices is None else vertices
        tri = V[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        vn = np.zeros_like(V)
        for k in range(3):
            np.add.at(vn, self.faces[:, k], n)
        return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)

    def with_vertices(self, vertices) -> "Mesh":
        """The same mesh (faces, UVs, texture, source map) with new positions ``(V, 3)``."""
        vertices = np.asarray(vertices, dtype=np.float64)
        if vertices.shape != self.vertices.shape:
            raise ValueError(f"expected vertices of shape {self.vertices.shape}, got {vertices.shape}")
        return replace(self, vertices=vertices, _labels=self._labels)

    def untextured(self) -> "Mesh":
        """The same geometry without texture or vertex colors (renders in plain grey)."""
        return replace(self, texture=None, corner_uv=None, vertex_colors=None, _labels=self._labels)

    def to_source_order(self, positions):
        """Cleaned-order positions ``(..., V, 3)`` -> the user's order ``(..., V_src, 3)``.

        Source vertices that cleaning dropped (unreferenced) keep their loaded position.
        """
        positions = np.asarray(positions)
        idx = self.source_index
        out = positions[..., np.maximum(idx, 0), :].copy()
        dropped = idx < 0
        if dropped.any():
            out[..., dropped, :] = self.source_vertices[dropped].astype(out.dtype)
        return out

    def to_trimesh(self, vertices=None):
        """A ``trimesh.Trimesh`` (no processing) of this mesh, or of ``vertices`` on its faces."""
        import trimesh

        V = self.vertices if vertices is None else vertices
        return trimesh.Trimesh(V, self.faces, vertex_colors=self.vertex_colors, process=False)


# ---------------------------------------------------------------------- helpers
def connected_components(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """``(V,)`` component label per vertex, labels sorted by decreasing component size."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as cc

    f = np.asarray(faces, dtype=np.int64)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    A = coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n_vertices,) * 2)
    _, labels = cc(A, directed=False)
    sizes = np.bincount(labels)
    order = np.argsort(-sizes, kind="stable")
    remap = np.empty_like(order)
    remap[order] = np.arange(len(order))
    return remap[labels].astype(np.int64)


def _merge_groups(V: np.ndarray, tol: float) -> np.ndarray:
    """Label vertices so that points closer than ``tol`` share a label (transitively).

    Exact duplicates are grouped with ``np.unique``; ``tol > 0`` additionally joins near
    duplicates through a KD-tree, robust to rounding-grid boundaries.
    """
    _, inverse = np.unique(V, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    if tol <= 0:
        return inverse
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components as cc
    from scipy.spatial import cKDTree

    pairs = cKDTree(V).query_pairs(tol, output_type="ndarray")
    if len(pairs) == 0:
        return inverse
    n = int(inverse.max()) + 1
    A = coo_matrix((np.ones(len(pairs)), (inverse[pairs[:, 0]], inverse[pairs[:, 1]])), shape=(n, n))
    _, lab = cc(A, directed=False)
    return lab[inverse]


def _clean(V, F, uv, texture, vc, path, merge_tol):
    n_src = len(V)
    tol = 1e-9 * max(float(np.linalg.norm(V.max(axis=0) - V.min(axis=0))), 1e-12)
    tol = tol if merge_tol is None else merge_tol
    group = _merge_groups(V, tol)
    n_groups = int(group.max()) + 1
    # first source vertex of each group gives its position (merges are within tol anyway)
    first = np.full(n_groups, n_src, dtype=np.int64)
    np.minimum.at(first, group, np.arange(n_src))
    # number groups by first appearance, so cleaning keeps the user's order where it can
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(n_groups)
    group, first = rank[group], first[order]
    Vm = V[first]
    vcm = None
    if vc is not None:
        acc = np.zeros((n_groups, 3))
        np.add.at(acc, group, vc.astype(np.float64))
        vcm = np.round(acc / np.bincount(group, minlength=n_groups)[:, None]).astype(np.uint8)
    Fm = group[F]
    # degenerate faces: repeated index or zero area
    rep = (Fm[:, 0] == Fm[:, 1]) | (Fm[:, 1] == Fm[:, 2]) | (Fm[:, 0] == Fm[:, 2])
    tri = Vm[Fm]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    scale = max(float(np.abs(Vm).max()), 1e-300)
    keep = ~rep & (area2 > 1e-14 * scale**2)
    if not keep.any():
        raise InputError("all faces are degenerate (zero area): nothing to render", path)
    Fm = Fm[keep]
    uv = None if uv is None else uv[keep]
    used = np.zeros(n_groups, dtype=bool)
    used[Fm.ravel()] = True
    new_index = np.full(n_groups, -1, dtype=np.int64)
    new_index[used] = np.arange(int(used.sum()))
    mesh = Mesh(
        vertices=Vm[used],
        faces=new_index[Fm],
        corner_uv=uv,
        texture=texture if uv is not None else None,
        vertex_colors=None if vcm is None else vcm[used],
        source_index=new_index[group],
        source_vertices=V.copy(),
        path=path,
    )
    return mesh


# ---------------------------------------------------------------------- loading
_TEXT_SUFFIXES = (".obj", ".off", ".mtl")


def text_as_utf8(data: bytes) -> tuple[bytes, str]:
    """``(utf-8 bytes, the encoding they were read as)`` of a text file's bytes in any common
    encoding: UTF-8 (with or without a BOM), UTF-16 with a BOM, else Windows-1252 where it
    decodes, else Latin-1 (which decodes any byte). Mesh text is ASCII apart from comments and
    names, so the fallback can only change how a comment reads, never a number."""
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        return data.decode("utf-16").encode("utf-8"), "utf-16"
    if data.startswith(b"\xef\xbb\xbf"):
        return data[3:], "utf-8-sig"
    try:
        data.decode("utf-8")
        return data, "utf-8"
    except UnicodeDecodeError:
        pass
    for enc in ("cp1252", "latin-1"):
        try:
            return data.decode(enc).encode("utf-8"), enc
        except UnicodeDecodeError:
            continue
    raise AssertionError("latin-1 decodes any byte string")  # pragma: no cover


def _load_text_mesh(trimesh, path: Path, suffix: str):
    """``trimesh.load`` of an OBJ/OFF whose bytes are not plain UTF-8, handed over as UTF-8 text
    (trimesh would otherwise guess with charset_normalizer, which is not installed); its
    material files are read the same way."""
    import io

    from trimesh.resolvers import FilePathResolver

    class _Utf8Resolver(FilePathResolver):
        def get(self, name):
            data = super().get(name)
            if isinstance(data, bytes) and str(name).lower().endswith(_TEXT_SUFFIXES):
                data = text_as_utf8(data)[0]
            return data

    data, _ = text_as_utf8(path.read_bytes())
    return trimesh.load(io.BytesIO(data), file_type=suffix[1:], process=False,
                        maintain_order=suffix != ".obj", resolver=_Utf8Resolver(str(path)))


def _obj_source_vertices(path: Path) -> np.ndarray | None:
    """The ``v`` lines of an OBJ in file order (trimesh may split them along UV seams)."""
    rows = []
    for line in text_as_utf8(path.read_bytes())[0].splitlines():
        if line.startswith(b"v ") or line.startswith(b"v\t"):
            rows.append(line.split()[1:4])
    if not rows:
        return None
    try:
        return np.array(rows, dtype=np.float64)
    except ValueError:
        return None


def _texture_of(visual) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """(per-vertex uv, texture image, vertex colors) of a trimesh visual."""
    uv = tex = vc = None
    kind = getattr(visual, "kind", None)
    if kind == "texture":
        uv = getattr(visual, "uv", None)
        mat = getattr(visual, "material", None)
        img = None
        if mat is not None:
            img = getattr(mat, "image", None)
            if img is None:
                img = getattr(mat, "baseColorTexture", None)
        if img is not None:
            tex = np.asarray(img.convert("RGB"))
        elif mat is not None:
            color = getattr(mat, "main_color", None)
            if color is not None and uv is not None:
                vc = np.tile(np.asarray(color)[:3], (len(uv), 1)).astype(np.uint8)
    elif kind == "vertex":
        vc = np.asarray(visual.vertex_colors)[:, :3]
    elif kind == "face":
        pass
    return uv, tex, vc


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Load and clean a mesh file (OBJ, PLY, GLB/GLTF, STL, OFF).

    Raises :class:`InputError` naming the file for a missing file, an unknown format, a file that
    is not a mesh (or a point cloud), an empty mesh, NaN/inf coordinates or bad face indices.
    A multi-mesh scene (GLB) is flattened with its node transforms; a single texture is kept when
    all parts share it, otherwise vertex colors are baked from each part's base color.
    """
    import trimesh

    path = Path(path)
    if not path.exists():
        raise InputError("no such file", path)
    if path.is_dir():
        raise InputError("is a directory, expected a mesh file", path)
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise InputError(
            f"unsupported mesh format '{suffix or '(none)'}' (expected one of "
            f"{', '.join(SUPPORTED_SUFFIXES)})",
            path,
        )
    if path.stat().st_size == 0:
        raise InputError("the file is empty", path)
    try:
        # OBJ: let trimesh split vertices per (v, vt) pair so per-corner UVs survive; the file's
        # own `v` order is recovered below (_obj_source_vertices)
        if suffix in _TEXT_SUFFIXES and text_as_utf8(path.read_bytes())[1] != "utf-8":
            loaded = _load_text_mesh(trimesh, path, suffix)  # comments in Latin-1, a BOM, UTF-16
        else:
            loaded = trimesh.load(str(path), process=False, maintain_order=suffix != ".obj")
    except Exception as err:  # trimesh raises many kinds on garbage input
        msg = str(err).splitlines()[0] if str(err) else type(err).__name__
        if isinstance(err, IndexError) or "index" in msg.lower() and "range" in msg.lower():
            raise InputError(f"face indices out of range ({msg})", path) from None
        raise InputError(f"not a readable {suffix[1:].upper()} mesh ({msg})", path) from None

    parts: list = []
    if isinstance(loaded, trimesh.Scene):
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            geom = loaded.geometry[geom_name]
            if isinstance(geom, trimesh.Trimesh):
                g = geom.copy()
                g.apply_transform(transform)
                parts.append(g)
            elif isinstance(geom, trimesh.PointCloud):
                raise InputError("contains a point cloud, not a surface mesh", path)
    elif isinstance(loaded, trimesh.Trimesh):
        parts = [loaded]
    elif isinstance(loaded, trimesh.PointCloud):
        raise InputError("is a point cloud (no faces): a surface mesh is needed", path)
    else:
        raise InputError(f"is not a triangle mesh (loaded as {type(loaded).__name__})", path)
    if not parts:
        raise InputError("contains no mesh geometry", path)

    verts, faces, uvs, vcs, texes = [], [], [], [], []
    offset = 0
    for g in parts:
        V = np.asarray(g.vertices, dtype=np.float64)
        Fc = np.asarray(g.faces, dtype=np.int64)
        uv, tex, vc = _texture_of(g.visual)
        verts.append(V)
        faces.append(Fc + offset)
        uvs.append(None if uv is None or len(uv) != len(V) else np.asarray(uv, dtype=np.float64))
        vcs.append(vc)
        texes.append(tex)
        offset += len(V)
    V = np.concatenate(verts) if verts else np.zeros((0, 3))
    F = np.concatenate(faces) if faces else np.zeros((0, 3), dtype=np.int64)
    if len(V) == 0:
        raise InputError("the mesh is empty (no vertices)", path)
    if len(F) == 0:
        raise InputError("the mesh has no faces (a point cloud?): a surface mesh is needed", path)

    corner_uv = texture = vertex_colors = None
    same_texture = all(t is not None for t in texes) and all(
        t.shape == texes[0].shape and np.array_equal(t, texes[0]) for t in texes[1:]
    )
    if same_texture and all(u is not None for u in uvs):
        uv_all = np.concatenate(uvs)
        corner_uv = uv_all[F]
        texture = texes[0]
    elif any(c is not None for c in vcs) or any(t is not None for t in texes):
        cols = []
        for g, c, t, u in zip(parts, vcs, texes, uvs):
            if c is not None:
                cols.append(np.asarray(c)[:, :3])
            elif t is not None and u is not None:  # bake a texture of a multi-texture scene
                h, w = t.shape[:2]
                px = np.clip((u[:, 0] % 1.0) * (w - 1), 0, w - 1).round().astype(int)
                py = np.clip((1 - u[:, 1] % 1.0) * (h - 1), 0, h - 1).round().astype(int)
                cols.append(t[py, px])
            else:
                cols.append(np.full((len(g.vertices), 3), 200, dtype=np.uint8))
        vertex_colors = np.concatenate(cols).astype(np.uint8)

    mesh = Mesh.from_arrays(V, F, corner_uv=corner_uv, texture=texture,
                            vertex_colors=vertex_colors, path=str(path))

    if suffix == ".obj":
        # map the user's `v` order (trimesh splits vertices on UV seams) onto the cleaned mesh
        src = _obj_source_vertices(path)
        if src is not None and (len(src) != len(V) or not np.array_equal(src, V)):
            mesh = _remap_sources(mesh, src, path)
    return mesh


def _remap_sources(mesh: Mesh, src: np.ndarray, path: Path) -> Mesh:
    """Re-express ``mesh.source_index`` over ``src`` (the file's own vertex list) by position."""
    from scipy.spatial import cKDTree

    if not np.all(np.isfinite(src)):
        bad = int((~np.isfinite(src)).any(axis=1).sum())
        raise InputError(f"{bad} vertices have NaN or infinite coordinates", path)
    dist, idx = cKDTree(mesh.vertices).query(src)
    tol = 1e-7 * max(mesh.scale, 1e-12)
    index = np.where(dist <= tol, idx, -1).astype(np.int64)
    mesh.source_index = index
    mesh.source_vertices = src.copy()
    return mesh
