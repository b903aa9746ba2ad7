"""Speed of the RGBD animation network: parameters, GFLOPs per frame, frames/s.

For each config it prints

* parameters (total and per group);
* GFLOPs per frame, counted with ``torch.utils.flop_counter.FlopCounterMode`` (convolutions and
  matrix products; elementwise ops and ``grid_sample`` are not counted) for the training forward
  (``RGBDAnimator.forward``: encode source + driving, generator) and for inference
  (``Animator.animate``: source encoded once, per driving frame the encoder, the generator and the
  dense flow generator);
* frames/s of ``Animator.animate`` (no grad) and of a training step (forward, ``L1(rgbd) + L1(warped)``,
  backward, Adam step), per frame of the batch.

Usage::

    python benchmarks/bench_network.py                        # all presets, CPU (+ CUDA if present)
    python benchmarks/bench_network.py --configs tiny-64 small-128 --devices cpu --threads 2
    python benchmarks/bench_network.py --configs paper-256 --devices cuda --amp bf16 --batch 16

Figures, not asserts: nothing here fails on a slow machine.
"""

from __future__ import annotations

import argparse
import contextlib
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from vfa.animation import Animator, ModelConfig, RGBDAnimator

DEFAULT_BATCH = {"cpu": {"tiny-64": 8, "small-128": 4, "paper-256": 1}, "cuda": {"tiny-64": 64, "small-128": 32, "paper-256": 8}}


def count_gflops(fn) -> float:
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops() / 1e9


def frames(b: int, size: int, device, seed: int) -> torch.Tensor:
    g = torch.Generator(device="cpu").manual_seed(seed)
    return (torch.rand(b, 4, size, size, generator=g) * 2 - 1).to(device)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device, iters: int, warmup: int) -> float:
    """Median seconds per call."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def bench(name: str, device: torch.device, batch: int, iters: int, warmup: int, amp: str | None,
          channels_last: bool) -> dict:
    cfg = ModelConfig.preset(name)
    torch.manual_seed(0)
    model = RGBDAnimator(cfg).to(device)
    if channels_last:  # 4-D weights only (modulated conv weights are 5-D, styles 2-D)
        for prm in model.parameters():
            if prm.ndim == 4:
                prm.data = prm.data.contiguous(memory_format=torch.channels_last)
    counts = model.num_parameters()
    src1, drv1 = frames(1, cfg.size, "cpu", 1), frames(1, cfg.size, "cpu", 2)
    cpu_model = model if device.type == "cpu" else RGBDAnimator(cfg)
    # counted with autograd on: FlopCounterMode's module tracker fails under no_grad (torch 2.13)
    gf_train_fwd = count_gflops(lambda: cpu_model(src1, drv1))
    with torch.no_grad():
        z_s, feats, _ = cpu_model.encode(src1)

        def infer_one():
            _, _, a_d = cpu_model.encode(drv1)
            out = cpu_model.decode(src1, feats, cpu_model.compose_latent(z_s, a_d, source_reading=cpu_model.source_reading(src1)))
            cpu_model.flow_generator(out["source"], out["flow_logits"], out["latent"])

        gf_infer = count_gflops(infer_one)
    del cpu_model
    ctx = (lambda: torch.autocast(device.type, dtype=torch.bfloat16)) if amp == "bf16" else contextlib.nullcontext
    src, drv = frames(1, cfg.size, device, 3), frames(batch, cfg.size, device, 4)
    if channels_last:
        src, drv = src.contiguous(memory_format=torch.channels_last), drv.contiguous(memory_format=torch.channels_last)
    animator = Animator(model, batch_size=batch)

    def infer():
        with ctx():
            animator.animate(src, drv)

    t_inf = timed(infer, device, iters, warmup)
    model.train()
    opt = torch.optim.Adam(model.animation_parameters(), lr=1e-4)
    src_b = src.expand(batch, -1, -1, -1)

    def step():
        with ctx():
            out = model(src_b, drv)
            loss = (out["rgbd"].float() - drv).abs().mean() + (out["warped"].float() - drv).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    t_train = timed(step, device, iters, warmup)
    return {
        "config": name,
        "device": str(device) + (f" {torch.cuda.get_device_name(device)}" if device.type == "cuda" else
                                 f" ({torch.get_num_threads()} threads)"),
        "amp": amp or "fp32",
        "batch": batch,
        "params_M": counts["total"] / 1e6,
        "params_groups_M": {k: round(v / 1e6, 3) for k, v in counts.items() if k != "total"},
        "gflops_train_fwd": gf_train_fwd,
        "gflops_infer": gf_infer,
        "fps_infer": batch / t_inf,
        "fps_train": batch / t_train,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--configs", nargs="+", default=["tiny-64", "small-128", "paper-256"])
    ap.add_argument("--devices", nargs="+", default=None, help="cpu, cuda (default: cpu, and cuda if available)")
    ap.add_argument("--batch", type=int, default=None, help="frames per batch (default per config and device)")
    ap.add_argument("--iters", type=int, default=5, help="timed iterations (median reported)")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="CPU threads (torch.set_num_threads)")
    ap.add_argument("--amp", choices=["bf16"], default=None, help="bf16 autocast")
    ap.add_argument("--channels-last", action="store_true", help="channels_last memory format")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    print(f"torch {torch.__version__}")
    header = f"{'config':<10} {'device':<28} {'amp':<5} {'B':>3} {'params(M)':>10} {'GF/frame fwd':>13} " \
             f"{'GF/frame inf':>13} {'inf fps':>9} {'train fps':>10}"
    print(header)
    for dev in devices:
        device = torch.device(dev)
        for name in args.configs:
            batch = args.batch or DEFAULT_BATCH[device.type][name]
            r = bench(name, device, batch, args.iters, args.warmup, args.amp, args.channels_last)
            print(f"{r['config']:<10} {r['device']:<28} {r['amp']:<5} {r['batch']:>3} {r['params_M']:>10.2f} "
                  f"{r['gflops_train_fwd']:>13.2f} {r['gflops_infer']:>13.2f} {r['fps_infer']:>9.2f} "
                  f"{r['fps_train']:>10.2f}", flush=True)
            print(f"           groups (M): {r['params_groups_M']}", flush=True)


if __name__ == "__main__":
    main()
