"""Pieces shared by the keypoint baselines (FOMM, OSFV / face-vid2vid, DaGAN).

Blocks follow FOMM's ``modules/util.py`` layout (conv + BatchNorm + ReLU, average-pool down,
nearest up, the hourglass with skip concatenation), written for 2-D images or 3-D feature volumes
(``dims=3``: the volume axes are ``(D,H,W)``; as in face-vid2vid, 3-D blocks resample H and W only).

Coordinates: every keypoint, grid and flow is in ``grid_sample`` coordinates with
``align_corners=False`` (pixel centres, x first), the project's flow convention. FOMM's own code
uses ``linspace(-1, 1, n)`` grids with ``align_corners=True`` sampling; the two agree up to the
half-pixel border convention.

Keypoint functions are pure and take device and dtype from their inputs.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..layers import identity_grid, warp

__all__ = [
    "BaselineConfig",
    "conv_nd",
    "norm_nd",
    "SameBlock",
    "DownBlock",
    "UpBlock",
    "ResBlock",
    "Hourglass",
    "identity_grid_3d",
    "soft_argmax",
    "gaussian_heatmap",
    "sparse_motions",
    "relative_keypoints",
    "upsample_flow",
    "check_frames",
    "broadcast_batch",
    "to_unit_range",
    "assemble_output",
    "KeypointAnimator",
]


# -- config base --------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """Base of the baselines' configs: ``size`` (square input, px) and ``image_channels`` (RGB + depth).

    Subclasses set the class attribute ``arch`` (registry name) and add their fields. Tuples are
    kept as tuples; :meth:`to_dict` gives JSON-able lists.
    """

    arch = "baseline"
    size: int = 64
    image_channels: int = 4

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):
                object.__setattr__(self, f.name, tuple(v))
        if self.size < 16 or self.size & (self.size - 1):
            raise ValueError(f"size should be a power of two >= 16, got {self.size}")
        if self.image_channels < 2:
            raise ValueError(f"image_channels should be >= 2 (colour + depth), got {self.image_channels}")
        self.validate()

    def validate(self) -> None:
        """Subclass checks (raise ``ValueError``)."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict of the fields (``arch`` is not a field: the checkpoint stores it beside)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "BaselineConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError`` naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} keys: {unknown}")
        return cls(**d)

    def replace(self, **changes: Any) -> "BaselineConfig":
        return dataclasses.replace(self, **changes)


# -- blocks -------------------------------------------------------------------------------------
def conv_nd(dims: int, cin: int, cout: int, k: int, padding: int | None = None) -> nn.Module:
    """``Conv2d``/``Conv3d`` with ``k`` (3-D: ``k x k x k``) and same padding by default."""
    cls = nn.Conv2d if dims == 2 else nn.Conv3d
    return cls(cin, cout, k, padding=k // 2 if padding is None else padding)


def norm_nd(dims: int, c: int) -> nn.Module:
    """BatchNorm as FOMM / face-vid2vid (they use synchronised BatchNorm)."""
    return nn.BatchNorm2d(c, affine=True) if dims == 2 else nn.BatchNorm3d(c, affine=True)


def _pool(dims: int, x: Tensor) -> Tensor:
    return F.avg_pool2d(x, 2) if dims == 2 else F.avg_pool3d(x, (1, 2, 2))


def _up(dims: int, x: Tensor) -> Tensor:
    return F.interpolate(x, scale_factor=2 if dims == 2 else (1, 2, 2), mode="nearest")


class SameBlock(nn.Module):
    """conv -> BN -> ReLU, resolution kept."""

    def __init__(self, cin: int, cout: int, k: int = 3, dims: int = 2):
        super().__init__()
        self.conv, self.norm = conv_nd(dims, cin, cout, k), norm_nd(dims, cout)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.norm(self.conv(x)))


