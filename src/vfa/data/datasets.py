"""Training pairs: (source, driving) frames of one clip, as network tensors.

Three kinds of clip, found by :func:`find_clips`:

- ``layout``: our dataset on disk (= MMFace4D's layout, :mod:`vfa.data.layout`), already face
  crops with a black background; depth normalised with the clip's stored ``depth_norm`` (or one
  fixed from frame 0 when the meta has none, as for MMFace4D).
- ``rgbd``: a generic RGBD folder ``<clip>/color/*.png|jpg`` (or ``rgb/``) + ``<clip>/depth/``,
  read by the same reader as ``vfa animate`` (:class:`vfa.data.readers.folder.FolderStream`:
  pairing by name or TUM timestamps, depth scale ``depth_scale_m`` metres per unit, else the
  folder's ``meta.json``, TUM's 1/5000, or millimetres). Frames go through :class:`vfa.data.preprocess.ClipPreprocessor`
  (MediaPipe face crop, background removal by depth, per-clip depth normalisation).
- ``video``: RGB-only clips (VoxCeleb-style pre-training): video files (``.mp4 .avi .mkv .mov
  .webm``) or folders of ``.png/.jpg`` frames without a depth folder. The depth channel holds the
  background value and ``has_depth`` is False, so the depth losses are off for them.

Every clip is checked when the dataset is built; a clip with missing depth, an unreadable video,
mismatched color/depth frame counts or no face is skipped with one warning listing its files. A
clip that fails later (mid-epoch) is skipped the same way and the item is drawn from the next
good clip, never a crash. No usable clip at all raises :class:`vfa.errors.InputError` at once.

Items are deterministic in ``(seed, epoch, index)`` (:meth:`PairDataset.set_epoch`), so a resumed
run sees exactly the pairs and augmentations the uninterrupted one would have.
"""

from __future__ import annotations

import os
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from vfa.data.depthnorm import DepthNorm
from vfa.data.preprocess import ClipPreprocessor, to_tensor
from vfa.errors import InputError

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
VIDEO_EXTS = (".mp4", ".avi", ".mkv", ".mov", ".webm")
TUM_MAX_DT_S = 0.02


def _warn(msg: str) -> None:
    print(f"vfa: warning: {msg}", file=sys.stderr)


@dataclass
class Clip:
    """One usable clip. ``kind`` in {layout, rgbd, video}; ``files`` names it in warnings."""

    kind: str
    name: str
    n_frames: int
    has_depth: bool
    files: list = field(default_factory=list)
    ref: object = None  # layout.ClipRef
    folder: object = None  # rgbd: vfa.data.readers.folder.FolderStream (the reader vfa animate uses)
    color_files: list = field(default_factory=list)  # video clips given as image folders
    video: Path | None = None


# --------------------------------------------------------------------------------------------
# discovery


def _images(d: Path) -> list[Path]:
    return sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXTS and not
                  p.name.startswith("."))


def _color_dir(d: Path) -> Path | None:
    for name in ("color", "rgb"):
        if (d / name).is_dir():
            return d / name
    return None


def _probe_frames(path: Path) -> int:
    """Frame count of a video by demuxing (no decoding); raises InputError when unreadable."""
    import av

    try:
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            n = sum(1 for pkt in c.demux(s) if pkt.size)
    except (av.error.FFmpegError, IndexError, FileNotFoundError) as err:
        raise InputError(f"not a readable video ({err})", path) from None
    if n == 0:
        raise InputError("video has no frames", path)
    return n


def _check_layout_clip(ref) -> Clip:
    from vfa.data import layout

    meta = layout.read_meta(ref)
    if not ref.depth_path.is_file():
        raise InputError("depth video missing", ref.depth_path)
    nc, nd = _probe_frames(ref.color_path), _probe_frames(ref.depth_path)
    if nc != nd:
        raise InputError(f"{nc} color frames but {nd} depth frames", ref.depth_path)
    n_meta = meta.get("n_frames")
    if n_meta and int(n_meta) != nc:
        raise InputError(f"meta says {n_meta} frames, the videos hold {nc}", ref.meta_path)
    files = [ref.color_path, ref.depth_path] + ([ref.meta_path] if ref.meta_path.is_file() else [])
    return Clip("layout", ref.name, nc, True, files=files, ref=ref)


