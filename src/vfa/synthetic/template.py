"""The face template: MediaPipe's own triangles on MediaPipe's own 3D landmarks of real photos.

Vertex ``i`` of the template is FaceMesh landmark ``i`` (468 surface landmarks; the 10 iris
landmarks 468..477 are kept separately in :attr:`FaceTemplate.iris`). The triangles are the
3-cliques of ``FACEMESH_TESSELATION`` (854) less the two spurious ones (a clique all of whose
edges are already shared by two other cliques), 852 in all, consistently oriented with normals
out of the face. Mouth and eyes are open (holes in the surface).

Coordinates: the *photo frame* is MediaPipe's (x right and y down in pixels, z in pixels of the
image width, smaller = nearer the camera). The *head frame* is metric (metres): x towards the
image right of a frontal view, y up, z out of the face (front = +z), origin about 9 cm behind the
face, the face (landmarks 234 to 454) :data:`FACE_WIDTH_M` wide.

The photos ship inside packages (scikit-image's astronaut, matplotlib's ``grace_hopper.jpg``);
the landmarks MediaPipe returns on them are stored in ``vfa/assets/face_landmarks.npz`` so that
the world is the same on every machine (:func:`compute_photo_landmarks` regenerates them).
"""

from __future__ import annotations

import collections
import functools
import itertools
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

PHOTOS = ("astronaut", "grace_hopper")
FACE_WIDTH_M = 0.14
N_LANDMARKS = 468
#: Symmetric landmark pairs (image-left, image-right) used to find the head's x axis.
_SYM_PAIRS = ((234, 454), (33, 263), (133, 362), (61, 291), (127, 356), (93, 323), (58, 288))
_FOREHEAD, _CHIN, _NOSE_TIP = 10, 152, 1
_ASSET = "face_landmarks.npz"


#: Photos read from files are scaled down to at most this many pixels on their longer side (the
#: face texture needs no more; MediaPipe sees the same scaled image, so UVs and texture agree).
MAX_PHOTO_SIDE = 1024


def is_bundled(name: str) -> bool:
    """Whether ``name`` is one of the bundled photos (:data:`PHOTOS`) rather than a file path."""
    return name in PHOTOS


@functools.lru_cache(maxsize=4)  # a photo is read for its landmarks, embedding and texture in turn
def load_photo(name: str) -> np.ndarray:
    """The photo ``name`` as ``(H, W, 3) uint8`` RGB, read-only: one of :data:`PHOTOS`, or a path
    to an image file (EXIF orientation applied, scaled to :data:`MAX_PHOTO_SIDE` at most)."""
    img = _read_photo(name)
    img.setflags(write=False)
    return img


def _read_photo(name: str) -> np.ndarray:
    if not is_bundled(name):
        from PIL import Image, ImageOps

        with Image.open(name) as im:
            im = ImageOps.exif_transpose(im).convert("RGB")
            scale = MAX_PHOTO_SIDE / max(im.size)
            if scale < 1:
                im = im.resize((max(1, round(im.width * scale)), max(1, round(im.height * scale))),
                               Image.LANCZOS)
            return np.asarray(im).copy()
    if name == "astronaut":
        import skimage.data

        return np.ascontiguousarray(skimage.data.astronaut()[..., :3])
    if name == "grace_hopper":
        from matplotlib.cbook import get_sample_data
        from PIL import Image

        with Image.open(get_sample_data("grace_hopper.jpg")) as im:
            return np.asarray(im.convert("RGB")).copy()
    raise ValueError(f"unknown photo {name!r}; expected one of {PHOTOS}")


def detect_landmarks(image: np.ndarray) -> np.ndarray | None:
    """MediaPipe FaceMesh (refined, 478 points) on ``image (H, W, 3) uint8`` RGB.

    Returns ``(478, 3)`` float64 in the photo frame (pixels; z in pixels of the width), or
    None when no face is found.
    """
    from mediapipe.python.solutions import face_mesh as fm

    h, w = image.shape[:2]
    with fm.FaceMesh(static_image_mode=True, refine_landmarks=True, max_num_faces=1) as det:
        res = det.process(np.ascontiguousarray(image[..., :3]))
    from vfa.data.preprocess import mesh_landmarks

    return mesh_landmarks(res, w, h)


def compute_photo_landmarks(path: str | Path | None = None) -> dict[str, np.ndarray]:
    """Run MediaPipe on every photo in :data:`PHOTOS`; write them to ``path`` when given."""
    out = {}
    for name in PHOTOS:
        lm = detect_landmarks(load_photo(name))
        if lm is None:
            raise RuntimeError(f"MediaPipe found no face in the {name} photo")
        out[name] = lm
    if path is not None:
        np.savez(path, **out)
    return out


@functools.lru_cache(maxsize=None)
def photo_landmarks(name: str) -> np.ndarray:
    """MediaPipe landmarks ``(478, 3)`` of photo ``name`` in the photo frame: stored for the
    bundled photos, detected (once per process) for a photo file; ``ValueError`` when MediaPipe
    finds no face in it."""
    if not is_bundled(name):
        if not Path(name).is_file():
            raise ValueError(f"unknown photo {name!r}: neither one of {PHOTOS} nor a file")
        lm = detect_landmarks(load_photo(name))
        if lm is None:
            raise ValueError(f"{name}: MediaPipe finds no face in this photo")
        return lm
    try:
        with resources.as_file(resources.files("vfa") / "assets" / _ASSET) as p:
            with np.load(p) as data:
                return data[name].copy()
    except (FileNotFoundError, KeyError, ModuleNotFoundError):
        return compute_photo_landmarks()[name]


