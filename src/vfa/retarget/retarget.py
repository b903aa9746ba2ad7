"""MeshRetargeter: animated RGBD frame + backward flow -> deformed avatar (paper Sec. 3.2).

Built once per avatar from ``(mesh, camera)``: controllers (MediaPipe on a render, or given),
their ``k`` nearest-controller weights (geodesic by default, Euclidean for the paper's ablation)
and rest pixels. Per frame, :meth:`MeshRetargeter.deform` tracks the controllers through the flow,
reads the animated depth, unprojects with ``P^-1``, drops the controllers that cannot be tracked
(weights renormalised for the frame) and blends their translations onto the vertices.

Example::

    rt = MeshRetargeter(mesh, camera)                    # once per avatar
    for flow, depth in frames:                           # flow (H,W,2) grid coords, depth (H,W) m
        verts = rt.deform(flow, depth)                   # (V_src, 3) float32, user's vertex order
    print(rt.stats)
"""

from __future__ import annotations

import warnings

import numpy as np

from vfa.errors import InputError
from vfa.geometry.geodesic import GeodesicSolver, knn_euclidean
from vfa.geometry.skinning import SkinWeights, blend, kabsch_rotations
from vfa.retarget.controllers import Controllers, find_controllers
from vfa.retarget.track import REASONS, track_controllers

__all__ = ["MeshRetargeter", "to_numpy_frame", "NETWORK_FILTERS"]

#: The filters ``vfa animate --motion vfa`` rigs with (not in the paper), chosen on the synthetic
#: ground truth (``benchmarks/surface_quality.py``, ``benchmarks/heldout_people.py``): the
#: displacement smoothing lowered the network path's error as well as its roughness. Its temporal
#: filtering is not here but after the rig, on the vertices (``AnimateOptions.smooth_frames``, a
#: centred filter without lag): the causal One-Euro filters this rig also has (``one_euro``,
#: ``head_one_euro``, ``offsets_one_euro``) lowered the jitter as much only by delaying fast motion,
#: which cost a sixth of the deforming vertices' motion on held-out people. The soft gate on the
#: controllers' displacements (``dead_band_rel``, of the face's size: about 0.75 mm) takes out the network's
#: wobble where the face is still: held-out people's mean error with a still head 1.31 -> 1.23 mm,
#: with head motion 1.76 -> 1.71, the deforming vertices' share level (54 / 52 %; a band of 1.2 mm:
#: 1.16 / 1.64 mm, but the pucker's, brows' and blink's shares 3-5 points down; a soft threshold
#: that shortens every motion by 1 mm: 1.09 / 1.53 mm, the deforming vertices 48 / 47 %). The
#: exact flow needs no filter.
NETWORK_FILTERS = {"smooth_vertices": (0.6, 20), "dead_band_rel": 0.0033}


