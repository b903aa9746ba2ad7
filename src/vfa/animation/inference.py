"""Inference with a trained animation network: ``Animator.from_pretrained(path).animate(source, driving)``.

* :class:`Animator` - eval-mode wrapper with batching (:meth:`Animator.animate`,
  :meth:`Animator.animate_stream`);
* :class:`AnimationSession` - one source (and reference driving frame) encoded once, then only the
  driving frames cost: what ``vfa animate`` runs per batch.

All tensors ``(B,C_img,H,W)`` in [-1,1] (RGB + normalised depth, DESIGN "Network tensors").

The model may be VFA's :class:`~vfa.animation.model.RGBDAnimator` or a baseline of
:mod:`vfa.animation.baselines` (FOMM, OSFV, DaGAN: their ``dense_flow`` per batch, the source's
keypoints recomputed each time). ``flow``: which flow :meth:`AnimationSession.animate` returns
for VFA: ``"dense"`` the distilled dense flow generator's (the paper's, default) or
``"generator"`` the generator's own final-level flow (ablation, issue 16); a baseline has one flow.
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterable, Iterator

import torch
from torch import Tensor

from .landmark_motion import frame_landmarks, landmark_features
from .model import RGBDAnimator, check_frames
from .persist import load_pretrained

__all__ = ["Animator", "AnimationSession", "torch_threads", "FLOW_SOURCES"]

FLOW_SOURCES = ("dense", "generator")


class Animator:
    """Inference-only wrapper: encodes the source once, animates batches of driving frames.

    ``Animator.from_pretrained(path).animate(source, driving, driving_ref) -> (rgbd, flow)``.
    """

    def __init__(self, model: RGBDAnimator, device: torch.device | str | None = None, batch_size: int = 8,
                 flow: str = "dense", landmark_motion: bool = True):
        if batch_size < 1:
            raise ValueError(f"batch_size should be >= 1, got {batch_size}")
        if flow not in FLOW_SOURCES:
            raise ValueError(f"flow should be one of {FLOW_SOURCES}, got {flow!r}")
        self.flow = flow
        # a model with a landmark motion term (not in the paper): False runs it without (the paper's encoder alone)
        self.landmark_motion = bool(landmark_motion)
        if device is not None:
            model = model.to(device)
        self.model = model.eval()
        self.config = model.config
        self.batch_size = batch_size

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, device: torch.device | str | None = None,
                        batch_size: int = 8, flow: str = "dense", landmark_motion: bool = True) -> "Animator":
        """Load any checkpoint :func:`vfa.animation.persist.load_pretrained` reads: a
        :func:`~vfa.animation.persist.save_model` file or directory, a trainer checkpoint, a LIA
        checkpoint. Raises :class:`vfa.errors.InputError` for what it cannot read."""
        return cls(load_pretrained(path, map_location="cpu"), device=device, batch_size=batch_size, flow=flow,
                   landmark_motion=landmark_motion)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.model.parameters()).dtype

    def _prep(self, name: str, x: Tensor | None) -> Tensor | None:
        if x is None:
            return None
        if not isinstance(x, Tensor):
            raise TypeError(f"{name} should be a torch.Tensor, got {type(x).__name__}")
        if x.ndim == 3:
            x = x[None]
        check_frames(name, x, self.config)
        return x.to(device=self.device, dtype=self.dtype)

    @torch.no_grad()
    def animate(self, source: Tensor, driving: Tensor, driving_ref: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Animate a source frame with driving frames.

        Args:
            source: ``(C_img,H,W)``, ``(1,C_img,H,W)`` or ``(T,C_img,H,W)`` in [-1,1].
            driving: ``(T,C_img,H,W)`` (or one frame ``(C_img,H,W)``).
            driving_ref: ``(C_img,H,W)`` or ``(1,C_img,H,W)`` reference driving frame ``D_0`` for
                relative (cross-identity) driving, or None (absolute, same identity).

        Returns:
            ``(rgbd (T,C_img,H,W) clamped to [-1,1], flow (T,H,W,2))`` on ``driving``'s device:
            the animated frames ``D_hat`` and the dense flows ``Phi`` (animated -> source,
            ``grid_sample`` coordinates, ``align_corners=False``).
        """
        out_device = driving.device if isinstance(driving, Tensor) else None
        src = self._prep("source", source)
        drv = self._prep("driving", driving)
        t = drv.shape[0]
        if src.shape[0] not in (1, t):
            raise ValueError(f"source has {src.shape[0]} frames; expected 1 or {t} (driving)")
        rgbds, flows = [], []
        if src.shape[0] == 1:
            chunks = (drv[i:i + self.batch_size] for i in range(0, t, self.batch_size))
            for rgbd, flow in self.animate_stream(src, chunks, driving_ref=driving_ref):
                rgbds.append(rgbd)
                flows.append(flow)
        else:  # one source per driving frame
            for i in range(0, t, self.batch_size):
                sl = slice(i, i + self.batch_size)
                for rgbd, flow in self.animate_stream(src[sl], [drv[sl]], driving_ref=driving_ref):
                    rgbds.append(rgbd)
                    flows.append(flow)
        rgbd, flow = torch.cat(rgbds), torch.cat(flows)
        if out_device is not None:
            rgbd, flow = rgbd.to(out_device), flow.to(out_device)
        return rgbd, flow

    @torch.no_grad()
    def animate_stream(self, source: Tensor, driving: Iterable[Tensor],
                       driving_ref: Tensor | str | None = None) -> Iterator[tuple[Tensor, Tensor]]:
        """Animate a stream of driving frames in batches; memory does not grow with clip length.

        Args:
            source: ``(C_img,H,W)`` or ``(B_s,C_img,H,W)`` (``B_s`` 1, or equal to every batch).
            driving: iterable of frames ``(C_img,H,W)`` or batches ``(b,C_img,H,W)``; regrouped into
                batches of ``batch_size`` frames.
            driving_ref: reference frame ``D_0`` (relative mode), ``"first"`` (the first driving
                frame of the stream), or None (absolute mode).

        Yields:
            ``(rgbd (b,C_img,H,W) clamped to [-1,1], flow (b,H,W,2))`` on the model's device.
        """
        session = self.session(source, driving_ref)

        def run(batch: list[Tensor]) -> tuple[Tensor, Tensor]:
            return session.animate(torch.cat(batch))

        pending: list[Tensor] = []
        n = 0
        for frame in driving:
            x = self._prep("driving", frame)
            pending.append(x)
            n += x.shape[0]
            if n >= self.batch_size:
                yield run(pending)
                pending, n = [], 0
        if pending:
            yield run(pending)

    @torch.no_grad()
    def session(self, source: Tensor, driving_ref: Tensor | str | None = None) -> "AnimationSession":
        """Encode ``source`` (and ``driving_ref``) once for many calls; see :class:`AnimationSession`."""
        return AnimationSession(self, source, driving_ref)


