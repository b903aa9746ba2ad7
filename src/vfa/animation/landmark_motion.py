"""Motion magnitudes read from MediaPipe's face landmarks (**not in the paper**, off by default).

The paper's encoder reads the motion magnitudes ``A`` from the frame's pixels. Trained on our CPU
budget it reads the jaw and the head but hardly a smile, pucker or blink of a new face, although
the generator draws them from magnitudes in its own dictionary (``benchmarks/fitted_motion.py``).
MediaPipe's face mesh, trained on far more faces than we can show a network here, does see them.
With ``ModelConfig.motion_landmarks = H`` the model gains :class:`LandmarkMotion`, a small MLP
(width ``H``) from the change of the 478 landmarks between a reference frame and the driving frame
to a term added to the driving frame's ``A``; its output layer starts at zero, so a trained model
gains one without changing what it does.

The change is measured with the head's pose taken out: the driving frame's landmarks are mapped
onto the reference frame's by the similarity (scale, rotation, translation; :func:`similarity`)
that best fits the skull's landmarks (:data:`vfa.retarget.rigid.STABLE_LANDMARKS`: nose, forehead,
temples, cheekbones) in MediaPipe's image space ``(u, v, z)``, and divided by the reference face's
size (the RMS spread of those landmarks), :func:`landmark_feature`. So a head that only turns or
moves gives no term, whatever the reader learnt, and the term depends on the face's size in the
frame no more than on its position.

The reference is the frame the motion is relative to: the source frame in training (a pair of one
clip) and in absolute mode, the first (reference) driving frame in relative mode, as in
``vfa animate``. Landmarks come from the frames exactly as the network sees them (the network's
input crop, :func:`frame_landmarks`), in training and at inference alike. A frame where MediaPipe
finds no face gets no term (its feature is marked invalid).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from vfa.retarget.rigid import STABLE_LANDMARKS

__all__ = ["N_LANDMARKS", "FEATURE_DIM", "frame_landmarks", "similarity", "landmark_feature",
           "landmark_features", "LandmarkMotion"]

N_LANDMARKS = 478  # MediaPipe FaceMesh with refined eyes and irises
FEATURE_DIM = 3 * N_LANDMARKS
_SKULL = np.asarray(STABLE_LANDMARKS)  # the landmarks the pose is fitted on


def frame_landmarks(frames: Tensor, detector=None) -> np.ndarray:
    """MediaPipe's landmarks of network frames ``frames (B,C,H,W)`` in [-1, 1] (RGB first):
    ``(B, 478, 3)`` float64, pixel ``u, v`` and MediaPipe's relative depth ``z`` (pixels), NaN for
    a frame where no face is found. ``detector``: ``image (H,W,3) uint8 -> (478,3) | None``
    (default :func:`vfa.retarget.controllers.detect_landmarks`)."""
    if detector is None:
        from vfa.retarget.controllers import detect_landmarks as detector
    if frames.ndim != 4 or frames.shape[1] < 3:
        raise ValueError(f"frames should be (B, C>=3, H, W), got {tuple(frames.shape)}")
    imgs = ((frames[:, :3].detach().float().cpu().permute(0, 2, 3, 1) + 1) * 127.5).round().clamp(0, 255)
    imgs = imgs.to(torch.uint8).numpy()
    out = np.full((len(imgs), N_LANDMARKS, 3), np.nan)
    for b, img in enumerate(imgs):
        lm = detector(np.ascontiguousarray(img))
        if lm is not None:
            out[b] = np.asarray(lm, dtype=np.float64)[:N_LANDMARKS]
    return out


def similarity(P: np.ndarray, Q: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity ``(s, R, t)`` minimising ``sum |s R p_i + t - q_i|^2`` over point pairs
    ``P, Q (N,D)``, ``D`` 2 or 3 (Umeyama 1991; ``R`` a proper rotation). float64."""
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    if P.shape != Q.shape or P.ndim != 2 or P.shape[1] not in (2, 3) or len(P) < 3:
        raise ValueError(f"similarity needs two (N>=3, 2|3) point sets, got {P.shape} and {Q.shape}")
    mp, mq = P.mean(0), Q.mean(0)
    Pc, Qc = P - mp, Q - mq
    U, S, Vt = np.linalg.svd(Qc.T @ Pc)
    d = np.ones(P.shape[1])
    d[-1] = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = (U * d) @ Vt
    var = (Pc ** 2).sum()
    s = float((S * d).sum() / var) if var > 0 else 1.0
    return s, R, mq - s * R @ mp


