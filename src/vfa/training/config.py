"""Training configuration: option groups (``model``, ``data``, ``optim``, ``loss``, ``distill``,
``run``) in one :class:`TrainConfig`; JSON/YAML round trip, written into every run directory.

``TrainConfig.load(path)`` reads ``.json`` or ``.yaml``/``.yml``, nested by group or with flat
option names (as configs were before the groups); unknown keys are an error naming them. The
model is a preset name plus optional field overrides (``model.overrides``), resolved by
:meth:`TrainConfig.model_config`. Step counts are optimizer steps (one step = ``grad_accum``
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
class ModelOptions:
    """The network: a preset with field overrides, optionally started from a checkpoint."""

    preset: str = "small-128"
    overrides: dict = dataclasses.field(default_factory=dict)
    init: str | None = None  # checkpoint (trainer .pt, model file, LIA) to start the weights from


@dataclasses.dataclass
class DataOptions:
    """Where the training pairs come from and how they are drawn and augmented."""

    path: str | list | None = None  # a folder, or a list of folders trained on together
    format: str = "auto"
    split: str | None = "train"  # layout datasets: split to train on (None: every split)
    depth_scale_m: float | None = None  # RGBD folders: metres per depth unit (None: meta.json, TUM, else mm)
    crop_face: bool | None = None  # None: off for layout clips (already crops), on otherwise
    remove_background: bool | None = None  # None: off for layout clips, on for raw RGBD
    pairs_per_clip: int = 16  # dataset items per clip per epoch
    max_frame_gap: int | None = None  # |source - driving| frame distance cap (None: any)
    landmark_flows: bool = False  # lambda_flow also on prepared captures, against the flow of
    #                               their MediaPipe face mesh (vfa.data.correspondence.LandmarkFlows)
    steady_pairs: float = 0.0  # probability that a pair's driving frame is steadied onto the source's
    #                            head pose, as `vfa animate --head depth` steadies (not in the paper;
    #                            clips with known head motion; vfa.data.datasets.PairDataset)
    steady_max_turn_deg: float | None = 10.0  # the most of a turn a steadied pair undoes (null: all)
    augment: bool = True
    flip_p: float = 0.5
    jitter: tuple = (0.1, 0.1, 0.1, 0.05)  # brightness, contrast, saturation, hue
    num_workers: int = 0

    def __post_init__(self):
        self.jitter = tuple(float(v) for v in self.jitter)


@dataclasses.dataclass
class OptimOptions:
    """Adam, its learning-rate schedule, batch and precision."""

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
    train_only: tuple = ()  # parameter-name prefixes (e.g. "encoder.reader"): train only those of
    #                         the stage's parameters, the rest frozen; empty = all of them

    def __post_init__(self):
        self.betas = tuple(float(v) for v in self.betas)
        self.train_only = (self.train_only,) if isinstance(self.train_only, str) else tuple(
            str(v) for v in self.train_only)


@dataclasses.dataclass
class LossOptions:
    """Stage ``generator``'s loss ``vgg L_vgg + rec L_rec + sm L_sm + sp L_sp`` (paper weights
    1/200/200/50), the terms beyond the paper (off by default) and the keypoint baselines' own
    terms (``lambda_equivariance`` ...; ``None``: the authors' weight for the model's arch, 0 for
    VFA; :mod:`vfa.training.keypoint_losses`)."""

    lambda_vgg: float = 1.0
    lambda_rec: float = 200.0
    lambda_sm: float = 200.0
    lambda_sp: float = 50.0
    lambda_warp: float = 0.0  # L1 of the warped source against the driving frame (not in the paper)
    rec_depth_weight: float = 1.0  # depth channel's weight in L_rec vs one RGB channel (paper: 1)
    lambda_flow: float = 0.0  # flow EPE (px) against ground-truth correspondences (synthetic data
    #                           only; not in the paper); both stages
    flow_motion_weight: float = 0.0  # lambda_flow: per-pixel weight 1 + this * |true motion, px|
    flow_expression_weight: float = 0.0  # lambda_flow: adds this * |motion by the expression
    #                                      alone, px| to that weight (head pose taken out)
    lambda_motion: float = 0.0  # motion magnitudes A[:, :K] against ground-truth expression/pose
    #                             codes (synthetic data only; not in the paper)
    motion_code_scale: float = 4.0  # lambda_motion: least change of A per unit of code
    motion_probe_lr_mul: float = 10.0  # lambda_motion: the read-out's lr as a multiple of lr
    lambda_reader_code: float = 0.0  # a motion reader's difference r(D) - r(S) against a learned
    #                                  function of the expression codes (synthetic data only; not in the paper)
    reader_code_lr_mul: float = 10.0  # lambda_reader_code: the code function's lr as a multiple of lr
    lambda_reader_pose: float = 0.0  # a motion reader's difference between frames whose expression
    #                                  codes hardly differ (synthetic data only; not in the paper)
    reader_pose_sigma: float = 0.1  # lambda_reader_pose: expression-code distance of weight 1/e
    sp_window: int = 5
    vgg_weights: str | None = None
    vgg_fallback: str = "off"  # no ImageNet weights: "off" (L_vgg = 0) or "random" (fixed seed)
    vgg_scales: tuple = (1.0, 0.5, 0.25, 0.125)
    vgg_layer_weights: tuple = (10.0, 10.0, 10.0, 10.0, 10.0)
    # the keypoint baselines' own losses (vfa.training.keypoint_losses); None: the authors' weight
    # for the model (FOMM, DaGAN: equivariance 10, jacobian 10; OSFV: equivariance 20, kp_prior 10,
    # expression 5; VFA: 0, it has no keypoints)
    lambda_equivariance: float | None = None  # |kp_D - W(kp_{D o W})| under a random TPS warp W
    lambda_equivariance_jacobian: float | None = None  # the keypoint jacobians under the same warp
    lambda_kp_prior: float | None = None  # OSFV: keypoints >= 0.1 apart, mean depth 0.33
    lambda_expression: float | None = None  # OSFV: L1 of the expression deltas
    equivariance_sigma_affine: float = 0.05  # the random warp (FOMM's transform_params)
    equivariance_sigma_tps: float = 0.005
    equivariance_points_tps: int = 5

    def __post_init__(self):
        self.vgg_scales = tuple(float(v) for v in self.vgg_scales)
        self.vgg_layer_weights = tuple(float(v) for v in self.vgg_layer_weights)


@dataclasses.dataclass
class DistillOptions:
    """Stage ``flow``'s loss: ``distill_rec L1 + distill_vgg L_vgg`` against the frozen generator."""

    distill_rec: float = 200.0
    distill_vgg: float = 1.0


