"""The two training stages: what each one trains, through which module, with which loss.

* :class:`GeneratorStage` (``stage: generator``): encoder, motion dictionary and RGBD generator
  reconstruct the driving frame (:class:`vfa.training.losses.AnimatorLoss`), plus the motion-code
  read-out (:class:`~vfa.training.losses.MotionCodeProbe`) when ``lambda_motion > 0``. A keypoint
  baseline (FOMM, OSFV, DaGAN) trains in this stage too, with its authors' keypoint losses added
  (:class:`vfa.training.keypoint_losses.KeypointLoss`; the module DDP wraps is then
  :class:`~vfa.training.keypoint_losses.WithTransformedKeypoints`).
* :class:`FlowStage` (``stage: flow``): everything but the dense flow generator is frozen and the
  dense flow generator is distilled against the frozen generator's frame
  (:func:`vfa.animation.flow.distillation_targets`, :class:`~vfa.training.losses.DistillLoss`).

A stage owns its trained parameters (:meth:`Stage.trained`), the module DDP wraps
(:meth:`Stage.ddp_target`), its loss (:meth:`Stage.build_loss`), the train/eval modes
(:meth:`Stage.set_modes`) and one step's forward (:meth:`Stage.forward_loss`); the
:class:`~vfa.training.trainer.Trainer` runs any of them the same way.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from vfa.errors import InputError
from vfa.training.config import TrainConfig

__all__ = ["AUX_MODULES", "Stage", "GeneratorStage", "FlowStage", "make_stage"]

# the loss's own trained modules: trainer-checkpoint key (None there: the run had it off) -> the
# setting that turns it on
AUX_MODULES = {"motion_probe": "lambda_motion", "reader_code": "lambda_reader_code"}


class Stage:
    """One training stage (see the module docstring). ``name`` is ``TrainConfig.stage``."""

    name = ""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.motion_probe: nn.Module | None = None
        self.reader_code: nn.Module | None = None

    def aux_modules(self) -> dict[str, nn.Module]:
        """The training-time modules of the loss that are trained beside the model, by their
        checkpoint key (:data:`AUX_MODULES`): the motion-code read-out, the reader's code function."""
        return {n: m for n in AUX_MODULES if (m := getattr(self, n)) is not None}

    def trained(self, model: nn.Module) -> list[nn.Parameter]:
        raise NotImplementedError

    def ddp_target(self, model: nn.Module) -> nn.Module:
        """The module whose gradients DDP averages (the one :meth:`forward_loss` calls as ``net``)."""
        raise NotImplementedError

    def perceptual_weight(self) -> float:
        """The weight of ``L_vgg`` in this stage's loss (0: no VGG is loaded)."""
        raise NotImplementedError

    def build_loss(self, perceptual: nn.Module | None) -> nn.Module:
        raise NotImplementedError

    def param_groups(self, model: nn.Module, params: list[nn.Parameter], dataset) -> list[dict]:
        """Optimizer groups ``{"params", "lr_mul"}`` over the trained parameters."""
        return [{"params": params, "lr_mul": 1.0}]

    def set_modes(self, model: nn.Module) -> None:
        model.train()

    def forward_loss(self, model: nn.Module, net: nn.Module, loss_fn: nn.Module, batch: dict,
                     src: Tensor, drv: Tensor, gt: dict) -> tuple[Tensor, dict, Tensor]:
        """``(loss, terms, output frame (B,C_img,H,W))`` of one micro-batch; ``net`` is
        :meth:`ddp_target` or its DDP wrapper, ``gt`` the ground-truth flow keywords."""
        raise NotImplementedError


