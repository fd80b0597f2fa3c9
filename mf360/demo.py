"""`mf360 demo`'s experiment: the street-split protocol of issue 20 on the embedded synthetic world.

Synthesise a world of whole streets, convert it with train, val and test on different streets,
train a fusion model and a LiDAR-only model (`fusion="none"`) with the same settings for each
training seed, evaluate every pair with every camera control and no-model baseline on the same
masks, combine the seeds (mean ± std over training seeds, `mf360.train.experiment`), draw the
pictures (fusion vs LiDAR-only vs interpolation, training curves), fine-tune a segmentation head
briefly (`mf360.finetune.compare`). Every setting lives in an `ExperimentPlan` (`FULL`, `QUICK`)
and a `ComparePlan` (`FINETUNE_FULL`, `FINETUNE_QUICK`). Each stage is one mf360 command that
the caller runs (`mf360/cli/demo.py` runs them in-process), so each can be rerun on its own.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mf360.finetune.compare import ComparePlan, ProtocolBudget
from mf360.train.experiment import ExperimentPlan, RunCommand, Variant

# The model of the experiment (chosen on val, tools/ablate.py, docs/benchmarks.md): the decoder
# corrects the row interpolation of the visible pixels, trained with L1, with a pixel head that a
# pixel-aligned camera guides; 75 % of the patches masked (MAE's ratio: with half the patches
# visible, interpolation leaves the camera little to add). The LiDAR-only model gets the same
# options.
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
        "--mask-ratio",
        "0.75",
    ),
    "interp_l1_pixel_m75",
)
# 11 streets x 22 frames (5 train, 2 val, 4 test), 64 x 256 panoramas, the pixel-aligned
# `panorama` camera mode and the token fusion's locality bias; 3 training seeds per model,
# validated on 16 val frames per epoch (the curves). 32 epochs (416 steps of 8 frames) to fit the
# demo's 15 minutes; the experiment of docs/benchmarks.md trains 64 (`tools/ablate.py --epochs 64`).
FULL = ExperimentPlan(train_extra=("--fusion-locality", "1.0", "--val-max-batches", "2"), epochs=32)
# The reduced `mf360 finetune-compare` of the demo: linear probe and fine-tuning (layer decay
# 0.75) at 10 % of the labelled train frames, 3 seeds, lr picked on val, scored on the test split.
# The two protocols run side by side; 60 fine-tuning steps make them take about as long (100
# probe steps 74 s, 100 fine-tuning steps 203 s on the idle 2-core machine), which the demo's 15
# minutes need (docs/finetune.md).
FINETUNE_FULL = ComparePlan(
    label_fractions=(0.1,),
    linear=ProtocolBudget(steps=100, batch_size=8, lr_grid=(1e-2, 1e-1), weight_decay=0.0),
    finetune=ProtocolBudget(
        steps=60, batch_size=4, lr_grid=(1e-3, 3e-3), warmup_steps=10, layer_decay=0.75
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


@dataclass(frozen=True)
class DemoResult:
    """What `run_demo` made.

    Attributes:
        report: the combined evaluation over training seeds (also OUT/eval.json).
        times_s: seconds per stage, in the order they ran.
        pictures: the PNGs drawn for the first training seed (the visualize stage adds more).
        finetune_table: the fine-tuning stage's markdown table, or None when it was skipped.
    """

    report: dict[str, Any]
    times_s: dict[str, float]
    pictures: list[Path]
    finetune_table: str | None


def run_demo(
    plan: ExperimentPlan,
    finetune_plan: ComparePlan,
    out_dir: Path,
    workers: int,
    run: RunCommand,
    heading: Callable[[str], None],
) -> DemoResult:
    """Every stage of the demo in OUT (`out_dir`): world, shards, both models per training seed,
    their evaluation (OUT/eval.json), the pictures (OUT/png/), the fine-tuning comparison.

    Args:
        plan: the experiment (`FULL`, `QUICK`, with the caller's threads and quiet).
        finetune_plan: the fine-tuning stage (`FINETUNE_FULL`, `FINETUNE_QUICK`).
        out_dir: the demo's folder.
        workers: processes for synth and convert.
        run: runs one mf360 command: (stage title, arguments) -> seconds.
        heading: shows a stage's title where no command is run (the pictures, a skipped stage).
    """
    from mf360.train.experiment import prepare_data, run_variant, seed_dirs

    shards, png = out_dir / "shards", out_dir / "png"
    times: dict[str, float] = {}
    n = STAGES
    data_titles = {
        "synth": f"1/{n} synthetic KITTI-360 world, one street per sequence",
        "convert": f"2/{n} convert to Parquet shards, split by street",
    }

    def data_stage(title: str, args: list[str]) -> float:
        times[args[0]] = run(data_titles[args[0]], args)
        return times[args[0]]

    prepare_data(plan, out_dir, data_stage, workers)
    start = time.perf_counter()

    def stage_title(title: str, args: list[str]) -> str:
        return f"{3 if args[0] == 'train' else 4}/{n} {title}"

    report = run_variant(plan, MODEL, shards, out_dir, run, stage_title)
    times["train + evaluate"] = time.perf_counter() - start
    (out_dir / "eval.json").write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    start = time.perf_counter()
    heading(f"5/{n} pictures: fusion vs LiDAR-only vs interpolation, training curves")
    fusion0, lidar0, _ = seed_dirs(out_dir, MODEL, plan.training_seeds[0])
    written = draw_pictures(shards, png, fusion0, lidar0, report, 2, plan.val_frames_note)
    run(f"5/{n} pictures", ["visualize", str(shards), "--out", str(png), "--split", "test", "--count", "1", *(["--quiet"] if plan.quiet else [])])  # fmt: skip
    times["pictures"] = time.perf_counter() - start
    stage = finetune_stage(finetune_plan, shards, out_dir / "world", fusion0, lidar0, out_dir / "finetune", run, heading, plan.jobs)  # fmt: skip
    if stage is not None:
        times["finetune"] = stage[1]
    return DemoResult(report, times, written, stage[0] if stage is not None else None)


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
    from mf360.shards.manifest import load_manifest, split_rows
    from mf360.shards.normalize import NormStats
    from mf360.train.eval.evaluate import load_model
    from mf360.viz.compare import compare_frames, comparison_curves, comparison_figure
    from mf360.viz.curves import read_metrics_csv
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
        args += ["--init", source if source.startswith("scratch") else f"{name}={source}"]
    args += ["--backbone", plan.backbone, "--finetune-head-steps", str(ft.head_steps)]
    args += ["--protocols", ",".join(plan.protocols), "--label-fractions", ",".join(map(str, plan.label_fractions)), "--seeds", ",".join(map(str, plan.seeds)), "--label-seed", str(plan.label_seed), "--preset", plan.preset, "--linear-steps", str(lin.steps), "--linear-batch-size", str(lin.batch_size), "--linear-lrs", ",".join(map(str, lin.lr_grid)), "--finetune-steps", str(ft.steps), "--finetune-batch-size", str(ft.batch_size), "--finetune-lrs", ",".join(map(str, ft.lr_grid)), "--layer-decay", str(ft.layer_decay), "--warmup-steps", str(ft.warmup_steps), "--test-split", plan.test_split, "--threads", str(plan.threads), "--device", "cpu"]  # fmt: skip
    args += ["--val-split", plan.val_split or ""]
    return args + (["--root", str(root)] if root is not None else [])


def finetune_stage(
    plan: ComparePlan,
    shards: Path,
    world: Path,
    run_dir: Path,
    lidar_run: Path,
    out: Path,
    run: RunCommand,
    heading: Callable[[str], None],
    jobs: int = 1,
) -> tuple[str, float] | None:
    """`mf360 finetune-compare` of scratch, the LiDAR-only MAE and MaskedFusion360 (`plan`).

    With `jobs` > 1 each protocol is its own ``mf360 finetune-compare`` process, side by side,
    in ``out / PROTOCOL`` (`run_parallel`; the runs are the same, each has its own folder).
    Returns the markdown table and the stage's seconds, or None (with a `heading` that says
    why) when the shards hold no `label` column.
    """
    tensors = json.loads((shards / "manifest.json").read_text()).get("tensors", {})
    if "label" not in tensors:
        heading(
            "fine-tuning skipped: the shards hold no `label` column (the synthetic world "
            "and `mf360 convert` must write labels for it)"
        )
        return None
    inits = {
        # A fused backbone's scratch init is random weights of the fusion run's architecture.
        "scratch": "scratch" if plan.backbone == "encoder" else f"scratch:{run_dir}",
        "LiDAR-only MAE": str(lidar_run),
        "MaskedFusion360": str(run_dir),
    }
    root = world if "index" in tensors else None
    title = f"6/{STAGES} fine-tuning: linear probe and fine-tuning from scratch / LiDAR-only MAE / MaskedFusion360"  # fmt: skip
    if jobs > 1 and len(plan.protocols) > 1:
        from mf360.train.experiment import run_parallel

        outs = [out / protocol for protocol in plan.protocols]
        commands = [
            (f"{title} ({protocol})",
             [*compare_args(dataclasses.replace(plan, protocols=(protocol,)), shards, folder, inits, root), "--quiet"],
             folder.with_name(folder.name + ".log"))
            for protocol, folder in zip(plan.protocols, outs, strict=True)
        ]  # fmt: skip
        start = time.perf_counter()
        run_parallel(commands, jobs)
        seconds = time.perf_counter() - start
    else:
        outs = [out]
        seconds = run(title, [*compare_args(plan, shards, out, inits, root), "--quiet"])
    tables = [(folder / "finetune_compare.md").read_text().rstrip("\n") for folder in outs]
    return "\n\n".join(tables), seconds
