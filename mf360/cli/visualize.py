"""`mf360 visualize`: PNG panoramas, reconstructions, calibration overlays and training curves.

The command checks the options; each mode lives in its own module: visualize_shards (SHARDS_DIR,
drawn by `mf360.viz.shard_pngs`), visualize_overlay (--overlay, `mf360.viz.overlay`),
visualize_metrics (--metrics).
"""

from __future__ import annotations

from pathlib import Path

import click

from mf360.cli.options import (
    ExistingPath,
    apply_threads,
    device_option,
    quiet_option,
    threads_option,
)
from mf360.cli.visualize_metrics import draw_curves
from mf360.cli.visualize_overlay import overlay_mode
from mf360.cli.visualize_shards import shards_mode


@click.command(context_settings={"show_default": True})
@click.argument("source", required=False, type=ExistingPath())  # a shards URL is staged locally
@click.option(
    "--out",
    "out_dir",
    required=True,
    type=click.Path(path_type=Path, file_okay=False),
    help="Folder for the PNGs (created).",
)
@click.option("--split", default="val", help="Split of SHARDS_DIR to draw frames from.")
@click.option(
    "--index",
    "indices",
    type=click.IntRange(min=0),
    multiple=True,
    help="Row of the split to draw (repeatable); the same numbering as `mf360 evaluate`.",
)
@click.option(
    "--count",
    type=click.IntRange(min=1),
    default=None,
    help="Draw this many frames spread evenly over the split (first and last included). [default: 4]",
)
@click.option(
    "--frame",
    "frame_key",
    default=None,
    help="SEQ:FRAME, e.g. 0:12 or 2013_05_28_drive_0000_sync:12 (a shards frame, or the --overlay frame).",
)
@click.option(
    "--checkpoint",
    type=click.Path(path_type=Path, exists=True),
    default=None,
    help="A checkpoint or RUN_DIR: also write reconstruction panels with / without camera features.",
)
@click.option(
    "--seed",
    default=0,
    help="Mask seed of the reconstructions (one of `mf360 evaluate --mask-seeds`).",
)
@device_option()
@click.option(
    "--overlay",
    is_flag=True,
    help="SOURCE is a KITTI-360 root: draw the --frame scan into the camera images (--camera).",
)
@click.option(
    "--camera",
    "overlay_cameras",
    default=None,
    help="With --overlay: comma-separated cameras to draw into (e.g. image_00). [default: image_02,image_03]",
)
@click.option(
    "--metrics",
    type=click.Path(path_type=Path, exists=True),
    default=None,
    help="A metrics.csv (or RUN_DIR): plot the training curves.",
)
@click.option(
    "--row-scale",
    default=4,
    type=click.IntRange(min=1),
    help="Every panorama row is drawn this many pixels tall (nearest neighbour).",
)
@click.option(
    "--allow-incomplete", is_flag=True, help="Draw from the shards of an interrupted conversion."
)
@threads_option()
@quiet_option()
def command(
    source: Path | None,
    out_dir: Path,
    split: str,
    indices: tuple[int, ...],
    count: int | None,
    frame_key: str | None,
    checkpoint: Path | None,
    seed: int,
    device: str,
    overlay: bool,
    overlay_cameras: str | None,
    metrics: Path | None,
    row_scale: int,
    allow_incomplete: bool,
    threads: int | None,
    quiet: bool,
) -> None:
    """Write PNGs that show every stage: panoramas, camera, reconstructions, overlays, curves.

    SOURCE is a converted SHARDS_DIR, or with --overlay a KITTI360_ROOT. Files are written
    atomically and named so that `ls OUT` reads like a report:

    \b
      IIII_SEQUENCE_FFFFFFFFFF_camera.png       camera image of the frame (FOV-matched)
      IIII_SEQUENCE_FFFFFFFFFF_range_m.png      range [m]          \\
      IIII_SEQUENCE_FFFFFFFFFF_intensity.png    intensity           > viridis, colour bar,
      IIII_SEQUENCE_FFFFFFFFFF_height_m.png     height [m]         /  no return: dark grey
      IIII_SEQUENCE_FFFFFFFFFF_overview.png     camera above the three channels
      IIII_SEQUENCE_FFFFFFFFFF_recon_<ch>.png   with --checkpoint: camera, masked input,
                                                reconstruction with / without camera, target
      SEQUENCE_FFFFFFFFFF_overlay_image_02.png  with --overlay: scan points in each --camera
      training_curves.png                       with --metrics
    IIII is the row of the split (the sample id `mf360 evaluate` uses), FFFFFFFFFF the frame id.

    Panoramas: column 0 looks backwards, W/4 left, W/2 forwards, 3W/4 right; colour limits are the
    1st / 99th percentile of the frame's valid pixels (shared by the panels of a reconstruction).
    In crop mode the camera's left half is image_02 (left camera), its right half image_03.

    \b
    Examples:
      mf360 visualize shards/ --out png/ --split val --count 8
      mf360 visualize shards/ --out png/ --split test --index 3 --checkpoint run/
      mf360 visualize kitti360/ --overlay --frame 0:12 --out png/
      mf360 visualize kitti360/ --overlay --frame 0:12 --camera image_00 --out png/
      mf360 visualize --metrics run/metrics.csv --out png/
    """
    written: list[Path] = []
    if source is None and metrics is None:
        raise click.UsageError("give SHARDS_DIR, KITTI360_ROOT with --overlay, or --metrics CSV")
    if overlay and source is None:
        raise click.UsageError("--overlay needs a KITTI360_ROOT")
    apply_threads(threads)
    if overlay and (checkpoint is not None or indices or count is not None):
        raise click.UsageError(
            "--overlay draws one --frame of a KITTI-360 root; --checkpoint, "
            "--index and --count apply to SHARDS_DIR"
        )
    if indices and count is not None:
        raise click.UsageError("--index and --count exclude each other")
    if overlay_cameras is not None and not overlay:
        raise click.UsageError("--camera chooses the cameras of --overlay")
    from mf360.datasets.kitti360.cameras import DEFAULT_CAMERAS, parse_camera_list

    try:
        cameras = parse_camera_list(overlay_cameras) if overlay_cameras else DEFAULT_CAMERAS
    except ValueError as err:
        raise click.BadParameter(str(err), param_hint="--camera") from None
    if metrics is not None:
        draw_curves(metrics, out_dir, written)
    if source is not None and overlay:
        written += overlay_mode(source, frame_key, cameras, out_dir)
    elif source is not None:
        if not source.is_dir():
            raise click.UsageError(
                f"{source}: SOURCE must be a folder (SHARDS_DIR or KITTI360_ROOT)"
            )
        written += shards_mode(
            source,
            out_dir,
            split,
            indices,
            count,
            frame_key,
            checkpoint,
            seed,
            device,
            row_scale,
            allow_incomplete,
            quiet,
        )
    click.echo(f"wrote {len(written)} PNG(s) to {out_dir}")
    for path in [] if quiet else written:
        click.echo(f"  {path.name}")
