"""The RGBD animation module (paper Sec. 3.1) and its inference API.

* :class:`RGBDAnimator` - the trainable network: shared :class:`~vfa.animation.encoder.Encoder`,
  :class:`~vfa.animation.motion.MotionDictionary`, :class:`~vfa.animation.generator.Generator`
  and :class:`~vfa.animation.flow.DenseFlowGenerator`, built from a
  :class:`~vfa.animation.config.ModelConfig`.

Inference (``Animator``, ``AnimationSession``) lives in :mod:`vfa.animation.inference`.

Latent composition (LIA's linear motion decomposition, DESIGN "Motion dictionary"):

* same identity (training, reconstruction): ``z_{S->D} = z_{S->R} + D_m(A_D)``;
* relative mode (cross-identity driving, ``driving_ref = D_0`` the first driving frame):
  ``z_{S->D} = z_{S->R} + D_m(A_D) - D_m(A_{D0}) + D_m(A_S)`` - the change of the driving motion
  is transferred, not the driving face.

All tensors ``(B,C_img,H,W)`` in [-1,1] (RGB + normalised depth, DESIGN "Network tensors").
"""

from __future__ import annotations

from typing import Any, Iterator

from torch import Tensor, nn

from .config import ModelConfig
from .encoder import Encoder
from .flow import DenseFlowGenerator
from .generator import Generator
from .landmark_motion import LandmarkMotion, frame_landmarks, landmark_features
from .layers import warp
from .motion import MotionDictionary

__all__ = ["RGBDAnimator", "check_frames"]