@functools.lru_cache(maxsize=None)
def tesselation_triangles() -> np.ndarray:
    """The 852 real triangles ``(852, 3) int64`` of ``FACEMESH_TESSELATION`` (unoriented)."""
    from mediapipe.python.solutions import face_mesh as fm

    edges = {tuple(sorted(e)) for e in fm.FACEMESH_TESSELATION}
    adj = collections.defaultdict(set)
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    cliques = sorted({tuple(sorted((a, b, c))) for a, b in edges for c in adj[a] & adj[b]})
    use = collections.Counter(e for t in cliques for e in itertools.combinations(t, 2))
    # A spurious clique is spanned by three edges that each already bound two real triangles.
    real = [t for t in cliques if not all(use[e] > 2 for e in itertools.combinations(t, 2))]
    return np.array(real, dtype=np.int64)


def orient_faces(vertices: np.ndarray, faces: np.ndarray, front: np.ndarray) -> np.ndarray:
    """Consistent winding for ``faces (F, 3)`` with the summed normal along ``front (3,)``."""
    import trimesh

    m = trimesh.Trimesh(vertices, faces, process=False)
    trimesh.repair.fix_winding(m)
    f = np.asarray(m.faces, dtype=np.int64)
    v = vertices
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]).sum(0)
    if n @ front < 0:
        f = f[:, ::-1].copy()
    return f


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Ordered boundary loops of an oriented triangle mesh (each loop follows the face winding)."""
    faces = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    _, inv, cnt = np.unique(np.sort(e, axis=1), axis=0, return_inverse=True, return_counts=True)
    border = e[cnt[inv.ravel()] == 1]  # directed edges whose undirected edge has one face
    nxt = dict(zip(border[:, 0].tolist(), border[:, 1].tolist()))
    loops, seen = [], set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        loops.append(np.array(loop, dtype=np.int64))
    return loops


@dataclass(frozen=True)
class FaceTemplate:
    """One photo's face as a metric template mesh (head frame, metres).

    ``vertices (468, 3)``, ``faces (852, 3)``, ``uv (468, 2)`` photo positions in [0, 1]
    (u = x / W right, v = y / H *down*), ``iris (10, 3)`` iris landmarks 468..477,
    ``photo (H, W, 3) uint8``, ``photo_to_head (4, 4)`` the similarity photo frame -> head frame.
    Hole loops: ``outer``, ``mouth`` (inner lip loop), ``eye_right``/``eye_left`` (image-left /
    image-right), each an ordered vertex index array.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    iris: np.ndarray
    photo: np.ndarray
    photo_to_head: np.ndarray
    outer: np.ndarray
    mouth: np.ndarray
    eye_right: np.ndarray
    eye_left: np.ndarray

    @property
    def face_width(self) -> float:
        """Distance between landmarks 234 and 454 in metres."""
        return float(np.linalg.norm(self.vertices[454] - self.vertices[234]))


def photo_to_head(lm: np.ndarray) -> np.ndarray:
    """Similarity (4, 4) from MediaPipe's photo frame to the metric head frame."""
    x = sum(lm[b] - lm[a] for a, b in _SYM_PAIRS)
    x /= np.linalg.norm(x)
    up = lm[_FOREHEAD] - lm[_CHIN]  # photo y is down, so this points up in the image
    y = up - (up @ x) * x
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    rot = np.stack([x, y, z])  # rows: head axes in photo coordinates
    scale = FACE_WIDTH_M / np.linalg.norm(rot @ (lm[454] - lm[234]))
    centre = lm[:N_LANDMARKS].mean(0)
    head = scale * (lm[:N_LANDMARKS] - centre) @ rot.T
    offset = np.array([0.0, 0.0, 0.09 - head[_NOSE_TIP, 2]])  # nose tip 9 cm ahead of origin
    m = np.eye(4)
    m[:3, :3] = scale * rot
    m[:3, 3] = -scale * rot @ centre + offset
    return m


def _classify_loops(loops: list[np.ndarray], v: np.ndarray) -> dict[str, np.ndarray]:
    loops = sorted(loops, key=len, reverse=True)
    if len(loops) != 4:
        raise RuntimeError(f"template should have 4 boundary loops, found {len(loops)}")
    outer, holes = loops[0], loops[1:]
    holes = sorted(holes, key=lambda l: v[l, 1].mean())  # lowest (mouth) first
    mouth, eyes = holes[0], sorted(holes[1:], key=lambda l: v[l, 0].mean())
    return {"outer": outer, "mouth": mouth, "eye_right": eyes[0], "eye_left": eyes[1]}


@functools.lru_cache(maxsize=None)
def face_template(name: str = "astronaut") -> FaceTemplate:
    """The template of photo ``name`` (cached; treat the arrays as read-only)."""
    lm = photo_landmarks(name)
    photo = load_photo(name)
    h, w = photo.shape[:2]
    m = photo_to_head(lm)
    pts = lm @ m[:3, :3].T + m[:3, 3]
    verts = pts[:N_LANDMARKS]
    faces = orient_faces(verts, tesselation_triangles(), np.array([0.0, 0.0, 1.0]))
    uv = lm[:N_LANDMARKS, :2] / np.array([w, h], dtype=np.float64)
    loops = _classify_loops(boundary_loops(faces), verts)
    for arr in (verts, faces, uv, photo, m):
        arr.setflags(write=False)
    return FaceTemplate(
        name=name, vertices=verts, faces=faces, uv=uv, iris=pts[N_LANDMARKS:], photo=photo,
        photo_to_head=m, **loops,
    )
