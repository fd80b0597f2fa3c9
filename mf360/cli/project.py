"""`mf360 project SCAN --out DIR`: one scan to panorama.npz and false-colour PNGs of its channels."""

from __future__ import annotations

import zipfile
from pathlib import Path

import click
import numpy as np

from mf360._io import atomic_path, write_png
from mf360.channels import continuous, panorama_fields

# What a scan alone gives: the channels the projection computes (mf360/channels.py).
SCAN_FIELDS = panorama_fields()
PICTURED = continuous(SCAN_FIELDS)
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed member dates: the same panorama gives the same bytes


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write arrays as a deflated `.npz` (what np.savez_compressed writes, but with fixed dates), atomically."""
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, array in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            with archive.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.ascontiguousarray(array), allow_pickle=False)


@click.command()
@click.argument("scan", type=click.Path(path_type=Path, dir_okay=False, exists=True))
@click.option(
    "--out",
    "out_dir",
    required=True,
    type=click.Path(path_type=Path, file_okay=False),
    help="Output folder (created).",
)
@click.option("--height", default=64, show_default=True, help="Panorama rows.")
@click.option("--width", default=1024, show_default=True, help="Panorama columns.")
@click.option(
    "--fov-up-deg", default=3.0, show_default=True, help="Elevation of the top edge of row 0."
)
@click.option(
    "--fov-down-deg",
    default=-25.0,
    show_default=True,
    help="Elevation of the bottom edge of the last row.",
)
@click.option(
    "--rows",
    type=click.Choice(["elevation", "ring"]),
    default="elevation",
    show_default=True,
    help="Rows from elevation, or from the laser ring in scan order (falls back to elevation).",
)
@click.option(
    "--row-scale",
    default=4,
    show_default=True,
    type=click.IntRange(min=1),
    help="PNG rows repeated this often (nearest neighbour).",
)
def command(
    scan: Path,
    out_dir: Path,
    height: int,
    width: int,
    fov_up_deg: float,
    fov_down_deg: float,
    rows: str,
    row_scale: int,
) -> None:
    """Project one LiDAR scan (.bin, .pcd, .ply) to range / intensity / height panoramas.

    Writes OUT/panorama.npz (range_m, intensity, height_m float32, index int32 with -1 empty,
    valid bool; all H x W, physical units) and OUT/range_m.png, intensity.png, height_m.png:
    the panorama pixel for pixel (viridis, limits at the 1st / 99th percentile, empty pixels dark
    grey) with azimuth and elevation axes and a colour bar in the channel's unit. Each panorama
    row is repeated --row-scale times (nearest neighbour) so that a 64-row panorama is legible.
    Column W/2 looks forward, W/4 left, 3W/4 right, column 0 backwards; row 0 is the highest
    elevation.

    \b
    Example:
      mf360 project velodyne_points/data/0000003000.bin --out pano/ --width 2048
    """
    from mf360.channels import channel
    from mf360.datasets.scan import ScanError, read_scan
    from mf360.projection import SphericalProjection
    from mf360.viz.figures import Elevation, compose, robust_limits
    from mf360.viz.panels import View, channel_panel

    try:
        projection = SphericalProjection(height, width, fov_up_deg, fov_down_deg, rows)
    except ValueError as err:
        raise click.UsageError(str(err)) from None
    try:
        points = read_scan(scan)
    except ScanError as err:
        raise click.ClickException(str(err)) from None
    pano = projection.project(points)

    arrays = {**pano.channels(SCAN_FIELDS), "valid": pano.valid}
    write_npz(out_dir / "panorama.npz", arrays)
    # Ring rows are not evenly spaced in elevation: no elevation ticks for them.
    ticks = Elevation(fov_up_deg, fov_down_deg) if pano.row_mode == "elevation" else None
    view = View(row_scale, ticks)
    caption = f"{scan.name}: {int(pano.valid.sum()):,} of {height * width:,} pixels hold a point"
    for name in PICTURED:
        values = getattr(pano, name)
        limits = robust_limits([values], [pano.valid])
        title = f"{channel(name).description}   (no return: dark grey)"
        panel = channel_panel(values, pano.valid, name, limits, view, title=title)
        write_png(out_dir / f"{name}.png", compose([panel], caption=caption).image)

    note = f" ({pano.note})" if pano.note else ""
    click.echo(
        f"{scan.name}: {int(pano.valid.sum()):,} of {height * width:,} pixels valid from "
        f"{pano.num_points:,} points; dropped {pano.num_dropped_fov:,} outside the FOV, "
        f"{pano.num_dropped_origin:,} at the origin, {pano.num_dropped_nonfinite:,} not finite; "
        f"rows: {pano.row_mode}{note} -> {out_dir}"
    )
