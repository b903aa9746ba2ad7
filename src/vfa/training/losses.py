"""The paper's training losses (Sec. 3.3): ``L = L_vgg + 200 L_rec + 200 L_sm + 50 L_sp``.

All functions take network tensors (RGB and depth in [-1, 1], depth normalised per clip) and
take device and dtype from their inputs.

- ``rec_loss``: L1 between the animated frame and the driving frame.
- ``laplacian`` / ``smooth_loss``: ``L_sm = E |lap(D) - lap(D^)|_2`` with the 4-neighbour
  Laplacian ``lap D(x,y) = D(x+1,y) + D(x-1,y) + D(x,y+1) + D(x,y-1) - 4 D(x,y)``, evaluated on
  interior pixels only (no padding, so image borders add no artificial edges).
- ``central_gradient`` / ``structure_loss``: ``L_sp = E_p | max_{q in 5x5(p)} |grad D(q)| -
  max_{q in 5x5(p)} |grad D^(q)| |`` (Jeon et al.), central differences
  ``grad_x D = D(x+1,y) - D(x-1,y)`` on interior pixels, the max over a 5x5 window clipped to the
  image (max-pooling, stride 1, padding 2).

``|.|_2`` over a per-pixel vector is its Euclidean norm over channels; for one-channel depth it is
the absolute value. ``D`` is the target (driving) depth, ``D^`` the prediction.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

# Inside the gradient magnitude: sqrt(gx^2 + gy^2 + eps) keeps the backward finite at 0.
_GRAD_EPS = 1e-12


def _per_sample_mean(x: torch.Tensor) -> torch.Tensor:
    return x.flatten(1).mean(1)


def _channel_norm(x: torch.Tensor) -> torch.Tensor:
    """``(B,C,H,W) -> (B,H,W)``: Euclidean norm over C (``abs`` when C == 1)."""
    if x.shape[1] == 1:
        return x[:, 0].abs()
    return torch.linalg.vector_norm(x, dim=1)


def rec_loss(pred: torch.Tensor, target: torch.Tensor, per_sample: bool = False) -> torch.Tensor:
    """Mean absolute error; ``(B,C,H,W)`` pair -> scalar, or ``(B,)`` with ``per_sample``."""
    d = _per_sample_mean((pred - target).abs())
    return d if per_sample else d.mean()


def laplacian(x: torch.Tensor) -> torch.Tensor:
    """4-neighbour Laplacian on interior pixels: ``(B,C,H,W) -> (B,C,H-2,W-2)``."""
    c = x[..., 1:-1, 1:-1]
    return (x[..., 1:-1, 2:] + x[..., 1:-1, :-2] + x[..., 2:, 1:-1] + x[..., :-2, 1:-1] - 4 * c)


def smooth_loss(pred: torch.Tensor, target: torch.Tensor, per_sample: bool = False) -> torch.Tensor:
    """``L_sm``: mean over pixels of ``|lap(target) - lap(pred)|_2``; ``(B,C,H,W)`` depth maps."""
    d = _per_sample_mean(_channel_norm(laplacian(target) - laplacian(pred)))
    return d if per_sample else d.mean()


def central_gradient(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Central differences on interior pixels: ``(B,C,H,W) -> (gx, gy)``, each (B,C,H-2,W-2)."""
    gx = x[..., 1:-1, 2:] - x[..., 1:-1, :-2]
    gy = x[..., 2:, 1:-1] - x[..., :-2, 1:-1]
    return gx, gy


def gradient_magnitude(x: torch.Tensor) -> torch.Tensor:
    """``(B,C,H,W) -> (B,1,H-2,W-2)``: Euclidean norm of the central gradient over x, y and C."""
    gx, gy = central_gradient(x)
    return torch.sqrt((gx * gx + gy * gy).sum(1, keepdim=True) + _GRAD_EPS)