class AnimationSession:
    """One source (and reference) encoded once; :meth:`animate` then costs only the driving
    frames. ``driving_ref``: a frame ``D_0`` (relative mode), ``"first"`` (the first driving frame
    seen), or None (absolute mode)."""

    def __init__(self, animator: Animator, source: Tensor, driving_ref: Tensor | str | None = None):
        m = animator.model
        self.animator, self.driving_ref = animator, driving_ref
        self.src = animator._prep("source", source)
        self.keypoint_model = not isinstance(m, RGBDAnimator)  # a baseline: dense_flow per batch
        self.ref = None
        # a landmark motion term (not in the paper): MediaPipe's landmarks of the reference frame,
        # found once; frames where no face is found get no term and are counted
        has_term = (not self.keypoint_model) and m.landmark_motion is not None
        self.landmarks = has_term and animator.landmark_motion
        self._no_term = has_term and not animator.landmark_motion  # the term held at zero
        self.landmarks_ref = None
        self.landmark_misses = 0
        if not self.keypoint_model:
            self.z_s, self.feats, self.alpha_s = m.encode(self.src)
            self.reading_s = m.source_reading(self.src)
        self.alpha_r = None
        if isinstance(driving_ref, str):
            if driving_ref != "first":
                raise ValueError(f"driving_ref should be a frame, 'first' or None, got {driving_ref!r}")
        elif driving_ref is not None:
            ref = animator._prep("driving_ref", driving_ref)
            if ref.shape[0] != 1:
                raise ValueError(f"driving_ref should be one frame, got {ref.shape[0]}")
            self.ref = ref
            if not self.keypoint_model:
                self.alpha_r = m.encode(ref)[2]
                if self.landmarks:
                    self.landmarks_ref = frame_landmarks(ref)
        elif self.landmarks:  # absolute mode: the motion is relative to the source, as in training
            self.landmarks_ref = frame_landmarks(self.src)

    def _landmark_term(self, d: Tensor, lm_d) -> Tensor | None:
        if self._no_term:
            return d.new_zeros(d.shape[0], self.animator.config.motion_dim)
        if not self.landmarks:
            return None
        feature, valid = landmark_features(self.landmarks_ref, lm_d)
        self.landmark_misses += int((~valid).sum())
        return self.animator.model.landmark_motion(feature, valid).to(d.dtype)

    @torch.no_grad()
    def animate(self, driving: Tensor) -> tuple[Tensor, Tensor]:
        """Driving frames ``(b,C_img,H,W)`` -> ``(rgbd (b,C_img,H,W) clamped to [-1,1], flow (b,H,W,2))``."""
        m = self.animator.model
        d = self.animator._prep("driving", driving)
        if self.src.shape[0] not in (1, d.shape[0]):
            raise ValueError(f"source has batch {self.src.shape[0]}; expected 1 or {d.shape[0]} (driving)")
        if self.keypoint_model:
            if self.driving_ref == "first" and self.ref is None:
                self.ref = d[:1]
            out = m.dense_flow(self.src, d, driving_ref=self.ref)
            return out["rgbd"].clamp(-1, 1), out["flow"]
        alpha_d = m.encode(d)[2]
        lm_d = frame_landmarks(d) if self.landmarks else None
        if self.driving_ref == "first" and self.alpha_r is None:
            self.alpha_r = alpha_d[:1]
            if self.landmarks:
                self.landmarks_ref = lm_d[:1]
        relative = self.alpha_r is not None
        latent = m.compose_latent(self.z_s, alpha_d, self.alpha_r, self.alpha_s if relative else None,
                                  self.reading_s, self._landmark_term(d, lm_d))
        out = m.decode(self.src, self.feats, latent)
        if self.animator.flow == "generator":  # ablation: the generator's own final-level flow
            return out["rgbd"].clamp(-1, 1), out["flow"]
        df = m.flow_generator(out["source"], out["flow_logits"], latent)
        return out["rgbd"].clamp(-1, 1), df["flow"]


@contextlib.contextmanager
def torch_threads(n: int | None):
    """torch's CPU threads set to ``n`` inside the block and restored after (None: left alone);
    ``vfa animate --threads`` without changing the rest of the process for good."""
    old = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)
