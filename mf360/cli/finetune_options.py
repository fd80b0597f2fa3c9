"""The arguments and options of `mf360 finetune` (the command is mf360/cli/finetune.py)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from mf360.cli.conventions import out_option
from mf360.cli.options import (
    PRESET,
    ExistingPath,
    device_option,
    quiet_option,
    threads_option,
)


def init_source(value: str) -> str:
    """An `--init` value with its path made absolute: "scratch", "scratch:RUN" or a checkpoint /
    RUN_DIR. Raises ValueError (the message names the path) when the path does not exist."""
    from mf360.finetune.init import SCRATCH, scratch_architecture

    if value == SCRATCH:
        return value
    like = scratch_architecture(value)
    path = Path(value if like is None else like)
    if not path.exists():
        raise ValueError(f"{str(path)!r}: no such checkpoint or run folder (or pass 'scratch')")
    return str(path.absolute()) if like is None else f"{SCRATCH}:{path.absolute()}"


def _check_init(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    if value is None:
        return value
    try:
        init_source(value)
    except ValueError as err:
        raise click.BadParameter(str(err), ctx=ctx, param=param) from None
    return value


def _check_weights(ctx: click.Context, param: click.Parameter, value: str) -> str | tuple:
    from mf360.finetune.classweights import MODES

    if value in MODES:
        return value
    # A --config / stored run gives the weights as a JSON list, which click's string type renders
    # as "[w1, w2, ...]".
    value = value.strip("[]")
    try:
        weights = tuple(float(v) for v in value.split(","))
    except ValueError:
        weights = ()
    if not weights or any(w < 0 for w in weights):
        raise click.BadParameter(
            f"{value!r}: give {', '.join(MODES)} or comma-separated weights >= 0, one per class",
            ctx=ctx,
            param=param,
        )
    return weights


_OPTIONS: tuple[Callable[..., Any], ...] = (
    click.argument("shards_dir", type=ExistingPath(file_okay=False), required=False),
    out_option(
        "RUN_DIR for finetune.pt, config.json, train_frames.txt, history.csv.", required=True
    ),
    click.option(
        "--init",
        "init",
        callback=_check_init,
        help="A `mf360 train` checkpoint or RUN_DIR (fusion or LiDAR-only), 'scratch' (--preset) or "
        "'scratch:RUN' (random weights of RUN's architecture); required, unless --config or "
        "--resume gives it.",
    ),
    click.option(
        "--task", type=click.Choice(["segment"]), default="segment", help="Downstream task."
    ),
    click.option(
        "--preset",
        type=PRESET,
        default=None,
        help="Encoder size with --init scratch (default tiny); with a checkpoint, its own.",
    ),
    click.option(
        "--head",
        type=click.Choice(["conv", "linear"]),
        default="conv",
        help="conv: light upsampling decoder; linear: per-token linear probe.",
    ),
    click.option(
        "--backbone",
        type=click.Choice(["encoder", "fused"]),
        default="encoder",
        help="encoder: the LiDAR encoder; fused: the whole network up to the decoder norm, camera "
        "and fusion included (the shards need the camera columns).",
    ),
    click.option(
        "--epochs", type=click.IntRange(min=1), default=10, help="Passes over the frames."
    ),
    click.option(
        "--max-steps", type=click.IntRange(min=1), default=None, help="Stop after this many steps."
    ),
    click.option(
        "--batch-size", type=click.IntRange(min=1), default=8, help="Frames per step per process."
    ),
    click.option(
        "--lr", type=click.FloatRange(min=0, min_open=True), default=5e-4, help="Peak lr."
    ),
    click.option("--min-lr", type=click.FloatRange(min=0), default=1e-6, help="Cosine floor."),
    click.option(
        "--weight-decay", type=click.FloatRange(min=0), default=0.05, help="AdamW weight decay."
    ),
    click.option("--warmup-steps", type=click.IntRange(min=0), default=0, help="Linear warm-up."),
    click.option(
        "--layer-decay",
        type=click.FloatRange(min=0, max=1, min_open=True),
        default=1.0,
        help="Layer-wise lr decay: block i trains at lr * d^(depth - i); 1 = off.",
    ),
    click.option(
        "--head-steps",
        type=click.IntRange(min=0),
        default=0,
        help="The first steps train the head only, the backbone frozen (LP-FT); 0 = off.",
    ),
    click.option(
        "--freeze-encoder", is_flag=True, help="Train the head only (linear / head probe)."
    ),
    click.option(
        "--label-fraction",
        type=click.FloatRange(min=0, max=1, min_open=True),
        default=1.0,
        help="Train on this seeded fraction of the labelled training frames.",
    ),
    click.option(
        "--label-seed",
        type=int,
        default=None,
        help="Seed of the label-fraction subset (default: --seed).",
    ),
    click.option(
        "--class-weights",
        default="none",
        callback=_check_weights,
        help="none, inverse, inverse-sqrt (from the training pixels), or w1,w2,... (one per class).",
    ),
    click.option(
        "--seed", default=0, help="Seeds the head (and scratch encoder) init and data order."
    ),
    click.option("--train-split", default="train", help="Split to train on."),
    device_option(),
    threads_option(),
    click.option(
        "--checkpoint-every",
        type=click.IntRange(min=1),
        default=None,
        help="Also checkpoint every N steps (always at the end).",
    ),
    click.option("--log-every", type=click.IntRange(min=1), default=10, help="Steps per log line."),
    click.option(
        "--config",
        "config_file",
        type=click.Path(path_type=Path, dir_okay=False),
        default=None,
        help='JSON of options (a fine-tuning run\'s config.json, or {"lr": 1e-4, ...} in this '
        "command's option names, - as _); options given here win.",
    ),
    click.option(
        "--resume",
        is_flag=True,
        help="Continue RUN_DIR/finetune.pt exactly, with the options of RUN_DIR/config.json.",
    ),
    click.option("--overwrite", is_flag=True, help="Start afresh over RUN_DIR/finetune.pt."),
    click.option(
        "--allow-incomplete", is_flag=True, help="Use the shards of an interrupted conversion."
    ),
    quiet_option(),
)


def finetune_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """Apply every argument and option, in the order `--help` lists them."""
    for option in reversed(_OPTIONS):
        command = option(command)
    return command
