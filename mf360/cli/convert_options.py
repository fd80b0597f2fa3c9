"""The arguments and options of `mf360 convert` (the command is mf360/cli/convert.py)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from mf360.cli.conventions import (
    legacy_out_argument,
    out_option,
)
from mf360.cli.options import ExistingPath, quiet_option
from mf360.datasets import SOURCES
from mf360.shards.convert.config import SPLIT_RULES
from mf360.shards.record import DEFAULT_TENSOR_ENCODING, TENSOR_ENCODINGS

_OPTIONS: tuple[Callable[..., Any], ...] = (
    click.argument("root", type=ExistingPath(file_okay=False)),
    legacy_out_argument(),
    out_option("OUT_DIR for the shards and manifest.json."),
    click.option(
        "--dataset",
        type=click.Choice(["auto", *SOURCES]),
        default="auto",
        help="The dataset's layout; auto detects it (KITTI-360 or SemanticKITTI).",
    ),
    click.option("--height", type=click.IntRange(min=1), default=64, help="Panorama rows."),
    click.option("--width", type=click.IntRange(min=1), default=1024, help="Panorama columns."),
    click.option("--fov-up-deg", default=3.0, help="Elevation of the panorama's top edge."),
    click.option("--fov-down-deg", default=-25.0, help="Elevation of the panorama's bottom edge."),
    click.option(
        "--rows",
        type=click.Choice(["elevation", "ring"]),
        default="elevation",
        help="Row from elevation, or one row per laser ring.",
    ),
    click.option(
        "--camera-mode",
        type=click.Choice(["crop", "panorama"]),
        default="crop",
        help="crop: FOV-matched camera crops side by side; panorama: cameras resampled onto the panorama grid.",
    ),
    click.option(
        "--cameras",
        "camera_list",
        default=None,
        show_default="KITTI-360: image_02,image_03; SemanticKITTI: none",
        help="Comma-separated cameras, or none (LiDAR-only shards). KITTI-360: the fish-eyes "
        "image_02,image_03, the forward perspective image_00 (and image_01); SemanticKITTI: image_2. "
        "Each is a crop side by side, or shares the panorama grid.",
    ),
    click.option(
        "--camera-scale",
        type=click.IntRange(min=1),
        default=1,
        help="Camera resolution as a multiple of the panorama's.",
    ),
    click.option(
        "--assumed-depth-m",
        default=10.0,
        help="Depth at which panorama rays are looked up in the cameras (fish-eyes: every pixel; "
        "perspective cameras in panorama mode: pixels without a LiDAR point).",
    ),
    click.option(
        "--ego-masks",
        "ego_mask_dir",
        type=click.Path(path_type=Path, file_okay=False, exists=True),
        default=None,
        help="Folder with image_02/image_03 ego-car masks (.png or .npy, non-zero = car body).",
    ),
    click.option(
        "--split",
        type=click.Choice(list(SPLIT_RULES)),
        default=None,
        show_default="KITTI-360: paper; SemanticKITTI: official",
        help="paper: val drawn at random from the non-test sequences, test = the dataset's test "
        "sequences; official: the dataset's own split (SemanticKITTI: train 00-07, 09, 10; val 08; "
        "test 11-21); sequences: explicit lists.",
    ),
    click.option(
        "--val-fraction",
        type=click.FloatRange(0.0, 1.0),
        default=6 / 76,
        help="Share of training-sequence frames drawn into val (paper split).",
    ),
    click.option(
        "--train",
        "train_seqs",
        default=None,
        help="Comma-separated train sequences (with --split sequences), e.g. 0,2,3.",
    ),
    click.option(
        "--val",
        "val_seqs",
        default=None,
        help="Comma-separated val sequences (with --split sequences).",
    ),
    click.option(
        "--test",
        "test_seqs",
        default=None,
        help="Comma-separated test sequences (with --split sequences).",
    ),
    click.option(
        "--sequences",
        "only",
        default=None,
        help="Convert only these sequences (to partition a big job; join with `mf360 merge`).",
    ),
    click.option("--seed", default=0, help="Seed of the val draw."),
    click.option(
        "--rows-per-shard",
        type=click.IntRange(min=1),
        default=256,
        help="Frames per shard (about 0.5 MB per frame at 64 x 1024: ~130 MB per 256).",
    ),
    click.option(
        "--row-group-size",
        type=click.IntRange(min=1),
        default=16,
        help="Frames per Parquet row group (the unit of streaming and sharding).",
    ),
    click.option(
        "--workers",
        type=click.IntRange(min=1),
        default=os.cpu_count() or 1,
        show_default="all cores",
        help="Parallel worker processes; the output does not depend on it.",
    ),
    click.option("--strict", is_flag=True, help="Exit non-zero when any frame was skipped."),
    click.option(
        "--max-skip-fraction",
        type=click.FloatRange(0.0, 1.0),
        default=0.5,
        help="Exit non-zero when more than this share of the frames was skipped for one reason (or none converted).",
    ),
    click.option(
        "--channels",
        "channel_list",
        default=None,
        show_default="range_m,intensity,height_m, + label when the dataset has label files",
        help="Comma-separated registry channels to store (mf360/channels.py; range_m always).",
    ),
    click.option(
        "--store-index",
        is_flag=True,
        help="Also store the index channel: the scan index of each pixel's winning point (-1 empty), "
        "to carry pixel predictions back to the points.",
    ),
    click.option(
        "--tensor-encoding",
        type=click.Choice(list(TENSOR_ENCODINGS)),
        default=DEFAULT_TENSOR_ENCODING,
        show_default=True,
        help="How tensor columns are stored: array (nested fixed-size lists that HF datasets, polars "
        "and DuckDB read as arrays) or binary (fixed_size_binary bytes, which other tools see as "
        "bytes); mf360 loads both at about the same CPU cost (docs/format.md).",
    ),
    click.option("--force", is_flag=True, help="Allow OUT_DIR inside ROOT (refused by default)."),
    click.option(
        "--overwrite", is_flag=True, help="Replace an existing conversion made with other options."
    ),
    quiet_option(),
)


def convert_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """Apply every argument and option, in the order `--help` lists them."""
    for option in reversed(_OPTIONS):
        command = option(command)
    return command
