"""`mf360 demo`: the street-split experiment of issue 20 on the embedded synthetic world.

Synthesise a world of whole streets, convert it with train, val and test on different streets,
train a fusion model and a LiDAR-only model (`fusion="none"`) with the same settings for each
training seed, evaluate every pair with every camera control and no-model baseline on the same
masks, combine the seeds (mean ± std over training seeds, `mf360.train.experiment`), draw the
pictures (fusion vs LiDAR-only vs interpolation, training curves), fine-tune a segmentation head
briefly, and print one table. Every setting lives in an `ExperimentPlan` (`FULL`, `QUICK`).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import click

from mf360.cli.options import quiet_option, threads_option
from mf360.finetune.compare import ComparePlan, ProtocolBudget
from mf360.train.experiment import ExperimentPlan, Variant

# The model of the experiment (chosen on val, tools/ablate.py, docs/benchmarks.md): the decoder
# corrects the row interpolation of the visible pixels, trained with L1, with a pixel head that a
# pixel-aligned camera guides. The LiDAR-only model gets the same options.
MODEL = Variant(
    "runs",
    (
        "--decoder-base",
        "interp",
        "--loss",
        "l1",
        "--pixel-head-depth",
        "3",
        "--pixel-head-width",
        "16",
    ),
    "interp_l1_pixel",
)
# 11 streets x 22 frames (5 train, 2 val, 4 test), 64 x 256 panoramas, the pixel-aligned
# `panorama` camera mode and the token fusion's locality bias; 3 training seeds of 8 epochs
# (104 steps of 8 frames) per model, validated on 16 val frames per epoch (the curves).
FULL = ExperimentPlan(train_extra=("--fusion-locality", "1.0", "--val-max-batches", "2"), epochs=8)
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
# One street per split, 6 frames each, one training seed, 2 epochs: a smoke run (CI).
QUICK = ExperimentPlan(
    sequences=3,
    test_sequences=1,
    frames=6,
    image_size=350,
    train_streets=(0,),
    val_streets=(2,),
    test_streets=(8,),
    epochs=2,
    batch_size=2,
    train_extra=("--fusion-locality", "1.0"),
    training_seeds=(0,),
    eval_splits=("test",),
)
FINETUNE_QUICK = ComparePlan(
    label_fractions=(0.1,),
    seeds=(0,),
    linear=ProtocolBudget(steps=2, batch_size=1, lr_grid=(1e-2,), weight_decay=0.0),
    finetune=ProtocolBudget(steps=2, batch_size=1, lr_grid=(3e-3,), layer_decay=0.75),
    val_split=None,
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
    help="A smaller world, one training seed and a short training (for CI; too short to learn anything).",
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
    """Synthesise streets, split them, train fusion and LiDAR-only models per seed, evaluate, draw.

    Every stage can be rerun on its own with the command it prints. Rerunning the demo keeps the
    world and the shards when they are complete and trains afresh. `python tools/ablate.py`
    runs the same protocol for the variants of docs/benchmarks.md.

    \b
    Examples:
      mf360 demo
      mf360 demo --quick --out /tmp/demo --quiet
    """
    import dataclasses

    from mf360.train.experiment import result_table, run_variant

    plan = dataclasses.replace(QUICK if quick else FULL, threads=threads, quiet=quiet)
    out_dir = out_dir or Path("demo-quick" if quick else "demo")
    shards, png = out_dir / "shards", out_dir / "png"
    times: dict[str, float] = {}
    n = STAGES
    data_titles = {
        "synth": f"1/{n} synthetic KITTI-360 world, one street per sequence",
        "convert": f"2/{n} convert to Parquet shards, split by street",
    }

    def data_stage(title: str, args: list[str]) -> float:
        times[args[0]] = _run(data_titles[args[0]], args)
        return times[args[0]]

    from mf360.train.experiment import prepare_data

    prepare_data(plan, out_dir, data_stage, workers)
    start = time.perf_counter()

    def model_stage(title: str, args: list[str]) -> float:
        return _run(f"{3 if args[0] == 'train' else 4}/{n} {title}", args)

    report = run_variant(plan, MODEL, shards, out_dir, model_stage)
    times["train + evaluate"] = time.perf_counter() - start
    (out_dir / "eval.json").write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    start = time.perf_counter()
    click.secho(f"\n== 5/{n} pictures: fusion vs LiDAR-only vs interpolation, training curves", bold=True)  # fmt: skip
    fusion0, lidar0, _ = _seed_dirs(out_dir, plan)
    written = draw_pictures(shards, png, fusion0, lidar0, report, 2, plan.val_frames_note)
    _run(f"5/{n} pictures", ["visualize", str(shards), "--out", str(png), "--split", "test", "--count", "1", *(["--quiet"] if quiet else [])])  # fmt: skip
    times["pictures"] = time.perf_counter() - start
    finetune = FINETUNE_QUICK if quick else FINETUNE_FULL
    finetune_table = _finetune_stage(finetune, shards, out_dir / "world", fusion0, lidar0, out_dir / "finetune")  # fmt: skip
    if finetune_table is not None:
        times["finetune"] = finetune_table[1]

    click.secho("\n== done", bold=True)
    click.echo("stage times: " + ", ".join(f"{k} {v:.0f} s" for k, v in times.items()))
    click.echo(f"table (JSON, over training seeds): {out_dir / 'eval.json'}")
    click.echo(f"per training seed:   {out_dir / MODEL.name}/seed-*/{{fusion,lidar-only,eval}}/")
    click.echo(f"pictures:            {png}/  ({len(list(png.glob('*.png')))} PNG files: {', '.join(p.name for p in written)}, ...)")  # fmt: skip
    click.echo("\n" + result_table(report))
    if finetune_table is not None:
        click.echo("\nsegmentation after fine-tuning:\n" + finetune_table[0])


def _seed_dirs(out_dir: Path, plan: ExperimentPlan) -> tuple[Path, Path, Path]:
    from mf360.train.experiment import seed_dirs

    return seed_dirs(out_dir, MODEL, plan.training_seeds[0])


def draw_pictures(
    shards: Path,
    png: Path,
    fusion_dir: Path,
    lidar_dir: Path,
    report: dict,
    count: int,
    val_note: str = "",
) -> list[Path]:
    """Both models of one training seed (their RUN_DIRs) on `count` test frames (mask seed 0),
    and their training curves beside the paper's; returns the PNGs written."""
    from mf360._io import write_png
    from mf360.cli.visualize_metrics import read_metrics_csv
    from mf360.shards.manifest import load_manifest, split_rows
    from mf360.shards.normalize import NormStats
    from mf360.train.eval.evaluate import load_model
    from mf360.viz.compare import compare_frames, comparison_curves, comparison_figure
    from mf360.viz.frames import read_frames, spread_indices

    fusion, state = load_model(fusion_dir / "checkpoint.pt", "cpu")
    lidar_only, _ = load_model(lidar_dir / "checkpoint.pt", "cpu")
    stats = NormStats.from_dict(state["stats"])
    manifest = load_manifest(shards)
    split = "test"
    frames = read_frames(shards, manifest, split, spread_indices(split_rows(shards, manifest, split), count))  # fmt: skip
    models = {"fusion (own camera)": fusion, "LiDAR-only": lidar_only}
    written = []
    note = f"both models: {fusion_dir}, {lidar_dir}; mask seed 0, as mf360 evaluate scores it"
    for frame, comp in zip(frames, compare_frames(models, stats, frames, seed=0), strict=True):
        path = png / f"{frame.stem}_compare_range_m.png"
        write_png(path, comparison_figure(frame, comp, note=note).image)
        written.append(path)
    interp = report["results"].get("val", {}).get("interp_baseline", {}).get("range_mae_masked_m")
    runs = {
        "fusion": read_metrics_csv(fusion_dir / "metrics.csv"),
        "LiDAR-only": read_metrics_csv(lidar_dir / "metrics.csv"),
    }
    title = f"{fusion_dir.parent}" + (f" (validation: {val_note})" if val_note else "")
    path = png / "training_curves.png"
    write_png(path, comparison_curves(runs, ["fusion"], interp, title=title))
    written.append(path)
    return written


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
    plan: ComparePlan, shards: Path, world: Path, run: Path, lidar_run: Path, out: Path
) -> tuple[str, float] | None:
    """`mf360 finetune-compare` of scratch, the LiDAR-only MAE and MaskedFusion360 (`plan`).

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
        f"6/{STAGES} fine-tuning: linear probe and fine-tuning from scratch / LiDAR-only MAE / MaskedFusion360",
        [*compare_args(plan, shards, out, inits, root), "--quiet"],
    )
    return (out / "finetune_compare.md").read_text().rstrip("\n"), seconds