@dataclasses.dataclass
class RunOptions:
    """Which stage, the seed, and the run's bookkeeping."""

    stage: str = "generator"
    seed: int = 0
    ckpt_every: int = 1000  # steps between checkpoints (always one at exit)
    keep_checkpoints: int = 3
    max_minutes: float = 0.0  # wall-clock budget: stop (as done, model file written) after it; 0 = off
    log_every: int = 10  # steps between TensorBoard scalars
    image_every: int = 500  # steps between TensorBoard image grids (0 = off)
    image_count: int = 4
    desc: str | None = None  # run directory suffix (default from model, stage, data)


GROUPS = {"model": ModelOptions, "data": DataOptions, "optim": OptimOptions, "loss": LossOptions,
          "distill": DistillOptions, "run": RunOptions}
# flat option names whose group field has another name (the flat names of configs before groups)
_RENAMED = {"model": "model.preset", "model_overrides": "model.overrides", "data": "data.path",
            "data_format": "data.format"}
_FLAT = {f.name: f"{g}.{f.name}" for g, cls in GROUPS.items() for f in dataclasses.fields(cls)}
_FLAT.update(_RENAMED)
_TUPLES = ("data.jitter", "optim.betas", "optim.train_only", "loss.vgg_scales", "loss.vgg_layer_weights")


