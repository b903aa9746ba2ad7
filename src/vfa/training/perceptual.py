"""Multi-scale VGG-19 perceptual loss (Johnson et al.), the paper's ``L_vgg``.

The VGG-19 feature extractor is built here in plain torch with torchvision's module layout, so a
torchvision ImageNet state dict (``vgg19-dcbbb2c1.pth``, keys ``features.0.weight`` ...) loads into
it unchanged. Weights are looked up, in order, at:

1. the ``weights`` argument (``TrainConfig.loss.vgg_weights``),
2. the environment variable ``VFA_VGG19_WEIGHTS``,
3. torch hub's cache, ``<torch.hub.get_dir()>/checkpoints/vgg19-dcbbb2c1.pth``
   (where ``torchvision.models.vgg19(weights="IMAGENET1K_V1")`` downloads it).

When no file is found, one warning line is printed and the ``fallback`` decides:

- ``"off"`` (default): the perceptual term is dropped (``L_vgg = 0``). Without ImageNet weights a
  VGG-19 does not measure perceptual similarity, and on CPU it is by far the most expensive part
  of a training step, so paying for it buys nothing the paper describes.
- ``"random"``: a VGG-19 with fixed-seed random (Kaiming) weights. Random conv features still
  match multi-scale local structure and are reproducible, but this is *not* the paper's loss.

Layers: relu1_1, relu2_1, relu3_1, relu4_1, relu5_1 (torchvision indices 1, 6, 11, 20, 29), each
weighted (default 10 each, as in FOMM/LIA's ``VGGLoss``), on an image pyramid (default scales
1, 1/2, 1/4, 1/8, antialiased bilinear downsampling). Scales whose shorter side would fall below
32 pixels are skipped (relu5_1 needs 16 px after four poolings; 32 keeps at least 2x2).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

VGG19_FILENAME = "vgg19-dcbbb2c1.pth"
ENV_VAR = "VFA_VGG19_WEIGHTS"
# torchvision cfg "E": numbers are conv output channels, "M" max-pooling.
_CFG_E = [64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M", 512, 512, 512, 512, "M",
          512, 512, 512, 512, "M"]
LAYER_INDICES = (1, 6, 11, 20, 29)  # relu1_1, relu2_1, relu3_1, relu4_1, relu5_1
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MIN_SIDE_PX = 32

_warned: set[str] = set()


def _warn_once(msg: str) -> None:
    if msg not in _warned:
        _warned.add(msg)
        print(f"vfa: warning: {msg}", file=sys.stderr)


def make_vgg19_features() -> nn.Sequential:
    """``nn.Sequential`` with torchvision's ``vgg19().features`` layout (37 modules)."""
    layers: list[nn.Module] = []
    c_in = 3
    for v in _CFG_E:
        if v == "M":
            layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
        else:
            layers += [nn.Conv2d(c_in, v, kernel_size=3, padding=1), nn.ReLU(inplace=False)]
            c_in = v
    return nn.Sequential(*layers)


def find_vgg19_weights(weights: str | os.PathLike | None = None) -> Path | None:
    """First existing file among ``weights``, ``$VFA_VGG19_WEIGHTS``, torch hub's cache; or None."""
    candidates = []
    if weights:
        candidates.append(Path(weights).expanduser())
    if os.environ.get(ENV_VAR):
        candidates.append(Path(os.environ[ENV_VAR]).expanduser())
    candidates.append(Path(torch.hub.get_dir()) / "checkpoints" / VGG19_FILENAME)
    for c in candidates:
        if c.is_file():
            return c
    return None


