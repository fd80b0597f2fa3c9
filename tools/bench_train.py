"""Training throughput of a preset on CPU (default: tiny, 2 threads, 64 x 1024), and whether it waits for data.

Three measurements in one run, on shards made from the real KITTI-360 scan and fish-eye image
(see tools/bench_loader.py):

- step only: forward + backward + AdamW on one batch already in memory (the ceiling);
- `mf360.train.train` with the loader in the training process (`--num-workers 0`);
- `mf360.train.train` with one DataLoader worker (`--num-workers 1`, the default).

Samples/s exclude the first `--warmup` steps; "waiting" is the share of time the loop spent
blocked on the loader. A training loop cannot be interleaved step by step with another, so the
three runs are interleaved run by run: every round runs each once, in turn (`--rounds`), and the
ratios to the step-only ceiling are taken per round. CPU seconds are those of the whole process
tree (DataLoader workers included) per sample, and the peak RSS is the tree's, both sampled from
/proc every 20 ms (`_bench.TreeSampler`); the load average is printed at both ends.

    python tools/bench_train.py [--preset tiny] [--threads 2] [--batch-size 8] [--steps 16] [--rounds 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402


def step_only(root: Path, preset: str, batch_size: int, steps: int, warmup: int) -> float:
    """Samples/s of forward + backward + AdamW on one batch in memory (median step time)."""
    import torch

    from mf360.model import build_model
    from mf360.shards.dataset import ShardDataset
    from mf360.shards.normalize import NormStats, normalize_camera, normalize_lidar

    ds = ShardDataset(root, "train", batch_size, shuffle=False)
    stats = NormStats.from_manifest(ds.manifest)
    batch = next(iter(ds))
    lidar, valid = normalize_lidar(batch["lidar"], stats)
    camera = normalize_camera(batch["camera"], batch["camera_valid"], stats)
    torch.manual_seed(0)
    model = build_model(
        preset, lidar_size=tuple(lidar.shape[-2:]), camera_size=tuple(camera.shape[-2:])
    )
    opt = torch.optim.AdamW(model.param_groups(0.05), lr=1e-4)
    times = []
    for _ in range(warmup + steps):
        t0 = time.perf_counter()
        out = model(lidar, valid, camera)
        opt.zero_grad(set_to_none=True)
        out.loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return batch_size / statistics.median(times[warmup:])


def loop(
    root: Path, out: Path, preset: str, batch_size: int, steps: int, warmup: int, workers: int
) -> tuple[float, float]:
    from mf360.train.config import TrainConfig
    from mf360.train.loop import StepLog, TrainHooks, train

    class Timer(TrainHooks):
        """Per-report throughput after the warm-up."""

        def __init__(self) -> None:
            self.rates: list[float] = []
            self.waits: list[float] = []

        def on_step(self, log: StepLog) -> None:
            if log.step > warmup:
                self.rates.append(log.samples_per_s)
                self.waits.append(log.data_wait_frac)

    timer = Timer()
    # The loop's own figures: samples/s per reported step, mean share of time waiting for data.
    config = TrainConfig(
        shards_dir=str(root), out_dir=str(out), preset=preset, epochs=100, max_steps=warmup + steps,
        batch_size=batch_size, device="cpu", num_workers=workers, val_split=None, log_every=1, overwrite=True,
    )  # fmt: skip
    train(config, hooks=timer)
    return statistics.median(timer.rates), statistics.mean(timer.waits)


def measured(fn, samples: int) -> tuple[object, float, float]:
    """(fn's result, tree CPU seconds per sample, peak tree RSS MB) of one run of `fn`."""
    with _bench.TreeSampler() as tree:
        result = fn()
    return result, tree.cpu_s / samples, tree.peak_rss_mb


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--steps", type=int, default=16, help="timed steps per measurement")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--rounds", type=int, default=2, help="rounds of the three runs")
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    import bench_loader
    import torch

    torch.set_num_threads(args.threads)
    print(f"machine: {_bench.machine()}, torch {torch.__version__}; {_bench.load()} at start")
    rng = np.random.default_rng(0)
    scan, image = bench_loader.source_scan_and_image(rng)
    samples = args.batch_size * (args.warmup + args.steps)
    names = (
        "step only (batch in memory)",
        "train loop, loader in process",
        "train loop, 1 loader worker",
    )
    rate = {n: [] for n in names}
    cpu = {n: [] for n in names}
    rss = {n: [] for n in names}
    wait = {n: [] for n in names[1:]}
    with tempfile.TemporaryDirectory(prefix="mf360-bench-train-") as tmp:
        root = Path(tmp) / "shards"
        bench_loader.make_shards(
            root, [bench_loader.rotated(scan, rng) for _ in range(args.frames)], image, rng
        )
        for k in range(args.rounds):
            runs = {
                names[0]: lambda: (
                    step_only(root, args.preset, args.batch_size, args.steps, args.warmup),
                    None,
                ),
                names[1]: lambda k=k: loop(
                    root, Path(tmp) / f"run0-{k}", args.preset, args.batch_size, args.steps,
                    args.warmup, 0,
                ),
                names[2]: lambda k=k: loop(
                    root, Path(tmp) / f"run1-{k}", args.preset, args.batch_size, args.steps,
                    args.warmup, 1,
                ),
            }  # fmt: skip
            for name, fn in runs.items():
                (r, w), c, m = measured(fn, samples)
                rate[name].append(r)
                cpu[name].append(c)
                rss[name].append(m)
                if w is not None:
                    wait[name].append(100 * w)
    print(
        f"\nTraining, preset {args.preset}, batch {args.batch_size}, 64 x 1024, CPU with "
        f"{args.threads} torch threads; {args.rounds} rounds of the three runs in turn; "
        f"median (min - max); {_bench.load()} at the end\n"
    )
    print(
        "| run | samples/s | vs step only (per round) | tree CPU s / sample (whole run) | waiting for data % "
        "| peak tree RSS MB |"
    )
    print("|---|---:|---:|---:|---:|---:|")
    ceiling = rate[names[0]]
    for name in names:
        waiting = _bench.spread(wait[name], fmt=".1f") if name in wait else "-"
        print(
            f"| {name} | {_bench.spread(rate[name])} | {_bench.spread(_bench.ratios(rate[name], ceiling))}x "
            f"| {_bench.spread(cpu[name], fmt='.3f')} | {waiting} | {_bench.spread(rss[name], fmt='.0f')} |"
        )
    print(f"\n{_bench.footer()}")


if __name__ == "__main__":
    main()
