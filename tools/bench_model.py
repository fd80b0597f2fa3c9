"""Benchmark the MaskedFusion360 presets: parameter counts and forward + backward speed.

Usage::

    python tools/bench_model.py                 # every preset counted, tiny @ 8 and paper @ 1 timed
    python tools/bench_model.py --skip-paper    # without the (slow, ~8 GB) paper timing
    python tools/bench_model.py --device cuda --bf16 --compile

Prints markdown tables and the machine it ran on (with its load average: on a shared machine the
median suffers, the best of ``--repeats`` less so). Timings are wall-clock forward + backward
passes (one untimed warm-up) on random inputs with 10 % empty pixels.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch

from mf360.model import PRESETS, build_model, count_parameters, get_config


def machine_info(device: str) -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    info = (
        f"python {platform.python_version()}, torch {torch.__version__}, {cpu}, "
        f"{os.cpu_count()} logical CPUs, torch threads {torch.get_num_threads()}, "
        f"load average {os.getloadavg()[0]:.1f} at start"
    )
    if device.startswith("cuda"):
        info += f", GPU {torch.cuda.get_device_name(device)}"
    return info


def time_step(
    preset: str, batch: int, device: str, repeats: int, bf16: bool, compile_model: bool
) -> tuple[float, float]:
    """Median and fastest seconds of one forward + backward."""
    torch.manual_seed(0)
    cfg = get_config(preset)
    model = build_model(cfg).to(device).train()
    step = torch.compile(model) if compile_model else model
    g = torch.Generator().manual_seed(0)
    lidar = torch.randn(batch, cfg.lidar_channels, *cfg.lidar_size, generator=g).to(device)
    valid = (torch.rand(batch, 1, *cfg.lidar_size, generator=g) > 0.1).to(device)
    camera = torch.randn(batch, cfg.camera_channels, *cfg.camera_size, generator=g).to(device)
    device_type = "cuda" if device.startswith("cuda") else "cpu"

    def once() -> float:
        if device_type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=bf16):
            out = step(lidar, valid, camera)
        out.loss.backward()
        model.zero_grad(set_to_none=True)
        if device_type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter() - start

    once()  # warm-up (and compilation)
    seconds = [once() for _ in range(repeats)]
    return statistics.median(seconds), min(seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--bf16", action="store_true", help="torch.autocast(bfloat16)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the model")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--skip-paper", action="store_true", help="do not time the paper preset")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    print(f"machine: {machine_info(args.device)}\n")
    print("| preset | encoder (LiDAR / camera) | fusion | decoder | parameters |")
    print("| --- | --- | --- | --- | ---: |")
    for name, cfg in PRESETS.items():
        enc = f"{cfg.encoder_dim} x {cfg.encoder_depth} / {cfg.camera_dim} x {cfg.camera_depth}"
        fus = f"{cfg.fusion} {cfg.fusion_dim} x {cfg.fusion_depth}"
        dec = f"{cfg.decoder_dim} x {cfg.decoder_depth}"
        print(f"| {name} | {enc} | {fus} | {dec} | {count_parameters(cfg) / 1e6:.2f} M |")

    runs = [("tiny", 8)] + ([] if args.skip_paper else [("paper", 1)])
    flags = ", ".join(f for f, on in (("bf16", args.bf16), ("compiled", args.compile)) if on)
    print(
        f"\nforward + backward on {args.device}{f' ({flags})' if flags else ''}, "
        f"{args.repeats} repeats:\n"
    )
    print("| preset | batch | s / step (median) | samples / s (median) | samples / s (best) |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for preset, batch in runs:
        median, best = time_step(preset, batch, args.device, args.repeats, args.bf16, args.compile)
        print(
            f"| {preset} | {batch} | {median:.3f} | {batch / median:.3g} | {batch / best:.3g} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