class VGG19Features(nn.Module):
    """Frozen VGG-19 returning the relu1_1 .. relu5_1 activations.

    ``forward(x (B,3,H,W) in [0,1]) -> list of 5 tensors (B,C_l,H_l,W_l)``. The module holds
    ``features`` (torchvision names) and ImageNet mean/std buffers; parameters never train.
    """

    def __init__(self, state_dict: dict | None = None, seed: int = 0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.features = make_vgg19_features()
        for m in self.features:
            if isinstance(m, nn.Conv2d):  # fixed-seed init, used only without a state dict
                std = (2.0 / (m.in_channels * 9)) ** 0.5
                with torch.no_grad():
                    m.weight.copy_(torch.randn(m.weight.shape, generator=g) * std)
                    m.bias.zero_()
        if state_dict is not None:
            feats = {k[len("features."):]: v for k, v in state_dict.items()
                     if k.startswith("features.")}
            if not feats:
                raise ValueError("state dict has no 'features.*' keys (torchvision VGG-19 format)")
            self.features.load_state_dict(feats, strict=True)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(False)
        self.eval()

    def train(self, mode: bool = True):  # always eval: no batch-norm here, but stay explicit
        return super().train(False)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        h = (x - self.mean.to(x.dtype)) / self.std.to(x.dtype)
        out = []
        last = LAYER_INDICES[-1]
        for i, layer in enumerate(self.features):
            h = layer(h)
            if i in LAYER_INDICES:
                out.append(h)
            if i == last:
                break
        return out


def load_vgg19(weights: str | os.PathLike | None = None, fallback: str = "off",
               seed: int = 0) -> VGG19Features | None:
    """Build the frozen VGG-19: ImageNet weights when found, else per ``fallback``.

    Returns None when no weights are found and ``fallback == "off"``. A file that exists but is
    not a torchvision VGG-19 state dict raises ``ValueError``.
    """
    if fallback not in ("off", "random"):
        raise ValueError(f"vgg fallback must be 'off' or 'random', got {fallback!r}")
    path = find_vgg19_weights(weights)
    if path is not None:
        sd = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
            sd = sd["state_dict"]
        try:
            return VGG19Features(sd)
        except (RuntimeError, ValueError) as err:
            raise ValueError(f"{path}: not a torchvision VGG-19 state dict ({err})") from None
    where = f"{weights or '-'}, ${ENV_VAR}, {Path(torch.hub.get_dir()) / 'checkpoints' / VGG19_FILENAME}"
    if fallback == "off":
        _warn_once(f"no ImageNet VGG-19 weights ({where}): perceptual loss L_vgg is off")
        return None
    _warn_once(f"no ImageNet VGG-19 weights ({where}): L_vgg uses fixed-seed random VGG-19 "
               f"features (seed {seed}), not the paper's ImageNet features")
    return VGG19Features(None, seed=seed)


def image_pyramid(x: torch.Tensor, scales) -> list[tuple[float, torch.Tensor]]:
    """``x (B,C,H,W)`` -> [(scale, (B,C,round(H*s),round(W*s)))], skipping sides < 32 px."""
    H, W = x.shape[-2:]
    out = []
    for s in scales:
        h, w = round(H * s), round(W * s)
        if min(h, w) < MIN_SIDE_PX:
            continue
        y = x if (h, w) == (H, W) else F.interpolate(x, size=(h, w), mode="bilinear",
                                                     align_corners=False, antialias=True)
        out.append((s, y))
    return out


class PerceptualLoss(nn.Module):
    """``forward(pred (B,3,H,W), target (B,3,H,W)) -> scalar``, images in [-1, 1].

    ``sum_scale sum_layer w_l * mean|VGG_l(pred_s) - VGG_l(target_s)|``; the target's features are
    computed without gradient. ``per_sample=True`` returns ``(B,)`` instead of the batch mean.
    """

    def __init__(self, vgg: VGG19Features, scales=(1.0, 0.5, 0.25, 0.125),
                 layer_weights=(10.0, 10.0, 10.0, 10.0, 10.0)):
        super().__init__()
        if len(layer_weights) != len(LAYER_INDICES):
            raise ValueError(f"layer_weights needs {len(LAYER_INDICES)} values")
        self.vgg = vgg
        self.scales = tuple(float(s) for s in scales)
        self.layer_weights = tuple(float(w) for w in layer_weights)

    def forward(self, pred: torch.Tensor, target: torch.Tensor, per_sample: bool = False):
        pred01 = (pred + 1) * 0.5
        tgt01 = (target + 1) * 0.5
        total = pred.new_zeros(pred.shape[0])
        for (_, p), (_, t) in zip(image_pyramid(pred01, self.scales),
                                  image_pyramid(tgt01, self.scales)):
            fp = self.vgg(p)
            with torch.no_grad():
                ft = self.vgg(t)
            for w, a, b in zip(self.layer_weights, fp, ft):
                total = total + w * (a - b).abs().flatten(1).mean(1)
        return total if per_sample else total.mean()
