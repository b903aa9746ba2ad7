"""The RGBD animation module (paper Sec. 3.1) and its inference API.

* :class:`RGBDAnimator` - the trainable network: shared :class:`~vfa.animation.encoder.Encoder`,
  :class:`~vfa.animation.motion.MotionDictionary`, :class:`~vfa.animation.generator.Generator`
  and :class:`~vfa.animation.flow.DenseFlowGenerator`, built from a
  :class:`~vfa.animation.config.ModelConfig`.
* :class:`Animator` - inference only: ``Animator.from_pretrained(path).animate(source, driving)``.

Latent composition (LIA's linear motion decomposition, DESIGN "Motion dictionary"):

* same identity (training, reconstruction): ``z_{S->D} = z_{S->R} + D_m(A_D)``;
* relative mode (cross-identity driving, ``driving_ref = D_0`` the first driving frame):
  ``z_{S->D} = z_{S->R} + D_m(A_D) - D_m(A_{D0}) + D_m(A_S)`` - the change of the driving motion
  is transferred, not the driving face.

All tensors ``(B,C_img,H,W)`` in [-1,1] (RGB + normalised depth, DESIGN "Network tensors").
"""

from __future__ import annotations

import os
from typing import Any, Iterable, Iterator

import torch
from torch import Tensor, nn

from .config import ModelConfig
from .encoder import Encoder
from .flow import DenseFlowGenerator
from .generator import Generator
from .layers import warp
from .motion import MotionDictionary

__all__ = ["RGBDAnimator", "Animator"]


def _check_frames(name: str, x: Tensor, config: ModelConfig) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} should be a torch.Tensor, got {type(x).__name__}")
    if x.ndim != 4 or x.shape[1] != config.image_channels or tuple(x.shape[-2:]) != (config.size, config.size):
        raise ValueError(
            f"{name} should have shape (B,{config.image_channels},{config.size},{config.size}), "
            f"got {tuple(x.shape)}"
        )
    if not x.is_floating_point():
        raise ValueError(f"{name} should be a floating-point tensor in [-1,1], got {x.dtype}")


def _broadcast_batch(name: str, x: Tensor, batch: int) -> Tensor:
    if x.shape[0] == batch:
        return x
    if x.shape[0] == 1:
        return x.expand(batch, *x.shape[1:])
    raise ValueError(f"{name} has batch {x.shape[0]}; expected 1 or {batch}")


