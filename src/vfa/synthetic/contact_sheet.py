"""Contact sheet of the synthetic world: ``python -m vfa.synthetic.contact_sheet [OUT.png]``.

Rows: identities (train and held-out test) at rest and in talking frames, the expressions one by
one, head motion, the avatars (remeshed, dense, stylised). Each tile shows colour above depth
(near = bright, background black). Writes ``docs/synthetic_contact_sheet.png`` by default.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

TILE = 160


def _depth_image(depth: np.ndarray) -> np.ndarray:
    fg = depth > 0
    out = np.zeros(depth.shape + (3,), dtype=np.uint8)
    if fg.any():
        lo, hi = np.percentile(depth[fg], [1, 99])
        v = 1.0 - np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
        out[fg] = (40 + 215 * v[fg, None]).astype(np.uint8)
    return out


def _label(img: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    ImageDraw.Draw(im).text((4, 3), text, fill=(255, 255, 120))
    return np.asarray(im)


def _tile(head, camera, expr, pose, text):
    res = head.render(camera, expr, pose)
    return np.concatenate([_label(res.color, text), _depth_image(res.depth)], axis=0)


def make_contact_sheet(path: str | Path = "docs/synthetic_contact_sheet.png", seed: int = 0) -> Path:
    from PIL import Image

    from vfa.synthetic.avatars import make_avatar
    from vfa.synthetic.expressions import EXPRESSIONS, talking_trajectory
    from vfa.synthetic.world import build_head, sample_identity, template_head

    def one(name, value=1.0):
        e = np.zeros(len(EXPRESSIONS))
        e[EXPRESSIONS.index(name)] = value
        return e

    rows = []
    # identities: rest + two talking frames each
    tiles = []
    for split, idx in (("train", 0), ("train", 1), ("train", 2), ("test", 0), ("test", 1), ("test", 2)):
        head = build_head(sample_identity(seed, split, idx))
        tiles.append(_tile(head, head.camera(TILE), None, None, f"{split} id {idx}"))
    rows.append(tiles)
    tiles = []
    head = build_head(sample_identity(seed, "train", 0))
    cam = head.camera(TILE)
    expr, pose = talking_trajectory(90, seed=seed + 1)
    for t in (5, 20, 35, 50, 65, 80):
        tiles.append(_tile(head, cam, expr[t], pose[t], f"talking t={t}"))
    rows.append(tiles)
    # expressions on the neutral templates
    th = template_head("astronaut")
    tg = template_head("grace_hopper")
    cam_a, cam_g = th.camera(TILE), tg.camera(TILE)
    exprs = [("jaw_open", 1.0), ("smile", 1.0), ("frown", 1.0), ("pucker", 1.0), ("lip_press", 1.0),
             ("brow", 1.0), ("brow", -1.0), ("blink_right", 1.0), ("cheek_puff", 1.0)]
    tiles = [_tile(th, cam_a, one(n, v), None, f"{n} {v:+.0f}") for n, v in exprs[:6]]
    rows.append(tiles)
    tiles = [_tile(tg, cam_g, one(n, v), None, f"{n} {v:+.0f}") for n, v in exprs[3:9]]
    rows.append(tiles)
    # head motion
    poses = [([30, 0, 0, 0, 0, 0], "yaw +30"), ([-30, 0, 0, 0, 0, 0], "yaw -30"),
             ([0, 15, 0, 0, 0, 0], "pitch +15"), ([0, 0, 12, 0, 0, 0], "roll +12"),
             ([0, 0, 0, 0, 0, 0.06], "tz +6 cm"), ([0, 0, 0, 0, 0, -0.06], "tz -6 cm")]
    rows.append([_tile(tg, cam_g, one("jaw_open", 0.3), p, s) for p, s in poses])
    # avatars
    tiles = []
    for kind in ("remeshed", "dense", "stylised"):
        av = make_avatar(kind)
        c = av.head.camera(TILE)
        tiles.append(_tile(av.head, c, None, None, f"{kind} {av.n_vertices} v"))
        e = one("jaw_open", 0.7) + one("smile", 0.8) + one("blink_left", 1.0)
        tiles.append(_tile(av.head, c, e, [15, 0, 0, 0, 0, 0], f"{kind} animated"))
    rows.append(tiles)
    sheet = np.concatenate([np.concatenate(r, axis=1) for r in rows], axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(sheet).save(path, optimize=True)
    return path


if __name__ == "__main__":  # pragma: no cover
    out = make_contact_sheet(*(sys.argv[1:2] or ["docs/synthetic_contact_sheet.png"]))
    print(f"wrote {out}")