def find_clips(root, data_format: str = "auto", split: str | None = "train", depth_scale_m: float | None = None):
    """Discover clips under ``root``: ``(good clips, [(files, reason)] of skipped ones)``.

    Raises :class:`InputError` when ``root`` does not exist or holds no clip at all.
    """
    root = Path(root)
    if not root.exists():
        raise InputError("training data not found", root)
    bad: list[tuple[list, str]] = []
    good: list[Clip] = []

    def attempt(files, fn):
        try:
            good.append(fn())
        except (InputError, ValueError, OSError) as err:
            bad.append(([str(f) for f in files], str(getattr(err, "problem", err))))

    fmt = data_format
    if fmt in ("auto", "layout") and root.is_dir():
        from vfa.data import layout

        refs = []
        try:
            splits = [p.name for p in root.iterdir() if p.is_dir()]
            use_split = split if (split is not None and split in splits) else None
            refs = layout.list_clips(root, use_split)
        except InputError:
            refs = []
        # clips with a color video but no depth video are bad clips of this layout
        persons = [p for s in root.iterdir() if s.is_dir() for p in s.iterdir()
                   if p.is_dir() and (p / "color").is_dir()
                   and (split is None or s.name == split or split not in splits)]
        if refs or fmt == "layout" or any((p / "depth").is_dir() for p in persons):
            listed = {r.color_path for r in refs}
            for p in persons:
                for c in sorted((p / "color").glob("*.mp4")):
                    if c not in listed and not c.name.startswith("."):
                        bad.append(([str(c)], "depth video missing"))
            for r in refs:
                attempt([r.color_path, r.depth_path], lambda r=r: _check_layout_clip(r))
            fmt = "layout"
    if fmt in ("auto", "rgbd"):
        cands = [root] if _color_dir(root) else (
            sorted(d for d in root.rglob("*") if d.is_dir() and _color_dir(d)) if root.is_dir()
            else [])
        for d in cands:
            cdir = _color_dir(d)
            ddir = d / "depth"
            if not ddir.is_dir():
                if fmt == "rgbd":
                    bad.append(([str(cdir)], "depth folder missing"))
                continue

            def mk(d=d, cdir=cdir, ddir=ddir):
                from vfa.data.readers.folder import FolderStream

                with warnings.catch_warnings():  # training needs no intrinsics
                    warnings.filterwarnings("ignore", message=".*no intrinsics")
                    folder = FolderStream(d, depth_scale_m=depth_scale_m, max_dt_s=TUM_MAX_DT_S)
                return Clip("rgbd", str(d), folder.n_frames, True, files=[cdir, ddir], folder=folder)

            attempt([cdir, ddir], mk)
        if cands and fmt == "auto" and any(_color_dir(d) and (d / "depth").is_dir() for d in cands):
            fmt = "rgbd"
    if fmt in ("auto", "video"):
        if root.is_file():
            vids, dirs = ([root] if root.suffix.lower() in VIDEO_EXTS else []), []
        else:
            # files only: FOMM's VoxCeleb frames come as directories named <clip>.mp4/
            vids = sorted(p for p in root.rglob("*") if p.suffix.lower() in VIDEO_EXTS
                          and p.is_file() and not p.name.startswith("."))
            dirs = sorted(d for d in [root, *root.rglob("*")] if d.is_dir()
                          and d.name != "depth" and not (d.parent / "depth").is_dir()
                          and any(p.suffix.lower() in IMAGE_EXTS for p in d.iterdir()))
        for v in vids:
            attempt([v], lambda v=v: Clip("video", str(v), _probe_frames(v), False,
                                          files=[v], video=v))
        for d in dirs:
            attempt([d], lambda d=d: Clip("video", str(d), len(_images(d)), False, files=[d],
                                          color_files=_images(d)))
    return good, bad


# --------------------------------------------------------------------------------------------
# reading frames


def _read_image_rgb(path: Path) -> np.ndarray:
    import cv2

    a = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if a is None:
        raise InputError("unreadable image", path)
    return np.ascontiguousarray(a[..., ::-1])


def _read_video_frames(path: Path, indices) -> dict[int, np.ndarray]:
    import av

    want = set(int(i) for i in indices)
    out = {}
    try:
        with av.open(str(path)) as c:
            for k, f in enumerate(c.decode(video=0)):
                if k in want:
                    out[k] = f.to_ndarray(format="rgb24")
                if len(out) == len(want):
                    break
    except (av.error.FFmpegError, IndexError) as err:
        raise InputError(f"corrupt video ({err})", path) from None
    missing = want - set(out)
    if missing:
        raise InputError(f"frames {sorted(missing)} could not be decoded", path)
    return out


