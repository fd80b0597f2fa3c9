"""`mf360 finetune-compare SHARDS --init scratch --init RUN ... --out DIR`: what the pre-training is worth.

Linear probe and fine-tuning with layer-wise lr decay, over label fractions, seeds and inits, the
lr chosen per init on val, scored on the test split (`mf360.finetune.compare`, docs/finetune.md).
Writes DIR/finetune_compare.json, DIR/finetune_compare.md, DIR/label_efficiency.png and one
result file per run under DIR/runs/ (a rerun skips the runs already done).
"""

from __future__ import annotations

from pathlib import Path

import click

from mf360.cli.compare_options import compare_inits, compare_protocols
from mf360.cli.conventions import out_option
from mf360.cli.options import (
    PRESET,
    ExistingPath,
    device_option,
    distinct_ints,
    positive_floats,
    quiet_option,
    unit_fractions,
)


@click.command(context_settings={"show_default": True})
@click.argument("shards_dir", type=ExistingPath(file_okay=False))
@out_option("Folder for finetune_compare.json / .md, label_efficiency.png, runs/.", required=True)
@click.option(
    "--init",
    "inits",
    multiple=True,
    required=True,
    callback=compare_inits,
    help="A backbone: 'scratch' (random, --preset), 'scratch:RUN' (random, RUN's architecture) "
    "or a `mf360 train` checkpoint / RUN_DIR, optionally NAME=...; repeat for each.",
)
@click.option(
    "--protocols", default="linear,finetune", callback=compare_protocols, help="linear, finetune."
)
@click.option(
    "--label-fractions",
    default="0.01,0.1,1.0",
    callback=unit_fractions,
    help="Of the labelled train frames.",
)
@click.option("--seeds", default="0,1,2", callback=distinct_ints, help="Run seeds.")
@click.option(
    "--lr-selection",
    type=click.Choice(["first-seed", "mean"]),
    default="first-seed",
    help="How val picks each cell's lr: the first seed's score (the other seeds run the chosen "
    "lr only), or the mean over every seed (every seed runs the whole grid).",
)
@click.option(
    "--label-seed", default=0, help="Seed of the label-fraction subsets (one for all runs)."
)
@click.option("--preset", type=PRESET, default="tiny", help="Encoder size of the scratch init.")
@click.option(
    "--backbone",
    type=click.Choice(["encoder", "fused"]),
    default="encoder",
    help="What is probed and fine-tuned: the LiDAR encoder, or the whole network up to the "
    "decoder norm, camera and fusion included (fused: the shards need the camera columns).",
)
@click.option(
    "--linear-steps", type=click.IntRange(min=1), default=300, help="Linear probe: steps per run."
)
@click.option(
    "--linear-batch-size",
    type=click.IntRange(min=1),
    default=8,
    help="Linear probe: frames per step.",
)
@click.option(
    "--linear-lrs",
    default="1e-3,1e-2,1e-1",
    callback=positive_floats,
    help="Linear probe: lr grid.",
)
@click.option(
    "--finetune-steps", type=click.IntRange(min=1), default=300, help="Fine-tuning: steps per run."
)
@click.option(
    "--finetune-batch-size",
    type=click.IntRange(min=1),
    default=4,
    help="Fine-tuning: frames per step.",
)
@click.option(
    "--finetune-lrs", default="1e-3,3e-3", callback=positive_floats, help="Fine-tuning: lr grid."
)
@click.option(
    "--layer-decay",
    type=click.FloatRange(0, 1, min_open=True),
    default=0.75,
    help="Fine-tuning: lr factor per block.",
)
@click.option(
    "--warmup-steps", type=click.IntRange(min=0), default=10, help="Fine-tuning: linear warm-up."
)
@click.option(
    "--finetune-head-steps",
    type=click.IntRange(min=0),
    default=0,
    help="Fine-tuning: the first steps train the head only, the backbone frozen (LP-FT).",
)
@click.option("--train-split", default="train", help="Split to train on.")
@click.option(
    "--val-split", default="val", help="Split that picks the lr ('': none, one lr per grid)."
)
@click.option("--test-split", default="test", help="Split that is scored (whole held-out streets).")
@click.option(
    "--root",
    type=click.Path(path_type=Path, file_okay=False, exists=True),
    default=None,
    help="Source root the shards were converted from: point-level scores too.",
)
@click.option(
    "--threads",
    type=click.IntRange(min=1),
    default=1,
    help="torch CPU threads (fixed: results repeat to every digit).",
)
@click.option(
    "--jobs",
    type=click.IntRange(min=1),
    default=1,
    help="Runs at once, each in its own process with --threads threads (the same results).",
)
@device_option("cpu: bit-reproducible; auto: CUDA when available.")
@click.option(
    "--allow-incomplete", is_flag=True, help="Use the shards of an interrupted conversion."
)
@quiet_option()
def command(**params: object) -> None:  # fmt: skip
    """Judge pre-trained backbones against scratch on the labelled shards in SHARDS_DIR.

    \b
    Examples:
      mf360 finetune-compare shards/ --init scratch --init run-lidar/ --init run/ --out cmp/
      mf360 finetune-compare shards/ --init scratch --init MF360=run/ --protocols linear \\
          --label-fractions 0.1 --seeds 0 --out cmp/
      mf360 finetune-compare shards/ --backbone fused --init scratch:run/ \\
          --init run-lidar/ --init run/ --out cmp-fused/
    """
    from mf360.finetune.compare import CompareConfig, ProtocolBudget, run_comparison
    from mf360.train.distributed import DistContext, resolve_device

    p = params
    try:
        device = str(resolve_device(str(p["device"]), DistContext()))
    except ValueError as err:
        raise click.UsageError(str(err)) from None
    if p["finetune_head_steps"] >= p["finetune_steps"]:  # type: ignore[operator]
        raise click.UsageError("--finetune-head-steps must be below --finetune-steps")
    linear = ProtocolBudget(
        p["linear_steps"], p["linear_batch_size"], p["linear_lrs"], weight_decay=0.0
    )  # type: ignore[arg-type]
    tune = ProtocolBudget(
        p["finetune_steps"], p["finetune_batch_size"], p["finetune_lrs"],  # type: ignore[arg-type]
        warmup_steps=p["warmup_steps"], layer_decay=p["layer_decay"],  # type: ignore[arg-type]
        head_steps=p["finetune_head_steps"],  # type: ignore[arg-type]
    )  # fmt: skip
    config = CompareConfig(
        p["shards_dir"], p["out_dir"], p["inits"], p["protocols"], p["label_fractions"],  # type: ignore[arg-type]
        p["seeds"], p["label_seed"], linear, tune, str(p["lr_selection"]),  # type: ignore[arg-type]
        str(p["preset"]),
        backbone=str(p["backbone"]), train_split=str(p["train_split"]),
        val_split=str(p["val_split"]) or None, test_split=str(p["test_split"]),
        root=p["root"], threads=p["threads"], device=device,  # type: ignore[arg-type]
        allow_incomplete=bool(p["allow_incomplete"]), jobs=p["jobs"],  # type: ignore[arg-type]
    )  # fmt: skip
    result = run_comparison(config, None if p["quiet"] else click.echo)
    if not p["quiet"]:
        click.echo("\n" + result.table + "\n")
    click.echo(
        f"{result.runs_done} run(s) done, {result.runs_reused} reused, "
        f"{result.report['meta']['seconds']:.0f} s; wrote {result.json_path}, {result.table_path}, "
        f"{result.plot_path}"
    )
