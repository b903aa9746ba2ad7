"""Seeded identities: smooth shape variation and appearance variation of the photo templates.

An :class:`Identity` is a photo (its texture and landmarks), a blend towards the other photo's
shape, a smooth random deformation (global proportions + low-frequency bumps with geodesic-free
Gaussian falloff in the head frame, mirrored to keep the face nearly symmetric) and an
appearance: skin tone, colour balance, iris colour and the light. Identities are drawn from
independent seed streams per split, so test identities are never training identities.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass

import numpy as np

from vfa.synthetic.template import PHOTOS, face_template

SPLITS = ("train", "test")


def stream_seed(*parts) -> int:
    """A 63-bit seed from any printable parts (stable across runs and machines)."""
    h = hashlib.sha256("/".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


@dataclass(frozen=True)
class Identity:
    """One synthetic person. All numbers are JSON-able (``to_dict``)."""

    name: str
    photo: str
    shape_mix: float  # 0 = the photo's own shape, 1 = the other photo's
    scale_xyz: tuple[float, float, float]
    bumps: tuple  # ((centre x, y, z), (displacement x, y, z), sigma m) per bump
    skin_gain: tuple[float, float, float]  # multiplies the face texture (skin tone)
    white_balance: tuple[float, float, float]  # multiplies everything (camera colour balance)
    gamma: float
    iris_rgb: tuple[int, int, int]
    light_direction: tuple[float, float, float]  # camera space, towards the light
    ambient: float
    diffuse: float
    mix_photo: str = ""  # the photo whose shape ``shape_mix`` blends towards ("" = the other bundled one)

    def to_dict(self) -> dict:
        return asdict(self)


def sample_identity(seed: int, split: str, index: int, photos: tuple[str, ...] | None = None) -> Identity:
    """Identity ``index`` of ``split`` ('train' or 'test') for the world ``seed``.

    ``photos``: the split's photo pool (paths; see :mod:`vfa.synthetic.photos`): identity
    ``i`` takes photo ``i mod len(photos)`` and blends its shape towards another photo of the same
    pool. None: the two bundled photos (:data:`PHOTOS`), the test split starting on the other one.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    rng = np.random.default_rng(stream_seed("identity", seed, split, index))
    if photos:
        photos = tuple(photos)
        photo = photos[index % len(photos)]
        others = [p for p in photos if p != photo]
        mix_photo = others[int(rng.integers(len(others)))] if others else photo
    else:
        photo = PHOTOS[(index + (1 if split == "test" else 0)) % len(PHOTOS)]
        mix_photo = ""
    t = face_template(photo)
    lo, hi = t.vertices.min(0), t.vertices.max(0)
    bumps = []
    for _ in range(6):
        c = rng.uniform(lo, hi)
        c[2] = hi[2] - rng.uniform(0.0, 0.04)
        d = rng.normal(0, 0.0035, 3)
        d[2] *= 1.3
        bumps.append((tuple(c.tolist()), tuple(d.tolist()), float(rng.uniform(0.02, 0.04))))
    tone = rng.uniform(0.55, 1.05)  # darker .. lighter skin
    warmth = rng.uniform(-0.08, 0.08)
    skin = np.array([1.0 + warmth, 1.0, 1.0 - warmth]) * tone
    wb = 1.0 + rng.normal(0, 0.05, 3)
    az, el = rng.uniform(-0.7, 0.7), rng.uniform(-0.6, 0.4)
    light = np.array([np.sin(az), np.sin(el), -1.0])
    iris_choices = [(90, 60, 40), (60, 40, 25), (70, 100, 130), (80, 110, 80), (110, 80, 50)]
    return Identity(
        name=f"{split}{index:03d}",
        photo=photo,
        shape_mix=float(rng.uniform(0.0, 0.6)),
        scale_xyz=tuple(np.clip(rng.normal(1.0, [0.04, 0.05, 0.06]), 0.88, 1.14).tolist()),
        bumps=tuple(bumps),
        skin_gain=tuple(skin.tolist()),
        white_balance=tuple(wb.tolist()),
        gamma=float(rng.uniform(0.9, 1.1)),
        iris_rgb=tuple(int(x) for x in iris_choices[int(rng.integers(len(iris_choices)))]),
        light_direction=tuple((light / np.linalg.norm(light)).tolist()),
        ambient=float(rng.uniform(0.3, 0.5)),
        diffuse=float(rng.uniform(0.5, 0.7)),
        mix_photo=mix_photo,
    )


def identity_shape(identity: Identity) -> np.ndarray:
    """Rest template vertices ``(468, 3)`` of ``identity`` (head frame, metres)."""
    own = face_template(identity.photo)
    other = face_template(identity.mix_photo or [p for p in PHOTOS if p != identity.photo][0])
    v = (1 - identity.shape_mix) * own.vertices + identity.shape_mix * other.vertices
    v = v * np.asarray(identity.scale_xyz)
    mirror = np.array([-1.0, 1.0, 1.0])
    for c, d, s in identity.bumps:
        c, d = np.asarray(c), np.asarray(d)
        for cc, dd in ((c, d), (c * mirror, d * mirror)):  # symmetric pair of bumps
            w = np.exp(-np.sum((v - cc) ** 2, axis=1) / (2 * s * s))
            v = v + 0.5 * w[:, None] * dd
    return v


def identity_texture(identity: Identity) -> np.ndarray:
    """The photo recoloured for ``identity``: skin tone (face texture only) ``(H, W, 3) uint8``."""
    photo = face_template(identity.photo).photo.astype(np.float64) / 255.0
    lin = photo ** 2.2
    lin = lin * np.asarray(identity.skin_gain)
    out = np.clip(lin, 0, 1) ** (1 / 2.2)
    return np.clip(out * 255 + 0.5, 0, 255).astype(np.uint8)


def color_balance(image: np.ndarray, identity: Identity) -> np.ndarray:
    """Camera colour balance and gamma of ``identity`` on a rendered ``(H, W, 3) uint8`` image."""
    x = image.astype(np.float64) / 255.0
    x = np.clip(x * np.asarray(identity.white_balance), 0, 1) ** identity.gamma
    return np.clip(x * 255 + 0.5, 0, 255).astype(np.uint8)
