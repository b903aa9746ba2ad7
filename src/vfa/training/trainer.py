"""The trainer: one process on CPU or GPU, or many through ``torchrun`` (DDP, one GPU per process,
gloo on CPU, NCCL on GPU, multi-node as torchrun sets it up).

Stage ``generator``: encoder, motion dictionary and RGBD generator learn to reconstruct the
driving frame (:class:`vfa.training.losses.AnimatorLoss`). Stage ``flow``: everything but the dense
flow generator is frozen (loaded from ``TrainConfig.model.init``) and the dense flow generator is distilled
against the frozen generator's frame (:class:`vfa.training.losses.DistillLoss`).

Run directory ``<out>/<NNNNN>-<desc>/`` (the next free number, EDM-style) holds ``config.json``
(the resolved training + model config, world size, data summary), ``checkpoints/step-XXXXXXXX.pt``
(atomic, every ``ckpt_every`` steps and at exit; the newest ``keep_checkpoints`` are kept),
``log.jsonl`` (one line of scalars per ``log_every`` steps), TensorBoard event files (scalars and
``samples`` image grids: source | driving | output, color row above depth row) and, at the end,
``model.safetensors``: the trained network alone (:func:`vfa.animation.persist.save_model`, no DDP
prefixes, config inside), for ``Animator.from_pretrained``.

Exact resume (``resume=``): the checkpoint holds the step, model, optimizer, grad scaler and every
rank's RNG states (python, numpy, torch CPU and CUDA). Data order is a pure function of the seed
and the number of micro-batches consumed (DistributedSampler seeded per epoch, dataset items
deterministic in (seed, epoch, index), DataLoader with its own generator), so a resumed run
continues exactly where the interrupted one stopped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import random
import re
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

from vfa.animation.persist import TRAIN_CHECKPOINT_FORMAT as CKPT_FORMAT
from vfa.animation.factory import arch_of_config
from vfa.errors import InputError, atomic_path
from vfa.training.config import TrainConfig
from vfa.training.stages import AUX_MODULES, make_stage

CKPT_VERSION = 1
MODEL_FILE = "model.safetensors"
_CKPT_RE = re.compile(r"^step-(\d{8})\.pt$")


# --------------------------------------------------------------------------------------------
# small helpers


def _log(msg: str, rank: int = 0) -> None:
    if rank == 0:
        print(f"vfa train: {msg}", file=sys.stderr, flush=True)


def next_run_dir(out: Path, desc: str) -> Path:
    """``out/<NNNNN>-<desc>`` with NNNNN one more than the largest number already there."""
    names = [p.name for p in out.iterdir()] if out.is_dir() else []
    nums = [int(m.group(1)) for n in names if (m := re.match(r"^(\d{5})-", n))]
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", desc).strip("_") or "run"
    return out / f"{(max(nums) + 1) if nums else 0:05d}-{safe}"


def list_checkpoints(run_dir: Path) -> list[Path]:
    """Checkpoints of a run, oldest first."""
    d = Path(run_dir) / "checkpoints"
    if not d.is_dir():
        return []
    return sorted(p for p in d.iterdir() if _CKPT_RE.match(p.name))


def resolve_resume(path) -> Path:
    """A checkpoint file, or a run directory (its newest checkpoint)."""
    p = Path(path)
    if p.is_dir():
        ckpts = list_checkpoints(p)
        if not ckpts:
            raise InputError("run directory has no checkpoints/step-*.pt to resume from", p)
        return ckpts[-1]
    if not p.is_file():
        raise InputError("checkpoint to resume from not found", p)
    return p


def load_checkpoint(path) -> dict:
    """Read a trainer checkpoint (InputError when it is not one)."""
    from vfa.safeload import load_torch_file

    ckpt = load_torch_file(path)  # weights only: a pickle naming anything else is refused unread
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        raise InputError(f"not a vfa training checkpoint (format {CKPT_FORMAT!r})", path)
    return ckpt


def load_state_checked(model: nn.Module, state: dict, path) -> None:
    """``model.load_state_dict(state)``, or an :class:`InputError` naming what does not fit."""
    from vfa.animation.persist import state_mismatch

    problem = state_mismatch(model, state)
    if problem:
        raise InputError(f"the weights do not fit the checkpoint's model config ({problem})", path)
    model.load_state_dict(state)


def save_model_file(model: nn.Module, path, step: int, stage: str) -> Path:
    """The trained network alone (``vfa.animation.persist.save_model``: safetensors + config),
    loadable by ``Animator.from_pretrained``."""
    from vfa.animation.persist import save_model

    return save_model(model, path, extra_metadata={"step": str(step), "stage": stage})


def rng_state() -> dict:
    """Every RNG's state as plain data (tuples, numbers, tensors), so a checkpoint holding it loads
    with ``torch.load(weights_only=True)``."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    s = {"python": random.getstate(),
         "numpy": (str(kind), torch.from_numpy(np.asarray(keys, dtype=np.int64)), int(pos),
                   int(has_gauss), float(cached)),
         "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        s["cuda"] = torch.cuda.get_rng_state_all()
    return s


