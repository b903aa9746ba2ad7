"""The keypoint baselines' own training losses (FOMM, OSFV / face-vid2vid, DaGAN), beside ours.

The project's losses (:mod:`vfa.training.losses`) train every model; these terms are what each
baseline's authors add to keep unsupervised keypoints meaningful, and the trainer adds them for the
baselines only (``TrainConfig.loss.lambda_equivariance`` etc.; ``None`` = the authors' weight for
the model, :data:`AUTHOR_WEIGHTS`; VFA has no keypoints and always gets 0).

* **Equivariance** (FOMM, Siarohin et al. NeurIPS 2019, Sec. 3.3; ``modules/model.py`` of
  AliaksandrSiarohin/first-order-model): a random thin-plate-spline warp ``W``
  (:class:`RandomTPS`) makes ``D' = D o W`` from the driving frame ``D``; keypoints of ``D'`` mapped
  back by ``W`` must be those of ``D``: ``L_eq = mean |kp_D - W(kp_D')|``, and the local affine
  jacobians must agree: ``L_eq_J = mean |I - J_D^-1 (dW(kp_D') J_D')|``. vox-256.yaml: weights 10
  and 10, ``sigma_affine 0.05``, ``sigma_tps 0.005``, ``points_tps 5``.
* **DaGAN** (Hong et al. CVPR 2022; harlanhong/CVPR2022-DaGAN ``config/vox-adv-256.yaml``): FOMM's
  two equivariance terms with the same weights (10, 10) on its RGB + depth keypoints; its depth
  network's terms (``depth_constraint``, ``kp_prior``, ``kp_scale``) are 0 in that config, and the
  sensor gives our depth, so there is nothing to estimate. Its ``kp_distance`` (weight 10) is a sum
  of ``sign(...)``: zero gradient everywhere it is defined, so it cannot change training and is
  left out.
* **OSFV** (face-vid2vid, Wang et al. CVPR 2021, Sec. 3.3; re-implementation
  zhanglonghao1992/One-Shot_Free-View_Neural_Talking_Head_Synthesis ``modules/model.py``):
  equivariance of the 3-D keypoints' image-plane ``(x, y)`` under the same warp (canonical keypoints
  of the source, pose and expression of ``D'``), weight 20 (the paper's ``lambda_E``; the
  re-implementation's config uses 10); the keypoint prior :func:`keypoint_prior_loss` (keypoints
  at least ``D_t = 0.1`` apart in squared distance, mean depth ``z_t = 0.33``), weight 10; the
  deformation prior :func:`expression_loss` (L1 of the expression deltas), weight 5. The head-pose
  loss (weight 20) needs a pretrained HopeNet as the teacher and is not here.

Coordinates are the project's ``grid_sample`` coordinates (``align_corners=False``, x first); the
authors' code uses ``linspace(-1, 1)`` grids with ``align_corners=True`` sampling, which differs by
the half-pixel border convention. Everything is pure and takes device and dtype from its inputs
(the random draw itself is on the CPU generator, so a resumed run repeats it).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vfa.animation.layers import identity_grid

__all__ = ["AUTHOR_WEIGHTS", "KeypointLossWeights", "resolve_weights", "RandomTPS", "equivariance_value_loss",
           "equivariance_jacobian_loss", "keypoint_prior_loss", "expression_loss", "KeypointLoss",
           "WithTransformedKeypoints"]

_LOG_EPS = 1e-6  # FOMM's r^2 log(r + 1e-6)

# the authors' weights per arch (sources in the module docstring)
AUTHOR_WEIGHTS: dict[str, dict[str, float]] = {
    "fomm": {"equivariance": 10.0, "equivariance_jacobian": 10.0, "kp_prior": 0.0, "expression": 0.0},
    "dagan": {"equivariance": 10.0, "equivariance_jacobian": 10.0, "kp_prior": 0.0, "expression": 0.0},
    "osfv": {"equivariance": 20.0, "equivariance_jacobian": 0.0, "kp_prior": 10.0, "expression": 5.0},
}
TERMS = ("equivariance", "equivariance_jacobian", "kp_prior", "expression")


@dataclasses.dataclass(frozen=True)
class KeypointLossWeights:
    """Resolved weights of :class:`KeypointLoss` (all 0: off) and the random warp's parameters."""

    equivariance: float = 0.0
    equivariance_jacobian: float = 0.0
    kp_prior: float = 0.0
    expression: float = 0.0
    sigma_affine: float = 0.05
    sigma_tps: float = 0.005
    points_tps: int = 5

    @property
    def active(self) -> bool:
        return any(getattr(self, t) != 0 for t in TERMS)

    @property
    def needs_transform(self) -> bool:
        return self.equivariance != 0 or self.equivariance_jacobian != 0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def resolve_weights(arch: str, model_config, loss) -> KeypointLossWeights:
    """The weights a model trains with: ``loss`` (a :class:`vfa.training.config.LossOptions`)
    ``lambda_equivariance``, ``lambda_equivariance_jacobian``, ``lambda_kp_prior``,
    ``lambda_expression`` where given, the authors' (:data:`AUTHOR_WEIGHTS`) where ``None``.

    ``ValueError`` naming the option for a negative weight or a term the model cannot have (any term
    for VFA; jacobians for OSFV or ``estimate_jacobian=False``; the prior and expression terms for
    FOMM and DaGAN, whose keypoints are 2-D and have no expression deltas).
    """
    given = {t: getattr(loss, f"lambda_{t}") for t in TERMS}
    defaults = dict(AUTHOR_WEIGHTS.get(arch, dict.fromkeys(TERMS, 0.0)))
    has_jac = arch in ("fomm", "dagan") and bool(getattr(model_config, "estimate_jacobian", False))
    if not has_jac:
        defaults["equivariance_jacobian"] = 0.0
    out = {}
    for t in TERMS:
        w = defaults[t] if given[t] is None else float(given[t])
        if w < 0:
            raise ValueError(f"lambda_{t} should be >= 0, got {w}")
        if w and arch not in AUTHOR_WEIGHTS:
            raise ValueError(f"lambda_{t} is a keypoint baseline's loss; model arch {arch!r} has no keypoints")
        if w and t == "equivariance_jacobian" and not has_jac:
            raise ValueError(f"lambda_equivariance_jacobian needs keypoint jacobians; this {arch} has none")
        if w and t in ("kp_prior", "expression") and arch != "osfv":
            raise ValueError(f"lambda_{t} needs OSFV's 3-D keypoints and expression deltas; {arch} has none")
        out[t] = w
    if loss.equivariance_sigma_affine < 0 or loss.equivariance_sigma_tps < 0 or loss.equivariance_points_tps < 2:
        raise ValueError("equivariance_sigma_affine and equivariance_sigma_tps should be >= 0 and "
                         "equivariance_points_tps >= 2")
    return KeypointLossWeights(**out, sigma_affine=float(loss.equivariance_sigma_affine),
                               sigma_tps=float(loss.equivariance_sigma_tps),
                               points_tps=int(loss.equivariance_points_tps))


