"""`mf360 convert ROOT --out OUT_DIR`: a KITTI-360 or SemanticKITTI root -> shards."""

from __future__ import annotations

import os
from pathlib import Path

import click

from mf360.cli.options import (
    ExistingPath,
    legacy_out_argument,
    out_option,
    quiet_option,
    resolve_out,
    staged_out,
    upload_out,
)
from mf360.datasets import SOURCES
from mf360.datasets.base import FrameSource
from mf360.shards.convert.config import SPLIT_RULES
from mf360.shards.record import DEFAULT_TENSOR_ENCODING, TENSOR_ENCODINGS


def _csv(value: str | None, source: FrameSource) -> tuple[str, ...]:
    if not value:
        return ()
    return tuple(source.sequence_name(v.strip()) for v in value.split(",") if v.strip())


def _cameras(value: str | None, source: FrameSource) -> tuple[str, ...]:
    """`--cameras`: None -> the source's default, "none" -> LiDAR only, else checked names."""
    if value is None:
        return source.default_cameras
    if value.strip().lower() == "none":
        return ()
    names = tuple(part.strip() for part in value.split(",") if part.strip())
    offered = source.cameras()
    if not names:
        raise click.BadParameter(
            f"give camera names ({', '.join(offered)}) or none", param_hint="--cameras"
        )
    if len(set(names)) != len(names):
        raise click.BadParameter(f"camera listed twice in {value!r}", param_hint="--cameras")
    unknown = [n for n in names if n not in offered]
    if unknown:
        raise click.BadParameter(
            f"unknown camera {unknown[0]!r}; {source.name} offers: {', '.join(offered)} (or none)",
            param_hint="--cameras",
        )
    return names


# `check_split_options`'s names for the options of this command.
_OPTION_NAMES = {
    "split": "--split ",
    "train_sequences": "--train",
    "val_sequences": "--val",
    "test_sequences": "--test",
    "sequences": "--sequences",
}