class RGBDAnimator(nn.Module):
    """The RGBD animation network: encoder, motion dictionary, RGBD generator, dense flow generator.

    Submodules: ``encoder``, ``motion``, ``generator``, ``flow_generator``. Build it from a config
    (or a preset name): ``RGBDAnimator(ModelConfig.preset("tiny-64"))``.
    """

    def __init__(self, config: ModelConfig | str = "paper-256"):
        super().__init__()
        if isinstance(config, str):
            config = ModelConfig.preset(config)
        self.config = config
        self.encoder = Encoder(config)
        self.motion = MotionDictionary(config.latent_dim, config.motion_dim)
        self.generator = Generator(config)
        self.flow_generator = DenseFlowGenerator(config)

    # -- pieces ---------------------------------------------------------------------------------
    def encode(self, x: Tensor) -> tuple[Tensor, list[Tensor], Tensor]:
        """Encode frames ``(B,C_img,H,W)`` -> ``(z (B,latent_dim), feats (coarse..fine), A (B,motion_dim))``."""
        z, feats = self.encoder(x)
        return z, feats, self.encoder.magnitudes(z)

    def compose_latent(self, z_source: Tensor, alpha_driving: Tensor, alpha_ref: Tensor | None = None,
                       alpha_source: Tensor | None = None) -> Tensor:
        """``z_{S->D}`` from the source latent and motion magnitudes (broadcast over a batch of 1).

        Args:
            z_source: ``z_{S->R}`` ``(B|1,latent_dim)``.
            alpha_driving: ``A_D`` ``(B|1,motion_dim)``.
            alpha_ref: ``A_{D0}`` of the reference driving frame, or None for absolute mode.
            alpha_source: ``A_S`` (required with ``alpha_ref``).

        Returns:
            ``(B,latent_dim)``: ``z_S + D(A_D)`` or ``z_S + D(A_D) - D(A_D0) + D(A_S)``.
        """
        if alpha_ref is None:
            return z_source + self.motion(alpha_driving)
        if alpha_source is None:
            raise ValueError("relative mode needs alpha_source (the source's own motion magnitudes)")
        return z_source + self.motion(alpha_driving) - self.motion(alpha_ref) + self.motion(alpha_source)

    def decode(self, source: Tensor, feats: list[Tensor], latent: Tensor) -> dict[str, Any]:
        """Run the generator for ``latent (B,latent_dim)`` on the source features (batch 1 broadcasts).

        Returns the dict documented in :meth:`forward`.
        """
        b = latent.shape[0]
        feats = [_broadcast_batch("source features", f, b) for f in feats]
        source = _broadcast_batch("source", source, b)
        out = self.generator(latent, feats)
        out["flow"] = out["flows"][-1]
        out["mask"] = out["masks"][-1]
        out["warped"] = warp(source, out["flow"])
        out["latent"] = latent
        out["source"] = source
        return out

    # -- training forward -----------------------------------------------------------------------
    def forward(self, source: Tensor, driving: Tensor, driving_ref: Tensor | None = None,
                source_ref: Tensor | None = None) -> dict[str, Any]:
        """Animate ``source`` with the motion of ``driving``.

        Args:
            source: ``(B|1,C_img,H,W)`` source frames S in [-1,1].
            driving: ``(B,C_img,H,W)`` driving frames D.
            driving_ref: ``(B|1,C_img,H,W)`` reference driving frame D_0 (first frame of the driving
                clip); given, the latent is relative: ``z_S + D(A_D) - D(A_D0) + D(A_S)``.
            source_ref: ``(B|1,C_img,H,W)`` frame whose motion stands for ``A_S`` in relative mode
                (default: the source itself). Only valid with ``driving_ref``.

        Returns:
            dict with

            * ``rgbd (B,C_img,H,W)`` animated frame (not clamped);
            * ``flow (B,H,W,2)`` final-level backward flow, ``grid_sample`` coordinates
              (``align_corners=False``); ``mask (B,1,H,W)`` final-level occlusion mask;
            * ``flows`` / ``masks`` lists over the pyramid levels, coarse to fine
              (``(B,r,r,2)`` / ``(B,1,r,r)``, ``r = 8 .. H``);
            * ``warped (B,C_img,H,W)`` the source image backward-warped by ``flow``;
            * ``flow_logits (B,3,H,W)`` final-level logits (input of the dense flow generator),
              ``betas`` list of depth-dictionary magnitudes ``(B,M,r,r)``, ``latent (B,latent_dim)``
              ``z_{S->D}``, ``source (B,C_img,H,W)`` (broadcast source), ``alpha_source
              (B|1,motion_dim)`` / ``alpha_driving (B,motion_dim)`` the motion magnitudes ``A_S``
              (of ``source_ref`` when given) and ``A_D``.
        """
        cfg = self.config
        _check_frames("source", source, cfg)
        _check_frames("driving", driving, cfg)
        if source.shape[0] not in (1, driving.shape[0]):
            raise ValueError(f"source has batch {source.shape[0]}; expected 1 or {driving.shape[0]} (driving)")
        z_s, feats, alpha_s = self.encode(source)
        _, _, alpha_d = self.encode(driving)
        alpha_r = None
        if driving_ref is not None:
            _check_frames("driving_ref", driving_ref, cfg)
            _, _, alpha_r = self.encode(driving_ref)
            if source_ref is not None:
                _check_frames("source_ref", source_ref, cfg)
                _, _, alpha_s = self.encode(source_ref)
        elif source_ref is not None:
            raise ValueError("source_ref is only used in relative mode (with driving_ref)")
        latent = self.compose_latent(z_s, alpha_d, alpha_r, alpha_s)
        out = self.decode(source, feats, latent)
        out["alpha_source"], out["alpha_driving"] = alpha_s, alpha_d
        return out

    def dense_flow(self, source: Tensor, driving: Tensor, driving_ref: Tensor | None = None,
                   source_ref: Tensor | None = None) -> dict[str, Any]:
        """Generator + dense flow generator: what the retargeter consumes.

        Same arguments as :meth:`forward`. Returns a dict with ``flow (B,H,W,2)`` the dense flow
        ``Phi`` (animated frame -> source, ``grid_sample`` coordinates, ``align_corners=False``),
        ``mask (B,1,H,W)``, ``rgbd (B,C_img,H,W)`` the generator's animated frame ``D_hat`` (its depth
        is what the retargeter unprojects), ``reconstruction (B,C_img,H,W)`` the dense flow
        generator's own frame ``m * f_w(S, Phi) + (1-m) * inpaint``, and ``warped`` ``f_w(S, Phi)``.
        """
        out = self.forward(source, driving, driving_ref=driving_ref, source_ref=source_ref)
        df = self.flow_generator(out["source"], out["flow_logits"], out["latent"])
        return {"flow": df["flow"], "mask": df["mask"], "rgbd": out["rgbd"], "reconstruction": df["rgbd"],
                "warped": df["warped"]}

    def distill(self, source: Tensor, driving: Tensor, driving_ref: Tensor | None = None,
                source_ref: Tensor | None = None) -> dict[str, Any]:
        """Distillation forward of the dense flow generator against the frozen generator.

        See :func:`vfa.animation.flow.distillation_targets`: returns ``target`` (teacher frame,
        detached), ``student``, ``flow``, ``mask``, ``warped``; only ``flow_generator`` gets gradients.
        """
        from .flow import distillation_targets

        return distillation_targets(self, source, driving, driving_ref=driving_ref, source_ref=source_ref)

    # -- parameter groups -----------------------------------------------------------------------
    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Named groups: ``encoder``, ``motion_dictionary``, ``generator_rgb`` (LIA's decoder),
        ``generator_depth`` (to-depth layers and depth dictionaries), ``dense_flow``."""
        gen_depth = [p for n, p in self.generator.named_parameters() if n.startswith(("to_depths", "depth_dicts"))]
        ids = {id(p) for p in gen_depth}
        gen_rgb = [p for p in self.generator.parameters() if id(p) not in ids]
        return {
            "encoder": list(self.encoder.parameters()),
            "motion_dictionary": list(self.motion.parameters()),
            "generator_rgb": gen_rgb,
            "generator_depth": gen_depth,
            "dense_flow": list(self.flow_generator.parameters()),
        }

    def animation_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters trained with the animation losses (everything but the dense flow generator)."""
        for name in ("encoder", "motion", "generator"):
            yield from getattr(self, name).parameters()

    def dense_flow_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters trained by distillation (the dense flow generator)."""
        yield from self.flow_generator.parameters()

    def num_parameters(self) -> dict[str, int]:
        """Parameter counts per group and ``total``."""
        counts = {k: sum(p.numel() for p in v) for k, v in self.parameter_groups().items()}
        counts["total"] = sum(p.numel() for p in self.parameters())
        return counts


class Animator:
    """Inference-only wrapper: encodes the source once, animates batches of driving frames.

    ``Animator.from_pretrained(path).animate(source, driving, driving_ref) -> (rgbd, flow)``.
    """

    def __init__(self, model: RGBDAnimator, device: torch.device | str | None = None, batch_size: int = 8):
        if batch_size < 1:
            raise ValueError(f"batch_size should be >= 1, got {batch_size}")
        if device is not None:
            model = model.to(device)
        self.model = model.eval()
        self.config = model.config
        self.batch_size = batch_size

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike, device: torch.device | str | None = None,
                        batch_size: int = 8) -> "Animator":
        """Load a model saved by :func:`vfa.animation.persist.save_model` (file or directory)."""
        from .persist import load_model

        return cls(load_model(path, map_location="cpu"), device=device, batch_size=batch_size)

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
        _check_frames(name, x, self.config)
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
        self.z_s, self.feats, self.alpha_s = m.encode(self.src)
        self.alpha_r = None
        if isinstance(driving_ref, str):
            if driving_ref != "first":
                raise ValueError(f"driving_ref should be a frame, 'first' or None, got {driving_ref!r}")
        elif driving_ref is not None:
            ref = animator._prep("driving_ref", driving_ref)
            if ref.shape[0] != 1:
                raise ValueError(f"driving_ref should be one frame, got {ref.shape[0]}")
            self.alpha_r = m.encode(ref)[2]

    @torch.no_grad()
    def animate(self, driving: Tensor) -> tuple[Tensor, Tensor]:
        """Driving frames ``(b,C_img,H,W)`` -> ``(rgbd (b,C_img,H,W) clamped to [-1,1], flow (b,H,W,2))``."""
        m = self.animator.model
        d = self.animator._prep("driving", driving)
        if self.src.shape[0] not in (1, d.shape[0]):
            raise ValueError(f"source has batch {self.src.shape[0]}; expected 1 or {d.shape[0]} (driving)")
        alpha_d = m.encode(d)[2]
        if self.driving_ref == "first" and self.alpha_r is None:
            self.alpha_r = alpha_d[:1]
        relative = self.alpha_r is not None
        latent = m.compose_latent(self.z_s, alpha_d, self.alpha_r, self.alpha_s if relative else None)
        out = m.decode(self.src, self.feats, latent)
        df = m.flow_generator(out["source"], out["flow_logits"], latent)
        return out["rgbd"].clamp(-1, 1), df["flow"]
