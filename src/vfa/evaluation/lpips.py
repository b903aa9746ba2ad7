"""LPIPS (Zhang et al. 2018, v0.1) with its real networks, from weights the user provides.

Two files, both in their public key layouts (see :mod:`vfa.evaluation.netweights` for how they are
read; nothing is downloaded):

- the **backbone**: torchvision's ImageNet AlexNet (``alexnet-owt-7be5be79.pth``) or VGG16
  (``vgg16-397923af.pth``) state dict; only ``features.<i>.weight/bias`` are used. Which one it is
  comes from ``features.0.weight``'s shape (11x11: AlexNet, 3x3: VGG16);
- the **linear layers**: the ``lpips`` package's ``weights/v0.1/alex.pth`` (or ``vgg.pth``), keys
  ``lin0.model.1.weight`` .. ``lin4.model.1.weight`` of shape ``(1, C_k, 1, 1)``.

``LPIPS(backbone)(x, y)`` with ``x, y (B,3,H,W)`` in [-1,1] -> ``(B,)``: each image is scaled by
LPIPS' ``ScalingLayer`` (``(x - shift) / scale``), the activations after the five ReLUs that LPIPS
taps are unit-normalised over channels (``x / (|x|_2 + 1e-10)``), their squared difference weighed
per channel by ``lin_k``, averaged over space and summed over the five layers, as
``lpips.LPIPS(net=..., version='0.1')`` (``spatial=False``, ``normalize=False``) computes it.
The module is written here (torchvision is not a dependency); its layers carry torchvision's indices.
"""

from __future__ import annotations

import os

import torch
from torch import Tensor, nn

from vfa.errors import InputError

__all__ = ["LPIPS", "load_lpips", "BACKBONES"]

_SHIFT = (-0.030, -0.088, -0.188)
_SCALE = (0.458, 0.448, 0.450)

#: per backbone: torchvision ``features`` layer list, the indices after which LPIPS taps (the ReLUs)
#: and the tapped channel counts
BACKBONES = {
    "alex": {"taps": (1, 4, 7, 9, 11), "channels": (64, 192, 384, 256, 256)},
    "vgg16": {"taps": (3, 8, 15, 22, 29), "channels": (64, 128, 256, 512, 512)},
}


def _alexnet_features() -> nn.Sequential:
    """torchvision ``alexnet().features`` (indices as there)."""
    return nn.Sequential(
        nn.Conv2d(3, 64, 11, stride=4, padding=2), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2),
        nn.Conv2d(64, 192, 5, padding=2), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2),
        nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(inplace=True), nn.MaxPool2d(3, 2))


def _vgg16_features() -> nn.Sequential:
    """torchvision ``vgg16().features`` (configuration "D", no batch norm; indices as there)."""
    layers: list[nn.Module] = []
    c_in = 3
    for v in (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M"):
        if v == "M":
            layers.append(nn.MaxPool2d(2, 2))
        else:
            layers += [nn.Conv2d(c_in, v, 3, padding=1), nn.ReLU(inplace=True)]
            c_in = v
    return nn.Sequential(*layers)


class _Lin(nn.Module):
    """LPIPS' ``NetLinLayer``: ``model = Sequential(Dropout, Conv1x1 C->1 without bias)``."""

    def __init__(self, channels: int):
        super().__init__()
        self.model = nn.Sequential(nn.Dropout(), nn.Conv2d(channels, 1, 1, bias=False))

    def forward(self, x: Tensor) -> Tensor:
        return self.model(x)


class LPIPS(nn.Module):
    """LPIPS v0.1 distance. ``backbone``: ``"alex"`` or ``"vgg16"``. Parameters: ``features.*``
    (torchvision names) and ``lin0..lin4`` (lpips names). Always in eval mode (no dropout)."""

    def __init__(self, backbone: str = "alex"):
        super().__init__()
        if backbone not in BACKBONES:
            raise ValueError(f"backbone should be one of {sorted(BACKBONES)}, got {backbone!r}")
        self.backbone = backbone
        spec = BACKBONES[backbone]
        feats = _alexnet_features() if backbone == "alex" else _vgg16_features()
        self.features = feats[: spec["taps"][-1] + 1]  # nothing after the last tap is needed
        self.taps = spec["taps"]
        for k, c in enumerate(spec["channels"]):
            setattr(self, f"lin{k}", _Lin(c))
        self.register_buffer("shift", torch.tensor(_SHIFT).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("scale", torch.tensor(_SCALE).view(1, 3, 1, 1), persistent=False)
        self.eval()
        self.requires_grad_(False)

    def train(self, mode: bool = True) -> "LPIPS":  # dropout stays off: a metric
        return super().train(False)

    def taps_of(self, x: Tensor) -> list[Tensor]:
        """The five tapped activations of ``x (B,3,H,W)`` in [-1,1] (after the scaling layer)."""
        h = (x - self.shift.to(x)) / self.scale.to(x)
        out, taps = [], set(self.taps)
        for i, layer in enumerate(self.features):
            h = layer(h)
            if i in taps:
                out.append(h)
        return out

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        """``x, y (B,3,H,W)`` in [-1,1] -> ``(B,)`` LPIPS distances."""
        if x.shape != y.shape or x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"expected two (B,3,H,W) images, got {tuple(x.shape)} and {tuple(y.shape)}")
        total = x.new_zeros(x.shape[0])
        for k, (fx, fy) in enumerate(zip(self.taps_of(x), self.taps_of(y))):
            nx = fx / (torch.sqrt((fx * fx).sum(1, keepdim=True)) + 1e-10)
            ny = fy / (torch.sqrt((fy * fy).sum(1, keepdim=True)) + 1e-10)
            total = total + getattr(self, f"lin{k}")((nx - ny) ** 2).mean((1, 2, 3))
        return total


def load_lpips(lin_path: str | os.PathLike, backbone_path: str | os.PathLike,
               backbone: str | None = None) -> LPIPS:
    """:class:`LPIPS` from the lpips linear-layer file and a torchvision backbone file (module
    docstring); ``backbone`` (``"alex"``/``"vgg16"``) is read from the backbone file's first
    convolution when None, and must agree with it when given."""
    from vfa.evaluation.netweights import load_into, read_state_file

    bb = read_state_file(backbone_path)
    w0 = bb.get("features.0.weight")
    if w0 is None or w0.ndim != 4:
        raise InputError("not a torchvision AlexNet/VGG16 state dict (no 'features.0.weight')",
                         backbone_path)
    found = {11: "alex", 3: "vgg16"}.get(int(w0.shape[-1]))
    if found is None:
        raise InputError(f"first convolution is {tuple(w0.shape)}: neither AlexNet (11x11) nor "
                         f"VGG16 (3x3)", backbone_path)
    if backbone is not None and backbone != found:
        raise InputError(f"holds a {found} backbone, not {backbone}", backbone_path)
    model = LPIPS(found)
    load_into(model.features, bb, backbone_path, prefix="features.")
    lin = read_state_file(lin_path)
    for k in range(5):
        load_into(getattr(model, f"lin{k}"), lin, lin_path, prefix=f"lin{k}.")
    return model