class DownBlock(nn.Module):
    """conv -> BN -> ReLU -> average pool (H, W halved)."""

    def __init__(self, cin: int, cout: int, dims: int = 2):
        super().__init__()
        self.dims = dims
        self.conv, self.norm = conv_nd(dims, cin, cout, 3), norm_nd(dims, cout)

    def forward(self, x: Tensor) -> Tensor:
        return _pool(self.dims, F.relu(self.norm(self.conv(x))))


class UpBlock(nn.Module):
    """nearest x2 (H, W) -> conv -> BN -> ReLU."""

    def __init__(self, cin: int, cout: int, dims: int = 2):
        super().__init__()
        self.dims = dims
        self.conv, self.norm = conv_nd(dims, cin, cout, 3), norm_nd(dims, cout)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(self.norm(self.conv(_up(self.dims, x))))


class ResBlock(nn.Module):
    """Pre-activation residual block: ``x + conv(relu(bn(conv(relu(bn(x))))))``."""

    def __init__(self, c: int, dims: int = 2):
        super().__init__()
        self.norm1, self.conv1 = norm_nd(dims, c), conv_nd(dims, c, c, 3)
        self.norm2, self.conv2 = norm_nd(dims, c), conv_nd(dims, c, c, 3)

    def forward(self, x: Tensor) -> Tensor:
        y = self.conv1(F.relu(self.norm1(x)))
        return x + self.conv2(F.relu(self.norm2(y)))


class Hourglass(nn.Module):
    """FOMM's hourglass: ``num_blocks`` down blocks, as many up blocks with skip concatenation.

    Widths ``min(max_features, block_expansion * 2**(i+1))``; output ``(B, out_channels, ...)``
    with ``out_channels = block_expansion + in_channels`` at the input resolution (which must be
    divisible by ``2**num_blocks`` in H and W).
    """

    def __init__(self, block_expansion: int, in_channels: int, num_blocks: int, max_features: int,
                 dims: int = 2):
        super().__init__()
        w = [min(max_features, block_expansion * 2 ** (i + 1)) for i in range(num_blocks)]
        self.down = nn.ModuleList(
            [DownBlock(in_channels if i == 0 else w[i - 1], w[i], dims) for i in range(num_blocks)])
        ups = []
        for i in reversed(range(num_blocks)):
            cin = w[i] * (1 if i == num_blocks - 1 else 2)
            cout = block_expansion if i == 0 else w[i - 1]
            ups.append(UpBlock(cin, cout, dims))
        self.up = nn.ModuleList(ups)
        self.out_channels = block_expansion + in_channels

    def forward(self, x: Tensor) -> Tensor:
        skips = [x]
        for layer in self.down:
            skips.append(layer(skips[-1]))
        y = skips.pop()
        for layer in self.up:
            y = torch.cat([layer(y), skips.pop()], dim=1)
        return y


# -- keypoint geometry (pure) -------------------------------------------------------------------
def identity_grid_3d(depth: int, height: int, width: int, device=None, dtype=None) -> Tensor:
    """Pixel-centre grid ``(1,D,H,W,3)`` (x, y, z), the 3-D ``grid_sample`` coordinates."""
    zs = (torch.arange(depth, device=device, dtype=dtype) * 2 + 1) / depth - 1
    ys = (torch.arange(height, device=device, dtype=dtype) * 2 + 1) / height - 1
    xs = (torch.arange(width, device=device, dtype=dtype) * 2 + 1) / width - 1
    gz, gy, gx = torch.meshgrid(zs, ys, xs, indexing="ij")
    return torch.stack((gx, gy, gz), dim=-1)[None]


def _grid_for(spatial: tuple[int, ...], device, dtype) -> Tensor:
    if len(spatial) == 2:
        return identity_grid(*spatial, device=device, dtype=dtype)
    return identity_grid_3d(*spatial, device=device, dtype=dtype)