class GeneratorStage(Stage):
    name = "generator"

    def __init__(self, cfg: TrainConfig):
        super().__init__(cfg)
        from vfa.training.keypoint_losses import KeypointLoss

        weights = cfg.keypoint_loss_weights()
        self.keypoint_loss = KeypointLoss(weights) if weights.active else None  # None: VFA, as before
        self._wrapped: nn.Module | None = None

    def trained(self, model):
        return list(model.animation_parameters())

    def ddp_target(self, model):
        if self.keypoint_loss is None or not self.keypoint_loss.weights.needs_transform:
            return model
        if self._wrapped is None or self._wrapped.model is not model:
            from vfa.training.keypoint_losses import WithTransformedKeypoints

            self._wrapped = WithTransformedKeypoints(model)
        return self._wrapped

    def perceptual_weight(self):
        return self.cfg.loss.lambda_vgg

    def build_loss(self, perceptual):
        from vfa.training.losses import AnimatorLoss, LossWeights

        c = self.cfg
        weights = LossWeights(vgg=c.loss.lambda_vgg, rec=c.loss.lambda_rec, sm=c.loss.lambda_sm, sp=c.loss.lambda_sp,
                              warp=c.loss.lambda_warp, flow=c.loss.lambda_flow, rec_depth=c.loss.rec_depth_weight,
                              flow_motion=c.loss.flow_motion_weight,
                              flow_expression=c.loss.flow_expression_weight)
        return AnimatorLoss(weights, perceptual, c.loss.sp_window)

    def param_groups(self, model, params, dataset):
        c = self.cfg
        groups = [{"params": params, "lr_mul": 1.0}]
        if c.optim.encoder_lr_mul != 1.0:  # one group otherwise: old resumes work
            enc = {id(q) for q in model.encoder.parameters()}
            groups = [{"params": [q for q in params if id(q) not in enc], "lr_mul": 1.0},
                      {"params": [q for q in params if id(q) in enc], "lr_mul": c.optim.encoder_lr_mul}]
        if c.loss.lambda_motion > 0:
            self.motion_probe = self._motion_probe(model, dataset).to(params[0].device)
            groups.append({"params": list(self.motion_probe.parameters()), "lr_mul": c.loss.motion_probe_lr_mul})
        if c.loss.lambda_reader_code > 0:
            from vfa.synthetic.expressions import EXPRESSIONS
            from vfa.training.losses import ReaderCodeTerm

            self.reader_code = ReaderCodeTerm(model.config.motion_dim, len(EXPRESSIONS),
                                              seed=c.run.seed).to(params[0].device)
            groups.append({"params": list(self.reader_code.parameters()), "lr_mul": c.loss.reader_code_lr_mul})
        return groups

    def _motion_probe(self, model, dataset):
        """The motion-code read-out, its per-entry spread measured on the training clips' ground
        truth (floor 0.05)."""
        from vfa.synthetic.expressions import MOTION_CODE_NAMES
        from vfa.training.losses import MotionCodeProbe

        codes = []
        reader = getattr(dataset, "motion_codes", None)
        if reader is not None:
            for k in range(len(dataset.clips)):
                c = reader(k, False)
                if c is not None:
                    codes.append(c)
        std = np.concatenate(codes).std(0).clip(min=0.05) if codes else None
        return MotionCodeProbe(model.config.motion_dim, len(MOTION_CODE_NAMES), self.cfg.loss.motion_code_scale,
                               std, seed=self.cfg.run.seed)

    def forward_loss(self, model, net, loss_fn, batch, src, drv, gt):
        hd = batch["has_depth"].to(src.device)
        tps = None
        if self.keypoint_loss is None:
            extra = _landmark_kwargs(batch)
            out = net(src, drv, readings=True, **extra) if self._reads() else net(src, drv, **extra)
        else:  # a baseline: the random warp of the driving frame goes through the same forward
            tps = self.keypoint_loss.sample_transform(drv.shape[0], drv.device)
            out = net(src, drv) if tps is None else net(src, drv, transformed=tps.transform_frame(drv.float()))
        loss, terms = loss_fn(out["rgbd"], drv, hd, warped=out["warped"], flows=out["flows"], **gt)
        if self.keypoint_loss is not None:
            kl, kterms = self.keypoint_loss(out, tps)
            terms = dict(terms, **kterms)
            terms["total"] = terms["total"] + kl.detach()
            loss = loss + kl
        if self.motion_probe is not None:
            loss, terms = self._with_motion_loss(loss, terms, out, batch)
        if self._reads():
            loss, terms = self._with_reader_losses(loss, terms, out, batch)
        return loss, terms, out["rgbd"]

    def _reads(self) -> bool:
        """Whether a term of the loss needs the motion reader's readings."""
        return self.reader_code is not None or self.cfg.loss.lambda_reader_pose > 0

    def _with_reader_losses(self, loss, terms, out, batch):
        """``loss + lambda_reader_code * ReaderCodeTerm.loss + lambda_reader_pose * reader_pose_loss``
        over the pair's readings and expression codes."""
        if "motion" not in batch:
            raise InputError("lambda_reader_code / lambda_reader_pose > 0 need ground-truth motion codes: a "
                             "dataset made with motion_targets=True (synthetic clips with gt/<clip>.npz)")
        from vfa.synthetic.expressions import EXPRESSIONS
        from vfa.training.losses import reader_pose_loss

        lo = self.cfg.loss
        code = batch["motion"].to(loss.device)[:, :, :len(EXPRESSIONS)]
        valid = batch["motion_valid"].to(loss.device)
        read_d = out["reading_driving"]
        read_s = out["reading_source"].expand_as(read_d)
        terms = dict(terms)
        if self.reader_code is not None:
            rl = self.reader_code.loss(read_s, read_d, code[:, 0], code[:, 1], valid)
            terms["reader_code"] = rl.detach()
            terms["total"] = terms["total"] + lo.lambda_reader_code * terms["reader_code"]
            loss = loss + lo.lambda_reader_code * rl
        if lo.lambda_reader_pose > 0:
            pl = reader_pose_loss(read_s, read_d, code[:, 0], code[:, 1], lo.reader_pose_sigma, valid)
            terms["reader_pose"] = pl.detach()
            terms["total"] = terms["total"] + lo.lambda_reader_pose * terms["reader_pose"]
            loss = loss + lo.lambda_reader_pose * pl
        return loss, terms

    def _with_motion_loss(self, loss, terms, out, batch):
        """``loss + lambda_motion * MotionCodeProbe.loss`` over the source and driving magnitudes."""
        if "motion" not in batch:
            raise InputError("lambda_motion > 0 needs ground-truth motion codes: a dataset made with "
                             "motion_targets=True (synthetic clips with gt/<clip>.npz)")
        lam = self.cfg.loss.lambda_motion
        code = batch["motion"].to(loss.device)
        valid = batch["motion_valid"].to(loss.device)
        alpha = torch.cat([out["alpha_source"].expand(code.shape[0], -1), out["alpha_driving"]])
        ml = self.motion_probe.loss(alpha, torch.cat([code[:, 0], code[:, 1]]), torch.cat([valid, valid]))
        terms = dict(terms, motion=ml.detach())
        terms["total"] = terms["total"] + lam * terms["motion"]
        return loss + lam * ml, terms


