"""Small synthetic RGBD frames shared by the tests (imported as ``frames``)."""

import numpy as np


def blob_frame(t: float, size: int = 32):
    """A textured disk (the 'face') moving right with t, nearer in its centre; black background.

    Returns ``(color (size,size,3) uint8, depth (size,size) float32 metres)``."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    cx, cy, r = size * (0.4 + 0.2 * t), size * 0.5, size * 0.3
    rr = np.sqrt((xx - cx) ** 2 + (yy - cy) ** 2)
    fg = rr < r
    color = np.zeros((size, size, 3), np.uint8)
    color[..., 0] = np.where(fg, 120 + 100 * (xx - cx) / r, 0).clip(0, 255)
    color[..., 1] = np.where(fg, 120 + 100 * (yy - cy) / r, 0).clip(0, 255)
    color[..., 2] = np.where(fg, 200, 0)
    depth = np.where(fg, 0.6 - 0.05 * np.cos(np.pi / 2 * np.minimum(rr / r, 1)), 0)
    return color, depth.astype(np.float32)


