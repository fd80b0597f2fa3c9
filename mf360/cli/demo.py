"""`mf360 demo`: the whole MaskedFusion360 experiment on the embedded synthetic world."""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import click


@dataclass(frozen=True)
class DemoPlan:
    """Sizes of one demo run (times in docs/benchmarks.md: `FULL` 17 min on 2 cores loaded by other jobs)."""

    sequences: int
    frames: int
    image_size: int
    width: int
    epochs: int
    batch_size: int
    fusion_locality: float


# Many short streets (9 train / val, 1 test), 64 x 256 panoramas, the pixel-aligned `panorama`
# camera mode and the fusion's locality bias: on two CPU cores this is what lets the tiny model
# learn to use the camera within minutes (measurements in docs/benchmarks.md).
FULL = DemoPlan(
    sequences=10,
    frames=22,
    image_size=400,
    width=256,
    epochs=30,
    batch_size=8,
    fusion_locality=1.0,
)
QUICK = DemoPlan(
    sequences=2, frames=12, image_size=350, width=256, epochs=2, batch_size=4, fusion_locality=1.0
)


def _run(stage: str, args: list[str]) -> float:
    """Run one mf360 command in-process (same progress bars and errors as on the command line)."""
    from mf360.cli import main

    click.secho(f"\n== {stage}: mf360 {' '.join(args)}", bold=True)
    start = time.perf_counter()
    main.main(args=args, prog_name="mf360", standalone_mode=False)
    return time.perf_counter() - start


@click.command()
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path, file_okay=False),
    default=None,
    help="Folder for the world, shards, run and PNGs.  [default: demo/, or demo-quick/ with --quick]",
)
@click.option(
    "--quick",
    is_flag=True,
    help="A smaller world and a shorter training (about 30 seconds on 2 cores; for CI).",
)
@click.option(
    "--workers",
    default=os.cpu_count() or 1,
    show_default="all cores",
    help="Processes for synth and convert.",
)
def command(out_dir: Path | None, quick: bool, workers: int) -> None:
    """Synthesise a world, convert it, train the tiny model, evaluate it, and draw the pictures.

    Every stage can be rerun on its own with the command it prints. Rerunning the demo keeps the
    world and the shards when they are complete and trains afresh.

    \b
    Examples:
      mf360 demo                 # minutes on 2 cores (docs/benchmarks.md)
      mf360 demo --quick --out /tmp/demo
    """
    plan = QUICK if quick else FULL
    out_dir = out_dir or Path("demo-quick" if quick else "demo")
    world, shards, run, png = (
        out_dir / "world",
        out_dir / "shards",
        out_dir / "run",
        out_dir / "png",
    )
    times: dict[str, float] = {}
    synth_args = ["synth", str(world), "--sequences", str(plan.sequences), "--frames", str(plan.frames), "--image-size", str(plan.image_size), "--seed", "0", "--workers", str(workers)]  # fmt: skip
    if (world / "synthetic.json").exists():
        synth_args.append("--resume")
    times["synth"] = _run("1/5 synthetic KITTI-360 world", synth_args)
    times["convert"] = _run("2/5 convert to Parquet shards", ["convert", str(world), str(shards), "--width", str(plan.width), "--camera-mode", "panorama", "--workers", str(workers), "--val-fraction", "0.15"])  # fmt: skip
    train_args = ["train", str(shards), "--preset", "tiny", "--epochs", str(plan.epochs), "--batch-size", str(plan.batch_size), "--lr", "2e-3", "--warmup-steps", "20", "--fusion-locality", str(plan.fusion_locality), "--overwrite", "--device", "cpu"]  # fmt: skip
    times["train"] = _run(
        "3/5 train MaskedFusion360 (tiny preset)", [*train_args, "--out", str(run)]
    )
    run_lidar = out_dir / "run-lidar"
    times["train_lidar"] = _run("3/5 train the LiDAR-only model, same settings", [*train_args, "--out", str(run_lidar), "--fusion", "none"])  # fmt: skip
    checkpoint = run / "checkpoint.pt"
    times["evaluate"] = _run("4/5 evaluate: camera, controls, LiDAR-only, baselines", ["evaluate", str(checkpoint), str(shards), "--device", "cpu", "--lidar-only", str(run_lidar)])  # fmt: skip
    start = time.perf_counter()
    _run("5/5 pictures", ["visualize", str(shards), "--out", str(png), "--split", "test", "--count", "2", "--checkpoint", str(checkpoint)])  # fmt: skip
    _run("5/5 pictures", ["visualize", "--metrics", str(run / "metrics.csv"), "--out", str(png)])
    times["visualize"] = time.perf_counter() - start

    click.secho("\n== done", bold=True)
    click.echo("stage times: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()))
    click.echo(f"table (CSV / JSON):  {run / 'eval.csv'}  {run / 'eval.json'}")
    click.echo(f"training curve:      {run / 'metrics.csv'}")
    click.echo(f"pictures:            {png}/  ({len(list(png.glob('*.png')))} PNG files)")
    eval_json = run / "eval.json"
    if eval_json.exists():
        click.echo("\n" + result_table(json.loads(eval_json.read_text())))


def result_table(report: dict) -> str:
    """The demo's table from `eval.json`: masked MS-SSIM and range MAE of every input, mean ± std over mask seeds."""
    results, std = report["results"], report.get("std", {})
    splits = list(results)
    inputs = list(results[splits[0]])
    head = f"| {'metric':<24} | {'input':<18} | " + " | ".join(f"{s:>15}" for s in splits) + " |"
    lines = [head, "|" + "|".join("-" * (w + 2) for w in (24, 18, *(15 for _ in splits))) + "|"]
    for metric, label in (
        ("ms_ssim_masked", "MS-SSIM masked (higher)"),
        ("range_mae_masked_m", "range MAE masked [m]"),
    ):
        for name in inputs:
            cells = []
            for s in splits:
                value = results[s][name].get(metric)
                spread = std.get(s, {}).get(name, {}).get(metric)
                cells.append("n/a" if value is None else f"{value:.4f} ± {spread or 0.0:.4f}")
            lines.append(
                f"| {label:<24} | {name:<18} | " + " | ".join(f"{c:>15}" for c in cells) + " |"
            )
    return "\n".join(lines)