class FlowStage(Stage):
    name = "flow"

    def trained(self, model):
        return list(model.dense_flow_parameters())

    def ddp_target(self, model):
        return model.flow_generator

    def perceptual_weight(self):
        return self.cfg.distill.distill_vgg

    def build_loss(self, perceptual):
        from vfa.training.losses import DistillLoss

        c = self.cfg
        return DistillLoss(c.distill.distill_rec, c.distill.distill_vgg, perceptual, flow_weight=c.loss.lambda_flow,
                           flow_motion_weight=c.loss.flow_motion_weight,
                           flow_expression_weight=c.loss.flow_expression_weight)

    def set_modes(self, model):
        model.eval()  # the frozen teacher runs as at inference
        model.flow_generator.train()

    def forward_loss(self, model, net, loss_fn, batch, src, drv, gt):
        from vfa.animation.flow import distillation_targets

        d = distillation_targets(model, src, drv, flow_generator=net, **_landmark_kwargs(batch))
        loss, terms = loss_fn(d["student"], d["target"], flow=d["flow"], **gt)
        return loss, terms, d["student"]


def _landmark_kwargs(batch: dict) -> dict:
    """``{"landmarks": (feature, valid)}`` of the batch's MediaPipe landmarks (source -> driving)
    for a model with a landmark motion term (the dataset adds them then), else ``{}``."""
    if "landmarks" not in batch:
        return {}
    from vfa.animation.landmark_motion import landmark_features

    lm = batch["landmarks"].cpu().numpy()
    return {"landmarks": landmark_features(lm[:, 0], lm[:, 1])}


_STAGES = {s.name: s for s in (GeneratorStage, FlowStage)}


def make_stage(cfg: TrainConfig) -> Stage:
    """The :class:`Stage` named by ``cfg.stage``."""
    return _STAGES[cfg.stage](cfg)