def read_clip_frames(clip: Clip, indices):
    """``[(color (H,W,3) uint8, depth (H,W) float32 metres | None)]`` for ``indices``."""
    if clip.kind == "layout":
        from vfa.data import layout

        return [(f.color, f.depth) for f in layout.read_frames(clip.ref, list(indices))]
    if clip.kind == "rgbd":
        return [clip.folder.read(i) for i in indices]
    if clip.video is not None:
        got = _read_video_frames(clip.video, indices)
        return [(got[int(i)], None) for i in indices]
    return [(_read_image_rgb(clip.color_files[i]), None) for i in indices]


def clip_preprocessor(clip: Clip, size: int, crop_face: bool | None = None,
                      remove_bg: bool | None = None, first=None) -> ClipPreprocessor:
    """``clip``'s preprocessing (:meth:`ClipPreprocessor.for_clip`, the rule ``vfa animate``
    follows too), fitted on its frame 0; a layout clip with its depth map needs no fit.
    ``first``: frame 0 as ``(color, depth)`` when the caller has read it already."""
    meta = None
    if clip.kind == "layout":
        from vfa.data import layout

        meta = layout.read_meta(clip.ref)
    prep = ClipPreprocessor.for_clip(size, meta, has_depth=clip.has_depth, crop_face=crop_face,
                                     remove_bg=remove_bg)
    if clip.kind == "layout" and not prep.crop_face and not prep.remove_bg and prep.depth_norm is not None:
        prep.fitted = True  # nothing to look at: crops already, map stored in the meta
        return prep
    color, depth = first if first is not None else read_clip_frames(clip, [0])[0]
    return prep.fit(color, depth)


# --------------------------------------------------------------------------------------------
# augmentation


def color_jitter(rgb: torch.Tensor, fg: torch.Tensor | None, brightness: float, contrast: float,
                 saturation: float, hue_turns: float) -> torch.Tensor:
    """Jitter ``rgb (...,3,H,W)`` in [-1, 1] by fixed factors (one draw for the whole pair).

    ``brightness``/``contrast``/``saturation`` are multiplicative factors (1 = unchanged), ``hue``
    a rotation in turns about the gray axis (YIQ chroma rotation). Only ``fg`` (...,1,H,W) pixels
    change when given, so the black background stays black.
    """
    x = (rgb + 1) * 0.5
    y = x * brightness
    gray_w = torch.tensor([0.299, 0.587, 0.114], dtype=x.dtype).view(3, 1, 1)
    lum = (y * gray_w).sum(-3, keepdim=True)
    m = lum.mean(dim=(-1, -2), keepdim=True) if fg is None else (
        (lum * fg).sum(dim=(-1, -2), keepdim=True) / fg.sum(dim=(-1, -2), keepdim=True).clamp(min=1))
    y = (y - m) * contrast + m
    lum = (y * gray_w).sum(-3, keepdim=True)
    y = (y - lum) * saturation + lum
    if hue_turns:
        to_yiq = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322],
                               [0.211, -0.523, 0.312]], dtype=x.dtype)
        a = 2 * np.pi * hue_turns
        rot = torch.tensor([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]],
                           dtype=x.dtype)
        M = torch.linalg.inv(to_yiq) @ rot @ to_yiq
        y = torch.einsum("ij,...jhw->...ihw", M, y)
    y = y.clamp(0, 1)
    if fg is not None:
        y = y * fg + x * (1 - fg)
    return y * 2 - 1


# --------------------------------------------------------------------------------------------
# datasets


