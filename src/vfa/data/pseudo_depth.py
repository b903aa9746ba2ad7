"""Depth for plain RGB video: MediaPipe's face mesh fitted per frame and rendered (an estimate).

MediaPipe FaceMesh returns, per frame, 478 landmarks in pixels with a relative depth ``z`` in
pixels of the image width. :func:`landmarks_to_camera` lifts them to metres in the camera frame:
the face is taken to be :data:`FACE_WIDTH_M` wide (cheek landmarks 234 to 454, as the synthetic
world's templates are), which fixes the scale ``s`` (metres per pixel at the face) and so the
cheeks' distance ``z0 = fx * s``; each landmark sits at ``z0 + s * (z_i - z_cheeks)`` and
unprojects through ``K``. :func:`face_depth` renders that mesh (MediaPipe's own triangles, its
mouth and eye openings closed by fans pushed back by :data:`HOLE_DEPTH_M`) into a depth map:
metres on the face, 0 elsewhere.

What it cannot know: the true distance (a wide or narrow face reads nearer or farther), the
head's shape beyond MediaPipe's fit, anything off the face (hair, ears, neck). Absolute scale
errors cancel in ``vfa animate``, which uses depth relative to the reference frame; what
remains is measured against true depth in the README.
"""

from __future__ import annotations

import functools

import numpy as np

FACE_WIDTH_M = 0.14
#: how far behind the opening's rim the fan that closes it lies: mouth, right eye, left eye (m)
HOLE_DEPTH_M = (0.012, 0.003, 0.003)


@functools.lru_cache(maxsize=1)
def _closed_faces() -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """MediaPipe's 852 triangles plus fans closing the mouth and eyes: ``(faces (F, 3), loops)``;
    fan ``k`` uses the extra vertex ``468 + k`` (the centre of ``loops[k]``)."""
    from vfa.synthetic.template import face_template

    t = face_template("astronaut")  # the topology only: every photo's template shares it
    faces = [t.faces]
    loops = (t.mouth, t.eye_right, t.eye_left)
    for k, loop in enumerate(loops):
        c = 468 + k
        ring = np.asarray(loop)
        fan = np.stack([ring, np.roll(ring, -1), np.full(len(ring), c)], axis=1)
        faces.append(fan[:, ::-1])  # either winding renders: depth only
    return np.concatenate(faces).astype(np.int64), loops


def landmarks_to_camera(landmarks: np.ndarray, K: np.ndarray, face_width_m: float = FACE_WIDTH_M) -> np.ndarray:
    """MediaPipe landmarks ``(N >= 468, 3)`` (pixels; z in pixels of the width) -> camera-frame
    points ``(N, 3)`` in metres (x right, y down, z forward), float64."""
    lm = np.asarray(landmarks, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    width_px = np.linalg.norm(lm[454] - lm[234])
    if not width_px > 0:
        raise ValueError("degenerate landmarks: the face has no width")
    s = face_width_m / width_px
    # the width is measured between the cheeks, so they are the ones at distance fx * s
    z = K[0, 0] * s + s * (lm[:, 2] - 0.5 * (lm[234, 2] + lm[454, 2]))
    x = (lm[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (lm[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


def face_depth(landmarks: np.ndarray, K: np.ndarray, size: tuple[int, int],
               face_width_m: float = FACE_WIDTH_M) -> np.ndarray:
    """Depth map ``(H, W) float32`` metres of the fitted face mesh (0 off the face) for an image
    of ``size = (W, H)`` with intrinsics ``K``."""
    from vfa.geometry.mesh import Mesh
    from vfa.geometry.render import Renderer

    W, H = size
    P = landmarks_to_camera(landmarks, K, face_width_m)[:468]
    faces, loops = _closed_faces()
    extra = []
    for loop, back in zip(loops, HOLE_DEPTH_M):
        c = P[loop].mean(0)
        extra.append(c * (1 + back / c[2]))  # along the ray, ``back`` metres deeper
    V = np.concatenate([P, np.stack(extra)])
    depth = np.zeros((H, W), dtype=np.float32)
    uv = V[:, :2] / V[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    x0, y0 = np.clip(np.floor(uv.min(0)).astype(int) - 1, 0, [W - 1, H - 1])
    x1, y1 = np.clip(np.ceil(uv.max(0)).astype(int) + 2, 0, [W, H])
    if x1 <= x0 or y1 <= y0:
        return depth
    u, v = np.meshgrid(np.arange(x0, x1, dtype=np.float64), np.arange(y0, y1, dtype=np.float64))
    dirs = np.stack([(u.ravel() - K[0, 2]) / K[0, 0], (v.ravel() - K[1, 2]) / K[1, 1],
                     np.ones(u.size)], axis=1)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    tri, _, t = Renderer(Mesh(vertices=V, faces=faces)).cast(np.zeros_like(dirs), dirs)
    z = np.where(tri >= 0, t * dirs[:, 2], 0.0)
    depth[y0:y1, x0:x1] = z.reshape(u.shape)
    return depth