def to_numpy_frame(x, name: str, trailing: tuple[int, ...], keep_dtype: bool = False) -> np.ndarray:
    """A numpy view of one frame (float64, or its own float dtype with ``keep_dtype``): accepts
    torch or numpy, drops leading singleton axes (``(1,H,W,2)``, ``(1,1,H,W)``); trailing dims are
    checked by the caller."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.number):
        raise InputError(f"{name} must be a numeric array, got dtype {a.dtype}")
    while a.ndim > 2 + len(trailing) and a.shape[0] == 1:
        a = a[0]
    if keep_dtype and np.issubdtype(a.dtype, np.floating):
        return a
    return a.astype(np.float64, copy=False)


class MeshRetargeter:
    """Deform one avatar from (backward flow, animated depth) frames.

    Args:
        mesh: :class:`vfa.geometry.mesh.Mesh` (cleaned; output is in its user's vertex order).
        camera: :class:`vfa.geometry.camera.Camera` of the source render the flow refers to.
        controllers: :class:`Controllers` to use; default: :func:`find_controllers` on a render.
        weights: 'geodesic' (paper) or 'euclidean' (ablation).
        k: controllers per vertex (paper: 10).
        eps_rel: ``eps`` of ``1/(d^2+eps)`` as ``(eps_rel * mesh size)^2``.
        depth_norm: a :class:`vfa.data.depthnorm.DepthNorm` when the animated depth is the
            network's normalised channel; None when it is in metres (mesh units).
        blend_mode: 'translation' (default, the paper's blend of translations) or 'rigid'
            (per-controller rotation, Kabsch-fitted to the motion of its geodesic neighbours,
            plus its translation: LBS with rigid transforms). Before the head's motion was
            factored out (``head``) it lowered the oracle-flow error by 10-30 %; since, it is
            within -0.01..+0.1 mm of 'translation' (``python -m vfa.evaluation.retarget_eval``)
            and costs ~2.5x per frame (``benchmarks/bench_retarget.py``): an option, not the default.
        temporal_alpha: exponential smoothing of controller positions (1 = off).
        depth_jump_rel: a controller whose 2x2 depth footprint varies more than this fraction of
            the mesh size is dropped for the frame.
        outlier_rel: a controller whose translation differs from the median translation of its
            geodesic neighbours (its 10 nearest controllers) by more than this fraction of the mesh
            size is dropped for the frame (None = off). The backward flow is not injective where
            the animated frame shows surface hidden in the source (inside an opening mouth, behind
            the nose): the inverse can land on that surface, several cm away in depth.
        min_valid_fraction: below this fraction of trackable controllers the frame falls back to
            the previous output (counted in ``stats['frames_fallback']``), or raises if ``strict``.
        cache_dir: geodesic cache (True = default dir, None = no cache).
        head: 'controllers' (default): per frame, the rigid motion of the controllers on the
            skull (:data:`vfa.retarget.rigid.STABLE_LANDMARKS`, all controllers when there are
            fewer than 6 of those; a robust fit, :func:`vfa.retarget.rigid.robust_rigid`) is
            factored out: the controllers' remaining, non-rigid motion is blended in the head's
            frame and the result moved rigidly. A blend of translations bends a rotating head
            (each vertex gets the rotation's translation at its controllers, not at itself); this
            keeps it rigid. None: the paper's blend of the raw translations.
        smooth_controllers: ``(lam, iters)``: Laplacian smoothing of the controllers' (head-frame)
            displacements over their geodesic neighbourhoods (:func:`vfa.retarget.filters.smooth_on_graph`);
            None = off.
        smooth_vertices: ``(lam, iters)``: Laplacian smoothing of the blended vertex displacements
            with the mesh's umbrella operator, ``d <- d - lam L d`` ``iters`` times (the authors'
            code: 0.6 x 5). Linear, so it is folded into the weights once (``S W``, entries
            below 1e-3 of their row dropped and the rows renormalised): the same result as
            smoothing every frame's displacements when all controllers are tracked, at the cost
            of a blend with more controllers per vertex. None = off (the paper).
        one_euro: ``(min_cutoff_hz, beta)``: One-Euro filtering of the controllers' head-frame
            displacements over time (:class:`vfa.retarget.filters.OneEuro`, at ``self.fps``,
            30 unless the caller sets it); None = off.
        head_one_euro: ``(min_cutoff_hz, beta)``: the same for the rigid head motion (rotation
            vector and translation); None = off.
        offsets_one_euro: ``(min_cutoff_hz, beta)``: the same for the ``offsets`` of
            :meth:`deform_cleaned` (eyelids), on their own (they skip the controllers' filters,
            which would lag a blink); None = off.
        rigid_parts: True (default): a connected component of the mesh that holds no controller
            (teeth, eyeballs) moves rigidly, by the best rigid fit (weighted Kabsch, float64,
            weights ``1/d^2`` from its centroid) of the motion of the controller nearest to its
            centroid and that controller's geodesic neighbours, which stay on one side of an
            opening: upper teeth with the upper lip and nose, lower teeth with the lower lip and
            chin; not by per-vertex blending, which stretches them. An int n: the n controllers
            nearest to the centroid instead (they straddle the lips). False: blended like the rest.
        dead_band_rel: a soft gate on each controller's (head-frame) displacement ``d`` after the
            filters, ``d |d|^4 / (|d|^4 + b^4)`` with ``b = dead_band_rel`` times the controllers'
            extent (the diagonal of their bounding box: the face's size, whatever else the mesh
            holds; 0.9 of the mesh size on a face mask): motion well
            within ``b`` (a network's flow wobbling where the face is still) vanishes, motion of a
            few ``b`` passes nearly whole (half at ``b``, 94 % at ``2b``); the eyelid offsets,
            measured, are added after it. None = off (the paper).
    """

    def __init__(
        self,
        mesh,
        camera,
        controllers: Controllers | None = None,
        weights: str = "geodesic",
        k: int = 10,
        eps_rel: float = 1e-3,
        depth_norm=None,
        blend_mode: str = "translation",
        temporal_alpha: float = 1.0,
        depth_jump_rel: float = 0.05,
        outlier_rel: float = 0.05,
        min_valid_fraction: float = 0.2,
        strict: bool = False,
        cache_dir=True,
        controller_options: dict | None = None,
        head: str | None = "controllers",
        smooth_controllers: tuple | None = None,
        smooth_vertices: tuple | None = None,
        one_euro: tuple | None = None,
        head_one_euro: tuple | None = None,
        rigid_parts: bool | int | str = True,
        offsets_one_euro: tuple | None = None,
        dead_band_rel: float | None = None,
    ):
        if weights not in ("geodesic", "euclidean"):
            raise ValueError(f"weights must be 'geodesic' or 'euclidean', got {weights!r}")
        if blend_mode not in ("translation", "rigid"):
            raise ValueError(f"blend_mode must be 'translation' or 'rigid', got {blend_mode!r}")
        if head not in (None, "controllers"):
            raise ValueError(f"head must be 'controllers' or None, got {head!r}")
        if not 0 < temporal_alpha <= 1:
            raise ValueError(f"temporal_alpha must be in (0, 1], got {temporal_alpha}")
        self.mesh, self.camera = mesh, camera
        self._P_inv = camera.P_inv
        self.controllers = (
            find_controllers(mesh, camera, **(controller_options or {})) if controllers is None else controllers
        )
        K = len(self.controllers)
        self.weights_kind, self.k = weights, k
        self.depth_norm = depth_norm
        self.blend_mode = blend_mode
        self.temporal_alpha = float(temporal_alpha)
        self.depth_jump_m = depth_jump_rel * mesh.scale
        self.outlier_m = None if outlier_rel is None else outlier_rel * mesh.scale
        self.min_valid = max(1, int(np.ceil(min_valid_fraction * K)))
        self.strict = strict
        self._build_weights(weights, k, eps_rel, smooth_vertices, cache_dir)
        self._read_rest()
        from vfa.retarget.rigid import STABLE_LANDMARKS

        self.head = head
        self.smooth_controllers, self.smooth_vertices = smooth_controllers, smooth_vertices
        self.one_euro, self.head_one_euro = one_euro, head_one_euro
        self.offsets_one_euro = offsets_one_euro
        # relative to the face (the controllers' extent), not the mesh: shoulders or hair would widen it
        pts = np.asarray(self.controllers.points, np.float64)
        self.dead_band = (None if dead_band_rel is None
                          else float(dead_band_rel) * float(np.linalg.norm(pts.max(0) - pts.min(0))))
        self.fps = 30.0
        stable = np.isin(self.controllers.landmark, STABLE_LANDMARKS)
        self._stable = stable if stable.sum() >= 6 else np.ones(K, dtype=bool)
        self._rigid_tol = 0.004 * mesh.scale
        self._rigid_k = "geodesic" if rigid_parts in (True, "geodesic") else int(rigid_parts)
        self._rigid_parts = self._find_rigid_parts(k) if rigid_parts else []
        si = mesh.source_index
        self._identity_order = len(si) == mesh.n_vertices and np.array_equal(si, np.arange(len(si)))
        self.reset()

    def _build_weights(self, weights: str, k: int, eps_rel: float, smooth_vertices, cache_dir) -> None:
        """``self.knn``, ``self.skin`` (the blending weights) and ``self._neighbours (K, k)`` (each
        controller's geodesic neighbourhood: rigid option, outlier test, rigid parts)."""
        mesh, c = self.mesh, self.controllers
        K = len(c)
        if weights == "geodesic":
            self.solver = GeodesicSolver.cached(mesh.vertices, mesh.faces, cache_dir=cache_dir)
            knn = self.solver.knn(c.tri, c.bary, k=k)
        else:
            self.solver = None
            knn = knn_euclidean(mesh.vertices, c.points, k=k)
        self.knn = knn
        self.skin = SkinWeights.from_knn(knn.index, knn.dist, K, eps=(eps_rel * mesh.scale) ** 2)
        if smooth_vertices is not None:
            from vfa.retarget.filters import smoothed_weights

            self.skin = smoothed_weights(self.skin, mesh.faces, *smooth_vertices)
        # geodesic neighbourhoods of the controllers: the k nearest controllers of the corner
        # vertex with the largest barycentric weight
        corner = mesh.faces[c.tri, np.argmax(c.bary, axis=1)]
        if weights == "geodesic":
            nbr = knn.index[corner]
        else:  # the ablation changes the blending weights only, not the tracking
            gknn = GeodesicSolver.cached(mesh.vertices, mesh.faces, cache_dir=cache_dir).knn(c.tri, c.bary, k=k)
            nbr = gknn.index[corner]
        self._neighbours = np.where(nbr >= 0, nbr, np.arange(K)[:, None])

    def _read_rest(self) -> None:
        """Rest positions read through the same path as the frames (bilinear depth of the source
        render at the controller pixel, unprojected), so that an identity flow with the source
        depth gives exactly zero motion; controllers whose rest depth cannot be read (silhouette)
        are never tracked. Sets ``source_uv``, ``rest_depth``, ``trackable``, ``rest_points``."""
        from vfa.geometry.render import Renderer

        mesh, camera, c = self.mesh, self.camera, self.controllers
        self.source_uv = camera.project(c.points.astype(np.float64))[:, :2]
        self.rest_depth = Renderer(mesh).render(camera, shading="none").depth
        rest = track_controllers(
            np.stack(np.meshgrid(np.arange(camera.width, dtype=np.float64),
                                 np.arange(camera.height, dtype=np.float64)), axis=-1),
            self.rest_depth.astype(np.float64), camera, self.source_uv, max_depth_jump_m=self.depth_jump_m)
        self.trackable = rest.valid
        self.rest_points = np.where(rest.valid[:, None], rest.positions, c.points)
        self._source_rest = (self.rest_points.copy(), self.trackable.copy())

    def _find_rigid_parts(self, k: int) -> list:
        """``[(vertices (n,), controllers (m,), weights (m,))]`` of the components without a controller."""
        mesh, c = self.mesh, self.controllers
        labels = mesh.component_labels
        held = np.unique(labels[mesh.faces[c.tri, 0]])
        parts = []
        for lab in np.setdiff1d(np.unique(labels[mesh.faces.ravel()]), held):
            verts = np.flatnonzero(labels == lab)
            centre = mesh.vertices[verts].mean(0)
            if self._rigid_k == "geodesic":  # the nearest controller and its geodesic neighbours
                near = int(np.argmin(np.linalg.norm(c.points - centre, axis=1)))
                ctrl = np.unique(np.r_[near, self._neighbours[near]])
            else:
                ctrl = knn_euclidean(centre[None], c.points, k=min(self._rigid_k, len(c))).index[0]
            w = 1.0 / (np.linalg.norm(c.points[ctrl] - centre, axis=1) ** 2 + (1e-3 * mesh.scale) ** 2)
            parts.append((verts, ctrl, w / w.sum()))
        return parts

    def _move_rigid_parts(self, out: np.ndarray, moved: np.ndarray, valid: np.ndarray, head=None) -> None:
        """Overwrite ``out``'s rigid parts with the best rigid fit of their controllers (in place),
        followed by the head's rigid motion ``head = (R, t)`` when given."""
        from vfa.retarget.rigid import apply_rigid, kabsch

        for verts, ctrl, w in self._rigid_parts:
            ok = valid[ctrl]
            if ok.sum() < 3:  # stays blended like the rest (and moved with the head)
                continue
            R, t = kabsch(self.rest_points[ctrl[ok]], moved[ctrl[ok]], w[ok])
            x = apply_rigid(self.mesh.vertices[verts], R, t)
            out[verts] = x if head is None else apply_rigid(x, *head)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget temporal state, statistics and any :meth:`rebase` (start of a new clip)."""
        self.rest_points, self.trackable = (a.copy() for a in self._source_rest)
        self._filtered = None
        self._last = None
        self.last_head = (np.eye(3), np.zeros(3))  # the rigid head motion factored out of the last frame
        self._euro = None
        self._head_euro = None
        self._offsets_euro = None
        self.stats = {"frames": 0, "frames_fallback": 0, "vertices_without_controller": 0}
        self.stats.update({f"dropped_{r}": 0 for r in REASONS + ("outlier",)})

    def rebase(self, flow, animated_depth) -> int:
        """Measure controller motion from this frame's tracked positions instead of the source
        render's (until :meth:`reset`).

        Called with the network's output for the reference driving frame, this cancels what the
        network gets wrong about the source itself (a depth offset, a slightly shifted flow):
        only the change from the reference frame moves the avatar, and the reference frame gives
        exactly the rest shape. Controllers not trackable in this frame stay off. Returns how
        many controllers remain trackable.
        """
        tr = self.track(flow, animated_depth)
        ok = tr.valid & self.trackable
        self.rest_points = np.where(ok[:, None], tr.positions, self.rest_points)
        self.trackable = ok
        return int(ok.sum())

    # ------------------------------------------------------------------ per frame
    def _check(self, flow, depth):
        H, W = self.camera.height, self.camera.width
        f = to_numpy_frame(flow, "flow", (2,), keep_dtype=True)
        if f.shape != (H, W, 2):
            raise InputError(f"flow should be ({H}, {W}, 2) grid_sample coordinates (or (1, {H}, {W}, 2)), got shape {f.shape}")
        d = to_numpy_frame(depth, "depth", ())
        if d.ndim == 3 and d.shape[0] == 1:
            d = d[0]
        if d.shape != (H, W):
            raise InputError(f"animated depth should be ({H}, {W}) (or (1, 1, {H}, {W})), got shape {d.shape}")
        if self.depth_norm is not None:
            fin = np.isfinite(d)
            d = np.where(fin, self.depth_norm.denormalize(np.where(fin, d, 0.0)), np.nan)
        return f, d

    def track(self, flow, animated_depth):
        """Controller tracking only: a :class:`vfa.retarget.track.TrackResult` for one frame."""
        f, d = self._check(flow, animated_depth)
        return track_controllers(f, d, self.camera, self.source_uv, max_depth_jump_m=self.depth_jump_m,
                                 grid=True, P_inv=self._P_inv)

    def _outliers(self, t: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """``(K,)`` True where a valid controller's translation is far from the median of its
        valid geodesic neighbours' (at least 3 of them)."""
        nb = self._neighbours
        K = len(t)
        ok = valid[nb] & (nb != np.arange(K)[:, None])
        T = np.where(ok[..., None], t[nb], np.nan)
        n = ok.sum(1)
        enough = n >= 3
        # per-axis median of the valid neighbours: sort puts the NaNs last
        Ts = np.sort(T, axis=1)
        lo = np.take_along_axis(Ts, np.maximum((n - 1) // 2, 0)[:, None, None].repeat(3, 2), axis=1)[:, 0]
        hi = np.take_along_axis(Ts, np.maximum(n // 2, 0)[:, None, None].repeat(3, 2), axis=1)[:, 0]
        med = np.where(enough[:, None], 0.5 * (lo + hi), 0.0)
        dev = np.linalg.norm(np.nan_to_num(t) - med, axis=1)
        return valid & enough & (dev > self.outlier_m)

    def head_motion(self, X: np.ndarray, valid: np.ndarray):
        """The rigid ``(R, t)`` (world) of the stable controllers from rest to ``X (K, 3)``
        (robust, :func:`vfa.retarget.rigid.robust_rigid`); identity with fewer than 3 of them."""
        from vfa.retarget.rigid import robust_rigid

        fit = robust_rigid(self.rest_points, X, valid & self._stable, min_scale=self._rigid_tol)
        if fit is None:
            fit = robust_rigid(self.rest_points, X, valid, min_scale=self._rigid_tol)
        return (np.eye(3), np.zeros(3)) if fit is None else fit[:2]

    def _filter_head(self, R, t):
        from scipy.spatial.transform import Rotation

        from vfa.retarget.filters import OneEuro

        if self._head_euro is None:
            self._head_euro = OneEuro(self.fps, *self.head_one_euro)
        x = np.concatenate([Rotation.from_matrix(R).as_rotvec(), t])[None]
        y = self._head_euro(x)[0]
        return Rotation.from_rotvec(y[:3]).as_matrix(), y[3:]

    def _usable(self, tr) -> np.ndarray:
        """``(K,)`` the controllers of this frame's tracking ``tr`` to blend: tracked, trackable at
        rest, not outliers (:meth:`_outliers`); counts the frame and the dropped ones in ``stats``."""
        self.stats["frames"] += 1
        for r, n in tr.counts.items():
            self.stats[f"dropped_{r}"] += n
        valid = tr.valid & self.trackable
        if self.outlier_m is not None and valid.any():
            out_mask = self._outliers(tr.positions - self.rest_points, valid)
            tr.counts["outlier"] = int(out_mask.sum())
            self.stats["dropped_outlier"] += int(out_mask.sum())
            valid = valid & ~out_mask
        return valid

    def _fallback(self, tr, valid: np.ndarray) -> np.ndarray:
        """Too few controllers: raise when ``strict``, else warn, count and keep the previous frame."""
        msg = (f"only {int(valid.sum())} of {len(valid)} controllers could be tracked in this frame "
               f"(dropped: {', '.join(f'{k} {v}' for k, v in tr.counts.items() if v)})")
        if self.strict:
            raise InputError(msg)
        self.stats["frames_fallback"] += 1
        warnings.warn(msg + "; keeping the previous frame", RuntimeWarning, stacklevel=3)
        return self.mesh.vertices.copy() if self._last is None else self._last.copy()

    def deform_cleaned(self, flow, animated_depth, offsets=None, head_pose=None) -> np.ndarray:
        """As :meth:`deform`, in the cleaned mesh's vertex order, float64 ``(V, 3)``.

        ``offsets = (offset (K, 3) world metres, mask (K,) bool)`` adds ``offset`` to the tracked
        motion of the masked controllers that are tracked in this frame (the eyelid motion of
        :class:`vfa.retarget.landmarks.EyelidDriver`), after the temporal and controller filters
        (in the head's frame); None: the flow alone.
        ``head_pose = (R (3,3), t (3,))``: the head's rigid motion from rest in world coordinates,
        measured elsewhere (``vfa animate --head depth``): the controllers' own rigid motion is
        factored out as with ``head='controllers'`` and this one applied instead."""
        tr = self.track(flow, animated_depth)
        valid = self._usable(tr)
        if valid.sum() < self.min_valid:
            return self._fallback(tr, valid)
        X = tr.positions
        if self.temporal_alpha < 1:
            if self._filtered is None:
                self._filtered = np.where(valid[:, None], X, self.rest_points)
            else:
                a = self.temporal_alpha
                self._filtered = np.where(valid[:, None], a * X + (1 - a) * self._filtered, self._filtered)
            X = np.where(valid[:, None], self._filtered, X)
        if offsets is not None:
            off, mask = offsets
            off = np.asarray(off, dtype=np.float64)
            if off.shape != X.shape or np.shape(mask) != (len(X),):
                raise ValueError(f"offsets should be ({len(X)}, 3) with a ({len(X)},) mask, "
                                 f"got {off.shape} and {np.shape(mask)}")
            on = valid & np.asarray(mask, dtype=bool)
            added = np.where(on[:, None], off, 0.0)
            if self.offsets_one_euro is not None:
                from vfa.retarget.filters import OneEuro

                if self._offsets_euro is None:
                    self._offsets_euro = OneEuro(self.fps, *self.offsets_one_euro)
                added = np.where(on[:, None], self._offsets_euro(added, on), 0.0)
        R_h, t_h = np.eye(3), np.zeros(3)
        R_in = R_h
        if self.head is not None or head_pose is not None:
            R_h, t_h = self.head_motion(X, valid)
            R_in = R_h
            X = np.where(valid[:, None], (X - t_h) @ R_h, X)  # R^T (X - t): the head's frame
            if head_pose is not None:
                R_h, t_h = (np.asarray(a, dtype=np.float64) for a in head_pose)
        if self.head_one_euro is not None and (self.head is not None or head_pose is not None):
            R_h, t_h = self._filter_head(R_h, t_h)
        self.last_head = (R_h, t_h)
        t = np.where(valid[:, None], X - self.rest_points, 0.0)
        if self.one_euro is not None:
            from vfa.retarget.filters import OneEuro

            if self._euro is None:
                self._euro = OneEuro(self.fps, *self.one_euro)
            t = np.where(valid[:, None], self._euro(t, valid), 0.0)
        if self.smooth_controllers is not None:
            from vfa.retarget.filters import smooth_on_graph

            t = np.where(valid[:, None], smooth_on_graph(t, self._neighbours, valid, *self.smooth_controllers), 0.0)
        if self.dead_band is not None:  # a soft gate: displacements well within the band vanish
            n4 = (t * t).sum(1, keepdims=True) ** 2
            t = t * (n4 / (n4 + self.dead_band ** 4))
        if offsets is not None:  # measured motion (eyelids): after the filters, which would lag a blink
            t = t + added @ R_in
        head_T = (R_h, t_h) if (self.head is not None or head_pose is not None) else None
        if self.blend_mode == "rigid":
            moved = self.rest_points + t
            R = kabsch_rotations(self.rest_points, moved, self._neighbours, valid)
            out, n_bad = blend(self.mesh.vertices, self.skin, t, valid, rotations=R, centers=self.rest_points,
                               transform=head_T)
        else:
            out, n_bad = blend(self.mesh.vertices, self.skin, t, valid, transform=head_T)
        self.stats["vertices_without_controller"] += n_bad
        if self._rigid_parts:
            self._move_rigid_parts(out, self.rest_points + t, valid, head_T)
        self._last = out
        return out

    def deform(self, flow, animated_depth) -> np.ndarray:
        """One frame: backward flow ``(H, W, 2)`` in ``grid_sample`` coordinates (animated ->
        source) and animated depth ``(H, W)`` (metres, 0 = background; or the normalised channel
        when ``depth_norm`` is set) -> deformed vertices ``(V_src, 3)`` float32 in the user's
        vertex order. Raises :class:`InputError` for wrong shapes."""
        out = self.deform_cleaned(flow, animated_depth)
        if self._identity_order:
            return out.astype(np.float32)
        return self.mesh.to_source_order(out).astype(np.float32)