class PairDataset(torch.utils.data.Dataset):
    """(source, driving) pairs from one clip at a time.

    ``PairDataset(root | [roots], size, data_format="auto", split="train", depth_scale_m=None,
    crop_face=None, remove_background=None, pairs_per_clip=16, max_frame_gap=None,
    augment=True, flip_p=0.5, jitter=(0.1, 0.1, 0.1, 0.05), seed=0)``.

    Item ``i`` -> dict ``source (4,S,S)``, ``driving (4,S,S)`` float32 in [-1, 1], ``has_depth``
    bool tensor, ``clip`` index (int), ``frames`` (2,) int64. Length = clips x ``pairs_per_clip``.
    The same flip and color jitter apply to both frames of a pair.

    ``flow_targets=True`` adds ``flow (S,S,2)`` float32, the exact backward flow driving -> source
    in ``grid_sample`` coordinates, and ``flow_valid (S,S)`` bool (:mod:`vfa.data.correspondence`)
    for clips with ground-truth geometry (synthetic layout clips, not face-cropped), and MediaPipe's
    estimate of it for prepared captures that keep their face mesh
    (:class:`vfa.data.correspondence.LandmarkFlows`) when ``landmark_flows=True``;
    other clips get ``flow_valid`` all False. With it comes ``flow_expression (S,S)`` float32, the pixels each
    driving pixel's surface point moved by the expression alone, without the head's motion
    (:func:`vfa.data.correspondence.expression_motion`; zeros without ground truth).

    ``motion_targets=True`` adds ``motion (2,K)`` float32, the ground-truth motion codes of the
    source and driving frames (:func:`vfa.synthetic.expressions.motion_code`: expression
    parameters and scaled pose, mirrored with a flipped pair), and ``motion_valid`` bool (False,
    codes zero, for clips without ``gt/<clip>.npz``).

    ``landmarks=True`` adds ``landmarks (2,478,3)`` float32, MediaPipe's landmarks of the source and
    driving frames as returned (after the flip; :func:`vfa.animation.landmark_motion.frame_landmarks`),
    NaN where no face is found; found once per clip frame and flip and kept (per worker).

    ``steady_pairs`` (**not in the paper**; 0: never): the probability that a pair's driving frame is
    steadied onto the source frame's head pose, as ``vfa animate --head depth`` steadies its driving
    frames onto the first one (:mod:`vfa.data.steady`, the turn undone up to ``steady_max_turn_deg``
    about its axis and the rest left): the head's rigid motion between the two frames
    (:class:`vfa.data.correspondence.ClipHeadMotion`, synthetic clips with ground truth and prepared
    captures with their face mesh, stored at ``size`` and not face-cropped; others are never
    steadied) is undone on the driving frame's color
    and depth, and its flow targets go through the same lookup; the item's ``steadied`` bool tensor
    says whether it was. The motion codes of a steadied pair give the driving frame the source's
    pose (exact but for the part of a turn beyond the cap), the landmarks are found on the
    steadied frame (not kept).
    """

    def __init__(self, root, size: int, data_format: str = "auto", split: str | None = "train",
                 depth_scale_m: float | None = None, crop_face: bool | None = None,
                 remove_background: bool | None = None, pairs_per_clip: int = 16,
                 max_frame_gap: int | None = None, augment: bool = True, flip_p: float = 0.5,
                 jitter=(0.1, 0.1, 0.1, 0.05), seed: int = 0, flow_targets: bool = False,
                 motion_targets: bool = False, landmark_flows: bool = False, landmarks: bool = False,
                 steady_pairs: float = 0.0, steady_max_turn_deg: float | None = 10.0):
        self.size = int(size)
        self.steady_pairs = float(steady_pairs)
        self.steady_max_turn = None if steady_max_turn_deg is None else np.radians(float(steady_max_turn_deg))
        self._steady_clips: dict[int, tuple | None] = {}
        self.landmarks = bool(landmarks)
        self._landmarks: dict[tuple[int, int, bool], np.ndarray] = {}
        self.flow_targets = bool(flow_targets)
        self.landmark_flows = bool(landmark_flows)
        self.motion_targets = bool(motion_targets)
        self._flows: dict[int, object] = {}
        self._codes: dict[int, object] = {}
        self.crop_face = crop_face
        self.remove_background = remove_background
        self.pairs_per_clip = int(pairs_per_clip)
        self.max_frame_gap = max_frame_gap
        self.augment = augment
        self.flip_p = float(flip_p)
        self.jitter = tuple(jitter)
        self.seed = int(seed)
        self.epoch = 0
        roots = [root] if isinstance(root, (str, os.PathLike)) else list(root)
        good, bad = [], []
        for r in roots:  # several folders: their clips together (e.g. a synthetic world + real captures)
            g, b = find_clips(r, data_format, split, depth_scale_m)
            good += g
            bad += b
        self._prep: dict[int, ClipPreprocessor] = {}
        clips = []
        for c in good:
            if c.n_frames < 1:
                bad.append(([str(f) for f in c.files], "no frames"))
                continue
            try:
                self._prep[len(clips)] = self._fit(c)
            except (InputError, ValueError, OSError, IndexError) as err:
                bad.append(([str(f) for f in c.files], str(getattr(err, "problem", err))))
                continue
            clips.append(c)
        self.clips = clips
        self.skipped = bad
        if int(os.environ.get("RANK", "0")) == 0:  # under torchrun: once, not once per process
            for files, why in bad:
                _warn(f"skipping clip ({why}): {', '.join(files)}")
        if not clips:
            raise InputError(
                f"no usable training clip ({len(bad)} skipped). Expected the dataset layout "
                f"<root>/<split>/<person>/color/<clip>.mp4 + depth/<clip>.nut, RGBD folders "
                f"<clip>/color/*.png|jpg + <clip>/depth/*.png, or RGB videos / frame folders",
                roots[0] if len(roots) == 1 else ", ".join(map(str, roots)))
        self._bad: set[int] = set()

    def _fit(self, c: Clip) -> ClipPreprocessor:
        return clip_preprocessor(c, self.size, self.crop_face, self.remove_background)

    def __len__(self) -> int:
        return len(self.clips) * self.pairs_per_clip

    def set_epoch(self, epoch: int) -> None:
        """Pairs and augmentation of epoch ``epoch`` (call before iterating, as for a sampler)."""
        self.epoch = int(epoch)

    def _pick(self, rng: np.random.Generator, n: int) -> tuple[int, int]:
        if n == 1:
            return 0, 0
        i = int(rng.integers(n))
        if self.max_frame_gap is None:
            j = int(rng.integers(n - 1))
            j += j >= i
        else:
            lo, hi = max(0, i - self.max_frame_gap), min(n - 1, i + self.max_frame_gap)
            j = int(rng.integers(lo, hi))
            j += j >= i
        return i, j

    def __getitem__(self, index: int) -> dict:
        n_clips = len(self.clips)
        rng = np.random.default_rng([self.seed, self.epoch, int(index)])
        ci = int(index) % n_clips
        for attempt in range(n_clips):
            k = (ci + attempt) % n_clips
            if k in self._bad:
                continue
            try:
                return self._item(k, rng)
            except (InputError, ValueError, OSError, IndexError, RuntimeError) as err:
                self._bad.add(k)
                files = ", ".join(str(f) for f in self.clips[k].files)
                _warn(f"skipping clip mid-epoch ({getattr(err, 'problem', err)}): {files}")
        raise RuntimeError("every training clip failed to read; see the warnings above")

    def _item(self, k: int, rng: np.random.Generator) -> dict:
        clip = self.clips[k]
        prep = self._prep[k]
        i, j = self._pick(rng, clip.n_frames)
        frames = read_clip_frames(clip, [i, j])
        has_depth = clip.has_depth
        flip = rng.random() < self.flip_p
        jit = [1 + rng.uniform(-v, v) for v in self.jitter[:3]] + [rng.uniform(-1, 1)
                                                                  * self.jitter[3]]
        steady = None  # drawn only when asked for: the other draws stay those of an unsteadied run
        if self.steady_pairs > 0 and i != j and has_depth and rng.random() < self.steady_pairs:
            steady = self._steadying(k, i, j, frames[0][1])
            if steady is not None:
                from vfa.data.steady import warp_rgbd_rigid

                R, t, lookup = steady
                K = self._steady_clip(k)[1]
                frames[1] = warp_rgbd_rigid(*frames[1], K, R, t, frames[0][1], lookup=lookup)
        src, drv = (prep.tensor(c, d) for c, d in frames)
        if self.augment:
            pair = torch.stack([src, drv])
            if flip:
                pair = pair.flip(-1)
            bg = prep.depth_norm.background if prep.depth_norm else DepthNorm.background
            fg = (pair[:, 3:] > bg + 1e-3).to(pair.dtype) if has_depth else None
            pair[:, :3] = color_jitter(pair[:, :3], fg, *jit)
            src, drv = pair[0], pair[1]
        item = {"source": src, "driving": drv, "has_depth": torch.tensor(has_depth),
                "clip": k, "frames": torch.tensor([i, j])}
        if self.steady_pairs > 0:
            item["steadied"] = torch.tensor(steady is not None)
        if self.flow_targets:
            flow, valid, expression = self._flow(k, i, j)
            if steady is not None:
                flow, valid, expression = self._steady_flow(flow, valid, expression, steady[2])
            if self.augment and flip:
                from vfa.data.correspondence import flip_flow

                flow, valid = flip_flow(flow, valid)
                expression = expression[:, ::-1].copy()
            item["flow"], item["flow_valid"] = torch.from_numpy(flow), torch.from_numpy(valid)
            item["flow_expression"] = torch.from_numpy(expression)
        if self.landmarks:
            flipped = self.augment and flip
            marks = [self._frame_landmarks(k, i, flipped, src)]
            if steady is None:
                marks.append(self._frame_landmarks(k, j, flipped, drv))
            else:  # a frame made for this pair: not kept
                from vfa.animation.landmark_motion import frame_landmarks

                marks.append(frame_landmarks(drv[None])[0].astype(np.float32))
            item["landmarks"] = torch.from_numpy(np.stack(marks))
        if self.motion_targets:
            codes = self.motion_codes(k, self.augment and flip)
            if codes is None:
                from vfa.synthetic.expressions import MOTION_CODE_NAMES

                item["motion"] = torch.zeros(2, len(MOTION_CODE_NAMES))
                item["motion_valid"] = torch.tensor(False)
            else:
                pair_codes = codes[[i, j]].copy()
                if steady is not None:
                    from vfa.synthetic.expressions import POSE_NAMES

                    pair_codes[1, -len(POSE_NAMES):] = pair_codes[0, -len(POSE_NAMES):]
                item["motion"] = torch.from_numpy(pair_codes)
                item["motion_valid"] = torch.tensor(True)
        return item

    def _steady_clip(self, k: int):
        """``(ClipHeadMotion, K (3,3))`` of clip ``k`` when its pairs can be steadied (a layout clip
        stored at ``size``, not face-cropped, with ground truth or a face mesh), else None; found
        once per clip."""
        if k not in self._steady_clips:
            entry, clip = None, self.clips[k]
            crop = self.crop_face if self.crop_face is not None else (clip.kind != "layout")
            if clip.kind == "layout" and not crop:
                from vfa.data import layout
                from vfa.data.correspondence import ClipHeadMotion

                meta = layout.read_meta(clip.ref)
                K = np.asarray(meta["K"], np.float64)
                at_size = (meta["width"], meta["height"]) == (self.size, self.size)
                if at_size and clip.ref.gt_path.is_file():
                    entry = (ClipHeadMotion.from_gt(clip.ref.gt_path), K)
                elif at_size and clip.ref.landmarks_path.is_file():
                    entry = (ClipHeadMotion.from_landmarks(clip.ref.landmarks_path, K), K)
            self._steady_clips[k] = entry
        return self._steady_clips[k]

    def _steadying(self, k: int, i: int, j: int, source_depth):
        """``(R, t, lookup)``: the motion that steadies driving frame ``j`` onto source frame ``i``
        (its turn capped) and :func:`vfa.data.steady.rigid_lookup`'s maps; None where clip ``k``'s
        pairs cannot be steadied (:meth:`_steady_clip`)."""
        entry = self._steady_clip(k)
        if entry is None or source_depth is None:
            return None
        from vfa.data.steady import capped_motion, rigid_lookup

        motion, K = entry
        R, t, _ = capped_motion(*motion(i, j), self.steady_max_turn)
        return R, t, rigid_lookup(K, R, t, source_depth)

    @staticmethod
    def _steady_flow(flow, valid, expression, lookup):
        """A driving frame's flow targets looked up where :func:`warp_rgbd_rigid` looked up its
        pixels: flow and expression motion bilinear, valid only where all four neighbours were."""
        import cv2

        mu, mv = lookup
        border = dict(borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        flow = cv2.remap(np.ascontiguousarray(flow, np.float32), mu, mv, cv2.INTER_LINEAR, **border)
        ok = cv2.remap(valid.astype(np.float32), mu, mv, cv2.INTER_LINEAR, **border) > 1 - 1e-4
        expression = cv2.remap(np.ascontiguousarray(expression, np.float32), mu, mv, cv2.INTER_LINEAR, **border)
        return flow.astype(np.float32), ok, expression.astype(np.float32)

    def frames(self, k: int, indices) -> torch.Tensor:
        """Frames ``indices`` of clip ``k`` as the network sees them, without augmentation:
        ``(T,4,S,S)`` float32 in [-1, 1]."""
        return torch.stack([self._prep[k].tensor(c, d) for c, d in read_clip_frames(self.clips[k], list(indices))])

    def _frame_landmarks(self, k: int, frame: int, flipped: bool, x: torch.Tensor) -> np.ndarray:
        key = (k, frame, flipped)
        if key not in self._landmarks:
            from vfa.animation.landmark_motion import frame_landmarks

            self._landmarks[key] = frame_landmarks(x[None])[0].astype(np.float32)
        return self._landmarks[key]

    def motion_codes(self, k: int, mirror: bool):
        """Motion codes ``(T,K)`` of every frame of clip ``k`` (mirrored for flipped pairs), or None."""
        if k not in self._codes:
            codes = None
            clip = self.clips[k]
            if clip.kind == "layout" and clip.ref.gt_path.is_file():
                from vfa.synthetic.expressions import motion_code

                with np.load(clip.ref.gt_path) as gt:
                    expr, pose = gt["expression"], gt["pose"]
                codes = (motion_code(expr, pose), motion_code(expr, pose, mirror=True))
            self._codes[k] = codes
        codes = self._codes[k]
        return None if codes is None else codes[int(mirror)]

    def target_flow(self, k: int, i: int, j: int):
        """The flow target of the pair (source frame ``i``, driving frame ``j``) of clip ``k``, as
        ``flow_targets=True`` items carry it, without augmentation: ``(flow (S,S,2), valid (S,S),
        expression motion (S,S))`` (all invalid where the clip has none)."""
        return self._flow(k, i, j)

    def _flow(self, k: int, i: int, j: int):
        """Ground-truth flow, valid mask and expression motion (px) of pair (source ``i``, driving
        ``j``) of clip ``k``, or an all-invalid flow with zero motion."""
        S = self.size
        flows = self._flows.get(k, False)
        if flows is False:
            flows = None
            clip = self.clips[k]
            crop = self.crop_face if self.crop_face is not None else (clip.kind != "layout")
            ref = clip.ref
            geometry = clip.kind == "layout" and not crop  # frames as stored: a mesh can be projected
            gt = geometry and ref.gt_path.is_file()
            marks = geometry and not gt and self.landmark_flows and ref.landmarks_path.is_file()
            if gt or marks:
                from vfa.data import layout
                from vfa.data.correspondence import ClipFlows, LandmarkFlows

                meta = layout.read_meta(ref)
                native = (meta["width"], meta["height"])
                flows = (ClipFlows(ref.gt_path, native, S) if gt
                         else LandmarkFlows(ref.landmarks_path, meta["K"], native, S))
            self._flows[k] = flows
        if flows is None:
            return np.zeros((S, S, 2), np.float32), np.zeros((S, S), bool), np.zeros((S, S), np.float32)
        return (*flows(i, j), flows.expression(i, j))


class FixedPairDataset(torch.utils.data.Dataset):
    """The same (source, driving) pair ``length`` times: overfitting checks and tests.

    ``source``, ``driving``: ``(4,S,S)`` tensors in [-1, 1].
    """

    def __init__(self, source: torch.Tensor, driving: torch.Tensor, has_depth: bool = True,
                 length: int = 1):
        if source.shape != driving.shape or source.dim() != 3 or source.shape[0] != 4:
            raise ValueError(f"source and driving should be (4,S,S), got {tuple(source.shape)} "
                             f"and {tuple(driving.shape)}")
        self.source, self.driving = source.float(), driving.float()
        self.has_depth = has_depth
        self.length = int(length)
        self.size = source.shape[-1]
        self.clips = [None]

    def set_epoch(self, epoch: int) -> None:
        pass

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict:
        return {"source": self.source, "driving": self.driving,
                "has_depth": torch.tensor(self.has_depth), "clip": 0,
                "frames": torch.tensor([0, 1])}


def pair_from_frames(color_s, depth_s, color_d, depth_d, size: int, crop_face: bool = False,
                     remove_bg: bool = False):
    """Two frames of one clip -> ``(source (4,S,S), driving (4,S,S))`` with a shared preprocessor
    fitted on the source frame."""
    prep = ClipPreprocessor(size, crop_face=crop_face, remove_bg=remove_bg).fit(color_s, depth_s)
    return prep.tensor(color_s, depth_s), prep.tensor(color_d, depth_d)


__all__ = ["Clip", "find_clips", "read_clip_frames", "color_jitter", "PairDataset",
           "FixedPairDataset", "pair_from_frames", "to_tensor"]