def set_rng_state(s: dict) -> None:
    random.setstate(tuple(s["python"][:1]) + (tuple(s["python"][1]),) + tuple(s["python"][2:]))
    kind, keys, pos, has_gauss, cached = s["numpy"]  # keys: a tensor, or (older checkpoints) an array
    keys = keys.numpy() if isinstance(keys, torch.Tensor) else np.asarray(keys)
    np.random.set_state((kind, keys.astype(np.uint32), int(pos), int(has_gauss), float(cached)))
    torch.set_rng_state(s["torch"])
    if "cuda" in s and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


def _with_init_terms(config, init):
    """``config`` with the landmark motion term of the ``--init`` checkpoint when the configured
    model has none: training from a checkpoint with such a term (the bundled one) keeps it
    without ``--set overrides``."""
    from vfa.animation.config import ModelConfig
    from vfa.animation.persist import checkpoint_model_config

    if not init or not isinstance(config, ModelConfig) or config.motion_landmarks:
        return config
    have = checkpoint_model_config(init)
    if isinstance(have, ModelConfig) and have.motion_landmarks:
        _log(f"--init {init}: keeps its landmark motion term (motion_landmarks={have.motion_landmarks})")
        return dataclasses.replace(config, motion_landmarks=have.motion_landmarks)
    return config


class _SkipSampler(torch.utils.data.Sampler):
    """Indices of ``base`` after skipping the first ``skip``."""

    def __init__(self, base, skip: int):
        self.base, self.skip = base, int(skip)

    def __iter__(self):
        for k, i in enumerate(self.base):
            if k >= self.skip:
                yield i

    def __len__(self):
        return max(0, len(self.base) - self.skip)


def image_grid(source: torch.Tensor, driving: torch.Tensor, output: torch.Tensor,
               count: int = 4) -> torch.Tensor:
    """``(B,4,H,W)`` x3 in [-1,1] -> ``(3, 2*count*H, 3*W)`` in [0,1]: per sample a color row
    (source | driving | output) above a depth row (gray)."""
    rows = []
    n = min(count, source.shape[0])
    for b in range(n):
        ims = [t[b].detach().float().cpu().clamp(-1, 1) for t in (source, driving, output)]
        rows.append(torch.cat([(x[:3] + 1) / 2 for x in ims], dim=-1))
        rows.append(torch.cat([((x[3:4] + 1) / 2).expand(3, -1, -1) for x in ims], dim=-1))
    return torch.cat(rows, dim=-2)


# --------------------------------------------------------------------------------------------
# the trainer


