"""Ground-truth flow between two frames of a clip whose geometry is known (synthetic clips).

The animation network predicts a *backward* flow: for each pixel of the driving frame, where to
sample the source frame (``grid_sample`` coordinates, ``align_corners=False``). With the mesh of
both frames (same faces, vertices per frame) that flow is exact:

1. cast the camera's pixel rays at the driving mesh: each hit pixel lands on a triangle at
   barycentrics ``b``;
2. the same ``(triangle, b)`` on the source mesh is the same surface point; project it with the
   camera -> source pixel ``(u, v)`` and depth ``z``;
3. the pixel is *valid* when that point is visible in the source frame: the source mesh's own
   depth at the nearest source pixel is within ``depth_tol_m`` of ``z`` (an open mouth's inside,
   hidden behind closed lips in the source, fails this test).

Pixels that miss the driving mesh are not valid (background: no correspondence to learn).

Real captures have no ground truth, but a prepared clip keeps MediaPipe's face mesh of every frame
(:mod:`vfa.data.prepare`): :class:`LandmarkFlows` lifts it to the camera frame
(:func:`vfa.data.pseudo_depth.landmarks_to_camera`) and takes the same flow between two frames of
that mesh, piecewise affine between its landmarks, defined on the face (not inside an open mouth or
the eyes, whose openings the mesh leaves open). It is MediaPipe's estimate, with its jitter (about a
pixel) and its idea of the face, not the truth.

Used by :class:`vfa.data.datasets.PairDataset` (``flow_targets=True``) for the optional
supervised flow term ``lambda_flow`` (not in the paper; synthetic clips, and prepared captures
with ``landmark_flows``). :func:`flip_flow` mirrors a flow with its images.

:func:`expression_motion` splits off the part of that motion the head pose does not explain: per
driving pixel, how far (in pixels) the surface point has moved by the *expression* alone, for the
flow term's ``flow_expression_weight`` (the motion of lips and lids next to the head's).
:class:`ClipHeadMotion` is the head's rigid motion between two frames of such a clip, for
steadied training pairs (``PairDataset(steady_pairs=...)``; not in the paper).
"""

from __future__ import annotations

import numpy as np

__all__ = ["correspondence_flow", "expression_motion", "frame_hits", "ClipFlows", "LandmarkFlows", "ClipHeadMotion",
           "flip_flow", "downsample_flow"]


def frame_hits(vertices: np.ndarray, faces: np.ndarray, camera):
    """Ray-cast ``camera``'s pixels at a mesh: ``tri (H*W,)`` (-1 = miss), ``bary (H*W,3)``,
    camera depth ``z (H*W,)`` (inf on a miss)."""
    from vfa.geometry.mesh import Mesh
    from vfa.geometry.render import Renderer

    mesh = Mesh(vertices=np.asarray(vertices, np.float64), faces=faces)
    origins, dirs = camera.rays()
    tri, bary, _ = Renderer(mesh).cast(origins, dirs)
    z = np.full(len(tri), np.inf)
    hit = tri >= 0
    pts = np.einsum("nk,nkd->nd", bary[hit], mesh.vertices[faces[tri[hit]]])
    z[hit] = camera.world_to_camera(pts)[:, 2]
    return tri, bary, z