def landmark_feature(ref: np.ndarray, cur: np.ndarray) -> np.ndarray | None:
    """The pose-free change of the landmarks from ``ref`` to ``cur`` (each ``(478,3)``): ``cur``
    mapped onto ``ref`` by the similarity of their skull landmarks, minus ``ref``, over the
    reference face's size; ``(1434,)`` float32, or None where either frame has no face (NaN)."""
    ref = np.asarray(ref, dtype=np.float64)
    cur = np.asarray(cur, dtype=np.float64)
    if ref.shape != (N_LANDMARKS, 3) or cur.shape != (N_LANDMARKS, 3):
        raise ValueError(f"landmarks should be ({N_LANDMARKS}, 3), got {ref.shape} and {cur.shape}")
    if not (np.isfinite(ref).all() and np.isfinite(cur).all()):
        return None
    s, R, t = similarity(cur[_SKULL], ref[_SKULL])
    spread = float(np.sqrt(((ref[_SKULL] - ref[_SKULL].mean(0)) ** 2).sum(1).mean()))
    if not spread > 0:
        return None
    return ((s * cur @ R.T + t - ref) / spread).reshape(-1).astype(np.float32)


def landmark_features(ref: np.ndarray, cur: np.ndarray) -> tuple[Tensor, Tensor]:
    """:func:`landmark_feature` over a batch: ``ref (B|1,478,3)``, ``cur (B,478,3)`` ->
    ``(feature (B,1434) float32, valid (B,) bool)`` (zeros where not valid)."""
    ref = np.asarray(ref)
    cur = np.asarray(cur)
    if ref.ndim != 3 or cur.ndim != 3 or ref.shape[0] not in (1, cur.shape[0]):
        raise ValueError(f"landmarks should be (B|1, {N_LANDMARKS}, 3) and (B, {N_LANDMARKS}, 3), got "
                         f"{ref.shape} and {cur.shape}")
    feats = np.zeros((len(cur), FEATURE_DIM), np.float32)
    valid = np.zeros(len(cur), bool)
    for b in range(len(cur)):
        f = landmark_feature(ref[b if len(ref) > 1 else 0], cur[b])
        if f is not None:
            feats[b], valid[b] = f, True
    return torch.from_numpy(feats), torch.from_numpy(valid)


class LandmarkMotion(nn.Module):
    """``(feature (B,1434), valid (B,)) -> (B, motion_dim)``: ``g(f) - g(0)`` where valid, 0
    elsewhere; ``g`` an MLP ``1434 -> H -> H -> motion_dim`` (SiLU), its last layer at zero."""

    def __init__(self, motion_dim: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(FEATURE_DIM, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                                 nn.Linear(hidden, motion_dim))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, feature: Tensor, valid: Tensor | None = None) -> Tensor:
        if feature.ndim != 2 or feature.shape[1] != FEATURE_DIM:
            raise ValueError(f"landmark feature should be (B, {FEATURE_DIM}), got {tuple(feature.shape)}")
        w = self.net[0].weight
        feature = feature.to(device=w.device, dtype=w.dtype)
        term = self.net(feature) - self.net(torch.zeros_like(feature[:1]))
        if valid is not None:
            term = term * valid.to(device=term.device, dtype=term.dtype).reshape(-1, 1)
        return term
