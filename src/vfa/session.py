"""One animation session: a driving RGBD stream in, a stream of typed :class:`AnimatedFrame` out.

Per driving frame: the clip's preprocessing (:meth:`vfa.data.preprocess.ClipPreprocessor.for_clip`,
the same rule as training) turns it into a face crop and a network tensor; then either

* ``--motion vfa``: frames are batched through the animation network
  (:class:`vfa.animation.inference.AnimationSession`: the animated RGBD frame and the dense flow
  ``Phi``), and the retargeter moves the controllers through them, with the head's rigid motion
  from the driving depth (``--head depth``, which also steadies the frames the network sees:
  :mod:`vfa.data.steady`) and the eyelids from MediaPipe (``--eyes landmarks``) when those are
  on; both measured on the crop as it came; or
* ``--motion landmarks`` (the baseline): MediaPipe landmarks relative to the first frame move the
  controllers directly.

A frame where MediaPipe finds no face holds the last pose (and is counted). The first frame is the
reference pose: it must show the face. Writers (:mod:`vfa.export.writers`) and evaluations
consume the same stream.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import asdict, dataclass
from typing import Iterator

import numpy as np

from vfa.avatar import AvatarSetup
from vfa.errors import InputError

__all__ = ["AnimatedFrame", "DrivingSession"]


@dataclass
class AnimatedFrame:
    """One frame of an animation session (``h = w``: the network size, or ``PREVIEW_SIZE`` for
    the landmark baseline; ``V``: the mesh's cleaned vertices, ``V_src``: the file's)."""

    index: int
    positions: np.ndarray  # (V,3) float64 deformed mesh, internal frame (metres, Y-up), mesh order
    file_positions: np.ndarray  # (V_src,3) float32 the same, in the file's units, axes and vertex order
    driving: np.ndarray  # (h,w,3) uint8 the driving frame's face crop
    animated_color: np.ndarray  # (h,w,3) uint8 the network's animated frame (baseline: the crop)
    animated_depth: np.ndarray  # (h,w) float32 its normalised depth in [-1,1] (background -1)
    flow: np.ndarray | None  # (H,W,2) dense flow Phi at retarget resolution (network frames only)
    has_face: bool  # False: no face found, the last pose is held


class DrivingSession:
    """Animate ``setup``'s avatar with ``stream``; iterate :meth:`frames`.

    ``animator``: a :class:`vfa.animation.inference.Animator` (``--motion vfa``) or None (the
    landmark baseline). ``opts``: :class:`vfa.pipeline.AnimateOptions`. ``avatar``, ``driving``:
    the paths named in errors. After iterating, :attr:`counts`, :attr:`timings` and :meth:`stats`
    describe the run."""

    def __init__(self, setup: AvatarSetup, stream, animator, opts, avatar, driving):
        self.setup, self.stream, self.animator, self.opts = setup, stream, animator, opts
        self.avatar, self.driving = avatar, driving
        sigma = opts.smooth_frames
        if not (isinstance(sigma, (int, float)) and 0 <= sigma <= 10):
            raise InputError(f"--smooth-frames must be between 0 and 10 frames, got {sigma!r}")
        self.retargeter = setup.retargeter
        self.retargeter.fps = float(stream.fps)
        self.counts = {"frames": 0, "no_face": 0, "network_frames": 0}
        self.timings = {"network_s": 0.0, "retarget_s": 0.0, "read_s": 0.0}
        self.baseline = self.head = self.eyes = self.steadier = None
        self._smoothing = animator is not None and bool(sigma)  # frames() smooths over time
        if animator is None:
            self._setup_baseline()
        else:
            self._setup_network_drivers()
        self.net_size = setup.net_camera.width

    # -- drivers ---------------------------------------------------------------------------------
    def _setup_baseline(self) -> None:
        from vfa.retarget.landmarks import LandmarkRetargeter

        try:
            self.baseline = LandmarkRetargeter(self.retargeter)
        except ValueError as err:
            raise InputError(f"--motion landmarks: {err}", self.avatar) from None

    def _setup_network_drivers(self) -> None:
        """``--head depth`` and ``--eyes landmarks`` (each off, with a warning, where the avatar
        cannot have it)."""
        detector = None
        if self.opts.head in ("depth", "depth-landmarks"):
            from vfa.retarget.headpose import DepthHeadPose, LastDetection

            detector = LastDetection()
            try:
                self.head = DepthHeadPose(self.retargeter, detector,
                                          refine="icp" if self.opts.head == "depth" else None)
            except ValueError as err:  # controllers from a file, or too few on the skull
                warnings.warn(f"--head depth is off for this avatar ({err}); the network's head motion",
                              UserWarning)
        if self.head is not None and self.opts.steady:
            from vfa.data.steady import DrivingSteadier

            self.steadier = DrivingSteadier()
        if self.opts.eyes == "landmarks" and (self.retargeter.controllers.landmark >= 0).any():
            from vfa.retarget.landmarks import EyelidDriver

            try:
                eyes = EyelidDriver(self.retargeter, detector)
            except ValueError as err:  # no face on the avatar's render for its scale: the flow alone
                warnings.warn(f"--eyes landmarks is off for this avatar ({err})", UserWarning)
            else:
                self.eyes = eyes if eyes.mask.any() else None

    # -- the stream ------------------------------------------------------------------------------
    def frame_cap(self) -> int | None:
        """How many frames :meth:`frames` yields at most (None: the stream does not say)."""
        cap, most = self.stream.n_frames, self.opts.max_frames
        return cap if most is None else (most if cap is None else min(cap, most))

    def frames(self) -> Iterator[AnimatedFrame]:
        """Every animated frame, in the driving clip's order (at most ``opts.max_frames``); with
        ``--motion vfa`` and ``opts.smooth_frames`` > 0 the vertex positions are smoothed over
        time (:class:`vfa.retarget.filters.CenteredSmoother`: frames come out ``ceil(2 sigma)``
        frames late, the first one unchanged; a held frame without a face is smoothed like the
        others)."""
        if not self._smoothing:
            yield from self._frames()
            return
        from dataclasses import replace

        from vfa.retarget.filters import CenteredSmoother

        smoother = CenteredSmoother(self.opts.smooth_frames)
        waiting: list[AnimatedFrame] = []

        def done(outputs):
            for P in outputs:
                yield replace(waiting.pop(0), positions=P, file_positions=self._file_positions(P))

        for f in self._frames():
            waiting.append(f)
            yield from done(smoother.push(f.positions))
        yield from done(smoother.flush())

    def _frames(self) -> Iterator[AnimatedFrame]:
        """:meth:`frames` before the temporal smoothing."""
        from vfa.data.preprocess import ClipPreprocessor, detect_face_landmarks

        setup, opts = self.setup, self.opts
        cap = self.frame_cap()
        pre = ClipPreprocessor.for_stream(self.stream, self.net_size, opts.crop_face, opts.crop_scale)
        self._last = setup.mesh.vertices
        self._ref_t = self._session = None
        pending: list = []  # (frame tensor, crop colour, (eyelids, head)) waiting for a network batch
        t_read = time.perf_counter()
        for frame in self.stream:
            self.timings["read_s"] += time.perf_counter() - t_read
            if cap is not None and self.counts["frames"] + len(pending) >= cap:
                break
            color, depth, K_crop = self._crop(pre, frame)
            has_face = detect_face_landmarks(color) is not None
            if not has_face and self.counts["frames"] == 0 and not pending:
                raise InputError("first frame: no face found (the performer's face must be visible "
                                 "in the first frame, which is the reference pose)", self.driving)
            if not has_face:
                self.counts["no_face"] += 1
                yield from self._flush(pending)  # keep the order of frames
                yield self._held(color)
            elif self.baseline is not None:
                yield self._baseline_frame(pre, color, depth, K_crop)
            else:
                x, drivers = self._network_input(pre, color, depth, K_crop)
                if self._ref_t is None:
                    self._ref_t = x[None]
                pending.append((x, color, drivers))
                if len(pending) >= opts.batch_size:
                    yield from self._flush(pending)
            t_read = time.perf_counter()
        yield from self._flush(pending)
        if self.counts["frames"] == 0:
            raise InputError("no frames could be animated", self.driving)

    def _network_input(self, pre, color, depth, K):
        """A face crop's network tensor (steadied with ``opts.steady``) and its ``(eyelid offsets,
        head pose)`` for the retargeter (None where that driver is off), measured on the crop."""
        from vfa.data.preprocess import to_tensor

        t = time.perf_counter()
        off = None if self.eyes is None else self.eyes.offsets(color, depth, K)
        pose = None if self.head is None else self.head.observe(color, depth, K)
        if self.steadier is not None:
            color, depth = self.steadier(color, depth, K, self.head.driving_motion, self.head.reference_points)
        self.timings["retarget_s"] += time.perf_counter() - t  # the drivers' share of retargeting
        return to_tensor(color, depth, pre.depth_norm), (off, pose)

    def _crop(self, pre, frame):
        """The frame's face crop ``(color, depth, K)``; the first frame fits the crop."""
        if not pre.fitted:
            try:
                pre.fit(frame.color, frame.depth)
            except ValueError as err:
                raise InputError(f"first frame: {err} (the performer's face must be visible in the "
                                 "first frame, which is the reference pose)", self.driving) from None
        return pre(frame.color, frame.depth, frame.K)

    def _frame(self, positions, driving, color, depth, flow, has_face: bool) -> AnimatedFrame:
        self._last = positions
        file_positions = None if self._smoothing else self._file_positions(positions)  # set once smoothed
        f = AnimatedFrame(self.counts["frames"], positions, file_positions, driving, color, depth, flow, has_face)
        self.counts["frames"] += 1
        return f

    def _file_positions(self, positions) -> np.ndarray:
        """``(V, 3)`` internal positions -> ``(V_src, 3)`` float32 in the file's units, axes and order."""
        return self.setup.frame.to_file(self.setup.mesh.to_source_order(positions)).astype(np.float32)

    def _held(self, color) -> AnimatedFrame:
        """A frame without a face: the last pose, beside the avatar's own source render."""
        s = self.setup
        return self._frame(self._last, color, s.source_color, s.depth_norm.normalize(s.source_depth), None, False)

    def _baseline_frame(self, pre, color, depth, K_crop) -> AnimatedFrame:
        t = time.perf_counter()
        clean = self.baseline.deform_cleaned(color, depth, K_crop)
        self.timings["retarget_s"] += time.perf_counter() - t
        return self._frame(clean, color, color, pre.depth_norm.normalize(depth), None, True)

    def _flush(self, pending: list) -> Iterator[AnimatedFrame]:
        """The pending frames through the network (one batch) and the retargeter."""
        if not pending:
            return
        rgbd_np, flow_np = self._network(pending)
        if self.opts.rebase and self.counts["network_frames"] == len(pending):
            # pending[0] is the reference frame: move the avatar by the change from it
            self.counts["controllers_after_rebase"] = self.retargeter.rebase(flow_np[0], rgbd_np[0, 3])
        for i, (_, drv_color, (off, pose)) in enumerate(pending):
            t = time.perf_counter()
            clean = self.retargeter.deform_cleaned(flow_np[i], rgbd_np[i, 3], offsets=off, head_pose=pose)
            self.timings["retarget_s"] += time.perf_counter() - t
            color = ((rgbd_np[i, :3].transpose(1, 2, 0) + 1) * 127.5).clip(0, 255).astype(np.uint8)
            yield self._frame(clean, drv_color, color, rgbd_np[i, 3], flow_np[i], True)
        pending.clear()

    def _network(self, pending: list) -> tuple[np.ndarray, np.ndarray]:
        """``(rgbd (b,4,H,W), flow (b,H,W,2))`` float32 of a batch, at the retarget resolution."""
        import torch
        import torch.nn.functional as F

        t = time.perf_counter()
        drv = torch.stack([p[0] for p in pending])
        if self._session is None:  # the source and the first driving frame, encoded once
            from vfa.data.preprocess import to_tensor

            s = self.setup
            source_t = to_tensor(s.source_color, s.source_depth, s.depth_norm)[None]
            self._session = self.animator.session(source_t, self._ref_t)
        rgbd, flow = self._session.animate(drv)
        size = self.setup.camera.height
        if self.net_size != self.setup.camera.width:  # retarget at the preview resolution
            rgbd = F.interpolate(rgbd, size=size, mode="bilinear", align_corners=False)
            flow = F.interpolate(flow.permute(0, 3, 1, 2), size=size, mode="bilinear",
                                 align_corners=False).permute(0, 2, 3, 1)
        self.timings["network_s"] += time.perf_counter() - t
        self.counts["network_frames"] += len(pending)
        return rgbd.float().cpu().numpy(), flow.float().cpu().numpy()

    def summary(self, total_s: float, timings: dict, n_glb: int, checkpoint) -> dict:
        """``summary.json`` of the run (after :meth:`frames`): counts, timings (``timings``: the
        writers' own), the drivers' counters, the avatar's frame, the options."""
        c, s, stream = self.counts, self.setup, self.stream
        return {
            "avatar": str(self.avatar), "driving": str(self.driving), "driving_format": stream.format_name,
            "driving_depth": "estimated" if stream.depth_estimated else "measured",
            "frames": c["frames"], "frames_without_face": c["no_face"], "frames_network": c["network_frames"],
            "controllers_after_rebase": c.get("controllers_after_rebase"), "glb_frames": n_glb,
            "fps": float(stream.fps), "fps_video": float(stream.fps), "seconds": round(total_s, 3),
            "frames_per_second": round(c["frames"] / max(total_s, 1e-9), 3),
            "timings_s": {k: round(v, 3) for k, v in {**s.timings, **self.timings, **timings}.items()},
            "retarget": {k: int(v) for k, v in self.retargeter.stats.items()},
            "eyes": None if self.eyes is None else self.eyes.stats,
            "head": None if self.head is None else self.head.stats,
            "steady": None if self.steadier is None else self.steadier.stats,
            # a network with a landmark motion term (not in the paper): frames MediaPipe found no face on
            "landmark_motion": ({"frames_without_face": self._session.landmark_misses}
                                if getattr(self._session, "landmarks", False) else None),
            "controllers": len(self.retargeter.controllers),
            "avatar_frame": s.frame.to_dict(), "vertices": len(s.mesh.source_vertices),
            "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self.opts).items()},
            "checkpoint": None if checkpoint is None else str(checkpoint),
        }
