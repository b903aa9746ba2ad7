"""A randomised look per clip: camera framing, light, colour and a depth sensor's errors.

The default world renders every clip alike (face filling 80 % of a 20-degree camera, the
identity's own light, exact depth). With ``vfa synth --randomize`` each clip draws a
:class:`ClipLook` from its own seed stream instead:

- framing: the face fills :data:`FILL_RANGE` of the crop, seen through a :data:`FOV_RANGE_DEG`
  camera (near and wide or far and narrow);
- light: direction anywhere in front of the face, ambient and diffuse strength, a colour tint;
- colour: contrast and per-channel gain of the camera, a little pixel noise;
- depth like a real time-of-flight / structured-light sensor (:func:`sensor_depth`): noise
  growing with the square of the distance, holes where the surface is seen at a grazing angle and
  along silhouette edges, millimetre quantisation (the dataset stores millimetres anyway).

Background stays black with depth 0 (what ``vfa animate`` makes of a real capture by removing
the background by depth).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

FILL_RANGE = (0.66, 0.88)
FOV_RANGE_DEG = (14.0, 45.0)


@dataclass(frozen=True)
class ClipLook:
    """How one clip is seen. All fields JSON-able (``to_dict``)."""

    fill: float
    fov_deg: float
    light_direction: tuple[float, float, float]
    ambient: float
    diffuse: float
    light_rgb: tuple[float, float, float]
    contrast: float
    pixel_noise: float  # standard deviation, 0-255 levels
    depth_noise_m_at_1m: float  # standard deviation at 1 m; grows with z^2
    grazing_cos: float  # surface seen at a cosine below this: a hole
    edge_drop: float  # probability that a pixel on a depth edge is lost

    def to_dict(self) -> dict:
        return asdict(self)


def sample_look(rng: np.random.Generator) -> ClipLook:
    """A random :class:`ClipLook`."""
    az, el = rng.uniform(-1.0, 1.0), rng.uniform(-0.8, 0.6)
    light = np.array([np.sin(az), np.sin(el), -1.0])
    tint = 1.0 + rng.normal(0, 0.06, 3)
    return ClipLook(
        fill=float(rng.uniform(*FILL_RANGE)),
        fov_deg=float(np.exp(rng.uniform(*np.log(FOV_RANGE_DEG)))),
        light_direction=tuple((light / np.linalg.norm(light)).tolist()),
        ambient=float(rng.uniform(0.2, 0.6)),
        diffuse=float(rng.uniform(0.4, 0.9)),
        light_rgb=tuple((tint / tint.mean()).tolist()),
        contrast=float(rng.uniform(0.8, 1.2)),
        pixel_noise=float(rng.uniform(0.0, 4.0)),
        depth_noise_m_at_1m=float(rng.uniform(0.0005, 0.004)),
        grazing_cos=float(rng.uniform(0.05, 0.25)),
        edge_drop=float(rng.uniform(0.0, 0.8)),
    )


def look_color(color: np.ndarray, look: ClipLook, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Light tint, contrast and pixel noise on a rendered ``color (H, W, 3) uint8``; the
    background (``mask (H, W)`` False) stays black."""
    x = color.astype(np.float64) * np.asarray(look.light_rgb)
    x = (x - 128.0) * look.contrast + 128.0
    if look.pixel_noise > 0:
        x = x + rng.normal(0, look.pixel_noise, x.shape)
    x = np.where(mask[..., None], x, 0.0)
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


def surface_cosine(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``(H, W)`` cosine between the surface normal (from the depth map's gradient) and the ray
    back to the camera; 0 on background and where a neighbour is missing."""
    z = np.asarray(depth, dtype=np.float64)
    H, W = z.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    P = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)
    du = np.zeros_like(P)
    dv = np.zeros_like(P)
    du[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dv[1:-1] = P[2:] - P[:-2]
    n = np.cross(du, dv)
    nn = np.linalg.norm(n, axis=-1)
    ray = -P / np.maximum(np.linalg.norm(P, axis=-1, keepdims=True), 1e-12)
    cos = np.abs(np.einsum("hwc,hwc->hw", n, ray)) / np.maximum(nn, 1e-30)
    valid = z > 0
    ok = valid.copy()
    ok[:, 1:-1] &= valid[:, 2:] & valid[:, :-2]
    ok[1:-1] &= valid[2:] & valid[:-2]
    ok[[0, -1], :] = False
    ok[:, [0, -1]] = False
    return np.where(ok & (nn > 0), cos, 0.0)


def depth_edges(depth: np.ndarray, jump_m: float = 0.01) -> np.ndarray:
    """``(H, W)`` bool: foreground pixels next to background or to a depth jump over ``jump_m``."""
    z = np.asarray(depth, dtype=np.float64)
    fg = z > 0
    pad = np.pad(z, 1, mode="constant")
    edge = np.zeros_like(fg)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = pad[dy:dy + z.shape[0], dx:dx + z.shape[1]]
        edge |= (nb <= 0) | (np.abs(nb - z) > jump_m)
    return edge & fg


def sensor_depth(depth: np.ndarray, K: np.ndarray, look: ClipLook, rng: np.random.Generator) -> np.ndarray:
    """A depth sensor's view of the exact ``depth (H, W)`` metres (0 = none): Gaussian noise of
    ``look.depth_noise_m_at_1m * z^2``, holes where the surface cosine is below
    ``look.grazing_cos``, edge pixels lost with probability ``look.edge_drop``, rounded to mm.
    Returns float32 metres, 0 where nothing was measured."""
    z = np.asarray(depth, dtype=np.float64)
    fg = z > 0
    out = z + rng.normal(0, 1, z.shape) * look.depth_noise_m_at_1m * z * z
    lost = fg & (surface_cosine(z, K) < look.grazing_cos)
    lost |= depth_edges(z) & (rng.random(z.shape) < look.edge_drop)
    out = np.where(fg & ~lost, np.round(out * 1000.0) / 1000.0, 0.0)
    return out.astype(np.float32)
