"""The metrics of the paper's same-identity reconstruction (Table 1) and of FID (Table 2).

Pure functions on network tensors (``(B,4,H,W)`` RGBD in [-1,1], depth normalised per clip, DESIGN
"Network tensors") or on their ``uint8`` images; device and dtype follow the inputs. ``pred`` is the
reconstructed frame ``D^``, ``target`` the driving frame ``D``. Every per-frame function returns
``(B,)`` so that a caller averages over frames (the paper's ``E``).

- :func:`rgb_l1`: mean absolute RGB error on the 0-255 scale (Table 1 ``L_1``).
- :func:`depth_l1`: mean absolute error of the normalised depth channel over all pixels (Table 1
  "Depth L_1": the paper's frames are normalised to [-1, 1], so its depth L1 is in those units);
  :func:`depth_l1_mm`: the same in millimetres on the driving frame's foreground, through the clip's
  :class:`~vfa.data.depthnorm.DepthNorm` (``z = z0 - d * half_range_m``, so ``|dz| = |dd| *
  half_range_m``; pixels clipped by the map count at the clipped value).
- :func:`smooth_metric`: ``L_sm = E |lap(D) - lap(D^)|_2`` (Sec. 3.3), the training loss's own
  implementation (:func:`vfa.training.losses.smooth_loss`), on the normalised depth.
- :func:`keypoint_distance` (AKD), :func:`identity_distance` (AED), :func:`identity_cosine` (CSIM)
  on landmarks / embeddings from :class:`DlibFaces`: dlib's 68-point shape predictor (the 68-point
  layout of Bulat and Tzimiropoulos' FAN, which the paper used) and dlib's 128-d ResNet face
  embedding (the paper used ArcFace), both shipped offline in ``face_recognition_models`` (AKD can
  use MediaPipe's 468 FaceMesh points instead). Numbers
  from these networks are not comparable with the paper's digit for digit.
- :func:`frechet_distance`, :func:`frechet_distance_samples`, :class:`FeatureMoments`: FID between
  two sets of features
  (the InceptionV3 features of :mod:`vfa.evaluation.fid`).

LPIPS lives in :mod:`vfa.evaluation.lpips` (it needs its network's weights).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["rgb_l1", "depth_l1", "depth_l1_mm", "smooth_metric", "to_uint8", "keypoint_distance",
           "identity_distance", "identity_cosine", "DlibFaces", "FaceResult", "frechet_distance",
           "FeatureMoments", "frechet_distance_samples"]


def _check_pair(pred: Tensor, target: Tensor, channels: int) -> None:
    if pred.shape != target.shape or pred.ndim != 4 or pred.shape[1] < channels:
        raise ValueError(f"expected two (B,C>={channels},H,W) tensors of one shape, got "
                         f"{tuple(pred.shape)} and {tuple(target.shape)}")


def rgb_l1(pred: Tensor, target: Tensor) -> Tensor:
    """``(B,C>=3,H,W)`` pair in [-1,1] -> ``(B,)`` mean ``|pred - target|`` over the RGB channels and
    pixels, on the 0-255 scale (``x * 127.5``); ``pred`` is clamped to [-1,1] first (an image)."""
    _check_pair(pred, target, 3)
    d = (pred[:, :3].clamp(-1, 1) - target[:, :3]).abs() * 127.5
    return d.flatten(1).mean(1)


def depth_l1(pred: Tensor, target: Tensor) -> Tensor:
    """``(B,4,H,W)`` pair -> ``(B,)`` mean ``|pred_d - target_d|`` of the normalised depth channel
    (index 3) over all pixels, background included, ``pred`` clamped to [-1,1]."""
    _check_pair(pred, target, 4)
    return (pred[:, 3].clamp(-1, 1) - target[:, 3]).abs().flatten(1).mean(1)


def depth_l1_mm(pred: Tensor, target: Tensor, half_range_m: float, background: float = -1.0,
                margin: float = 0.05) -> Tensor:
    """``(B,4,H,W)`` pair -> ``(B,)`` mean depth error in millimetres over the driving frame's
    foreground (``target_d > background + margin / 2``, :class:`~vfa.data.depthnorm.DepthNorm`'s
    test); ``NaN`` for a frame without foreground. The map is linear on the foreground, so the error
    is ``|pred_d - target_d| * half_range_m * 1000`` (``pred`` clamped to [-1,1])."""
    _check_pair(pred, target, 4)
    fg = target[:, 3] > background + margin / 2
    d = (pred[:, 3].clamp(-1, 1) - target[:, 3]).abs() * (half_range_m * 1000.0)
    n = fg.flatten(1).sum(1)
    s = (d * fg).flatten(1).sum(1)
    return torch.where(n > 0, s / n.clamp_min(1), torch.full_like(s, float("nan")))


def smooth_metric(pred: Tensor, target: Tensor) -> Tensor:
    """``(B,4,H,W)`` pair -> ``(B,)`` ``L_sm`` of the depth channel, as the paper defines it and the
    trainer optimises it (:func:`vfa.training.losses.smooth_loss`: 4-neighbour Laplacian on interior
    pixels, absolute value for one channel), ``pred`` clamped to [-1,1]."""
    from vfa.training.losses import smooth_loss

    _check_pair(pred, target, 4)
    return smooth_loss(pred[:, 3:4].clamp(-1, 1), target[:, 3:4], per_sample=True)


def to_uint8(x: Tensor) -> np.ndarray:
    """``(B,C>=3,H,W)`` in [-1,1] -> ``(B,H,W,3)`` uint8 RGB images (rounded, clamped)."""
    rgb = ((x[:, :3].detach().float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)
    return np.ascontiguousarray(rgb.permute(0, 2, 3, 1).cpu().numpy())


def keypoint_distance(pred: np.ndarray, target: np.ndarray) -> float:
    """AKD of one frame: mean Euclidean distance (pixels) between corresponding landmarks
    ``(K, 2)`` of the reconstructed and the driving frame."""
    p, t = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if p.shape != t.shape or p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"expected two (K,2) landmark arrays, got {p.shape} and {t.shape}")
    return float(np.linalg.norm(p - t, axis=1).mean())


def identity_distance(a: np.ndarray, b: np.ndarray) -> float:
    """AED of one frame: Euclidean distance between two identity embeddings ``(C,)``."""
    return float(np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64)))


def identity_cosine(a: np.ndarray, b: np.ndarray) -> float:
    """CSIM of one frame: cosine similarity of two identity embeddings ``(C,)``."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-300))