class Trainer:
    """``Trainer(config, out_dir="runs", resume=None, dataset=None, device=None).run()``.

    ``config``: a :class:`TrainConfig` (``config.data.path`` names the training data unless a
    ``dataset`` object is given: anything with ``__len__``, ``__getitem__`` -> dict of
    ``source``, ``driving`` (4,S,S), ``has_depth``, and optionally ``set_epoch``). ``resume``: a
    checkpoint file or run directory; the run continues in that checkpoint's run directory.
    ``device``: "cpu", "cuda", "cuda:N" or None (GPU ``LOCAL_RANK`` when there is one, else CPU).
    Under ``torchrun`` (``WORLD_SIZE > 1``) the process group is set up here.
    """

    def __init__(self, config: TrainConfig, out_dir="runs", resume=None, dataset=None,
                 device: str | None = None):
        self.cfg = config.validate()
        self.out_dir = Path(out_dir)
        self.resume_path = resolve_resume(resume) if resume is not None else None
        self._dataset = dataset
        self._device_arg = device
        self._stop_signal = None
        self._run_started, self._budget_spent = time.time(), False
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.run_dir: Path | None = None
        self.step = 0
        self.micro_done = 0  # micro-batches consumed per process (the data position)
        self.distributed = False

    # -- setup -------------------------------------------------------------------------------
    def _setup_device(self):
        arg = self._device_arg
        if arg in (None, "auto"):
            dev = torch.device(f"cuda:{self.local_rank}") if torch.cuda.is_available() else \
                torch.device("cpu")
        else:
            dev = torch.device(arg)
            if dev.type == "cuda" and dev.index is None:
                dev = torch.device(f"cuda:{self.local_rank}")
            if dev.type == "cuda" and not torch.cuda.is_available():
                raise InputError("device cuda requested but no GPU is available")
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        self.device = dev
        p = self.cfg.optim.precision
        if p == "auto":
            p = "fp32" if dev.type != "cuda" else ("bf16" if torch.cuda.is_bf16_supported()
                                                  else "fp16")
        if p == "fp16" and dev.type != "cuda":
            raise InputError("precision fp16 needs a GPU; use fp32 or bf16 on CPU")
        self.precision = p
        dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(p)
        self.autocast = (lambda: torch.autocast(device_type=dev.type, dtype=dtype)) if dtype \
            else contextlib.nullcontext
        self.scaler = torch.amp.GradScaler("cuda", enabled=(p == "fp16"))

    def _setup_dist(self):
        self.distributed = self.world > 1
        if self.distributed and not dist.is_initialized():
            backend = "nccl" if self.device.type == "cuda" else "gloo"
            dist.init_process_group(backend=backend)
        if self.distributed:
            self.world, self.rank = dist.get_world_size(), dist.get_rank()

    def _build_dataset(self):
        if self._dataset is not None:
            return self._dataset
        cfg = self.cfg
        if not cfg.data.path:
            raise InputError("no training data: pass --data or set 'data' in the config")
        from vfa.data.datasets import PairDataset

        return PairDataset(cfg.data.path, self.model_config.size, data_format=cfg.data.format,
                           split=cfg.data.split, depth_scale_m=cfg.data.depth_scale_m, crop_face=cfg.data.crop_face,
                           remove_background=cfg.data.remove_background,
                           pairs_per_clip=cfg.data.pairs_per_clip, max_frame_gap=cfg.data.max_frame_gap,
                           augment=cfg.data.augment, flip_p=cfg.data.flip_p, jitter=cfg.data.jitter,
                           seed=cfg.run.seed, flow_targets=cfg.loss.lambda_flow > 0,
                           motion_targets=max(cfg.loss.lambda_motion, cfg.loss.lambda_reader_code,
                                              cfg.loss.lambda_reader_pose) > 0,
                           landmark_flows=cfg.data.landmark_flows, steady_pairs=cfg.data.steady_pairs,
                           steady_max_turn_deg=cfg.data.steady_max_turn_deg,
                           landmarks=bool(getattr(self.model_config, "motion_landmarks", 0)))

    def _build_model(self):
        from vfa.animation.factory import build_model
        from vfa.animation.persist import load_pretrained

        cfg = self.cfg
        torch.manual_seed(cfg.run.seed)
        if cfg.model.init:
            model = load_pretrained(cfg.model.init, self.model_config, log=_log)
        else:  # VFA's RGBDAnimator or a baseline (FOMM, OSFV, DaGAN), by the config's arch
            model = build_model(self.model_config)
        train_params = self.stage.trained(model)
        only = cfg.optim.train_only
        if only:
            keep = {id(p) for n, p in model.named_parameters() if n.startswith(only)}
            train_params = [p for p in train_params if id(p) in keep]
            if not train_params:
                raise InputError(f"train_only {list(only)}: no parameter of stage {cfg.stage!r} has a name "
                                 f"starting so (e.g. encoder, encoder.reader, motion, generator)")
        ids = {id(p) for p in train_params}
        for p in model.parameters():
            p.requires_grad_(id(p) in ids)
        return model.to(self.device), train_params

    def _build_losses(self):
        from vfa.training.perceptual import PerceptualLoss, load_vgg19

        cfg = self.cfg
        perceptual = None
        if self.stage.perceptual_weight() != 0:
            try:
                vgg = load_vgg19(cfg.loss.vgg_weights, fallback=cfg.loss.vgg_fallback, seed=cfg.run.seed)
            except ValueError as err:
                raise InputError(str(err)) from None
            if vgg is not None:
                perceptual = PerceptualLoss(vgg, cfg.loss.vgg_scales, cfg.loss.vgg_layer_weights)
        self.vgg_active = perceptual is not None
        return self.stage.build_loss(perceptual).to(self.device)

    def describe(self) -> str:
        cfg = self.cfg
        paths = [cfg.data.path] if isinstance(cfg.data.path, str) else list(cfg.data.path or [])
        data = "+".join(Path(p).name for p in paths) if paths else "custom"
        eff = cfg.optim.batch_size * cfg.optim.grad_accum * self.world
        return cfg.run.desc or f"{cfg.model.preset}-{cfg.stage}-{data}-b{eff}"

    def setup(self, dry_run: bool = False) -> dict:
        """Build everything; returns a summary dict. With ``dry_run`` nothing is written."""
        cfg = self.cfg
        self.model_config = _with_init_terms(cfg.model_config(), cfg.model.init)
        self.stage = make_stage(cfg)
        self._setup_device()
        self._setup_dist()
        self.dataset = self._build_dataset()
        self.model, self.train_params = self._build_model()
        self.loss_fn = self._build_losses()
        per_rank = len(self.dataset) // self.world
        self.batches_per_epoch = per_rank // cfg.optim.batch_size
        if self.batches_per_epoch < 1:
            raise InputError(f"the dataset has {len(self.dataset)} pairs: fewer than one batch "
                             f"of {cfg.optim.batch_size} per process x {self.world} processes; lower "
                             f"batch_size or raise pairs_per_clip")
        groups = self.stage.param_groups(self.model, self.train_params, self.dataset)
        self.motion_probe = self.stage.motion_probe
        self.aux = self.stage.aux_modules()
        self.optimizer = torch.optim.Adam(groups, lr=cfg.optim.lr, betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay)
        self.ddp = None
        if self.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.ddp = DDP(self.stage.ddp_target(self.model), device_ids=ids)
        n_train = sum(p.numel() for p in self.train_params)
        summary = {
            "stage": cfg.stage, "model": cfg.model.preset, "model_arch": arch_of_config(self.model_config),
            "model_config": self.model_config.to_dict(),
            "parameters_trained": n_train,
            "parameters_total": sum(p.numel() for p in self.model.parameters()),
            "device": str(self.device), "precision": self.precision, "world_size": self.world,
            "dataset_pairs": len(self.dataset),
            "dataset_clips": len(getattr(self.dataset, "clips", []) or []),
            "clips_skipped": len(getattr(self.dataset, "skipped", []) or []),
            "batches_per_epoch": self.batches_per_epoch,
            "effective_batch": cfg.optim.batch_size * cfg.optim.grad_accum * self.world,
            "perceptual": "on" if self.vgg_active else "off",
            "keypoint_losses": self.cfg.keypoint_loss_weights().to_dict() if getattr(
                self.stage, "keypoint_loss", None) is not None else "off",
        }
        self.summary = summary
        if dry_run:
            return summary
        if self.resume_path is not None:
            self._restore(load_checkpoint(self.resume_path))
            self.run_dir = self.resume_path.parent.parent
        else:
            self.run_dir = next_run_dir(self.out_dir, self.describe()) if self.rank == 0 else None
        if self.distributed:
            obj = [str(self.run_dir) if self.run_dir else None]
            dist.broadcast_object_list(obj, src=0)
            self.run_dir = Path(obj[0])
        if self.rank == 0:
            (self.run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
            resolved = {"train": cfg.to_dict(), "summary": summary,
                        "resumed_from": str(self.resume_path) if self.resume_path else None,
                        "argv": sys.argv}
            name = "config.json" if self.resume_path is None else f"config-resume-{self.step:08d}.json"
            with atomic_path(self.run_dir / name) as tmp:
                tmp.write_text(json.dumps(resolved, indent=1, default=str))
        return summary

    # -- checkpoints -------------------------------------------------------------------------
    def _restore(self, ckpt: dict) -> None:
        stage = TrainConfig.stage_of(ckpt.get("train_config") or {})
        if stage != self.cfg.stage:
            raise InputError(f"checkpoint is from stage {stage!r}, "
                             f"this run is stage {self.cfg.stage!r}", self.resume_path)
        from vfa.animation.factory import config_from_dict

        arch = ckpt.get("model_arch", "vfa")  # checkpoints from before the baselines: VFA
        if arch != arch_of_config(self.model_config) or \
                config_from_dict(arch, ckpt["model_config"]) != self.model_config:
            raise InputError("checkpoint model config differs from the configured model",
                             self.resume_path)
        load_state_checked(self.model, ckpt["model"], self.resume_path)
        for name, setting in AUX_MODULES.items():
            have, saved = self.aux.get(name), ckpt.get(name)
            if have is not None and saved is None:
                raise InputError(f"checkpoint was trained without {setting}; resume it without, or "
                                 "start a new run from it with --init", self.resume_path)
            if have is None and saved is not None:
                raise InputError(f"checkpoint was trained with {setting} > 0; resume it with the same "
                                 "setting", self.resume_path)
            if have is not None:
                have.load_state_dict(saved)
        self.optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("scaler"):
            self.scaler.load_state_dict(ckpt["scaler"])
        self.step = int(ckpt["step"])
        self.micro_done = int(ckpt["micro_batches"])
        states = ckpt.get("rng") or []
        if len(states) == self.world:
            set_rng_state(states[self.rank])
        else:
            _log(f"checkpoint was written by {len(states)} processes, this run has {self.world}: "
                 f"data order continues, per-process RNG states are re-seeded", self.rank)
            torch.manual_seed(self.cfg.run.seed + self.step * 1000 + self.rank)
        _log(f"resumed from {self.resume_path} at step {self.step}", self.rank)

    def save_checkpoint(self) -> Path | None:
        """Write ``checkpoints/step-<step>.pt`` atomically (rank 0); prune old ones."""
        states = [rng_state()]
        if self.distributed:
            states = [None] * self.world
            dist.all_gather_object(states, rng_state())
        if self.rank != 0:
            return None
        ckpt = {
            "format": CKPT_FORMAT, "version": CKPT_VERSION, "step": self.step,
            "micro_batches": self.micro_done, "world_size": self.world,
            "model_arch": arch_of_config(self.model_config),
            "model_config": self.model_config.to_dict(), "train_config": self.cfg.to_dict(),
            "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
            **{n: (self.aux[n].state_dict() if n in self.aux else None) for n in AUX_MODULES},
            "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None,
            "rng": states,
        }
        path = self.run_dir / "checkpoints" / f"step-{self.step:08d}.pt"
        with atomic_path(path) as tmp:
            torch.save(ckpt, tmp)
        for old in list_checkpoints(self.run_dir)[:-self.cfg.run.keep_checkpoints]:
            old.unlink(missing_ok=True)
        return path

    # -- data --------------------------------------------------------------------------------
    def _batches(self):
        """Endless micro-batches starting at ``self.micro_done`` (resume position)."""
        cfg = self.cfg
        epoch, offset = divmod(self.micro_done, self.batches_per_epoch)
        while True:
            if hasattr(self.dataset, "set_epoch"):
                self.dataset.set_epoch(epoch)
            sampler = torch.utils.data.DistributedSampler(
                self.dataset, num_replicas=self.world, rank=self.rank, shuffle=True,
                seed=cfg.run.seed, drop_last=True)
            sampler.set_epoch(epoch)
            s = _SkipSampler(sampler, offset * cfg.optim.batch_size)
            gen = torch.Generator().manual_seed(cfg.run.seed * 1_000_003 + epoch)
            loader = torch.utils.data.DataLoader(
                self.dataset, batch_size=cfg.optim.batch_size, sampler=s, drop_last=True,
                num_workers=cfg.data.num_workers, generator=gen,
                pin_memory=self.device.type == "cuda",
                persistent_workers=False)
            for batch in loader:
                yield batch
            epoch, offset = epoch + 1, 0

    # -- one step ----------------------------------------------------------------------------
    def _forward_loss(self, batch):
        src = batch["source"].to(self.device, non_blocking=True)
        drv = batch["driving"].to(self.device, non_blocking=True)
        gt = {}
        if self.cfg.loss.lambda_flow > 0:
            if "flow" not in batch:
                raise InputError("lambda_flow > 0 needs ground-truth flows: a dataset made with "
                                 "flow_targets=True (synthetic clips with gt/<clip>.npz)")
            gt = {"gt_flow": batch["flow"].to(self.device), "flow_valid": batch["flow_valid"].to(self.device)}
            if self.cfg.loss.flow_expression_weight > 0:
                gt["flow_expression"] = batch["flow_expression"].to(self.device)
        net = self.ddp if self.ddp is not None else self.stage.ddp_target(self.model)
        with self.autocast():
            loss, terms, output = self.stage.forward_loss(self.model, net, self.loss_fn, batch, src, drv, gt)
        return loss, terms, (src, drv, output)

    def _on_signal(self, signum, frame):
        if self._stop_signal is not None:  # second signal: stop hard
            raise KeyboardInterrupt
        self._stop_signal = signum
        _log(f"signal {signum}: finishing the step and writing a checkpoint "
             f"(send again to stop at once)", self.rank)

    def _out_of_time(self) -> bool:
        """The config's ``max_minutes`` have passed since :meth:`run` began (0: never)."""
        m = self.cfg.run.max_minutes
        return bool(m) and time.time() - self._run_started > 60.0 * m

    def _should_stop(self) -> bool:
        flag = 1.0 if self._stop_signal is not None else (2.0 if self._out_of_time() else 0.0)
        if self.distributed:
            t = torch.tensor([flag], device=self.device if self.device.type == "cuda" else "cpu")
            dist.all_reduce(t, op=dist.ReduceOp.MAX)
            flag = float(t.item())
        if flag == 2.0:  # every rank stops at the same step, as at the end of training
            self._budget_spent = True
        return flag > 0

    # -- the loop ----------------------------------------------------------------------------
    def run(self, max_steps: int | None = None) -> dict:
        """Train to ``config.steps`` (or stop after ``max_steps`` more steps, as if interrupted).

        Returns ``{"step", "run_dir", "interrupted", "last": {term: value}, "checkpoint"}``.
        """
        from tqdm import tqdm

        if not hasattr(self, "model"):
            self.setup()
        cfg = self.cfg
        writer = self._open_writer()
        old_handlers = {}
        if threading_main():
            for sig in (signal.SIGINT, signal.SIGTERM):
                old_handlers[sig] = signal.signal(sig, self._on_signal)
        self.stage.set_modes(self.model)
        batches = self._batches()
        self._run_started, self._budget_spent = time.time(), False
        target_step = cfg.optim.steps if max_steps is None else min(cfg.optim.steps, self.step + max_steps)
        pbar = tqdm(total=cfg.optim.steps, initial=self.step, disable=self.rank != 0,
                    desc=f"{cfg.stage}", dynamic_ncols=True, file=sys.stderr)
        last: dict = {}
        interrupted = False
        ckpt_path = None
        self._t_last, self._step_last = time.time(), self.step
        try:
            while self.step < target_step:
                if self._should_stop():
                    interrupted = not self._budget_spent
                    break
                last, vis = self._optimizer_step(batches)
                pbar.update(1)
                pbar.set_postfix(loss=f"{last['total']:.4f}", rec=f"{last['rec']:.4f}")
                self._log_step(writer, last, vis, target_step)
                if self.step % cfg.run.ckpt_every == 0 and self.step < target_step:
                    ckpt_path = self.save_checkpoint() or ckpt_path
        except KeyboardInterrupt:
            interrupted = True
        finally:
            pbar.close()
            for sig, h in old_handlers.items():
                signal.signal(sig, h)
        # at exit (end, interruption): always a checkpoint of the last finished step
        if self.step > 0:
            ckpt_path = self.save_checkpoint() or ckpt_path
        self._finish(writer, interrupted)
        return {"step": self.step, "run_dir": self.run_dir, "interrupted": interrupted,
                "last": last, "checkpoint": ckpt_path}

    def _open_writer(self):
        """TensorBoard's writer on rank 0 (None elsewhere, or without tensorboard)."""
        if self.rank != 0:
            return None
        try:
            from torch.utils.tensorboard import SummaryWriter

            return SummaryWriter(str(self.run_dir), purge_step=self.step or None)
        except ImportError:  # tensorboard is a dependency; keep training without it
            _log("tensorboard unavailable: no event files, log.jsonl only")
            return None

    def _optimizer_step(self, batches) -> tuple[dict, tuple]:
        """One optimizer step over ``grad_accum`` micro-batches: ``(mean terms, last images)``."""
        cfg = self.cfg
        self.optimizer.zero_grad(set_to_none=True)
        lr = cfg.lr_at(self.step)  # a function of the step: resumes exactly
        for group in self.optimizer.param_groups:
            group["lr"] = lr * group.get("lr_mul", 1.0)
        sums: dict[str, float] = {}
        vis = ()
        for micro in range(cfg.optim.grad_accum):
            batch = next(batches)
            last_micro = micro == cfg.optim.grad_accum - 1
            sync_ctx = self.ddp.no_sync() if (self.ddp is not None and not last_micro) else contextlib.nullcontext()
            with sync_ctx:
                loss, terms, vis = self._forward_loss(batch)
                if not torch.isfinite(loss):
                    raise RuntimeError(f"loss is {loss.item()} at step {self.step}; lower lr or use fp32")
                self.scaler.scale(loss / cfg.optim.grad_accum).backward()
            self.micro_done += 1
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v) / cfg.optim.grad_accum
        if self.aux and self.distributed:  # not inside DDP: average by hand
            for q in (q for m in self.aux.values() for q in m.parameters()):
                if q.grad is not None:
                    dist.all_reduce(q.grad)
                    q.grad /= self.world
        if cfg.optim.grad_clip > 0:
            self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(self.train_params, cfg.optim.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.step += 1
        return sums, vis

    def _log_step(self, writer, sums: dict, vis: tuple, target_step: int) -> None:
        """``log.jsonl`` and TensorBoard scalars every ``log_every`` steps, image grids every
        ``image_every``."""
        cfg = self.cfg
        if self.step % cfg.run.log_every == 0 or self.step == target_step:
            now = time.time()
            sec = (now - self._t_last) / max(self.step - self._step_last, 1)
            self._t_last, self._step_last = now, self.step
            if self.rank == 0:
                rec = {"step": self.step, **{f"loss/{k}": v for k, v in sums.items()},
                       "lr": self.optimizer.param_groups[0]["lr"], "sec_per_step": sec}
                with open(self.run_dir / "log.jsonl", "a") as fh:
                    fh.write(json.dumps(rec) + "\n")
                if writer is not None:
                    for k, v in rec.items():
                        if k != "step":
                            writer.add_scalar(k, v, self.step)
        if writer is not None and cfg.run.image_every and self.step % cfg.run.image_every == 0:
            writer.add_image("samples", image_grid(*vis, count=cfg.run.image_count), self.step)

    def _finish(self, writer, interrupted: bool) -> None:
        """The model file when training is done, and the closing line."""
        cfg = self.cfg
        done = not interrupted and (self.step >= cfg.optim.steps or self._budget_spent)
        if self.rank == 0 and done:
            save_model_file(self.model, self.run_dir / MODEL_FILE, self.step, cfg.stage)
        if writer is not None:
            writer.flush()
            writer.close()
        if self._budget_spent and not interrupted:
            _log(f"time budget of {cfg.run.max_minutes:g} min spent at step {self.step}; model in "
                 f"{self.run_dir / MODEL_FILE} (continue with --resume {self.run_dir})", self.rank)
        elif interrupted or self.step < cfg.optim.steps:
            _log(f"stopped at step {self.step}; continue with --resume {self.run_dir}", self.rank)
        else:
            _log(f"done: step {self.step}, model in {self.run_dir / MODEL_FILE}", self.rank)

    def close(self) -> None:
        if self.distributed and dist.is_initialized():
            dist.destroy_process_group()


def threading_main() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()
