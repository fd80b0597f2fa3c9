"""`mf360 export-points`: a panorama (original or reconstructed) as a coloured .ply point cloud.

Parses the options and calls `mf360.viz.point_export.export_points`.
"""

from __future__ import annotations

from pathlib import Path

import click

from mf360.cli.options import ExistingPath, apply_threads, device_option, threads_option
from mf360.viz.points import color_channels


@click.command(context_settings={"show_default": True})
@click.argument("sources", nargs=-1, required=True, type=ExistingPath())
@click.option(
    "--out",
    "out_path",
    required=True,
    type=click.Path(path_type=Path, dir_okay=False),
    help="The .ply file to write.",
)
@click.option("--split", default="val", help="Split of SHARDS_DIR.")
@click.option(
    "--index",
    type=click.IntRange(min=0),
    default=None,
    help="Row of the split (as in `mf360 visualize` / `mf360 evaluate`). [default: 0]",
)
@click.option("--frame", "frame_key", default=None, help="SEQ:FRAME instead of --index, e.g. 0:12.")
@click.option(
    "--color-by",
    type=click.Choice(color_channels()),
    default="range_m",
    help="Channel that colours the points (viridis, 1st / 99th percentile of the original frame).",
)
@click.option(
    "--no-camera",
    is_flag=True,
    help="With CKPT: export the reconstruction without camera features (camera input zeros, same mask).",
)
@click.option(
    "--masked-only",
    is_flag=True,
    help="With CKPT: only the points of masked patches (the ones the model predicted).",
)
@click.option(
    "--seed", default=0, help="With CKPT: mask seed (one of `mf360 evaluate --mask-seeds`)."
)
@device_option()
@click.option(
    "--allow-incomplete", is_flag=True, help="Read the shards of an interrupted conversion."
)
@threads_option()
def command(
    sources: tuple[Path, ...],
    out_path: Path,
    split: str,
    index: int | None,
    frame_key: str | None,
    color_by: str,
    no_camera: bool,
    masked_only: bool,
    seed: int,
    device: str,
    allow_incomplete: bool,
    threads: int | None,
) -> None:
    """Unproject a panorama to a coloured point cloud (.ply) that opens in any 3-D viewer.

    SOURCES is SHARDS_DIR (the converted panorama of one frame) or CKPT SHARDS_DIR (that frame
    reconstructed by a checkpoint or RUN_DIR: visible patches from the input, masked patches
    predicted, the mask `mf360 evaluate` uses). Each valid pixel becomes one point on its
    pixel-centre ray at the stored range, in the Velodyne frame (x forward, y left, z up, metres).

    \b
    Examples:
      mf360 export-points shards/ --split val --index 3 --out frame3.ply
      mf360 export-points run/ shards/ --split val --index 3 --out frame3_recon.ply
      mf360 export-points run/ shards/ --index 3 --no-camera --masked-only --out pred_nocam.ply
    """
    apply_threads(threads)
    from mf360.cli.inputs import parse_frame_key, split_frames, warn_if_incomplete
    from mf360.train.checkpoint import CheckpointError
    from mf360.viz.point_export import PointExportError, export_points

    if len(sources) == 1:
        checkpoint, shards_dir = None, sources[0]
    elif len(sources) == 2:
        checkpoint, shards_dir = sources
    else:
        raise click.UsageError("give SHARDS_DIR or CKPT SHARDS_DIR")
    if checkpoint is None and (no_camera or masked_only):
        raise click.UsageError("--no-camera and --masked-only need a checkpoint: CKPT SHARDS_DIR")
    if index is not None and frame_key is not None:
        raise click.UsageError("--index and --frame exclude each other")
    if out_path.suffix.lower() != ".ply":
        raise click.UsageError(f"{out_path}: --out must end in .ply")
    split_frames(shards_dir, warn_if_incomplete(shards_dir, allow_incomplete), split, "--split")
    try:
        done = export_points(
            shards_dir,
            out_path,
            split,
            index=index,
            frame_key=None if frame_key is None else parse_frame_key(frame_key),
            color_by=color_by,
            checkpoint=checkpoint,
            seed=seed,
            device=device,
            no_camera=no_camera,
            masked_only=masked_only,
        )
    except (PointExportError, CheckpointError) as err:
        raise click.ClickException(str(err)) from None
    click.echo(
        f"{done.key} ({split} #{done.index}): {done.what}, {done.points:,} points coloured by "
        f"{color_by} [{done.limits[0]:.3g}, {done.limits[1]:.3g}] -> {out_path}"
    )
