"""`mf360 convert ROOT --out OUT_DIR`: a KITTI-360 or SemanticKITTI root -> shards."""

from __future__ import annotations

from pathlib import Path

import click

from mf360.cli.conventions import (
    resolve_out,
    staged_out,
    upload_out,
)
from mf360.cli.convert_options import convert_options
from mf360.datasets.base import FrameSource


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
@convert_options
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
    from mf360.shards.summary import summary_table

    click.echo(summary_table(result.manifest, out_url or out_dir))
    if result.skipped:
        click.echo(
            f"{len(result.skipped)} frame(s) skipped; reasons are in {out_dir / 'manifest.json'} under 'skipped'."
        )
        if config.strict:
            raise SystemExit(1)