class FaceResult:
    """One face: ``landmarks (K,2)`` float64 pixels (x, y) (K = 68 dlib, 468 MediaPipe) and
    ``embedding (128,)`` float64 or None."""

    __slots__ = ("landmarks", "embedding")

    def __init__(self, landmarks: np.ndarray, embedding: np.ndarray | None):
        self.landmarks = landmarks
        self.embedding = embedding


class DlibFaces:
    """dlib's HOG face detector, 68-point shape predictor and 128-d ResNet face embedding.

    ``DlibFaces()(image (H,W,3) uint8) -> FaceResult | None`` (None: no face found). The largest
    detection is used; the detector tries the image as it is, then upsampled 2x (dlib's
    ``upsample_num_times=1``: small face crops). ``embed=False`` skips the embedding (AKD only).
    ``landmarks="mediapipe"``: the landmarks are MediaPipe FaceMesh's 468 points instead
    (:func:`vfa.data.preprocess.detect_face_landmarks`); a face then counts as found only when both
    MediaPipe and dlib's detector find it (the embedding still comes from dlib).
    """

    def __init__(self, embed: bool = True, landmarks: str = "dlib"):
        import dlib

        if landmarks not in ("dlib", "mediapipe"):
            raise ValueError(f"landmarks should be 'dlib' or 'mediapipe', got {landmarks!r}")
        from vfa.data.preprocess import dlib_models_dir

        models = dlib_models_dir()
        self.landmarks = landmarks
        self._detector = dlib.get_frontal_face_detector()
        self._shape = dlib.shape_predictor(str(models / "shape_predictor_68_face_landmarks.dat"))
        self._embed = (dlib.face_recognition_model_v1(str(models / "dlib_face_recognition_resnet_model_v1.dat"))
                       if embed else None)

    def detect(self, image: np.ndarray):
        """The largest face rectangle (dlib) in ``image (H,W,3) uint8``, or None."""
        img = np.ascontiguousarray(image[..., :3], dtype=np.uint8)
        for up in (0, 1):
            rects = self._detector(img, up)
            if len(rects):
                return max(rects, key=lambda r: r.width() * r.height())
        return None

    def __call__(self, image: np.ndarray) -> FaceResult | None:
        img = np.ascontiguousarray(image[..., :3], dtype=np.uint8)
        rect = self.detect(img)
        if rect is None:
            return None
        shape = self._shape(img, rect)
        if self.landmarks == "mediapipe":
            from vfa.data.preprocess import detect_face_landmarks

            lm = detect_face_landmarks(img)
            if lm is None:
                return None
        else:
            lm = np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float64)
        emb = None
        if self._embed is not None:
            emb = np.asarray(self._embed.compute_face_descriptor(img, shape), dtype=np.float64)
        return FaceResult(lm, emb)


