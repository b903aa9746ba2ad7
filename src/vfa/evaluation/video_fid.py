"""Video FID's 3D ResNeXt-101 (Hara et al., "Can spatiotemporal 3D CNNs retrace the history of 2D
CNNs and ImageNet?", CVPR 2018), from the weights file the user provides. Nothing is downloaded.

The weights are kenshohara/3D-ResNets-PyTorch's Kinetics ``resnext-101-kinetics.pth``: a
``torch.save`` dict whose ``state_dict`` holds ``nn.DataParallel``'s ``module.``-prefixed keys
(``module.conv1.weight``, ``module.layer1.0.conv2.weight``, ``module.layer3.22.bn3.running_var``,
``module.layer4.0.downsample.0.weight``, ``module.fc.weight``, ...), read weights-only
(:mod:`vfa.evaluation.netweights`; a safetensors file with the same keys, prefixed or not, works
too). Its ``fc.*`` head is not used. The module is written here with the repository's module names
(``models/resnext.py``: shortcut type B, cardinality 32, bottleneck expansion 2, blocks 3-4-23-3),
so that the state dict loads key for key.

Features as G3AN's video-FID code computes them (wyhsirius/g3an-project ``evaluation/fid.py``, which
the paper's video-FID reference is): each frame resized to 112x112 (bilinear), RGB on the 0..255
scale minus the ActivityNet mean ``(114.7748, 107.7354, 99.4750)`` (no division), ``(B,3,T,H,W)``
through the network to ``layer4``, then averaged over time and space (their ``AvgPool3d`` over the
4x4 map of a 112x112 input, then ``adaptive_avg_pool3d`` over time when T > 16): ``(B,2048)``.
The network is fully convolutional in time: 16 frames (what it was trained on) or the paper's 32.

``ResNeXt3D()(x (B,3,T,112,112) normalised) -> (B,2048)``; :class:`VideoFIDNet` adds the
preprocessing: ``VideoFIDNet(net)(video (B,T,3,H,W) in [-1,1]) -> (B,2048)``. The Fréchet distance
is :class:`vfa.evaluation.metrics.FeatureMoments` / :func:`~vfa.evaluation.metrics.frechet_distance`.
"""

from __future__ import annotations

import os

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["ResNeXt3D", "VideoFIDNet", "load_video_fid", "FEATURE_DIM", "SIZE", "MEAN_255"]

FEATURE_DIM = 2048
SIZE = 112
MEAN_255 = (114.7748, 107.7354, 99.4750)  # G3AN's ClipNormalize mean (std 1), RGB, 0..255
RESNEXT101_LAYERS = (3, 4, 23, 3)