def soft_argmax(logits: Tensor, temperature: float = 0.1) -> tuple[Tensor, Tensor]:
    """Keypoints as expected positions under a spatial softmax (FOMM's ``gaussian2kp``).

    Args:
        logits: ``(B,K,H,W)`` or ``(B,K,D,H,W)`` heatmap logits.
        temperature: softmax temperature (FOMM: 0.1).

    Returns:
        ``(kp (B,K,2|3), heatmap)``: positions in grid coordinates (x, y[, z]) and the normalised
        heatmap (same shape as ``logits``, sums to 1 over space).
    """
    b, k = logits.shape[:2]
    spatial = tuple(logits.shape[2:])
    heat = torch.softmax(logits.reshape(b, k, -1) / temperature, dim=-1).reshape(logits.shape)
    grid = _grid_for(spatial, logits.device, logits.dtype)  # (1,*spatial,n)
    kp = (heat.unsqueeze(-1) * grid.unsqueeze(1)).flatten(2, -2).sum(2)
    return kp, heat


def gaussian_heatmap(kp: Tensor, spatial: tuple[int, ...], variance: float) -> Tensor:
    """``exp(-|grid - kp|^2 / (2 variance))``: ``kp (B,K,n)`` -> ``(B,K,*spatial)`` (n = len(spatial))."""
    grid = _grid_for(tuple(spatial), kp.device, kp.dtype)[0]  # (*spatial, n)
    shape = (kp.shape[0], kp.shape[1]) + (1,) * len(spatial) + (kp.shape[2],)
    d = grid.unsqueeze(0).unsqueeze(0) - kp.reshape(shape)
    return torch.exp(-0.5 * (d * d).sum(-1) / variance)


def sparse_motions(spatial: tuple[int, ...], kp_source: Tensor, kp_driving: Tensor,
                   jac_source: Tensor | None = None, jac_driving: Tensor | None = None) -> Tensor:
    """Per-keypoint backward motions ``T_{S<-D}^k(z) = kp_s + J_s J_d^{-1} (z - kp_d)`` plus identity.

    FOMM eq. (4) (first-order Taylor expansion around each keypoint); without jacobians it is the
    pure translation ``z - kp_d + kp_s`` (face-vid2vid's default).

    Args:
        spatial: ``(H,W)`` or ``(D,H,W)``.
        kp_source, kp_driving: ``(B,K,n)``.
        jac_source, jac_driving: ``(B,K,n,n)`` or None.

    Returns:
        ``(B,K+1,*spatial,n)``; index 0 is the background (identity).
    """
    b, k, n = kp_driving.shape
    grid = _grid_for(tuple(spatial), kp_driving.device, kp_driving.dtype)  # (1,*sp,n)
    shape = (b, k) + (1,) * len(spatial) + (n,)
    z = grid.unsqueeze(1) - kp_driving.reshape(shape)  # (B,K,*sp,n)
    if jac_source is not None and jac_driving is not None:
        jac = jac_source @ torch.linalg.inv(jac_driving)  # (B,K,n,n)
        jshape = (b, k) + (1,) * len(spatial) + (n, n)
        z = (jac.reshape(jshape) @ z.unsqueeze(-1)).squeeze(-1)
    motions = z + kp_source.reshape(shape)
    bg = grid.expand(b, *grid.shape[1:]).unsqueeze(1)
    return torch.cat([bg, motions], dim=1)


