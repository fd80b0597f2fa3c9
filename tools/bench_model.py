"""Benchmark the MaskedFusion360 presets: parameter counts and forward + backward speed.

Usage::

    python tools/bench_model.py                 # every preset counted; tiny @ 8, small @ 2 timed
    python tools/bench_model.py --paper         # also the (slow on a CPU) paper preset @ 1
    python tools/bench_model.py --device cuda --dtype bf16 --paper --threads 1   # on a GPU

Prints markdown tables and the machine it ran on with its load average at both ends. Forward +
backward passes (one untimed warm-up) on random inputs with 10 % empty pixels, each torch thread
count, and a matrix product of the same dtype on the same device (1024^3 float32 on a CPU,
8192^3 on a GPU: the device's measured matrix-product rate) interleaved round by round; achieved
FLOP/s from torch.utils.flop_counter plus attention counted analytically (`step_flops`), against
that measured rate and, on a GPU, against the vendor's dense peak for the dtype (`--peak-tflops`,
or looked up by device name in `GPU_PEAK_TFLOPS`).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench

from mf360.model import PRESETS, build_model, count_parameters, get_config


def machine_info(device: str) -> str:
    info = f"{_bench.machine()}, torch {torch.__version__}; {_bench.load()} at start"
    if device.startswith("cuda"):
        info += f", GPU {torch.cuda.get_device_name(device)}"
    else:
        info += "; no GPU used"
    return info


# Vendor dense (no sparsity) tensor-core peaks, TFLOP/s, by a substring of the device name.
GPU_PEAK_TFLOPS = {
    "bf16": {"H100 SXM": 989.0, "H100 PCIe": 756.0, "H100": 989.0, "H200": 989.0, "A100": 312.0},
    "fp32": {"H100 SXM": 67.0, "H100 PCIe": 51.0, "H100": 67.0, "H200": 67.0, "A100": 19.5},
}


def gpu_peak_tflops(device: str, dtype: str) -> float | None:
    """The vendor's dense peak of this GPU for `dtype`, or None when the name is not listed."""
    name = torch.cuda.get_device_name(device)
    for key, peak in GPU_PEAK_TFLOPS[dtype].items():
        if key in name:
            return peak
    return None


def make_step(preset: str, batch: int, device: str, bf16: bool, compile_model: bool):
    """A function running one forward + backward of `preset` on random inputs (10 % empty pixels)."""
    torch.manual_seed(0)
    cfg = get_config(preset)
    model = build_model(cfg).to(device).train()
    step = torch.compile(model) if compile_model else model
    g = torch.Generator().manual_seed(0)
    lidar = torch.randn(batch, cfg.lidar_channels, *cfg.lidar_size, generator=g).to(device)
    valid = (torch.rand(batch, 1, *cfg.lidar_size, generator=g) > 0.1).to(device)
    camera = torch.randn(batch, cfg.camera_channels, *cfg.camera_size, generator=g).to(device)
    device_type = "cuda" if device.startswith("cuda") else "cpu"

    def once() -> None:
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=bf16):
            out = step(lidar, valid, camera)
        out.loss.backward()
        model.zero_grad(set_to_none=True)
        if device_type == "cuda":
            torch.cuda.synchronize(device)

    once()  # warm-up (and compilation)
    return once


def step_flops(once) -> tuple[float, float]:
    """(FLOPs of one step as torch.utils.flop_counter counts them, attention FLOPs it missed).

    CPU SDPA kernels are not in the flop counter's registry; every
    `F.scaled_dot_product_attention` call is therefore also counted analytically, 4 N h Lq Lk d
    forward (Q K^T and P V) and 8 N h Lq Lk d backward (dV, dP, dQ, dK), and added when the counter
    saw no attention op.
    """
    from torch.nn import functional
    from torch.utils.flop_counter import FlopCounterMode

    sdpa = functional.scaled_dot_product_attention
    attention = 0.0

    def counting(q, k, v, *args, **kwargs):
        nonlocal attention
        *lead, lq, d = q.shape
        attention += 12.0 * math.prod(lead) * lq * k.shape[-2] * d
        return sdpa(q, k, v, *args, **kwargs)

    functional.scaled_dot_product_attention = counting
    try:
        with FlopCounterMode(display=False) as counter:
            once()
    finally:
        functional.scaled_dot_product_attention = sdpa
    counted_attention = any(
        "attention" in str(op) for ops in counter.get_flop_counts().values() for op in ops
    )
    return float(counter.get_total_flops()), 0.0 if counted_attention else attention