# -- the random warp ----------------------------------------------------------------------------
def _control_points(n: int, device=None, dtype=None) -> Tensor:
    """FOMM's ``make_coordinate_grid((n, n))``: ``(n*n, 2)`` points (x, y) on ``linspace(-1, 1, n)``,
    y outer, x inner."""
    v = torch.linspace(-1, 1, n, device=device, dtype=dtype)
    gy, gx = torch.meshgrid(v, v, indexing="ij")
    return torch.stack((gx, gy), -1).reshape(-1, 2)


class RandomTPS:
    """FOMM's random thin-plate-spline warp (``Transform`` in ``modules/model.py``):
    ``W(z) = A z + a + sum_p c_p U(|z - q_p|_1) (1, 1)``, ``U(r) = r^2 log(r + 1e-6)``.

    As in the authors' code the radial part uses the L1 distance and adds the same scalar to x and
    y. ``theta (B,2,3)`` is ``[A | a]``; ``control_params (B,n*n)`` the ``c_p``;
    ``control_points (n*n,2)`` the ``q_p`` (default: the ``n x n`` grid on ``[-1,1]^2``).
    """

    def __init__(self, theta: Tensor, control_params: Tensor | None = None, control_points: Tensor | None = None):
        if theta.ndim != 3 or theta.shape[1:] != (2, 3):
            raise ValueError(f"theta should have shape (B,2,3), got {tuple(theta.shape)}")
        self.theta = theta
        self.control_params = control_params
        if control_params is not None and control_points is None:
            n = round(control_params.shape[-1] ** 0.5)
            control_points = _control_points(n, theta.device, theta.dtype)
        self.control_points = control_points

    @classmethod
    def sample(cls, batch: int, sigma_affine: float = 0.05, sigma_tps: float = 0.005, points_tps: int = 5,
               device=None, dtype=None, generator: torch.Generator | None = None) -> "RandomTPS":
        """``theta = [I | 0] + N(0, sigma_affine)``, ``c_p ~ N(0, sigma_tps)``, drawn on the CPU
        (the global generator unless ``generator``), then moved to ``device``/``dtype``."""
        theta = torch.randn(batch, 2, 3, generator=generator) * sigma_affine + torch.eye(2, 3)
        params = torch.randn(batch, points_tps ** 2, generator=generator) * sigma_tps
        return cls(theta.to(device=device, dtype=dtype), params.to(device=device, dtype=dtype))

    def _radial(self, coords: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(diff (B,K,P,2), r (B,K,P), c (B,1,P))`` for ``coords (B,K,2)``."""
        q = self.control_points.to(coords)
        diff = coords.unsqueeze(2) - q.view(1, 1, -1, 2)
        return diff, diff.abs().sum(-1), self.control_params.to(coords).unsqueeze(1)

    def warp_coordinates(self, coords: Tensor) -> Tensor:
        """``W(coords)``: ``(B,K,2) -> (B,K,2)`` (``B`` may be 1 for shared points)."""
        theta = self.theta.to(coords)
        out = coords @ theta[:, :, :2].transpose(1, 2) + theta[:, None, :, 2]
        if self.control_params is not None:
            _, r, c = self._radial(coords.expand(theta.shape[0], *coords.shape[1:]))
            out = out + (c * r * r * torch.log(r + _LOG_EPS)).sum(-1, keepdim=True)
        return out

    def jacobian(self, coords: Tensor) -> Tensor:
        """``dW/dz`` at ``coords (B,K,2)``: ``(B,K,2,2)``, row = output coordinate (analytic; FOMM
        takes it by autograd)."""
        theta = self.theta.to(coords)
        jac = theta[:, None, :, :2].expand(theta.shape[0], coords.shape[1], 2, 2)
        if self.control_params is not None:
            diff, r, c = self._radial(coords.expand(theta.shape[0], *coords.shape[1:]))
            du = 2 * r * torch.log(r + _LOG_EPS) + r * r / (r + _LOG_EPS)  # dU/dr
            grad = (c.unsqueeze(-1) * du.unsqueeze(-1) * diff.sign()).sum(2)  # (B,K,2)
            jac = jac + grad.unsqueeze(2)  # the same row for x and y
        return jac

    def transform_frame(self, frame: Tensor) -> Tensor:
        """``D o W``: ``frame (B,C,H,W)`` sampled at ``W`` of every pixel centre (bilinear,
        reflection outside, as FOMM)."""
        b, _, h, w = frame.shape
        grid = identity_grid(h, w, device=frame.device, dtype=frame.dtype).reshape(1, h * w, 2)
        grid = self.warp_coordinates(grid).reshape(b, h, w, 2)
        return F.grid_sample(frame, grid, mode="bilinear", padding_mode="reflection", align_corners=False)


# -- the losses ---------------------------------------------------------------------------------
def equivariance_value_loss(kp_driving: Tensor, kp_transformed: Tensor, tps: RandomTPS) -> Tensor:
    """``mean |kp_D - W(kp_D')|`` over B, K and x, y: ``kp (B,K,2)`` (only x, y of 3-D keypoints
    are read)."""
    return (kp_driving[..., :2] - tps.warp_coordinates(kp_transformed[..., :2])).abs().mean()


def equivariance_jacobian_loss(jac_driving: Tensor, kp_transformed: Tensor, jac_transformed: Tensor,
                               tps: RandomTPS) -> Tensor:
    """``mean |I - J_D^-1 dW(kp_D') J_D'|``: ``jac (B,K,2,2)``, ``kp_transformed (B,K,2)``."""
    value = torch.linalg.inv(jac_driving) @ (tps.jacobian(kp_transformed[..., :2]) @ jac_transformed)
    return (torch.eye(2, device=value.device, dtype=value.dtype) - value).abs().mean()


def keypoint_prior_loss(kp: Tensor, min_distance: float = 0.1, depth: float = 0.33) -> Tensor:
    """face-vid2vid's prior: ``sum_{i != j} mean_B max(0, D_t - |x_i - x_j|^2) + mean_B |mean_K z - z_t|``
    for ``kp (B,K,3)`` (``D_t = 0.1``, ``z_t = 0.33``).

    Over ordered pairs, as the re-implementation's double loop; that loop also counts the K pairs
    ``i = j``, a constant ``0.1 K`` with no gradient, left out here so well-spread keypoints give 0.
    """
    k = kp.shape[1]
    d2 = ((kp.unsqueeze(2) - kp.unsqueeze(1)) ** 2).sum(-1)  # (B,K,K)
    off = ~torch.eye(k, dtype=torch.bool, device=kp.device)
    spread = (torch.relu(min_distance - d2) * off).sum((1, 2)).mean()
    return spread + (kp[..., 2].mean(-1) - depth).abs().mean()


def expression_loss(exp: Tensor) -> Tensor:
    """face-vid2vid's deformation prior ``|delta|_1``: ``exp (B,K,3)`` -> sum over K and xyz, mean over B."""
    return exp.abs().flatten(1).sum(1).mean()


class WithTransformedKeypoints(nn.Module):
    """A baseline and, in the same forward (one forward for DDP, as FOMM's ``GeneratorFullModel``),
    the keypoints of the warped driving frame: ``forward(source, driving, transformed=None)`` is
    ``model(source, driving)`` plus ``kp_transformed`` (OSFV: the source's canonical keypoints with
    the warped frame's pose and expression, as face-vid2vid)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, source: Tensor, driving: Tensor, transformed: Tensor | None = None) -> dict:
        out = self.model(source, driving)
        if transformed is not None:
            out["kp_transformed"] = self.model.keypoints(transformed, source=False, source_kp=out["kp_source"])
        return out


class KeypointLoss(nn.Module):
    """The weighted sum of the terms above: ``forward(out, tps) -> (total, terms)``, ``out`` the
    output of :class:`WithTransformedKeypoints` (``kp_driving``, ``kp_transformed``), ``tps`` the
    warp that made the transformed frame (None when no equivariance term is on). ``terms``: the
    unweighted, detached values of the active terms, by the names of :data:`TERMS`. Computed in
    float32 outside autocast (a 2x2 inverse in bf16 is not one)."""

    def __init__(self, weights: KeypointLossWeights):
        super().__init__()
        self.weights = weights

    def sample_transform(self, batch: int, device, dtype=torch.float32) -> RandomTPS | None:
        w = self.weights
        if not w.needs_transform:
            return None
        return RandomTPS.sample(batch, w.sigma_affine, w.sigma_tps, w.points_tps, device=device, dtype=dtype)

    def forward(self, out: dict, tps: RandomTPS | None) -> tuple[Tensor, dict[str, Tensor]]:
        w = self.weights
        kp_d = out["kp_driving"]
        with torch.autocast(device_type=kp_d["value"].device.type, enabled=False):
            values = {}
            if w.needs_transform:
                kp_t = out["kp_transformed"]
                if w.equivariance:
                    values["equivariance"] = equivariance_value_loss(kp_d["value"].float(), kp_t["value"].float(), tps)
                if w.equivariance_jacobian:
                    values["equivariance_jacobian"] = equivariance_jacobian_loss(
                        kp_d["jacobian"].float(), kp_t["value"].float(), kp_t["jacobian"].float(), tps)
            if w.kp_prior:
                values["kp_prior"] = keypoint_prior_loss(kp_d["value"].float())
            if w.expression:
                values["expression"] = expression_loss(kp_d["exp"].float())
            total = sum(getattr(w, t) * v for t, v in values.items())
        return total, {t: v.detach() for t, v in values.items()}
