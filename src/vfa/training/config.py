"""Training configuration: one dataclass, JSON/YAML round trip, written into every run directory.

``TrainConfig.load(path)`` reads ``.json`` or ``.yaml``/``.yml``; unknown keys are an error naming
them. The model is a preset name plus optional field overrides (``model_overrides``), resolved
by :meth:`TrainConfig.model_config`. Step counts are optimizer steps (one step = ``grad_accum``
micro-batches of ``batch_size`` per process).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from vfa.errors import InputError

STAGES = ("generator", "flow")
PRECISIONS = ("auto", "fp32", "bf16", "fp16")
DATA_FORMATS = ("auto", "layout", "rgbd", "video")


@dataclasses.dataclass
class TrainConfig:
    """All training options. Units are in the names; see the module docstring.

    Stage ``generator`` trains encoder + RGBD generator with ``L = vgg L_vgg + rec L_rec +
    sm L_sm + sp L_sp`` (paper weights 1/200/200/50). Stage ``flow`` freezes them (loaded from
    ``init``) and distils the dense flow generator: ``rec L1 + vgg L_vgg`` against the frozen
    generator's animated frame.
    """

    # model
    model: str = "small-128"
    model_overrides: dict = dataclasses.field(default_factory=dict)
    stage: str = "generator"
    init: str | None = None  # checkpoint (trainer .pt or persist file) to start the weights from
    # data
    data: str | None = None
    data_format: str = "auto"
    split: str | None = "train"  # layout datasets: split to train on (None: every split)
    depth_scale_m: float | None = None  # RGBD folders: metres per depth unit (None: meta.json, TUM, else mm)
    crop_face: bool | None = None  # None: off for layout clips (already crops), on otherwise
    remove_background: bool | None = None  # None: off for layout clips, on for raw RGBD
    pairs_per_clip: int = 16  # dataset items per clip per epoch
    max_frame_gap: int | None = None  # |source - driving| frame distance cap (None: any)
    augment: bool = True
    flip_p: float = 0.5
    jitter: tuple = (0.1, 0.1, 0.1, 0.05)  # brightness, contrast, saturation, hue
    num_workers: int = 0
    # optimisation
    batch_size: int = 4  # per process
    grad_accum: int = 1
    steps: int = 10000  # optimizer steps
    lr: float = 2e-4
    betas: tuple = (0.5, 0.999)
    weight_decay: float = 0.0
    lr_schedule: str = "constant"  # "constant" or "cosine" (from lr_decay_start to steps)
    lr_warmup_steps: int = 0  # linear warm-up from 0
    lr_decay_start: int = 0  # cosine: the step where decay begins
    lr_final_ratio: float = 0.05  # cosine: lr at the last step, as a fraction of lr
    encoder_lr_mul: float = 1.0  # stage generator: the encoder's lr as a multiple of lr
    grad_clip: float = 0.0  # max grad norm; 0 = off
    precision: str = "auto"  # auto: fp32 on CPU, bf16 on a GPU that supports it, else fp16
    seed: int = 0
    # losses
    lambda_vgg: float = 1.0
    lambda_rec: float = 200.0
    lambda_sm: float = 200.0
    lambda_sp: float = 50.0
    lambda_warp: float = 0.0  # L1 of the warped source against the driving frame (not in the paper)
    rec_depth_weight: float = 1.0  # depth channel's weight in L_rec vs one RGB channel (paper: 1)
    lambda_flow: float = 0.0  # flow EPE (px) against ground-truth correspondences (synthetic data
    #                           only; not in the paper); both stages
    flow_motion_weight: float = 0.0  # lambda_flow: per-pixel weight 1 + this * |true motion, px|
    lambda_motion: float = 0.0  # motion magnitudes A[:, :K] against ground-truth expression/pose
    #                             codes (synthetic data only; not in the paper)
    motion_code_scale: float = 4.0  # lambda_motion: least change of A per unit of code
    motion_probe_lr_mul: float = 10.0  # lambda_motion: the read-out's lr as a multiple of lr
    sp_window: int = 5
    vgg_weights: str | None = None
    vgg_fallback: str = "off"  # no ImageNet weights: "off" (L_vgg = 0) or "random" (fixed seed)
    vgg_scales: tuple = (1.0, 0.5, 0.25, 0.125)
    vgg_layer_weights: tuple = (10.0, 10.0, 10.0, 10.0, 10.0)
    distill_rec: float = 200.0
    distill_vgg: float = 1.0
    # bookkeeping
    ckpt_every: int = 1000  # steps between checkpoints (always one at exit)
    keep_checkpoints: int = 3
    max_minutes: float = 0.0  # wall-clock budget: stop (as done, model file written) after it; 0 = off
    log_every: int = 10  # steps between TensorBoard scalars
    image_every: int = 500  # steps between TensorBoard image grids (0 = off)
    image_count: int = 4
    desc: str | None = None  # run directory suffix (default from model, stage, data)

    def __post_init__(self):
        self.jitter = tuple(float(v) for v in self.jitter)
        self.betas = tuple(float(v) for v in self.betas)
        self.vgg_scales = tuple(float(v) for v in self.vgg_scales)
        self.vgg_layer_weights = tuple(float(v) for v in self.vgg_layer_weights)
        self.model_overrides = dict(self.model_overrides or {})

    def validate(self) -> "TrainConfig":
        """Raise ``InputError`` on out-of-range values, naming the option and the range."""
        def need(ok, msg):
            if not ok:
                raise InputError(f"config: {msg}")
        need(self.stage in STAGES, f"stage should be one of {STAGES}, got {self.stage!r}")
        need(self.precision in PRECISIONS, f"precision should be one of {PRECISIONS}, "
                                           f"got {self.precision!r}")
        need(self.data_format in DATA_FORMATS, f"data_format should be one of {DATA_FORMATS}, "
                                               f"got {self.data_format!r}")
        for name in ("batch_size", "grad_accum", "steps", "pairs_per_clip", "ckpt_every",
                     "log_every", "keep_checkpoints"):
            need(int(getattr(self, name)) >= 1, f"{name} should be >= 1, got {getattr(self, name)}")
        need(self.num_workers >= 0, f"num_workers should be >= 0, got {self.num_workers}")
        need(self.lr > 0, f"lr should be > 0, got {self.lr}")
        need(self.lr_schedule in ("constant", "cosine"),
             f"lr_schedule should be 'constant' or 'cosine', got {self.lr_schedule!r}")
        need(self.lr_warmup_steps >= 0 and self.lr_decay_start >= 0,
             "lr_warmup_steps and lr_decay_start should be >= 0")
        need(0 <= self.lr_final_ratio <= 1, f"lr_final_ratio should be in [0, 1], "
                                            f"got {self.lr_final_ratio}")
        need(self.depth_scale_m is None or self.depth_scale_m > 0,
             f"depth_scale_m (metres per depth unit) should be > 0 or null, got {self.depth_scale_m}")
        need(0 <= self.flip_p <= 1, f"flip_p should be in [0, 1], got {self.flip_p}")
        need(len(self.jitter) == 4 and all(v >= 0 for v in self.jitter),
             f"jitter should be 4 values >= 0 (brightness, contrast, saturation, hue), "
             f"got {self.jitter}")
        need(len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas),
             f"betas should be two values in [0, 1), got {self.betas}")
        need(self.vgg_fallback in ("off", "random"),
             f"vgg_fallback should be 'off' or 'random', got {self.vgg_fallback!r}")
        need(self.sp_window >= 1 and self.sp_window % 2 == 1,
             f"sp_window should be an odd number >= 1, got {self.sp_window}")
        need(self.max_frame_gap is None or self.max_frame_gap >= 1,
             f"max_frame_gap should be >= 1 or null, got {self.max_frame_gap}")
        need(self.rec_depth_weight >= 0, f"rec_depth_weight should be >= 0, got {self.rec_depth_weight}")
        need(self.flow_motion_weight >= 0, f"flow_motion_weight should be >= 0, got {self.flow_motion_weight}")
        need(self.lambda_flow >= 0, f"lambda_flow should be >= 0, got {self.lambda_flow}")
        need(self.lambda_motion >= 0, f"lambda_motion should be >= 0, got {self.lambda_motion}")
        need(self.motion_code_scale > 0, f"motion_code_scale should be > 0, got {self.motion_code_scale}")
        need(self.encoder_lr_mul > 0, f"encoder_lr_mul should be > 0, got {self.encoder_lr_mul}")
        need(self.motion_probe_lr_mul > 0, f"motion_probe_lr_mul should be > 0, got {self.motion_probe_lr_mul}")
        need(self.lambda_motion == 0 or self.stage == "generator", "lambda_motion trains the encoder: "
                                                              "stage 'generator' only")
        need(self.stage != "flow" or self.init, "stage 'flow' needs init: a trained generator "
                                                "checkpoint to distil from")
        self.model_config()
        return self

    def lr_at(self, step: int) -> float:
        """Learning rate of optimizer step ``step`` (0-based): warm-up, then constant or cosine."""
        if step < self.lr_warmup_steps:
            return self.lr * (step + 1) / self.lr_warmup_steps
        if self.lr_schedule == "constant":
            return self.lr
        start = max(self.lr_decay_start, self.lr_warmup_steps)
        if step < start:
            return self.lr
        t = min(1.0, (step - start) / max(self.steps - 1 - start, 1))
        lo = self.lr * self.lr_final_ratio
        return lo + (self.lr - lo) * 0.5 * (1 + math.cos(math.pi * t))

    def model_config(self):
        """The resolved :class:`vfa.animation.config.ModelConfig`."""
        from vfa.animation.config import ModelConfig

        try:
            return ModelConfig.preset(self.model).replace(**self.model_overrides)
        except (ValueError, TypeError) as err:
            raise InputError(f"config: model: {err}") from None

    # -- (de)serialisation ---------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise InputError(f"config: unknown training options {unknown}")
        try:
            return cls(**d)
        except (TypeError, ValueError) as err:
            raise InputError(f"config: {err}") from None

    @classmethod
    def load(cls, path) -> "TrainConfig":
        """Read a ``.json`` / ``.yaml`` / ``.yml`` file (a mapping of option -> value)."""
        path = Path(path)
        if not path.is_file():
            raise InputError("config file not found", path)
        text = path.read_text()
        try:
            if path.suffix.lower() in (".yaml", ".yml"):
                import yaml

                data = yaml.safe_load(text) or {}
            else:
                data = json.loads(text)
        except Exception as err:  # json/yaml parse errors carry their own line numbers
            raise InputError(f"not a readable config ({err})", path) from None
        if not isinstance(data, dict):
            raise InputError("config should be a mapping of option: value", path)
        try:
            return cls.from_dict(data)
        except InputError as err:
            raise InputError(err.problem, path) from None

    def save(self, path) -> None:
        from vfa.errors import atomic_path

        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(self.to_dict(), indent=1))

    def apply_overrides(self, pairs: list[str]) -> "TrainConfig":
        """``["lr=1e-3", "jitter=[0,0,0,0]"]`` -> a new config; values parsed as JSON when they
        parse, else kept as strings."""
        d = self.to_dict()
        for p in pairs:
            if "=" not in p:
                raise InputError(f"--set expects key=value, got {p!r}")
            k, v = p.split("=", 1)
            k = k.strip()
            try:
                d[k] = json.loads(v)
            except json.JSONDecodeError:
                d[k] = v
        return TrainConfig.from_dict(d)