def frechet_distance(mu1: np.ndarray, sigma1: np.ndarray, mu2: np.ndarray, sigma2: np.ndarray) -> float:
    """Fréchet distance between ``N(mu1, sigma1)`` and ``N(mu2, sigma2)`` (``(C,)``, ``(C,C)``):
    ``|mu1 - mu2|^2 + tr(sigma1) + tr(sigma2) - 2 tr(sqrtm(sigma1 sigma2))``, float64.

    ``tr(sqrtm(sigma1 sigma2))`` is computed as ``sum sqrt(eig(A sigma2 A))`` with ``A =
    sigma1^(1/2)`` (symmetric eigendecompositions, eigenvalues below 0 from rounding set to 0): the
    same number as pytorch-fid's ``scipy.linalg.sqrtm`` (whose imaginary part it drops), about 3x
    faster at ``C = 2048`` (13 s against 40 s on one core) and defined for singular covariances.
    With the samples at hand and fewer of them than ``C``, :func:`frechet_distance_samples` is exact
    and far cheaper."""
    mu1, mu2 = np.atleast_1d(np.asarray(mu1, np.float64)), np.atleast_1d(np.asarray(mu2, np.float64))
    s1, s2 = np.atleast_2d(np.asarray(sigma1, np.float64)), np.atleast_2d(np.asarray(sigma2, np.float64))
    if mu1.shape != mu2.shape or s1.shape != s2.shape or s1.shape != mu1.shape * 2:
        raise ValueError(f"mean/covariance shapes do not match: {mu1.shape} {s1.shape} "
                         f"{mu2.shape} {s2.shape}")
    s1, s2 = (s1 + s1.T) / 2, (s2 + s2.T) / 2
    w, V = np.linalg.eigh(s1)
    A = (V * np.sqrt(np.clip(w, 0, None))) @ V.T
    e = np.linalg.eigvalsh(A @ s2 @ A)
    tr_covmean = float(np.sqrt(np.clip(e, 0, None)).sum())
    diff = mu1 - mu2
    return float(diff @ diff + np.trace(s1) + np.trace(s2) - 2 * tr_covmean)


class FeatureMoments:
    """Running mean and covariance of feature vectors (float64 sums: memory ``C^2``, not ``N C``).

    ``add(x (B,C))`` any number of times; ``mean() (C,)`` and ``cov() (C,C)`` (unbiased, as
    ``np.cov(rowvar=False)``); ``n`` the count. While there are no more vectors than dimensions the
    vectors themselves are kept too, and :meth:`fid` between two such sets takes the exact shortcut
    of :func:`frechet_distance_samples` (an ``N x N`` SVD instead of ``C x C`` eigenproblems).
    """

    def __init__(self, dim: int):
        self.dim = int(dim)
        self.n = 0
        self._s = np.zeros(self.dim)
        self._ss = np.zeros((self.dim, self.dim))
        self._rows: list[np.ndarray] | None = []

    def add(self, x) -> None:
        x = np.asarray(x.detach().cpu() if isinstance(x, Tensor) else x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"expected features (B,{self.dim}), got {x.shape}")
        self.n += len(x)
        self._s += x.sum(0)
        self._ss += x.T @ x
        if self._rows is not None:
            self._rows.append(x.copy())
            if self.n > self.dim:
                self._rows = None

    def mean(self) -> np.ndarray:
        return self._s / max(self.n, 1)

    def cov(self) -> np.ndarray:
        if self.n < 2:
            raise ValueError(f"a covariance needs at least 2 feature vectors, got {self.n}")
        mu = self.mean()
        return (self._ss - self.n * np.outer(mu, mu)) / (self.n - 1)

    def fid(self, other: "FeatureMoments") -> float:
        """:func:`frechet_distance` between this set and ``other``."""
        if self._rows is not None and other._rows is not None and self.n >= 2 and other.n >= 2:
            return frechet_distance_samples(np.concatenate(self._rows), np.concatenate(other._rows))
        return frechet_distance(self.mean(), self.cov(), other.mean(), other.cov())


def frechet_distance_samples(x: np.ndarray, y: np.ndarray) -> float:
    """:func:`frechet_distance` of the sample means and unbiased covariances of ``x (N1,C)`` and
    ``y (N2,C)``, exactly, in the samples' space: with ``A = (x - mean x) / sqrt(N1 - 1)`` and
    ``B`` likewise, ``sigma1 = A^T A``, ``sigma2 = B^T B`` and ``tr sqrtm(sigma1 sigma2)`` is the sum
    of the singular values of ``A B^T`` (the non-zero eigenvalues of ``A^T A B^T B`` are those of
    ``(A B^T)(A B^T)^T``). Cheap when ``N1, N2`` are small against ``C``."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1] or len(x) < 2 or len(y) < 2:
        raise ValueError(f"expected two (N>=2, C) sample arrays, got {x.shape} and {y.shape}")
    mx, my = x.mean(0), y.mean(0)
    A = (x - mx) / np.sqrt(len(x) - 1)
    B = (y - my) / np.sqrt(len(y) - 1)
    tr_covmean = float(np.linalg.svd(A @ B.T, compute_uv=False).sum())
    d = mx - my
    return float(d @ d + (A * A).sum() + (B * B).sum() - 2 * tr_covmean)