def check_frames(name: str, x: Tensor, config: ModelConfig) -> None:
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
        self.landmark_motion = None
        if config.motion_landmarks:  # not in the paper: a term of A read from MediaPipe's landmarks
            self.landmark_motion = LandmarkMotion(config.motion_dim, config.motion_landmarks)

    # -- pieces ---------------------------------------------------------------------------------
    def encode(self, x: Tensor) -> tuple[Tensor, list[Tensor], Tensor]:
        """Encode frames ``(B,C_img,H,W)`` -> ``(z (B,latent_dim), feats (coarse..fine), A (B,motion_dim))``."""
        z, feats = self.encoder(x)
        return z, feats, self.encoder.magnitudes(z, x)

    def source_reading(self, x: Tensor) -> Tensor | None:
        """The reader's term of source frames ``x (B,C_img,H,W)`` that
        :attr:`ModelConfig.motion_reader_relative` takes out of the latent ``(B,motion_dim)``,
        or None (no relative reader: nothing to take out)."""
        if not self.config.motion_reader_relative:
            return None
        return self.encoder.reader(x)

    def landmark_term(self, reference: Tensor, driving: Tensor, landmarks=None) -> Tensor | None:
        """The :class:`~vfa.animation.landmark_motion.LandmarkMotion` term ``(B,motion_dim)`` of the
        driving frames against the reference frame(s) ``reference (B|1,C_img,H,W)``, or None (no
        such module). ``landmarks``: their ``(feature (B,1434), valid (B,))`` when the caller has
        them (:func:`~vfa.animation.landmark_motion.landmark_features`); otherwise MediaPipe runs
        on the frames here."""
        if self.landmark_motion is None:
            if landmarks is not None:
                raise ValueError("landmarks were given, but the model has no landmark motion term "
                                 "(ModelConfig.motion_landmarks)")
            return None
        if landmarks is None:
            landmarks = landmark_features(frame_landmarks(reference), frame_landmarks(driving))
        feature, valid = landmarks
        if feature.shape[0] != driving.shape[0]:
            raise ValueError(f"landmark features have batch {feature.shape[0]}; expected {driving.shape[0]}")
        return self.landmark_motion(feature, valid)

    def compose_latent(self, z_source: Tensor, alpha_driving: Tensor, alpha_ref: Tensor | None = None,
                       alpha_source: Tensor | None = None, source_reading: Tensor | None = None,
                       landmark_term: Tensor | None = None) -> Tensor:
        """``z_{S->D}`` from the source latent and motion magnitudes (broadcast over a batch of 1).

        Args:
            z_source: ``z_{S->R}`` ``(B|1,latent_dim)``.
            alpha_driving: ``A_D`` ``(B|1,motion_dim)``.
            alpha_ref: ``A_{D0}`` of the reference driving frame, or None for absolute mode.
            alpha_source: ``A_S`` (required with ``alpha_ref``).
            source_reading: ``r(S)`` ``(B|1,motion_dim)`` of :meth:`source_reading` (required with a
                relative reader, else None): taken out of ``A_D`` (absolute mode) or ``A_S``.
            landmark_term: the :meth:`landmark_term` ``(B,motion_dim)`` of the driving frames
                (required with ``ModelConfig.motion_landmarks``, else None): added to ``A_D``.

        Returns:
            ``(B,latent_dim)``: ``z_S + D(A_D)`` or ``z_S + D(A_D) - D(A_D0) + D(A_S)`` (with a
            relative reader ``A_D - r(S)`` or ``A_S - r(S)`` in their place).
        """
        if (source_reading is None) == self.config.motion_reader_relative:
            raise ValueError("source_reading is needed exactly when the model's motion reader is relative"
                             " (model.source_reading(source))")
        if (landmark_term is None) == (self.landmark_motion is not None):
            raise ValueError("landmark_term is needed exactly when the model has a landmark motion term"
                             " (model.landmark_term(reference, driving))")
        if landmark_term is not None:
            alpha_driving = alpha_driving + landmark_term
        if alpha_ref is None:
            if source_reading is not None:
                alpha_driving = alpha_driving - source_reading
            return z_source + self.motion(alpha_driving)
        if alpha_source is None:
            raise ValueError("relative mode needs alpha_source (the source's own motion magnitudes)")
        if source_reading is not None:
            alpha_source = alpha_source - source_reading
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
                source_ref: Tensor | None = None, readings: bool = False, landmarks=None) -> dict[str, Any]:
        """Animate ``source`` with the motion of ``driving``.

        Args:
            source: ``(B|1,C_img,H,W)`` source frames S in [-1,1].
            driving: ``(B,C_img,H,W)`` driving frames D.
            driving_ref: ``(B|1,C_img,H,W)`` reference driving frame D_0 (first frame of the driving
                clip); given, the latent is relative: ``z_S + D(A_D) - D(A_D0) + D(A_S)``.
            source_ref: ``(B|1,C_img,H,W)`` frame whose motion stands for ``A_S`` in relative mode
                (default: the source itself). Only valid with ``driving_ref``.
            readings: also return the motion reader's readings (a model with a reader only).
            landmarks: with ``ModelConfig.motion_landmarks``, the landmarks' ``(feature, valid)``
                of the driving frames against ``driving_ref`` (relative mode) or ``source``
                (:meth:`landmark_term`); None: found here by MediaPipe.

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
              (of ``source_ref`` when given) and ``A_D``;
            * with ``readings``: ``reading_source (B|1,motion_dim)`` / ``reading_driving
              (B,motion_dim)``, the reader's terms ``r(S)`` (of ``source_ref`` when given) and ``r(D)``.
        """
        cfg = self.config
        check_frames("source", source, cfg)
        check_frames("driving", driving, cfg)
        if source.shape[0] not in (1, driving.shape[0]):
            raise ValueError(f"source has batch {source.shape[0]}; expected 1 or {driving.shape[0]} (driving)")
        z_s, feats, alpha_s = self.encode(source)
        _, _, alpha_d = self.encode(driving)
        alpha_r = None
        if driving_ref is not None:
            check_frames("driving_ref", driving_ref, cfg)
            _, _, alpha_r = self.encode(driving_ref)
            if source_ref is not None:
                check_frames("source_ref", source_ref, cfg)
                _, _, alpha_s = self.encode(source_ref)
        elif source_ref is not None:
            raise ValueError("source_ref is only used in relative mode (with driving_ref)")
        if readings and self.encoder.reader is None:
            raise ValueError("readings=True needs a model with a motion reader (ModelConfig.motion_reader)")
        reading = self.source_reading(source_ref if source_ref is not None else source)
        term = self.landmark_term(driving_ref if driving_ref is not None else source, driving, landmarks)
        latent = self.compose_latent(z_s, alpha_d, alpha_r, alpha_s, reading, term)
        out = self.decode(source, feats, latent)
        out["alpha_source"], out["alpha_driving"] = alpha_s, alpha_d
        if readings:
            out["reading_source"] = reading if reading is not None else self.encoder.reader(
                source_ref if source_ref is not None else source)
            out["reading_driving"] = self.encoder.reader(driving)
        return out

    def dense_flow(self, source: Tensor, driving: Tensor, driving_ref: Tensor | None = None,
                   source_ref: Tensor | None = None, landmarks=None) -> dict[str, Any]:
        """Generator + dense flow generator: what the retargeter consumes.

        Same arguments as :meth:`forward`. Returns a dict with ``flow (B,H,W,2)`` the dense flow
        ``Phi`` (animated frame -> source, ``grid_sample`` coordinates, ``align_corners=False``),
        ``mask (B,1,H,W)``, ``rgbd (B,C_img,H,W)`` the generator's animated frame ``D_hat`` (its depth
        is what the retargeter unprojects), ``reconstruction (B,C_img,H,W)`` the dense flow
        generator's own frame ``m * f_w(S, Phi) + (1-m) * inpaint``, and ``warped`` ``f_w(S, Phi)``.
        """
        out = self.forward(source, driving, driving_ref=driving_ref, source_ref=source_ref, landmarks=landmarks)
        df = self.flow_generator(out["source"], out["flow_logits"], out["latent"])
        return {"flow": df["flow"], "mask": df["mask"], "rgbd": out["rgbd"], "reconstruction": df["rgbd"],
                "warped": df["warped"]}

    def distill(self, source: Tensor, driving: Tensor, driving_ref: Tensor | None = None,
                source_ref: Tensor | None = None, landmarks=None) -> dict[str, Any]:
        """Distillation forward of the dense flow generator against the frozen generator.

        See :func:`vfa.animation.flow.distillation_targets`: returns ``target`` (teacher frame,
        detached), ``student``, ``flow``, ``mask``, ``warped``; only ``flow_generator`` gets gradients.
        """
        from .flow import distillation_targets

        return distillation_targets(self, source, driving, driving_ref=driving_ref, source_ref=source_ref,
                                    landmarks=landmarks)

    # -- parameter groups -----------------------------------------------------------------------
    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Named groups: ``encoder``, ``motion_dictionary``, ``generator_rgb`` (LIA's decoder),
        ``generator_depth`` (to-depth layers and depth dictionaries), ``dense_flow``, and
        ``landmark_motion`` for a model with a landmark motion term."""
        gen_depth = [p for n, p in self.generator.named_parameters() if n.startswith(("to_depths", "depth_dicts"))]
        ids = {id(p) for p in gen_depth}
        gen_rgb = [p for p in self.generator.parameters() if id(p) not in ids]
        return {
            "encoder": list(self.encoder.parameters()),
            "motion_dictionary": list(self.motion.parameters()),
            "generator_rgb": gen_rgb,
            "generator_depth": gen_depth,
            "dense_flow": list(self.flow_generator.parameters()),
            **({"landmark_motion": list(self.landmark_motion.parameters())} if self.landmark_motion is not None
               else {}),
        }

    def animation_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters trained with the animation losses (everything but the dense flow generator)."""
        for name in ("encoder", "motion", "generator"):
            yield from getattr(self, name).parameters()
        if self.landmark_motion is not None:
            yield from self.landmark_motion.parameters()

    def dense_flow_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters trained by distillation (the dense flow generator)."""
        yield from self.flow_generator.parameters()

    def num_parameters(self) -> dict[str, int]:
        """Parameter counts per group and ``total``."""
        counts = {k: sum(p.numel() for p in v) for k, v in self.parameter_groups().items()}
        counts["total"] = sum(p.numel() for p in self.parameters())
        return counts
