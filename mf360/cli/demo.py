"""`mf360 demo`: the whole MaskedFusion360 experiment on the embedded synthetic world.

Synthesise a world, convert it, train the fusion model and a LiDAR-only model (`fusion="none"`)
with the same settings, evaluate both with every camera control and no-model baseline over three
mask seeds, draw the pictures, and print one table (mean ± std over mask seeds) with the camera
benefit. Every setting lives in a `DemoPlan` (`FULL`, `QUICK`).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import click

from mf360.cli.options import quiet_option, threads_option
from mf360.finetune.compare import ComparePlan, ProtocolBudget

# The reduced `mf360 finetune-compare` of the demo: linear probe and fine-tuning (layer decay
# 0.75) at 10 % of the labelled train frames, 3 seeds, lr picked on val, scored on the test split;
# 198 CPU s, 300 s wall measured (docs/finetune.md).
FINETUNE_FULL = ComparePlan(
    label_fractions=(0.1,),
    linear=ProtocolBudget(steps=100, batch_size=8, lr_grid=(1e-2, 1e-1), weight_decay=0.0),
    finetune=ProtocolBudget(
        steps=100, batch_size=4, lr_grid=(1e-3, 3e-3), warmup_steps=10, layer_decay=0.75
    ),
)


@dataclass(frozen=True)
class DemoPlan:
    """Every setting of one demo run, in one place; both models train with the same ones.

    Attributes:
        sequences, frames, image_size: the synthetic world (`mf360 synth`).
        width, camera_mode, val_fraction: the shards (`mf360 convert`).
        preset, fusion: the fusion model; the LiDAR-only model is the same preset with
            `fusion="none"`.
        epochs, batch_size, lr, warmup_steps, mask_ratio: training (`mf360 train`), both models.
        train_extra: further `mf360 train` arguments, both models.
        mask_seeds: evaluation mask seeds (`mf360 evaluate --mask-seeds`).
        eval_splits: the splits evaluated (the train split is the largest and the least telling;
            leaving it out keeps the evaluation of 8 inputs x 3 seeds within the budget).
        chamfer: also compute the Chamfer distance in the evaluation (open3d, per frame and input).
        finetune: the segmentation stage (scratch / LiDAR-only / fusion encoder, one budget);
            it runs when the shards hold a `label` column.
    """

    sequences: int
    frames: int
    image_size: int
    width: int
    epochs: int
    batch_size: int
    camera_mode: str = "panorama"
    val_fraction: float = 0.15
    preset: str = "tiny"
    fusion: str = "token"
    lr: float = 2e-3
    warmup_steps: int = 20
    mask_ratio: float = 0.5
    train_extra: tuple[str, ...] = ()
    mask_seeds: tuple[int, ...] = (0, 1, 2)
    eval_splits: tuple[str, ...] = ("val", "test")
    chamfer: bool = True
    finetune: ComparePlan = FINETUNE_FULL

    def synth_args(self, world: Path, workers: int) -> list[str]:
        return ["synth", "--out", str(world), "--num-sequences", str(self.sequences), "--frames", str(self.frames), "--image-size", str(self.image_size), "--seed", "0", "--workers", str(workers)]  # fmt: skip

    def convert_args(self, world: Path, shards: Path, workers: int) -> list[str]:
        return ["convert", str(world), "--out", str(shards), "--width", str(self.width), "--camera-mode", self.camera_mode, "--workers", str(workers), "--val-fraction", str(self.val_fraction), "--store-index"]  # fmt: skip

    def train_args(self, shards: Path, run: Path, fusion: str) -> list[str]:
        return ["train", str(shards), "--out", str(run), "--preset", self.preset, "--fusion", fusion, "--mask-ratio", str(self.mask_ratio), "--epochs", str(self.epochs), "--batch-size", str(self.batch_size), "--lr", str(self.lr), "--warmup-steps", str(self.warmup_steps), "--overwrite", "--device", "cpu", *self.train_extra]  # fmt: skip

    def evaluate_args(self, run: Path, lidar_run: Path, shards: Path) -> list[str]:
        seeds = ",".join(str(s) for s in self.mask_seeds)
        splits = [a for s in self.eval_splits for a in ("--split", s)]
        chamfer = "--chamfer" if self.chamfer else "--no-chamfer"
        return ["evaluate", str(run / "checkpoint.pt"), str(shards), "--lidar-only", str(lidar_run / "checkpoint.pt"), "--mask-seeds", seeds, "--device", "cpu", chamfer, *splits]  # fmt: skip


# Many short streets (9 train / val, 1 test), 64 x 256 panoramas, the pixel-aligned `panorama`
# camera mode and the token fusion's locality bias: on two CPU cores this is what lets the tiny
# model learn to use the camera within minutes (measurements in docs/benchmarks.md).
FULL = DemoPlan(
    sequences=10,
    frames=22,
    image_size=400,
    width=256,
    epochs=30,
    batch_size=8,
    train_extra=("--fusion-locality", "1.0"),
)
# The quick world has no val split; one split and no Chamfer distance (the costliest metric on
# CPU, tested elsewhere) keep the CI smoke run short.
QUICK = DemoPlan(
    sequences=2,
    frames=12,
    image_size=350,
    width=512,
    epochs=2,
    batch_size=4,
    train_extra=("--fusion-locality", "1.0"),
    eval_splits=("test",),
    chamfer=False,
    finetune=ComparePlan(
        label_fractions=(0.1,),
        seeds=(0,),
        linear=ProtocolBudget(steps=2, batch_size=1, lr_grid=(1e-2,), weight_decay=0.0),
        finetune=ProtocolBudget(steps=2, batch_size=1, lr_grid=(3e-3,), layer_decay=0.75),
        val_split=None,
    ),
)

STAGES = 6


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
    help="Folder for the world, shards, runs and PNGs.  [default: demo/, or demo-quick/ with --quick]",
)
@click.option(
    "--quick",
    is_flag=True,
    help="A smaller world and a shorter training (for CI; too short to learn anything).",
)
@click.option(
    "--workers",
    default=os.cpu_count() or 1,
    show_default="all cores",
    help="Processes for synth and convert.",
)
@threads_option()
@quiet_option()
def command(
    out_dir: Path | None, quick: bool, workers: int, threads: int | None, quiet: bool
) -> None:
    """Synthesise a world, convert it, train a fusion and a LiDAR-only model, evaluate, draw.

    Every stage can be rerun on its own with the command it prints. Rerunning the demo keeps the
    world and the shards when they are complete and trains afresh.

    \b
    Examples:
      mf360 demo
      mf360 demo --quick --out /tmp/demo --quiet
    """
    plan = QUICK if quick else FULL
    out_dir = out_dir or Path("demo-quick" if quick else "demo")
    world, shards, run, lidar_run, png = (
        out_dir / "world",
        out_dir / "shards",
        out_dir / "run",
        out_dir / "run-lidar-only",
        out_dir / "png",
    )
    times: dict[str, float] = {}
    # Passed on to every stage that has them.
    thread_args = ["--threads", str(threads)] if threads else []
    quiet_args = ["--quiet"] if quiet else []
    synth_args = plan.synth_args(world, workers)
    if (world / "synthetic.json").exists():
        synth_args.append("--resume")
    n = STAGES
    times["synth"] = _run(f"1/{n} synthetic KITTI-360 world", [*synth_args, *quiet_args])
    times["convert"] = _run(f"2/{n} convert to Parquet shards", [*plan.convert_args(world, shards, workers), *quiet_args])  # fmt: skip
    times["train"] = _run(f"3/{n} train MaskedFusion360 ({plan.preset}, fusion {plan.fusion})", [*plan.train_args(shards, run, plan.fusion), *thread_args, *quiet_args])  # fmt: skip
    times["train_lidar_only"] = _run(f"4/{n} train the LiDAR-only model ({plan.preset}, fusion none, same settings)", [*plan.train_args(shards, lidar_run, "none"), *thread_args, *quiet_args])  # fmt: skip
    times["evaluate"] = _run(f"5/{n} evaluate: camera, controls, LiDAR-only, baselines", [*plan.evaluate_args(run, lidar_run, shards), *thread_args, *quiet_args])  # fmt: skip
    checkpoint = run / "checkpoint.pt"
    start = time.perf_counter()
    _run(f"6/{n} pictures", ["visualize", str(shards), "--out", str(png), "--split", "test", "--count", "2", "--checkpoint", str(checkpoint), *thread_args, *quiet_args])  # fmt: skip
    _run(f"6/{n} pictures", ["visualize", "--metrics", str(run / "metrics.csv"), "--out", str(png), *quiet_args])  # fmt: skip
    times["visualize"] = time.perf_counter() - start
    finetune_table = _finetune_stage(plan, shards, world, run, lidar_run, out_dir / "finetune")
    if finetune_table is not None:
        times["finetune"] = finetune_table[1]

    click.secho("\n== done", bold=True)
    click.echo("stage times: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()))
    click.echo(f"table (CSV / JSON):  {run / 'eval.csv'}  {run / 'eval.json'}")
    click.echo(f"training curves:     {run / 'metrics.csv'}  {lidar_run / 'metrics.csv'}")
    click.echo(f"pictures:            {png}/  ({len(list(png.glob('*.png')))} PNG files)")
    eval_json = run / "eval.json"
    if eval_json.exists():
        click.echo("\n" + result_table(json.loads(eval_json.read_text())))
    if finetune_table is not None:
        click.echo("\nsegmentation after fine-tuning:\n" + finetune_table[0])


def compare_args(
    plan: ComparePlan, shards: Path, out: Path, inits: dict[str, str], root: Path | None
) -> list[str]:
    """The `mf360 finetune-compare` command line of the demo's fine-tuning stage."""
    lin, ft = plan.linear, plan.finetune
    args = ["finetune-compare", str(shards), "--out", str(out)]
    for name, source in inits.items():
        args += ["--init", source if source == "scratch" else f"{name}={source}"]
    args += ["--protocols", ",".join(plan.protocols), "--label-fractions", ",".join(map(str, plan.label_fractions)), "--seeds", ",".join(map(str, plan.seeds)), "--label-seed", str(plan.label_seed), "--preset", plan.preset, "--linear-steps", str(lin.steps), "--linear-batch-size", str(lin.batch_size), "--linear-lrs", ",".join(map(str, lin.lr_grid)), "--finetune-steps", str(ft.steps), "--finetune-batch-size", str(ft.batch_size), "--finetune-lrs", ",".join(map(str, ft.lr_grid)), "--layer-decay", str(ft.layer_decay), "--warmup-steps", str(ft.warmup_steps), "--test-split", plan.test_split, "--threads", str(plan.threads), "--device", "cpu"]  # fmt: skip
    args += ["--val-split", plan.val_split or ""]
    return args + (["--root", str(root)] if root is not None else [])