def correspondence_flow(vertices_source: np.ndarray, vertices_driving: np.ndarray, faces: np.ndarray,
                        camera, depth_tol_m: float = 0.003, hits_source=None,
                        hits_driving=None) -> tuple[np.ndarray, np.ndarray]:
    """Exact backward flow driving -> source and where it is defined.

    Args:
        vertices_source: ``(V, 3)`` world positions in the source frame.
        vertices_driving: ``(V, 3)`` world positions in the driving frame (same ``faces``).
        faces: ``(F, 3)`` int vertex indices.
        camera: :class:`vfa.geometry.camera.Camera` that rendered both frames (``H x W``).
        depth_tol_m: visibility tolerance in metres for the source-side depth test.
        hits_source, hits_driving: the frames' ray casts if already made (:func:`frame_hits`).

    Returns:
        ``flow (H, W, 2) float32`` grid coordinates into the source (identity where not valid)
        and ``valid (H, W) bool``.
    """
    from vfa.geometry.camera import pixel_to_grid

    faces = np.asarray(faces, dtype=np.int64)
    Vs = np.asarray(vertices_source, np.float64)
    H, W = camera.height, camera.width
    tri_d, bary_d, _ = hits_driving or frame_hits(vertices_driving, faces, camera)
    _, _, z_src_img = hits_source or frame_hits(Vs, faces, camera)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    uv = np.stack([u.ravel(), v.ravel()], axis=-1)
    idx = np.nonzero(tri_d >= 0)[0]
    X = np.einsum("nk,nkd->nd", bary_d[idx], Vs[faces[tri_d[idx]]])
    p = camera.project(X)
    ui, vi = np.rint(p[:, 0]).astype(np.int64), np.rint(p[:, 1]).astype(np.int64)
    inside = (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    zs = z_src_img[np.clip(vi, 0, H - 1) * W + np.clip(ui, 0, W - 1)]
    seen = inside & (np.abs(zs - p[:, 2]) <= depth_tol_m)
    uv[idx[seen]] = p[seen, :2]
    valid = np.zeros(H * W, dtype=bool)
    valid[idx[seen]] = True
    flow = pixel_to_grid(uv, W, H).reshape(H, W, 2).astype(np.float32)
    return flow, valid.reshape(H, W)


def expression_motion(vertices_source: np.ndarray, vertices_driving: np.ndarray, pose_source,
                      pose_driving, faces: np.ndarray, camera, hits_driving=None) -> np.ndarray:
    """Image motion of each driving pixel's surface point caused by the expression alone.

    A pixel that hits the driving mesh at ``(triangle, b)`` sees the point ``X_d``; the same
    point on the source mesh, ``X_s``, is taken into the head frame with the source's pose and
    back out with the driving's, ``X_s' = P_d P_s^-1 X_s``: where the point would be had only the
    head moved. The result is ``|project(X_d) - project(X_s')|`` in pixels.

    Args:
        vertices_source, vertices_driving: ``(V, 3)`` world positions (posed), same ``faces``.
        pose_source, pose_driving: ``(6,)`` head poses of the two frames
            (:func:`vfa.synthetic.expressions.pose_matrix`: degrees, metres).
        faces: ``(F, 3)`` int vertex indices.
        camera: the :class:`vfa.geometry.camera.Camera` of the frames (``H x W``).
        hits_driving: the driving frame's ray cast if already made (:func:`frame_hits`).

    Returns ``(H, W) float32`` pixels, 0 where the driving pixel misses the mesh.
    """
    from vfa.synthetic.expressions import pose_matrix

    faces = np.asarray(faces, dtype=np.int64)
    H, W = camera.height, camera.width
    tri, bary, _ = hits_driving or frame_hits(vertices_driving, faces, camera)
    idx = np.nonzero(tri >= 0)[0]
    out = np.zeros(H * W, np.float32)
    if len(idx) == 0:
        return out.reshape(H, W)
    corners = faces[tri[idx]]
    Xd = np.einsum("nk,nkd->nd", bary[idx], np.asarray(vertices_driving, np.float64)[corners])
    Xs = np.einsum("nk,nkd->nd", bary[idx], np.asarray(vertices_source, np.float64)[corners])
    Ps, Pd = pose_matrix(pose_source), pose_matrix(pose_driving)
    head = (Xs - Ps[:3, 3]) @ Ps[:3, :3]  # P_s^-1 X_s (rows: x R = R^T x)
    Xs_moved = head @ Pd[:3, :3].T + Pd[:3, 3]
    d = camera.project(Xd)[:, :2] - camera.project(Xs_moved)[:, :2]
    out[idx] = np.sqrt((d * d).sum(-1))
    return out.reshape(H, W)


class _MeshFlows:
    """Flows between frames of one mesh sequence ``vertices (T,V,3)``, ``faces``, seen by
    ``camera``; ray casts cached per frame (about 330 kB per frame at 128 px)."""

    def _setup(self, vertices, faces, camera, depth_tol_m: float, max_cached_frames: int) -> None:
        self.vertices, self.faces, self.camera = vertices, faces, camera
        self.depth_tol_m = float(depth_tol_m)
        self.max_cached_frames = int(max_cached_frames)
        self._cache: dict[int, tuple] = {}

    def hits(self, frame: int):
        h = self._cache.get(frame)
        if h is None:
            h = frame_hits(self.vertices[frame], self.faces, self.camera)
            if len(self._cache) >= self.max_cached_frames:
                self._cache.pop(next(iter(self._cache)))
            self._cache[frame] = h
        return h

    def __call__(self, source: int, driving: int):
        """``(flow (S,S,2) float32, valid (S,S) bool)`` of driving frame ``driving`` -> source ``source``."""
        return correspondence_flow(self.vertices[source], self.vertices[driving], self.faces, self.camera,
                                   self.depth_tol_m, hits_source=self.hits(source),
                                   hits_driving=self.hits(driving))


class ClipFlows(_MeshFlows):
    """Ground-truth flows between frames of one synthetic clip (``gt/<clip>.npz``), at ``size``.

    ``ClipFlows(gt_path, native_size, size)(i, j) -> (flow (S,S,2) float32, valid (S,S) bool)``:
    driving frame ``j``, source frame ``i``. Ray casts are cached per frame (about 330 kB per
    frame at 128 px), so after the first epoch a pair costs two small numpy passes.
    :meth:`expression` is the pair's :func:`expression_motion` (zeros when the ground truth has
    no ``pose``).
    """

    def __init__(self, gt_path, native_size: tuple[int, int], size: int, depth_tol_m: float = 0.003,
                 max_cached_frames: int = 512):
        from vfa.geometry.camera import Camera

        with np.load(gt_path) as g:
            missing = [k for k in ("vertices", "faces", "camera_K", "camera_R", "camera_t") if k not in g]
            if missing:
                raise ValueError(f"{gt_path}: ground truth lacks {missing}")
            vertices = g["vertices"]
            self.pose = g["pose"].astype(np.float64) if "pose" in g else None
            faces = g["faces"].astype(np.int64)
            w, h = native_size
            cam = Camera(g["camera_K"], int(w), int(h), R=g["camera_R"], t=g["camera_t"])
        cam = cam if (w, h) == (size, size) else cam.resized(size, size)
        self._setup(vertices, faces, cam, depth_tol_m, max_cached_frames)

    def expression(self, source: int, driving: int) -> np.ndarray:
        """``(S, S) float32``: pixels of motion by the expression alone (:func:`expression_motion`)."""
        if self.pose is None:
            return np.zeros((self.camera.height, self.camera.width), np.float32)
        return expression_motion(self.vertices[source], self.vertices[driving], self.pose[source],
                                 self.pose[driving], self.faces, self.camera, self.hits(driving))


def capture_mesh(landmarks_path, K) -> np.ndarray:
    """A prepared capture's MediaPipe face mesh (``landmarks/<clip>.npz``, ``(T, 468, 3)`` pixels) in
    the camera frame of intrinsics ``K (3,3)``: ``(T, 468, 3)`` float64 metres
    (:func:`vfa.data.pseudo_depth.landmarks_to_camera`). ``ValueError`` naming the file when it
    holds no such array."""
    from vfa.data.pseudo_depth import landmarks_to_camera

    with np.load(landmarks_path) as g:
        if "landmarks" not in g:
            raise ValueError(f"{landmarks_path}: no 'landmarks' array")
        lm = np.asarray(g["landmarks"], np.float64)
    if lm.ndim != 3 or lm.shape[1:] != (468, 3):
        raise ValueError(f"{landmarks_path}: landmarks should be (T, 468, 3), got {lm.shape}")
    lm[..., :2] -= 0.5  # MediaPipe puts pixel i's centre at i + 0.5, the camera at i
    return np.stack([landmarks_to_camera(f, K) for f in lm])


class LandmarkFlows(_MeshFlows):
    """Flows between frames of a prepared capture from its face mesh (``landmarks/<clip>.npz``).

    ``LandmarkFlows(landmarks_path, K, native_size, size)(i, j) -> (flow (S,S,2) float32,
    valid (S,S) bool)``, the backward flow driving frame ``j`` -> source frame ``i``
    (:func:`correspondence_flow` on MediaPipe's mesh of the two frames, lifted with the clip's
    ``K (3,3)`` at ``native_size (W, H)``; triangles of :func:`vfa.synthetic.template.face_template`,
    the mouth and eyes left open). :meth:`expression` is zeros: the head's pose is not known.
    """

    def __init__(self, landmarks_path, K, native_size: tuple[int, int], size: int,
                 depth_tol_m: float = 0.003, max_cached_frames: int = 512):
        from vfa.geometry.camera import Camera
        from vfa.synthetic.template import face_template

        w, h = native_size
        vertices = capture_mesh(landmarks_path, K)
        cam = Camera(np.asarray(K, np.float64), int(w), int(h))
        cam = cam if (w, h) == (size, size) else cam.resized(size, size)
        self._setup(vertices, np.asarray(face_template().faces, np.int64), cam, depth_tol_m, max_cached_frames)

    def expression(self, source: int, driving: int) -> np.ndarray:
        """Zeros ``(S, S) float32``: without the head's pose the expression's share is unknown."""
        return np.zeros((self.camera.height, self.camera.width), np.float32)


class ClipHeadMotion:
    """The head's rigid motion between frames of one clip, from its skull points.

    ``ClipHeadMotion(points)``: ``points (T,N,3)`` the skull points of every frame in the camera
    frame (metres; :data:`vfa.retarget.rigid.STABLE_LANDMARKS`). ``motion(i, j) -> (rotvec (3,),
    centre_move (3,), centre (3,))``: frame ``i``'s skull turned by ``rotvec`` (radians) about its
    centroid ``centre`` and moved by ``centre_move`` lands on frame ``j``'s (least squares,
    :func:`vfa.retarget.rigid.kabsch`), the same parts :class:`vfa.data.steady.DrivingSteadier`
    works in. :meth:`from_gt`: a synthetic clip's mesh (its vertices on MediaPipe's skull landmarks,
    taken into the camera frame); :meth:`from_landmarks`: a prepared capture's face mesh
    (:func:`vfa.data.pseudo_depth.landmarks_to_camera`).
    """

    def __init__(self, points):
        self.points = np.asarray(points, np.float64)

    @classmethod
    def from_gt(cls, gt_path) -> "ClipHeadMotion":
        from vfa.retarget.rigid import STABLE_LANDMARKS

        with np.load(gt_path) as g:
            missing = [k for k in ("vertices", "landmark_vertex_ids", "camera_R", "camera_t") if k not in g]
            if missing:
                raise ValueError(f"{gt_path}: ground truth lacks {missing}")
            ids = np.asarray(g["landmark_vertex_ids"], np.int64)[list(STABLE_LANDMARKS)]
            world = np.asarray(g["vertices"][:, ids], np.float64)
            R, t = np.asarray(g["camera_R"], np.float64), np.asarray(g["camera_t"], np.float64)
        return cls(world @ R.T + t)

    @classmethod
    def from_landmarks(cls, landmarks_path, K) -> "ClipHeadMotion":
        from vfa.retarget.rigid import STABLE_LANDMARKS

        return cls(capture_mesh(landmarks_path, K)[:, list(STABLE_LANDMARKS)])

    def __call__(self, i: int, j: int):
        from vfa.data.steady import motion_about
        from vfa.retarget.rigid import kabsch

        P = self.points[i]
        c = P.mean(0)
        return (*motion_about(*kabsch(P, self.points[j]), c), c)


def flip_flow(flow, valid):
    """The flow of horizontally mirrored images: ``(..., H, W, 2)``, ``(..., H, W)`` -> same shapes.

    Pixel ``x`` of the mirrored driving frame is pixel ``W-1-x`` of the original, and a source
    location ``g_x`` (grid coordinates, ``align_corners=False``) mirrors to ``-g_x``.
    Works on numpy arrays and torch tensors.
    """
    if isinstance(flow, np.ndarray):
        f = flow[..., ::-1, :].copy()
        f[..., 0] *= -1
        return f, valid[..., ::-1].copy()
    f = flow.flip(-2).clone()
    f[..., 0] = -f[..., 0]
    return f, valid.flip(-1)


def downsample_flow(flow, valid, size: int, min_valid: float = 0.75):
    """Area-average a ground-truth flow to ``size x size`` using valid pixels only.

    Args:
        flow: ``(B, H, W, 2)`` tensor, grid coordinates (resolution independent).
        valid: ``(B, H, W)`` bool tensor.
        size: output side ``r`` (``H`` and ``W`` multiples of it).
        min_valid: an output pixel is valid when at least this fraction of its block is.

    Returns ``flow (B, r, r, 2)`` and ``valid (B, r, r)`` bool.
    """
    import torch.nn.functional as F

    B, H, W, _ = flow.shape
    if H == size and W == size:
        return flow, valid
    if H % size or W % size:
        raise ValueError(f"flow of {H}x{W} cannot be block-averaged to {size}x{size}")
    k = (H // size, W // size)
    m = valid.to(flow.dtype)[:, None]
    num = F.avg_pool2d(flow.permute(0, 3, 1, 2) * m, k)
    den = F.avg_pool2d(m, k)
    out = (num / den.clamp(min=1e-6)).permute(0, 2, 3, 1)
    return out, den[:, 0] >= min_valid
