"""The arguments and options of `mf360 train` (the command is mf360/cli/train.py)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from mf360.cli.conventions import renamed_option
from mf360.cli.options import (
    PRESET,
    ExistingPath,
    device_option,
    quiet_option,
    threads_option,
)

_OPTIONS: tuple[Callable[..., Any], ...] = (
    click.argument(
        "shards_dir",
        required=False,
        type=ExistingPath(file_okay=False),
    ),
    click.option(
        "--out",
        "out_dir",
        type=click.Path(path_type=Path, file_okay=False),
        default=None,
        show_default=False,
        help="RUN_DIR for checkpoint.pt, metrics.csv, config.json. Leaving it out writes ./run with a warning (deprecated).",
    ),
    click.option(
        "--config",
        "config_file",
        type=ExistingPath(dir_okay=False),
        default=None,
        help='JSON of options (a run\'s config.json, or {"lr": 2e-4, ...} in TrainConfig names); options given here win.',
    ),
    click.option(
        "--resume",
        is_flag=True,
        help="Continue RUN_DIR/checkpoint.pt exactly, with the options of RUN_DIR/config.json (SHARDS_DIR too).",
    ),
    click.option(
        "--init-from",
        type=ExistingPath(),
        default=None,
        help="Start a new run from this checkpoint's (or RUN_DIR's) model weights; fresh optimiser and schedule; --preset/--fusion default to its.",
    ),
    click.option(
        "--overwrite", is_flag=True, help="Start afresh even if RUN_DIR holds a checkpoint."
    ),
    click.option("--preset", type=PRESET, default="tiny", help="Model size (mf360.model.PRESETS)."),
    click.option(
        "--fusion",
        type=click.Choice(["token", "cls", "none"]),
        default=None,
        help="Camera fusion (token: every LiDAR token attends; cls: CrossViT class token; none: LiDAR only). Default: the preset's.",
    ),
    click.option(
        "--norm-pix-loss", is_flag=True, help="Regress per-patch normalised targets (MAE option)."
    ),
    click.option("--mask-ratio", default=0.5, help="Fraction of LiDAR patches masked."),
    click.option(
        "--fusion-locality",
        "fusion_locality_patches",
        default=0.0,
        help="token fusion: bias the cross-attention to the camera tokens at the query's place (Gaussian sigma in patches; for --camera-mode panorama shards; 0: off).",
    ),
    click.option(
        "--loss",
        type=click.Choice(["mse", "l1", "huber"]),
        default="mse",
        help="Reconstruction loss over masked valid pixels, normalised units (mse: the paper's).",
    ),
    click.option(
        "--decoder-base",
        type=click.Choice(["none", "interp"]),
        default="none",
        help="interp: the decoder corrects the row interpolation of the visible pixels (none: the paper's).",
    ),
    click.option(
        "--pixel-head-depth",
        type=click.IntRange(min=0),
        default=0,
        help="Convolutions of a per-pixel correction head after the decoder, guided by a pixel-aligned camera (0: none, the paper's).",
    ),
    click.option(
        "--pixel-head-width", type=click.IntRange(min=1), default=32, help="Channels of that head."
    ),
    click.option(
        "--pixel-head-kernel",
        type=click.IntRange(min=1),
        default=3,
        help="Width of the head's first convolution (odd; 3 rows high).",
    ),
    click.option("--epochs", default=57, help="Passes over the train split (paper: 57)."),
    click.option(
        "--max-steps",
        type=int,
        default=None,
        help="Stop after this many steps in total (smoke runs); the cosine then anneals over them. 0: no limit (lifts a resumed run's).",
    ),
    click.option("--batch-size", default=8, help="Samples per step per process."),
    click.option("--lr", default=1e-4, help="Peak learning rate (AdamW)."),
    click.option("--min-lr", default=0.0, help="Floor of the cosine schedule."),
    click.option(
        "--weight-decay", default=0.05, help="AdamW weight decay (not on biases, norms, tokens)."
    ),
    click.option("--warmup-steps", default=0, help="Linear warm-up steps before the cosine."),
    click.option("--grad-clip", default=1.0, help="Max gradient norm; 0 disables clipping."),
    click.option("--seed", default=0, help="Seeds model init, data order and masks."),
    device_option(),
    click.option("--amp/--no-amp", default=True, help="bf16 autocast on CUDA."),
    click.option("--compile", "compile_", is_flag=True, help="torch.compile the model."),
    renamed_option(
        "--workers",
        "num_workers",
        old="--num-workers",
        type=click.IntRange(min=0),
        default=1,
        help="DataLoader worker processes per GPU/process (0: load in the training process).",
    ),
    click.option(
        "--shuffle-buffer",
        default=64,
        help="Rows in each loader stream's shuffle buffer (about 1 MB each at 64 x 1024).",
    ),
    click.option("--val-split", default="val", help="Split validated every epoch ('' for none)."),
    click.option(
        "--val-max-batches",
        type=int,
        default=None,
        help="Validate on at most this many batches per process.",
    ),
    click.option(
        "--eval-batch-size",
        type=int,
        default=None,
        help="Validation batch size (default: --batch-size).",
    ),
    click.option(
        "--checkpoint-every",
        type=int,
        default=None,
        help="Also checkpoint every N steps (always at epoch ends).",
    ),
    click.option(
        "--allow-incomplete", is_flag=True, help="Train on the shards of an interrupted conversion."
    ),
    click.option("--log-every", default=10, help="Steps between progress updates."),
    threads_option(),
    click.option(
        "--tensorboard/--no-tensorboard",
        default=True,
        help="Write RUN_DIR/tensorboard (a note on stderr when tensorboard is not installed).",
    ),
    quiet_option(),
)


def train_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """Apply every argument and option, in the order `--help` lists them."""
    for option in reversed(_OPTIONS):
        command = option(command)
    return command