def sgemm(n: int = 1024, device: str = "cpu", dtype: torch.dtype = torch.float32):
    """One n x n x n matrix product of `dtype` on `device` (2 n^3 FLOPs), synchronised."""
    a = torch.randn(n, n, device=device).to(dtype)
    b = torch.randn(n, n, device=device).to(dtype)
    out = torch.empty(n, n, device=device, dtype=dtype)
    cuda = device.startswith("cuda")

    def once() -> None:
        torch.mm(a, b, out=out)
        if cuda:
            torch.cuda.synchronize(device)

    once()
    return once, 2.0 * n**3


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds")
    parser.add_argument(
        "--dtype", choices=("fp32", "bf16"), default="fp32", help="bf16: torch.autocast(bfloat16)"
    )
    parser.add_argument("--bf16", action="store_true", help="the same as --dtype bf16")
    parser.add_argument(
        "--peak-tflops", type=float, default=None, help="the GPU's dense peak for --dtype"
    )
    parser.add_argument("--compile", action="store_true", help="torch.compile the model")
    parser.add_argument(
        "--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to compare"
    )
    parser.add_argument(
        "--paper", action="store_true", help="also time the paper preset at batch 1"
    )
    args = parser.parse_args()
    args.bf16 = args.bf16 or args.dtype == "bf16"
    dtype = "bf16" if args.bf16 else "fp32"
    cuda = args.device.startswith("cuda")
    if cuda and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device is available")

    print(f"machine: {machine_info(args.device)}\n")
    print("| preset | encoder (LiDAR / camera) | fusion | decoder | parameters |")
    print("| --- | --- | --- | --- | ---: |")
    for name, cfg in PRESETS.items():
        enc = f"{cfg.encoder_dim} x {cfg.encoder_depth} / {cfg.camera_dim} x {cfg.camera_depth}"
        fus = f"{cfg.fusion} {cfg.fusion_dim} x {cfg.fusion_depth}"
        dec = f"{cfg.decoder_dim} x {cfg.decoder_depth}"
        print(f"| {name} | {enc} | {fus} | {dec} | {count_parameters(cfg) / 1e6:.2f} M |")

    runs = [("tiny", 8), ("small", 2)] + ([("paper", 1)] if args.paper else [])
    steps, flops = {}, {}
    for preset, batch in runs:
        steps[preset] = make_step(preset, batch, args.device, args.bf16, args.compile)
        counted, attention = step_flops(steps[preset])
        flops[preset] = (counted, attention)
    mm, mm_flops = (
        sgemm(8192, args.device, torch.bfloat16 if args.bf16 else torch.float32)
        if cuda
        else sgemm()
    )
    mm_name = f"{'bf16' if args.bf16 and cuda else 'sgemm'} {8192 if cuda else 1024}^3"
    peak = (args.peak_tflops or gpu_peak_tflops(args.device, dtype)) if cuda else None
    fns = {}
    for threads in args.threads:
        for name, fn in [("matmul", mm)] + [(p, steps[p]) for p, _ in runs]:

            def run(fn=fn, threads=threads) -> None:
                torch.set_num_threads(threads)
                fn()

            fns[(name, threads)] = run
    results = _bench.interleave(fns, args.rounds)
    flags = ", ".join(f for f, on in (("bf16", args.bf16), ("compiled", args.compile)) if on)
    print(
        f"\nforward + backward on {args.device}{f' ({flags})' if flags else ''}; every round runs "
        f"each (thing, threads) once in turn; {args.rounds} rounds; median (min - max); "
        f"{_bench.load()} at the end\n"
    )
    if cuda:
        # On a GPU the wall rate is the figure (CPU time is the host's); against the measured
        # matrix product and against the vendor's peak.
        print(
            "| preset | batch | s / step | samples / s | GFLOP / step (of which attention, "
            f"analytic) | TFLOP/s | of the measured {mm_name} | of the {dtype} peak "
            f"({peak if peak else 'unknown'} TFLOP/s) |"
        )
        print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        gemm = results[("matmul", args.threads[0])]
        gemm_rate = [mm_flops / t / 1e12 for t in gemm.wall]
        print(
            f"| {mm_name} | | {_bench.spread(gemm.wall, fmt='.4f')} | | {mm_flops / 1e9:.0f} "
            f"| {_bench.spread(gemm_rate, fmt='.0f')} | 100 % "
            f"| {_bench.spread(gemm_rate, 100 / peak, '.0f') + ' %' if peak else '-'} |"
        )
        for preset, batch in runs:
            r = results[(preset, args.threads[0])]
            total = sum(flops[preset])
            rate = [total / t / 1e12 for t in r.wall]
            print(
                f"| {preset} | {batch} | {_bench.spread(r.wall, fmt='.3f')} "
                f"| {_bench.spread([batch / t for t in r.wall], fmt='.1f')} "
                f"| {total / 1e9:.1f} ({flops[preset][1] / 1e9:.1f}) | {_bench.spread(rate, fmt='.1f')} "
                f"| {_bench.spread(_bench.ratios(rate, gemm_rate), 100, '.0f')} % "
                f"| {_bench.spread(rate, 100 / peak, '.0f') + ' %' if peak else '-'} |"
            )
        print(f"\n{_bench.footer()}")
        return
    print(
        "| preset | batch | threads | s / step | CPU s / step | samples / s | GFLOP / step "
        "(of which attention, analytic) | GFLOP/s (wall) | GFLOP per CPU-s | of sgemm's per CPU-s |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for threads in args.threads:
        # Rates per CPU-second do not move with the load of a shared machine; wall rates do.
        gemm = results[("matmul", threads)]
        gemm_cpu_rate = [mm_flops / t / 1e9 for t in gemm.cpu]
        print(
            f"| sgemm 1024^3 | | {threads} | {_bench.spread(gemm.wall, fmt='.4f')} | "
            f"{_bench.spread(gemm.cpu, fmt='.4f')} | | {mm_flops / 1e9:.2f} "
            f"| {_bench.spread([mm_flops / t / 1e9 for t in gemm.wall], fmt='.1f')} "
            f"| {_bench.spread(gemm_cpu_rate, fmt='.1f')} | 100 % |"
        )
        for preset, batch in runs:
            r = results[(preset, threads)]
            counted, attention = flops[preset]
            total = counted + attention
            cpu_rate = [total / t / 1e9 for t in r.cpu]
            share = _bench.ratios(cpu_rate, gemm_cpu_rate)
            print(
                f"| {preset} | {batch} | {threads} | {_bench.spread(r.wall, fmt='.3f')} "
                f"| {_bench.spread(r.cpu, fmt='.3f')} "
                f"| {_bench.spread([batch / t for t in r.wall], fmt='.2f')} "
                f"| {total / 1e9:.1f} ({attention / 1e9:.1f}) "
                f"| {_bench.spread([total / t / 1e9 for t in r.wall], fmt='.1f')} "
                f"| {_bench.spread(cpu_rate, fmt='.1f')} | {_bench.spread(share, 100, '.0f')} % |",
                flush=True,
            )
    if len(args.threads) == 2:
        a, b = args.threads
        for preset, _ in runs:
            speed = _bench.ratios(results[(preset, a)].wall, results[(preset, b)].wall)
            cpu = _bench.ratios(results[(preset, b)].cpu, results[(preset, a)].cpu)
            print(
                f"\n{preset}: {b} threads vs {a}: {_bench.spread(speed)}x the speed (wall, per "
                f"round), {_bench.spread(cpu)}x the CPU seconds per step"
            )
    print(f"\n{_bench.footer()}")


if __name__ == "__main__":
    main()