@click.command(context_settings={"show_default": True})
@click.argument("root", type=ExistingPath(file_okay=False))
@legacy_out_argument()
@out_option("OUT_DIR for the shards and manifest.json.")
@click.option(
    "--dataset",
    type=click.Choice(["auto", *SOURCES]),
    default="auto",
    help="The dataset's layout; auto detects it (KITTI-360 or SemanticKITTI).",
)
@click.option("--height", type=click.IntRange(min=1), default=64, help="Panorama rows.")
@click.option("--width", type=click.IntRange(min=1), default=1024, help="Panorama columns.")
@click.option("--fov-up-deg", default=3.0, help="Elevation of the panorama's top edge.")
@click.option("--fov-down-deg", default=-25.0, help="Elevation of the panorama's bottom edge.")
@click.option(
    "--rows",
    type=click.Choice(["elevation", "ring"]),
    default="elevation",
    help="Row from elevation, or one row per laser ring.",
)
@click.option(
    "--camera-mode",
    type=click.Choice(["crop", "panorama"]),
    default="crop",
    help="crop: FOV-matched camera crops side by side; panorama: cameras resampled onto the panorama grid.",
)
@click.option(
    "--cameras",
    "camera_list",
    default=None,
    show_default="KITTI-360: image_02,image_03; SemanticKITTI: none",
    help="Comma-separated cameras, or none (LiDAR-only shards). KITTI-360: the fish-eyes "
    "image_02,image_03, the forward perspective image_00 (and image_01); SemanticKITTI: image_2. "
    "Each is a crop side by side, or shares the panorama grid.",
)
@click.option(
    "--camera-scale",
    type=click.IntRange(min=1),
    default=1,
    help="Camera resolution as a multiple of the panorama's.",
)
@click.option(
    "--assumed-depth-m",
    default=10.0,
    help="Depth at which panorama rays are looked up in the cameras (fish-eyes: every pixel; "
    "perspective cameras in panorama mode: pixels without a LiDAR point).",
)
@click.option(
    "--ego-masks",
    "ego_mask_dir",
    type=click.Path(path_type=Path, file_okay=False, exists=True),
    default=None,
    help="Folder with image_02/image_03 ego-car masks (.png or .npy, non-zero = car body).",
)
@click.option(
    "--split",
    type=click.Choice(list(SPLIT_RULES)),
    default=None,
    show_default="KITTI-360: paper; SemanticKITTI: official",
    help="paper: val drawn at random from the non-test sequences, test = the dataset's test "
    "sequences; official: the dataset's own split (SemanticKITTI: train 00-07, 09, 10; val 08; "
    "test 11-21); sequences: explicit lists.",
)
@click.option(
    "--val-fraction",
    type=click.FloatRange(0.0, 1.0),
    default=6 / 76,
    help="Share of training-sequence frames drawn into val (paper split).",
)
@click.option(
    "--train",
    "train_seqs",
    default=None,
    help="Comma-separated train sequences (with --split sequences), e.g. 0,2,3.",
)
@click.option(
    "--val",
    "val_seqs",
    default=None,
    help="Comma-separated val sequences (with --split sequences).",
)
@click.option(
    "--test",
    "test_seqs",
    default=None,
    help="Comma-separated test sequences (with --split sequences).",
)
@click.option(
    "--sequences",
    "only",
    default=None,
    help="Convert only these sequences (to partition a big job; join with `mf360 merge`).",
)
@click.option("--seed", default=0, help="Seed of the val draw.")
@click.option(
    "--rows-per-shard",
    type=click.IntRange(min=1),
    default=256,
    help="Frames per shard (about 0.5 MB per frame at 64 x 1024: ~130 MB per 256).",
)
@click.option(
    "--row-group-size",
    type=click.IntRange(min=1),
    default=16,
    help="Frames per Parquet row group (the unit of streaming and sharding).",
)
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=os.cpu_count() or 1,
    show_default="all cores",
    help="Parallel worker processes; the output does not depend on it.",
)
@click.option("--strict", is_flag=True, help="Exit non-zero when any frame was skipped.")
@click.option(
    "--max-skip-fraction",
    type=click.FloatRange(0.0, 1.0),
    default=0.5,
    help="Exit non-zero when more than this share of the frames was skipped for one reason (or none converted).",
)
@click.option(
    "--channels",
    "channel_list",
    default=None,
    show_default="range_m,intensity,height_m, + label when the dataset has label files",
    help="Comma-separated registry channels to store (mf360/channels.py; range_m always).",
)
@click.option(
    "--store-index",
    is_flag=True,
    help="Also store the index channel: the scan index of each pixel's winning point (-1 empty), "
    "to carry pixel predictions back to the points.",
)
@click.option(
    "--tensor-encoding",
    type=click.Choice(list(TENSOR_ENCODINGS)),
    default=DEFAULT_TENSOR_ENCODING,
    show_default=True,
    help="How tensor columns are stored: array (nested fixed-size lists that HF datasets, polars "
    "and DuckDB read as arrays) or binary (fixed_size_binary bytes, which other tools see as "
    "bytes); mf360 loads both at about the same CPU cost (docs/format.md).",
)
@click.option("--force", is_flag=True, help="Allow OUT_DIR inside ROOT (refused by default).")
@click.option(
    "--overwrite", is_flag=True, help="Replace an existing conversion made with other options."
)
@quiet_option()
def command(
    root: Path,
    legacy_out: Path | None,
    out_dir: Path | None,
    quiet: bool,
    train_seqs: str | None,
    val_seqs: str | None,
    test_seqs: str | None,
    only: str | None,
    camera_list: str | None,
    channel_list: str | None,
    dataset: str,
    **options: object,
) -> None:
    """Convert a KITTI-360 or SemanticKITTI root into Parquet shards of panoramas and camera images.

    Writes OUT_DIR/<split>/shard-NNNNN.parquet and OUT_DIR/manifest.json. Interrupt it at any time:
    running the same command again keeps the finished shards and does the rest.

    \b
    Examples:
      mf360 convert /data/KITTI-360 --out shards/
      mf360 convert world/ --out shards/ --camera-mode panorama --camera-scale 2 --workers 8
      mf360 convert /data/KITTI-360 --out part0/ --sequences 0,2    # one partition of a big job
      mf360 convert /data/KITTI-360 --out shards/ --cameras image_00 --camera-mode panorama
      mf360 convert /data/SemanticKITTI --out seg/ --store-index      # labels, official split, LiDAR only
      mf360 convert /data/SemanticKITTI --out seg/ --cameras image_2 --camera-mode panorama
    """
    from tqdm import tqdm

    from mf360.datasets import open_source
    from mf360.datasets.base import SourceError
    from mf360.shards.convert import (
        ConvertConfig,
        ConvertError,
        ConvertOptionError,
        check_split_options,
        run_conversion,
    )

    out_dir, out_url = staged_out(resolve_out("convert", out_dir, legacy_out))
    try:
        # Only the listing here: usage errors come before any data is read; a root that is no
        # dataset root is reported as such.
        source = open_source(root, dataset, check=False)
    except SourceError as err:
        raise click.ClickException(str(err)) from None
    cameras = _cameras(camera_list, source)
    channels = None
    if channel_list is not None:
        from mf360.channels import parse_channel_list

        try:
            channels = parse_channel_list(channel_list)
        except ValueError as err:
            raise click.BadParameter(str(err), param_hint="--channels") from None
    split_lists = {
        "train_sequences": _csv(train_seqs, source),
        "val_sequences": _csv(val_seqs, source),
        "test_sequences": _csv(test_seqs, source),
    }
    sequences = _csv(only, source)
    split = str(options.pop("split") or source.default_split)
    # Unknown sequences are usage errors too, found from the folder listing before any work.
    try:
        check_split_options(split, split_lists, sequences, source.sequences(), _OPTION_NAMES)
    except ConvertOptionError as err:
        raise click.UsageError(str(err)) from None
    try:
        config = ConvertConfig(
            root=root,
            out_dir=out_dir,
            dataset=source.name,
            split=split,
            sequences=sequences,
            cameras=cameras,
            channels=channels,
            **split_lists,
            **options,  # type: ignore[arg-type]
        )
    except ConvertOptionError as err:  # e.g. --channels without range_m
        raise click.UsageError(str(err)) from None
    bars: list[tqdm] = []

    def on_plan(todo: int, done: int) -> None:
        if done and not quiet:
            click.echo(f"resuming: {done} frames are already in finished shards", err=True)
        bars.append(
            tqdm(total=todo, unit="frame", desc="convert", dynamic_ncols=True, disable=quiet)
        )

    try:
        result = run_conversion(config, on_frame=lambda: bars[0].update(1), on_plan=on_plan)
    except ConvertError as err:
        raise click.ClickException(str(err)) from None
    finally:
        for bar in bars:
            bar.close()
    upload_out(out_dir, out_url)
    from mf360.cli.inspect import summary_table

    click.echo(summary_table(result.manifest, out_url or out_dir))
    if result.skipped:
        click.echo(
            f"{len(result.skipped)} frame(s) skipped; reasons are in {out_dir / 'manifest.json'} under 'skipped'."
        )
        if config.strict:
            raise SystemExit(1)