def local_max(x: torch.Tensor, window: int = 5) -> torch.Tensor:
    """Max over a ``window x window`` neighbourhood clipped to the image; shape kept."""
    return F.max_pool2d(x, kernel_size=window, stride=1, padding=window // 2)


def structure_loss(pred: torch.Tensor, target: torch.Tensor, window: int = 5,
                   per_sample: bool = False) -> torch.Tensor:
    """``L_sp``: mean |local_max|grad target| - local_max|grad pred||; ``(B,C,H,W)`` depth maps."""
    d = local_max(gradient_magnitude(target), window) - local_max(gradient_magnitude(pred), window)
    d = _per_sample_mean(d.abs())
    return d if per_sample else d.mean()


def flow_loss(flows, gt_flow: torch.Tensor, valid: torch.Tensor, motion_weight: float = 0.0,
              expression: torch.Tensor | None = None, expression_weight: float = 0.0) -> torch.Tensor:
    """Supervised flow term (not in the paper): mean end-point error in pixels of the full image.

    Args:
        flows: list of predicted backward flows ``(B,r,r,2)`` (``grid_sample`` coordinates), any
            resolutions dividing ``H`` (the pyramid levels, coarse to fine), or one tensor.
        gt_flow: ``(B,H,W,2)`` ground-truth flow (:mod:`vfa.data.correspondence`).
        valid: ``(B,H,W)`` bool, where the ground truth is defined.

    At each level the ground truth is block-averaged over its valid pixels
    (:func:`vfa.data.correspondence.downsample_flow`); the error at a pixel is
    ``|f - f_gt|_2 * W / 2`` (grid units to full-resolution pixels). Levels are averaged with equal
    weight over the levels that have a valid pixel; no valid pixel anywhere gives 0.

    ``motion_weight`` ``c > 0`` weighs each pixel by ``1 + c * |f_gt - identity|`` (ground-truth
    motion in full-resolution pixels), so small moving parts (eyelids, lips) count for more than
    the still rest of the face; the mean is then weighted.

    ``expression_weight`` ``e > 0`` with ``expression (B,H,W)`` (the pixels each point moved by the
    expression alone, :func:`vfa.data.correspondence.expression_motion`) adds ``e * expression``
    to that weight, block-averaged like the flow: lips, lids and brows count for more, a head turn
    does not. The two weights add.
    """
    from vfa.animation.layers import identity_grid
    from vfa.data.correspondence import downsample_flow

    if isinstance(flows, torch.Tensor):
        flows = [flows]
    W = gt_flow.shape[2]
    gt_flow = gt_flow.to(flows[-1].dtype)
    total = gt_flow.new_zeros(())
    n = 0
    if expression_weight and expression is None:
        raise ValueError("expression_weight > 0 needs the expression motion (PairDataset(flow_targets=True))")
    for f in flows:
        g, m = downsample_flow(gt_flow, valid, f.shape[1])
        if not bool(m.any()):
            continue
        d = (f.float() - g.float()) * (W / 2)
        epe = torch.sqrt((d * d).sum(-1) + _GRAD_EPS)
        if motion_weight or expression_weight:
            w = torch.ones_like(epe)
            if motion_weight:
                still = identity_grid(f.shape[1], f.shape[2], g.device, torch.float32)
                w = w + motion_weight * ((g.float() - still) * (W / 2)).norm(dim=-1)
            if expression_weight:
                k = expression.shape[-1] // f.shape[2]
                e = expression.float()[:, None]
                e = (F.avg_pool2d(e, k) if k > 1 else e)[:, 0]
                w = w + expression_weight * e
            total = total + (epe * w)[m].sum() / w[m].sum()
        else:
            total = total + epe[m].mean()
        n += 1
    return total / max(n, 1)


def valid_mean(err: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """Mean of the per-sample errors ``err (B,)`` over ``valid (B,)`` bool (None: all); 0, with zero
    gradients, when no sample is valid."""
    if valid is None:
        return err.mean()
    v = valid.to(err.device, torch.bool).view(-1)
    return err[v].mean() if bool(v.any()) else err.sum() * 0


class MotionCodeProbe(nn.Module):
    """A linear read-out of ground-truth motion codes from the motion magnitudes, and its loss.

    Not in the paper (off by default; ``TrainConfig.lambda_motion``). With synthetic data the
    motion of every frame is known (:func:`vfa.synthetic.expressions.motion_code`). Asking
    the motion magnitudes ``A`` to predict it makes the motion latent carry small motions such as
    blinks, which the image losses alone let it drop. The read-out is

        ``code_hat = (A @ u^T) / scale + bias``, ``u`` = the rows of ``weight`` scaled to unit length,

    so a code change of 1 needs ``A`` to move by at least ``scale`` (the probe cannot make up for
    a latent that hardly moves by growing its weights). Each entry's error is divided by
    ``code_std`` (its spread in the training data), so rare small motions weigh as much as head
    pose. The probe is a training-time module: it lives in the trainer and its checkpoints, not
    in the model.

    Shapes: ``alpha (B,M)`` (``M = motion_dim``), ``code (B,K)``.
    """

    def __init__(self, motion_dim: int, code_dim: int, scale: float = 4.0, code_std=None, seed: int = 0):
        super().__init__()
        if scale <= 0:
            raise ValueError(f"scale should be > 0, got {scale}")
        g = torch.Generator().manual_seed(seed)
        self.weight = nn.Parameter(torch.randn(code_dim, motion_dim, generator=g) * 0.05)
        self.bias = nn.Parameter(torch.zeros(code_dim))
        std = torch.ones(code_dim) if code_std is None else torch.as_tensor(code_std, dtype=torch.float32)
        if std.shape != (code_dim,) or not bool((std > 0).all()):
            raise ValueError(f"code_std should be {code_dim} values > 0, got {tuple(std.shape)}")
        self.register_buffer("code_std", std.clone())
        self.scale = float(scale)

    def forward(self, alpha: torch.Tensor) -> torch.Tensor:
        """Predicted codes ``(B,K)`` from ``alpha (B,M)``."""
        u = self.weight / self.weight.norm(dim=1, keepdim=True).clamp_min(1e-12)
        return alpha.float() @ u.t() / self.scale + self.bias

    def loss(self, alpha: torch.Tensor, code: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Mean over valid samples and the K entries of ``((code_hat - code) / code_std)^2``
        (0, with zero gradients, when no sample is valid)."""
        if alpha.ndim != 2 or code.ndim != 2 or alpha.shape[0] != code.shape[0]:
            raise ValueError(f"expected alpha (B,M) and code (B,K), got {tuple(alpha.shape)} and {tuple(code.shape)}")
        if alpha.shape[1] != self.weight.shape[1] or code.shape[1] != self.weight.shape[0]:
            raise ValueError(f"this probe maps {self.weight.shape[1]} magnitudes to {self.weight.shape[0]} "
                             f"codes, got alpha {tuple(alpha.shape)} and code {tuple(code.shape)}")
        err = (((self(alpha) - code.to(alpha.device).float()) / self.code_std) ** 2).mean(dim=1)
        return valid_mean(err, valid)


class ReaderCodeTerm(nn.Module):
    """Holds a motion reader's difference to what the expression changed, and its loss.

    Not in the paper (off by default; ``TrainConfig.lambda_reader_code``). A relative motion
    reader (``ModelConfig.motion_reader_relative``) adds ``r(D) - r(S)`` to the motion magnitudes;
    trained on the image losses alone it also reads a head's turn or shift as a change (measured:
    the animated frame moves with the head, and a still head moves). With synthetic data each
    frame's expression code ``c`` (the first ``len(EXPRESSIONS)`` entries of
    :data:`vfa.synthetic.expressions.MOTION_CODE_NAMES`, no pose) is known; the term asks the
    difference to be a function of the expression codes alone:

        ``mean_k ((r(D) - r(S)) - (g(c_D) - g(c_S)))^2``,

    ``g`` a small MLP (``code_dim -> hidden -> motion_dim``) learned with it, so whatever of the
    difference the pose (or the person) changes and the expression does not is penalised. ``g`` is a
    training-time module: it lives in the trainer and its checkpoints, not in the model.

    Shapes: readings ``(B,M)`` (``M = motion_dim``), codes ``(B,K)``, ``valid (B,)`` bool.
    """

    def __init__(self, motion_dim: int, code_dim: int, hidden: int = 64, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.hidden = nn.Linear(code_dim, hidden)
        self.out = nn.Linear(hidden, motion_dim)
        with torch.no_grad():
            for lin in (self.hidden, self.out):
                bound = 1.0 / lin.in_features ** 0.5
                lin.weight.copy_(torch.empty_like(lin.weight).uniform_(-bound, bound, generator=g))
                lin.bias.zero_()

    def forward(self, code: torch.Tensor) -> torch.Tensor:
        """``g(code)``: ``(B,K) -> (B,M)``."""
        return self.out(torch.nn.functional.leaky_relu(self.hidden(code.float()), 0.2))

    def loss(self, read_s: torch.Tensor, read_d: torch.Tensor, code_s: torch.Tensor, code_d: torch.Tensor,
             valid: torch.Tensor | None = None) -> torch.Tensor:
        """Mean over the valid samples of ``mean_k ((read_d - read_s) - (g(code_d) - g(code_s)))^2``
        (0, with zero gradients, when no sample is valid)."""
        if read_s.shape != read_d.shape or read_s.ndim != 2 or read_s.shape[1] != self.out.out_features:
            raise ValueError(f"expected readings (B,{self.out.out_features}), got {tuple(read_s.shape)} "
                             f"and {tuple(read_d.shape)}")
        if code_s.shape != code_d.shape or code_s.shape != (read_s.shape[0], self.hidden.in_features):
            raise ValueError(f"expected codes (B,{self.hidden.in_features}) with B={read_s.shape[0]}, got "
                             f"{tuple(code_s.shape)} and {tuple(code_d.shape)}")
        dev = read_s.device
        err = ((read_d.float() - read_s.float()) - (self(code_d.to(dev)) - self(code_s.to(dev)))) ** 2
        return valid_mean(err.mean(dim=1), valid)


def reader_pose_loss(read_s: torch.Tensor, read_d: torch.Tensor, code_s: torch.Tensor, code_d: torch.Tensor,
                     sigma: float, valid: torch.Tensor | None = None) -> torch.Tensor:
    """A motion reader's difference where the expression did not change: the mean over the valid
    pairs of ``w * mean_k (r(D) - r(S))^2``, ``w = exp(-|c_D - c_S|^2 / sigma^2)`` of the pair's
    expression codes ``c (B,K)`` (no pose). Not in the paper (``TrainConfig.lambda_reader_pose``).

    Between two frames of one clip that differ in head pose and hardly in expression, whatever the
    reader reads is its answer to the pose, and is penalised; pairs whose expression changed
    (``|c_D - c_S| >> sigma``) are left free, so the reading of an expression is not. Readings
    ``(B,M)``; ``valid (B,)`` bool (0, with zero gradients, when no pair is valid)."""
    if read_s.shape != read_d.shape or read_s.ndim != 2:
        raise ValueError(f"expected readings (B,M), got {tuple(read_s.shape)} and {tuple(read_d.shape)}")
    if code_s.shape != code_d.shape or code_s.ndim != 2 or code_s.shape[0] != read_s.shape[0]:
        raise ValueError(f"expected codes (B,K) with B={read_s.shape[0]}, got {tuple(code_s.shape)} and "
                         f"{tuple(code_d.shape)}")
    if not sigma > 0:
        raise ValueError(f"sigma should be > 0, got {sigma}")
    dev = read_s.device
    dc = (code_d.to(dev).float() - code_s.to(dev).float()).pow(2).sum(1)
    w = torch.exp(-dc / sigma**2)
    return valid_mean(w * (read_d.float() - read_s.float()).pow(2).mean(1), valid)


@dataclass(frozen=True)
class LossWeights:
    """``L = vgg * L_vgg + rec * L_rec + sm * L_sm + sp * L_sp`` (paper: 1, 200, 200, 50),
    plus ``warp * L1(warped source, driving)`` when ``warp > 0`` (not in the paper; off by default):
    a direct signal for the final flow, which the paper's losses reach only through the decoder;
    plus ``flow * flow_loss`` when ``flow > 0`` (not in the paper; off by default): the pyramid's
    flows against ground-truth correspondences, which only synthetic data has. ``rec_depth``
    weighs the depth channel inside ``L_rec`` against each RGB channel (1 = the paper's plain L1
    over the four channels)."""

    vgg: float = 1.0
    rec: float = 200.0
    sm: float = 200.0
    sp: float = 50.0
    warp: float = 0.0
    flow: float = 0.0
    rec_depth: float = 1.0
    flow_motion: float = 0.0
    flow_expression: float = 0.0


class AnimatorLoss(nn.Module):
    """The full training loss of the RGBD animation module.

    ``forward(pred (B,4,H,W), target (B,4,H,W), has_depth (B,) bool) -> (total, terms)``.
    ``terms`` holds the unweighted batch means ``rec``, ``vgg``, ``sm``, ``sp`` (detached) and
    ``total``. For samples without depth (RGB-only data) the depth channel is left out of
    ``L_rec`` and ``L_sm``/``L_sp`` are not applied; ``L_vgg`` always uses RGB only.
    ``perceptual`` is a :class:`vfa.training.perceptual.PerceptualLoss` or None (term off).
    """

    def __init__(self, weights: LossWeights = LossWeights(), perceptual: nn.Module | None = None,
                 sp_window: int = 5):
        super().__init__()
        self.weights = weights
        self.perceptual = perceptual
        self.sp_window = sp_window

    def forward(self, pred: torch.Tensor, target: torch.Tensor, has_depth: torch.Tensor | None = None,
                warped: torch.Tensor | None = None, flows=None, gt_flow: torch.Tensor | None = None,
                flow_valid: torch.Tensor | None = None, flow_expression: torch.Tensor | None = None):
        if pred.shape != target.shape or pred.shape[1] != 4:
            raise ValueError(f"expected (B,4,H,W) pred and target, got {tuple(pred.shape)} "
                             f"and {tuple(target.shape)}")
        B = pred.shape[0]
        if has_depth is None:
            has_depth = torch.ones(B, dtype=torch.bool, device=pred.device)
        hd = has_depth.to(device=pred.device, dtype=pred.dtype).view(B)
        pred = pred.float() if pred.dtype in (torch.float16, torch.bfloat16) else pred
        target = target.to(pred.dtype)
        hd = hd.to(pred.dtype)
        w = self.weights
        rgb_l1 = rec_loss(pred[:, :3], target[:, :3], per_sample=True)
        dep_l1 = rec_loss(pred[:, 3:], target[:, 3:], per_sample=True)
        wd = w.rec_depth * hd
        rec = ((3 * rgb_l1 + wd * dep_l1) / (3 + wd)).mean()
        n_depth = hd.sum().clamp(min=1)
        sm = (smooth_loss(pred[:, 3:], target[:, 3:], per_sample=True) * hd).sum() / n_depth
        sp = (structure_loss(pred[:, 3:], target[:, 3:], self.sp_window, per_sample=True)
              * hd).sum() / n_depth
        total = w.rec * rec + w.sm * sm + w.sp * sp
        vgg = pred.new_zeros(())
        if self.perceptual is not None and w.vgg != 0:
            vgg = self.perceptual(pred[:, :3], target[:, :3])
            total = total + w.vgg * vgg
        terms = {"rec": rec.detach(), "vgg": vgg.detach(), "sm": sm.detach(), "sp": sp.detach()}
        if w.warp != 0:
            if warped is None:
                raise ValueError("LossWeights.warp > 0 needs the warped source image")
            warped = warped.to(pred.dtype)
            w_rgb = rec_loss(warped[:, :3], target[:, :3], per_sample=True)
            w_dep = rec_loss(warped[:, 3:], target[:, 3:], per_sample=True)
            warp = ((3 * w_rgb + hd * w_dep) / (3 + hd)).mean()
            total = total + w.warp * warp
            terms["warp"] = warp.detach()
        if w.flow != 0:
            if flows is None or gt_flow is None or flow_valid is None:
                raise ValueError("LossWeights.flow > 0 needs the predicted flows and the "
                                 "ground-truth flow with its valid mask (PairDataset(flow_targets=True))")
            fl = flow_loss(flows, gt_flow, flow_valid, w.flow_motion, flow_expression, w.flow_expression)
            total = total + w.flow * fl
            terms["flow"] = fl.detach()
        terms["total"] = total.detach()
        return total, terms


class DistillLoss(nn.Module):
    """Stage two: the dense flow generator's image against the frozen generator's output.

    ``forward(student (B,C,H,W), teacher (B,C,H,W)) -> (total, terms)`` with
    ``total = rec * L1 + vgg * L_vgg`` (RGB channels for ``L_vgg``); the teacher is detached.
    With ``flow_weight > 0`` the student's flow also meets the ground truth (:func:`flow_loss`).
    """

    def __init__(self, rec_weight: float = 200.0, vgg_weight: float = 1.0,
                 perceptual: nn.Module | None = None, flow_weight: float = 0.0,
                 flow_motion_weight: float = 0.0, flow_expression_weight: float = 0.0):
        super().__init__()
        self.flow_motion_weight = flow_motion_weight
        self.flow_expression_weight = flow_expression_weight
        self.rec_weight = rec_weight
        self.vgg_weight = vgg_weight
        self.perceptual = perceptual
        self.flow_weight = flow_weight

    def forward(self, student: torch.Tensor, teacher: torch.Tensor, flow: torch.Tensor | None = None,
                gt_flow: torch.Tensor | None = None, flow_valid: torch.Tensor | None = None,
                flow_expression: torch.Tensor | None = None):
        teacher = teacher.detach().float()
        student = student.float()
        rec = rec_loss(student, teacher)
        total = self.rec_weight * rec
        vgg = student.new_zeros(())
        if self.perceptual is not None and self.vgg_weight != 0:
            vgg = self.perceptual(student[:, :3], teacher[:, :3])
            total = total + self.vgg_weight * vgg
        terms = {"rec": rec.detach(), "vgg": vgg.detach()}
        if self.flow_weight != 0:
            if flow is None or gt_flow is None or flow_valid is None:
                raise ValueError("flow_weight > 0 needs the student's flow and the ground-truth flow")
            fl = flow_loss(flow, gt_flow, flow_valid, self.flow_motion_weight, flow_expression,
                           self.flow_expression_weight)
            total = total + self.flow_weight * fl
            terms["flow"] = fl.detach()
        terms["total"] = total.detach()
        return total, terms