def _finetune_stage(
    plan: DemoPlan, shards: Path, world: Path, run: Path, lidar_run: Path, out: Path
) -> tuple[str, float] | None:
    """`mf360 finetune-compare` of scratch, the LiDAR-only MAE and MaskedFusion360 (`plan.finetune`).

    Returns the markdown table and the stage's seconds, or None (with a note) when the shards
    hold no `label` column.
    """
    tensors = json.loads((shards / "manifest.json").read_text()).get("tensors", {})
    if "label" not in tensors:
        click.secho(
            "\n== fine-tuning skipped: the shards hold no `label` column (the synthetic world "
            "and `mf360 convert` must write labels for it)",
            bold=True,
        )
        return None
    inits = {"scratch": "scratch", "LiDAR-only MAE": str(lidar_run), "MaskedFusion360": str(run)}
    root = world if "index" in tensors else None
    seconds = _run(
        "fine-tuning: linear probe and fine-tuning from scratch / LiDAR-only MAE / MaskedFusion360",
        [*compare_args(plan.finetune, shards, out, inits, root), "--quiet"],
    )
    return (out / "finetune_compare.md").read_text().rstrip("\n"), seconds


def result_table(report: dict) -> str:
    """The demo's table from `eval.json`: every input and baseline on the two headline metrics
    (mean ± std over mask seeds), then the camera-benefit lines."""
    from mf360.train.eval.report import EvalReport
    from mf360.train.eval.tables import benefit_lines, summary_table

    rep = EvalReport.from_json(report)
    head = (
        f"fusion {rep.fusion!r} ({rep.preset}) vs LiDAR-only, mask seeds "
        f"{', '.join(map(str, rep.seeds))} (mean ± std); metrics over masked valid pixels"
    )
    lines = benefit_lines(rep)
    return "\n".join([head, "", summary_table(rep), "", "camera benefit:", *lines])