def relative_keypoints(kp_source: Tensor, kp_driving: Tensor, kp_ref: Tensor,
                       jac_source: Tensor | None = None, jac_driving: Tensor | None = None,
                       jac_ref: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
    """FOMM's relative motion transfer (``normalize_kp`` without the hull-area scale):
    ``kp = kp_s + (kp_d - kp_ref)``, ``J = J_d J_ref^{-1} J_s``. Shapes ``(B,K,n)`` / ``(B,K,n,n)``."""
    kp = kp_source + (kp_driving - kp_ref)
    jac = None
    if jac_source is not None and jac_driving is not None and jac_ref is not None:
        jac = jac_driving @ torch.linalg.inv(jac_ref) @ jac_source
    return kp, jac


def upsample_flow(flow: Tensor, size: tuple[int, int]) -> Tensor:
    """Resample a backward flow ``(B,h,w,2)`` to ``(B,H,W,2)``: its displacement from the identity
    grid is interpolated bilinearly and the fine identity grid added back (so identity stays exact)."""
    b, h, w, _ = flow.shape
    if (h, w) == tuple(size):
        return flow
    disp = (flow - identity_grid(h, w, device=flow.device, dtype=flow.dtype)).permute(0, 3, 1, 2)
    disp = F.interpolate(disp, size=size, mode="bilinear", align_corners=False).permute(0, 2, 3, 1)
    return disp + identity_grid(*size, device=flow.device, dtype=flow.dtype)


def resize(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear resize ``(B,C,h,w) -> (B,C,H,W)`` (anti-aliased when shrinking, as FOMM's
    ``AntiAliasInterpolation2d``)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    shrink = size[0] < x.shape[-2]
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=shrink)


def deform(x: Tensor, flow: Tensor) -> Tensor:
    """Backward-warp ``x (B,C,h,w)`` by ``flow`` resampled to ``(h,w)`` (FOMM's ``deform_input``)."""
    return warp(x, upsample_flow(flow, tuple(x.shape[-2:])))


def to_unit_range(x: Tensor) -> Tensor:
    """``2 sigmoid(x) - 1``: the baselines' sigmoid output head mapped to the [-1,1] tensors."""
    return 2 * torch.sigmoid(x) - 1


# -- input checks -------------------------------------------------------------------------------
def check_frames(name: str, x: Tensor, size: int, channels: int) -> None:
    """``x`` should be a float ``(B,channels,size,size)`` tensor; ``ValueError``/``TypeError`` otherwise."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} should be a torch.Tensor, got {type(x).__name__}")
    if x.ndim != 4 or x.shape[1] != channels or tuple(x.shape[-2:]) != (size, size):
        raise ValueError(f"{name} should have shape (B,{channels},{size},{size}), got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise ValueError(f"{name} should be a floating-point tensor in [-1,1], got {x.dtype}")


def broadcast_batch(name: str, x: Tensor, batch: int) -> Tensor:
    """A batch of 1 expands to ``batch``; any other mismatch raises ``ValueError``."""
    if x.shape[0] == batch:
        return x
    if x.shape[0] == 1:
        return x.expand(batch, *x.shape[1:])
    raise ValueError(f"{name} has batch {x.shape[0]}; expected 1 or {batch}")


# -- the shared forward -------------------------------------------------------------------------
def assemble_output(source: Tensor, rgbd: Tensor, flow: Tensor, occlusion: Tensor) -> dict[str, Any]:
    """The common output dict from a coarse flow ``(B,h,w,2)`` and occlusion ``(B,1,h,w)``:
    ``rgbd``, full-resolution ``flow (B,H,W,2)`` and ``mask (B,1,H,W)``, ``warped``, and the lists
    ``flows``/``masks`` (coarse, full; one entry when the flow is already full size)."""
    size = tuple(source.shape[-2:])
    full = upsample_flow(flow, size)
    mask = resize(occlusion, size)
    flows = [flow, full] if tuple(flow.shape[1:3]) != size else [full]
    masks = [occlusion, mask] if tuple(occlusion.shape[-2:]) != size else [mask]
    return {"rgbd": rgbd, "flow": full, "mask": mask, "warped": warp(source, full), "flows": flows,
            "masks": masks, "source": source}


class KeypointAnimator(nn.Module):
    """Shared forward of the keypoint baselines: ``forward(source, driving, driving_ref=None,
    source_ref=None)`` and ``dense_flow``. Subclasses define :meth:`keypoints` and :meth:`animate`."""

    config: BaselineConfig

    def _check(self, source: Tensor, driving: Tensor, driving_ref: Tensor | None, source_ref: Tensor | None):
        cfg = self.config
        check_frames("source", source, cfg.size, cfg.image_channels)
        check_frames("driving", driving, cfg.size, cfg.image_channels)
        if source.shape[0] not in (1, driving.shape[0]):
            raise ValueError(f"source has batch {source.shape[0]}; expected 1 or {driving.shape[0]} (driving)")
        if driving_ref is not None:
            check_frames("driving_ref", driving_ref, cfg.size, cfg.image_channels)
        if source_ref is not None:
            if driving_ref is None:
                raise ValueError("source_ref is only used in relative mode (with driving_ref)")
            check_frames("source_ref", source_ref, cfg.size, cfg.image_channels)
        return broadcast_batch("source", source, driving.shape[0])

    def forward(self, source: Tensor, driving: Tensor, driving_ref: Tensor | None = None,
                source_ref: Tensor | None = None) -> dict[str, Any]:
        """Animate ``source (B|1,C_img,H,W)`` with the motion of ``driving (B,C_img,H,W)``.

        With ``driving_ref`` (the first driving frame ``D_0``) the motion is relative:
        ``kp = kp_S + kp_D - kp_D0`` (FOMM's relative transfer; ``source_ref`` stands for the
        source's own keypoints when given).

        Returns a dict with ``rgbd (B,C_img,H,W)``, ``flow (B,H,W,2)`` backward flow (animated ->
        source, ``grid_sample`` coordinates, ``align_corners=False``), ``mask (B,1,H,W)``
        occlusion, ``warped (B,C_img,H,W)`` source warped by ``flow``, ``flows``/``masks`` (coarse
        to fine), ``kp_source``/``kp_driving`` (dicts with ``value (B,K,n)`` and ``jacobian``).
        """
        source = self._check(source, driving, driving_ref, source_ref)
        b = driving.shape[0]
        kp_s = self.keypoints(source, source=True)
        kp_d = self.keypoints(driving, source=False, source_kp=kp_s)
        if driving_ref is not None:
            kp_r = self.keypoints(broadcast_batch("driving_ref", driving_ref, b), source=False, source_kp=kp_s)
            kp_own = kp_s if source_ref is None else self.keypoints(
                broadcast_batch("source_ref", source_ref, b), source=False, source_kp=kp_s)
            value, jac = relative_keypoints(kp_own["value"], kp_d["value"], kp_r["value"], kp_own.get("jacobian"),
                                            kp_d.get("jacobian"), kp_r.get("jacobian"))
            kp_d = dict(kp_d, value=value, jacobian=jac)
        out = self.animate(source, kp_s, kp_d)
        out["kp_source"], out["kp_driving"] = kp_s, kp_d
        return out

    def dense_flow(self, source: Tensor, driving: Tensor, driving_ref: Tensor | None = None,
                   source_ref: Tensor | None = None) -> dict[str, Any]:
        """What the retargeter consumes: ``flow (B,H,W,2)``, ``mask (B,1,H,W)``, ``rgbd`` (its depth is
        unprojected), ``warped``. A keypoint model has no separate dense flow generator: this is
        its own final flow."""
        out = self.forward(source, driving, driving_ref=driving_ref, source_ref=source_ref)
        return {k: out[k] for k in ("flow", "mask", "rgbd", "warped")}

    def keypoints(self, x: Tensor, source: bool, source_kp: dict | None = None) -> dict:
        raise NotImplementedError

    def animate(self, source: Tensor, kp_source: dict, kp_driving: dict) -> dict[str, Any]:
        raise NotImplementedError

    def animation_parameters(self):
        """Parameters the trainer's generator stage trains: all of them (no separate flow stage)."""
        yield from self.parameters()

    def dense_flow_parameters(self):
        """None: a keypoint model's flow is its own; there is no distilled dense flow generator."""
        yield from ()

    def num_parameters(self) -> dict[str, int]:
        counts = {n: sum(p.numel() for p in m.parameters()) for n, m in self.named_children()}
        counts["total"] = sum(p.numel() for p in self.parameters())
        return counts