class Bottleneck(nn.Module):
    """kenshohara's ``ResNeXtBottleneck``: 1x1x1 conv, grouped 3x3x3 conv (``stride``), 1x1x1 conv to
    ``2 * planes``, batch norm after each, ReLU, the shortcut (``downsample``: 1x1x1 conv + BN, type
    B) added before the last ReLU. ``(B,C,T,H,W) -> (B,2*planes,T',H',W')``."""

    expansion = 2

    def __init__(self, inplanes: int, planes: int, cardinality: int, stride: int = 1,
                 downsample: nn.Module | None = None):
        super().__init__()
        mid = cardinality * (planes // 32)
        self.conv1 = nn.Conv3d(inplanes, mid, kernel_size=1, bias=False)
        self.bn1 = nn.BatchNorm3d(mid)
        self.conv2 = nn.Conv3d(mid, mid, kernel_size=3, stride=stride, padding=1, groups=cardinality,
                               bias=False)
        self.bn2 = nn.BatchNorm3d(mid)
        self.conv3 = nn.Conv3d(mid, planes * self.expansion, kernel_size=1, bias=False)
        self.bn3 = nn.BatchNorm3d(planes * self.expansion)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return F.relu(out + (self.downsample(x) if self.downsample is not None else x))


class ResNeXt3D(nn.Module):
    """kenshohara's 3D ResNeXt up to the global average pool (module docstring); the defaults are
    ResNeXt-101. ``planes`` (multiples of 32) and ``stem`` only shrink it for tests. ``fc`` is kept
    (400 Kinetics classes) so that the file's keys all have a place; :meth:`forward` does not use it.
    ``x (B,3,T,H,W) -> (B, 2 * planes[-1])``."""

    def __init__(self, layers=RESNEXT101_LAYERS, cardinality: int = 32,
                 planes=(128, 256, 512, 1024), stem: int = 64, n_classes: int = 400):
        super().__init__()
        self.conv1 = nn.Conv3d(3, stem, kernel_size=7, stride=(1, 2, 2), padding=(3, 3, 3), bias=False)
        self.bn1 = nn.BatchNorm3d(stem)
        self._inplanes = stem
        for i, (n, p) in enumerate(zip(layers, planes)):
            self.add_module(f"layer{i + 1}", self._make_layer(p, n, cardinality, 1 if i == 0 else 2))
        self.fc = nn.Linear(planes[-1] * Bottleneck.expansion, n_classes)
        self.feature_dim = planes[-1] * Bottleneck.expansion
        self.eval()
        self.requires_grad_(False)

    def _make_layer(self, planes: int, blocks: int, cardinality: int, stride: int) -> nn.Sequential:
        down = None
        if stride != 1 or self._inplanes != planes * Bottleneck.expansion:
            down = nn.Sequential(nn.Conv3d(self._inplanes, planes * Bottleneck.expansion, kernel_size=1,
                                           stride=stride, bias=False),
                                 nn.BatchNorm3d(planes * Bottleneck.expansion))
        out = [Bottleneck(self._inplanes, planes, cardinality, stride, down)]
        self._inplanes = planes * Bottleneck.expansion
        out += [Bottleneck(self._inplanes, planes, cardinality) for _ in range(1, blocks)]
        return nn.Sequential(*out)

    def train(self, mode: bool = True) -> "ResNeXt3D":  # batch norm stays in eval mode
        return super().train(False)

    def forward(self, x: Tensor) -> Tensor:
        """``x (B,3,T,H,W)`` (normalised as the module docstring says) -> ``(B,feature_dim)``."""
        if x.ndim != 5 or x.shape[1] != 3:
            raise ValueError(f"expected (B,3,T,H,W) clips, got {tuple(x.shape)}")
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.max_pool3d(x, kernel_size=3, stride=2, padding=1)
        for i in range(1, 5):
            x = getattr(self, f"layer{i}")(x)
        return x.mean(dim=(2, 3, 4))


class VideoFIDNet(nn.Module):
    """The preprocessing of G3AN's video FID around a :class:`ResNeXt3D`:
    ``video (B,T,C>=3,H,W)`` in [-1,1] (the first 3 channels, RGB) -> ``(B,feature_dim)``.

    Frames are quantised to 0..255 integers first (as the videos G3AN reads from files are), resized
    to 112x112 bilinear (antialiased when shrinking, as PIL's resize is), the mean subtracted."""

    def __init__(self, net: ResNeXt3D, size: int = SIZE):
        super().__init__()
        self.net = net
        self.size = int(size)
        self.register_buffer("mean", torch.tensor(MEAN_255).view(1, 3, 1, 1, 1), persistent=False)

    @property
    def feature_dim(self) -> int:
        return self.net.feature_dim

    def preprocess(self, video: Tensor) -> Tensor:
        """``(B,T,C>=3,H,W)`` in [-1,1] -> ``(B,3,T,112,112)`` network input."""
        if video.ndim != 5 or video.shape[2] < 3:
            raise ValueError(f"expected (B,T,C>=3,H,W) videos, got {tuple(video.shape)}")
        B, T, _, H, W = video.shape
        x = ((video[:, :, :3].float().clamp(-1, 1) + 1) * 127.5).round().reshape(B * T, 3, H, W)
        if (H, W) != (self.size, self.size):
            shrink = H > self.size or W > self.size
            x = F.interpolate(x, size=(self.size, self.size), mode="bilinear", align_corners=False,
                              antialias=shrink)
        x = x.reshape(B, T, 3, self.size, self.size).permute(0, 2, 1, 3, 4)
        return x - self.mean.to(x.device)

    def forward(self, video: Tensor) -> Tensor:
        return self.net(self.preprocess(video))


def load_video_fid(path: str | os.PathLike, **arch) -> VideoFIDNet:
    """:class:`VideoFIDNet` with the weights of ``path`` (kenshohara's ``resnext-101-kinetics.pth``
    or any state dict in its key layout, ``module.``-prefixed or not; ``arch``: :class:`ResNeXt3D`'s
    arguments, ResNeXt-101 by default). A missing key or a wrong shape is a one-line error naming
    it."""
    from vfa.evaluation.netweights import load_into, read_state_file

    net = ResNeXt3D(**arch)
    state = read_state_file(path)
    prefix = "module." if any(k.startswith("module.") for k in state) else ""
    load_into(net, state, path, prefix=prefix, ignore=("num_batches_tracked",))
    return VideoFIDNet(net)