@dataclasses.dataclass
class TrainConfig:
    """All training options, in groups: ``model``, ``data``, ``optim``, ``loss``, ``distill``,
    ``run`` (the dataclasses above). An option is named ``group.field`` (``optim.lr``) or by its
    field alone where that is unique (``lr``, ``lambda_flow``; ``model`` / ``data`` name the
    preset and the data path): :meth:`of`, :meth:`replace`, ``--set`` and config files take both.
    """

    model: ModelOptions = dataclasses.field(default_factory=ModelOptions)
    data: DataOptions = dataclasses.field(default_factory=DataOptions)
    optim: OptimOptions = dataclasses.field(default_factory=OptimOptions)
    loss: LossOptions = dataclasses.field(default_factory=LossOptions)
    distill: DistillOptions = dataclasses.field(default_factory=DistillOptions)
    run: RunOptions = dataclasses.field(default_factory=RunOptions)

    @property
    def stage(self) -> str:
        return self.run.stage

    @staticmethod
    def stage_of(d: dict[str, Any]) -> str | None:
        """The stage a stored config (nested or flat, e.g. a checkpoint's ``train_config``) names."""
        return (d.get("run") or {}).get("stage", d.get("stage"))

    @classmethod
    def of(cls, **options) -> "TrainConfig":
        """A config from options by name (``TrainConfig.of(model="tiny-64", steps=2)``)."""
        return cls().replace(**options)

    def replace(self, **options) -> "TrainConfig":
        """A copy with ``options`` (flat or ``group.field`` names) changed."""
        return TrainConfig.from_dict(_merge(self.to_dict(), options))

    def validate(self) -> "TrainConfig":
        """Raise ``InputError`` on out-of-range values, naming the option and the range."""
        def need(ok, msg):
            if not ok:
                raise InputError(f"config: {msg}")
        d, o, lo, r = self.data, self.optim, self.loss, self.run
        need(r.stage in STAGES, f"stage should be one of {STAGES}, got {r.stage!r}")
        need(o.precision in PRECISIONS, f"precision should be one of {PRECISIONS}, got {o.precision!r}")
        need(d.format in DATA_FORMATS, f"data_format should be one of {DATA_FORMATS}, got {d.format!r}")
        for name, value in (("batch_size", o.batch_size), ("grad_accum", o.grad_accum), ("steps", o.steps),
                            ("pairs_per_clip", d.pairs_per_clip), ("ckpt_every", r.ckpt_every),
                            ("log_every", r.log_every), ("keep_checkpoints", r.keep_checkpoints)):
            need(int(value) >= 1, f"{name} should be >= 1, got {value}")
        need(d.num_workers >= 0, f"num_workers should be >= 0, got {d.num_workers}")
        need(o.lr > 0, f"lr should be > 0, got {o.lr}")
        need(o.lr_schedule in ("constant", "cosine"),
             f"lr_schedule should be 'constant' or 'cosine', got {o.lr_schedule!r}")
        need(o.lr_warmup_steps >= 0 and o.lr_decay_start >= 0, "lr_warmup_steps and lr_decay_start should be >= 0")
        need(0 <= o.lr_final_ratio <= 1, f"lr_final_ratio should be in [0, 1], got {o.lr_final_ratio}")
        need(d.depth_scale_m is None or d.depth_scale_m > 0,
             f"depth_scale_m (metres per depth unit) should be > 0 or null, got {d.depth_scale_m}")
        need(0 <= d.flip_p <= 1, f"flip_p should be in [0, 1], got {d.flip_p}")
        need(0 <= d.steady_pairs <= 1, f"steady_pairs should be in [0, 1], got {d.steady_pairs}")
        need(d.steady_max_turn_deg is None or d.steady_max_turn_deg > 0,
             f"steady_max_turn_deg should be > 0 or null, got {d.steady_max_turn_deg}")
        need(len(d.jitter) == 4 and all(v >= 0 for v in d.jitter),
             f"jitter should be 4 values >= 0 (brightness, contrast, saturation, hue), got {d.jitter}")
        need(len(o.betas) == 2 and all(0 <= b < 1 for b in o.betas),
             f"betas should be two values in [0, 1), got {o.betas}")
        need(lo.vgg_fallback in ("off", "random"), f"vgg_fallback should be 'off' or 'random', got {lo.vgg_fallback!r}")
        need(lo.sp_window >= 1 and lo.sp_window % 2 == 1, f"sp_window should be an odd number >= 1, got {lo.sp_window}")
        need(d.max_frame_gap is None or d.max_frame_gap >= 1,
             f"max_frame_gap should be >= 1 or null, got {d.max_frame_gap}")
        for name in ("rec_depth_weight", "flow_motion_weight", "flow_expression_weight", "lambda_flow",
                     "lambda_motion", "lambda_reader_code", "lambda_reader_pose"):
            need(getattr(lo, name) >= 0, f"{name} should be >= 0, got {getattr(lo, name)}")
        for name, value in (("motion_code_scale", lo.motion_code_scale), ("encoder_lr_mul", o.encoder_lr_mul),
                            ("motion_probe_lr_mul", lo.motion_probe_lr_mul),
                            ("reader_code_lr_mul", lo.reader_code_lr_mul),
                            ("reader_pose_sigma", lo.reader_pose_sigma)):
            need(value > 0, f"{name} should be > 0, got {value}")
        need(lo.lambda_motion == 0 or r.stage == "generator", "lambda_motion trains the encoder: stage 'generator' only")
        for name in ("lambda_reader_code", "lambda_reader_pose"):
            need(getattr(lo, name) == 0 or r.stage == "generator", f"{name} trains the motion reader: stage 'generator' only")
        need(r.stage != "flow" or self.model.init, "stage 'flow' needs init: a trained generator checkpoint to distil from")
        mc = self.model_config()
        for name in ("lambda_reader_code", "lambda_reader_pose"):
            need(getattr(lo, name) == 0 or bool(getattr(mc, "motion_reader", None)),
                 f"{name} trains a motion reader: the model has none (set overrides.motion_reader)")
        from vfa.animation.factory import arch_of_config

        arch = arch_of_config(mc)
        if arch != "vfa":  # a baseline: one stage, no motion dictionary, no encoder of VFA's
            p = self.model.preset
            need(r.stage == "generator", f"model {p} ({arch}) trains in stage 'generator' only (its flow "
                                         f"is its own; no dense flow generator to distil)")
            need(lo.lambda_motion == 0, f"lambda_motion reads VFA's motion magnitudes; model {p} ({arch}) has none")
            need(o.encoder_lr_mul == 1.0, f"encoder_lr_mul applies to VFA's encoder; model {p} ({arch}) has none")
        self.keypoint_loss_weights()
        return self

    def keypoint_loss_weights(self):
        """The keypoint baselines' loss weights this config trains with
        (:func:`vfa.training.keypoint_losses.resolve_weights`; all 0 for VFA)."""
        from vfa.animation.factory import arch_of_config
        from vfa.training.keypoint_losses import resolve_weights

        mc = self.model_config()
        try:
            return resolve_weights(arch_of_config(mc), mc, self.loss)
        except ValueError as err:
            raise InputError(f"config: {err}") from None

    def lr_at(self, step: int) -> float:
        """Learning rate of optimizer step ``step`` (0-based): warm-up, then constant or cosine."""
        o = self.optim
        if step < o.lr_warmup_steps:
            return o.lr * (step + 1) / o.lr_warmup_steps
        if o.lr_schedule == "constant":
            return o.lr
        start = max(o.lr_decay_start, o.lr_warmup_steps)
        if step < start:
            return o.lr
        t = min(1.0, (step - start) / max(o.steps - 1 - start, 1))
        lo = o.lr * o.lr_final_ratio
        return lo + (o.lr - lo) * 0.5 * (1 + math.cos(math.pi * t))

    def model_config(self):
        """The resolved model config: a :class:`vfa.animation.config.ModelConfig` for VFA's presets,
        a baseline's config (:mod:`vfa.animation.baselines`) for ``fomm-64``, ``osfv-128``, ..."""
        from vfa.animation.factory import config_for_preset

        try:
            return config_for_preset(self.model.preset, self.model.overrides)
        except (ValueError, TypeError) as err:
            raise InputError(f"config: model: {err}") from None

    # -- (de)serialisation ---------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """``{group: {field: value}}``, tuples as lists (JSON)."""
        return {g: {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(getattr(self, g)).items()}
                for g in GROUPS}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        """From :meth:`to_dict`'s nesting, flat option names (configs and checkpoints written
        before the groups), or both mixed; unknown names are an :class:`InputError`."""
        nested = {g: {} for g in GROUPS}
        if "depth_scale" in d:  # configs before depth_scale_m: depth units per metre
            d = dict(d)
            d.setdefault("depth_scale_m", 1.0 / float(d.pop("depth_scale")))
        for key, value in _dotted(d).items():
            g, f = key.split(".", 1)
            nested[g][f] = tuple(value) if key in _TUPLES and isinstance(value, list) else value
        try:
            groups = {g: GROUPS[g](**fields) for g, fields in nested.items()}
        except (TypeError, ValueError) as err:
            raise InputError(f"config: {err}") from None
        groups["model"].overrides = dict(groups["model"].overrides or {})
        return cls(**groups)

    @classmethod
    def load(cls, path) -> "TrainConfig":
        """Read a ``.json`` / ``.yaml`` / ``.yml`` file (a mapping of option -> value, nested by
        group or flat)."""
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
        """``["lr=1e-3", "data.jitter=[0,0,0,0]"]`` -> a new config; values parsed as JSON when
        they parse, else kept as strings."""
        import argparse

        from vfa.commands._args import key_value

        options = {}
        for p in pairs:
            try:
                k, v = key_value(p)
            except argparse.ArgumentTypeError:
                raise InputError(f"--set expects key=value, got {p!r}") from None
            options[k] = v
        return self.replace(**options)


def _dotted(d: dict[str, Any]) -> dict[str, Any]:
    """Options by ``group.field``: nested groups flattened, flat names resolved (InputError for
    names that are neither)."""
    out, unknown = {}, []
    for key, value in d.items():
        if key in GROUPS and isinstance(value, dict):
            fields = {f.name for f in dataclasses.fields(GROUPS[key])}
            unknown += [f"{key}.{k}" for k in value if k not in fields]
            out.update({f"{key}.{k}": v for k, v in value.items() if k in fields})
        elif "." in key and key.split(".", 1)[0] in GROUPS and key.split(".", 1)[1] in {
                f.name for f in dataclasses.fields(GROUPS[key.split(".", 1)[0]])}:
            out[key] = value
        elif key in _FLAT:
            out[_FLAT[key]] = value
        else:
            unknown.append(key)
    if unknown:
        raise InputError(f"config: unknown training options {sorted(unknown)}")
    return out


def _merge(d: dict[str, Any], options: dict[str, Any]) -> dict[str, Any]:
    """``d`` (nested, :meth:`TrainConfig.to_dict`) with ``options`` (any names) set on top."""
    out = _dotted(d)
    out.update(_dotted(options))
    return out
