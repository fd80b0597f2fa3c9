"""Panoramas (original or reconstructed) back to coloured point clouds.

Every valid pixel becomes one point along its pixel-centre ray at the stored range
(`SphericalProjection.unproject`); that is all a reconstruction (which has no point indices)
allows, so an original panorama comes back within range * (pi / W + fov / 2H) of its points.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from mf360.channels import CHANNELS
from mf360.projection.spherical import SphericalProjection
from mf360.viz.colormap import colorize
from mf360.viz.figures import robust_limits


def color_channels() -> tuple[str, ...]:
    """Channels points can be coloured by: the continuous registry channels (mf360/channels.py)."""
    return tuple(c.name for c in CHANNELS.values() if c.kind == "continuous")


@dataclass(frozen=True, eq=False)
class ColoredPoints:
    """A point cloud with one RGB colour per point.

    Attributes:
        xyz: (M, 3) float32 x, y, z in the Velodyne frame, metres.
        rgb: (M, 3) uint8 colours.
        values: (M,) float32 the coloured channel at each point.
        pixels: (M, 2) int64 (row, col) of each point's panorama pixel.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    values: np.ndarray
    pixels: np.ndarray


def projection_from_manifest(manifest: Mapping[str, Any]) -> SphericalProjection:
    """The projection a dataset was converted with; raises ValueError for ring rows (no fixed pitch)."""
    from mf360.shards.manifest import manifest_projection

    projection = manifest_projection(dict(manifest))
    if projection is None:
        raise ValueError(
            "this dataset was converted with --rows ring: its rows have no fixed elevation, "
            "so pixels cannot be unprojected to points"
        )
    return projection


def panorama_points(
    projection: SphericalProjection,
    channels: Mapping[str, np.ndarray],
    valid: np.ndarray,
    color_by: str = "range_m",
    limits: tuple[float, float] | None = None,
    cmap: str = "viridis",
) -> ColoredPoints:
    """Unproject the valid pixels of a panorama and colour them by one channel.

    Args:
        projection: the dataset's projection (elevation rows).
        channels: channel name (at least range_m and `color_by`) -> (H, W) float arrays in
            physical units
            (a reconstruction may hold negative ranges: those pixels are left out).
        valid: (H, W) bool, pixels to export.
        color_by: the channel that sets the colour.
        limits: colour limits; default its 1st / 99th percentile over the exported pixels.
    """
    if color_by not in color_channels():
        raise ValueError(f"color_by must be one of {color_channels()}, got {color_by!r}")
    range_m = np.asarray(channels["range_m"], dtype=np.float32)
    keep = np.asarray(valid, bool) & np.isfinite(range_m) & (range_m > 0)
    xyz = projection.unproject_pixels(range_m, keep)
    rows, cols = np.nonzero(keep)  # the row-major order unproject uses
    values = np.asarray(channels[color_by], dtype=np.float32)[rows, cols]
    if limits is None:
        limits = robust_limits([values], [np.ones(values.shape, bool)])
    rgb = colorize(values[None, :], np.ones((1, values.size), bool), *limits, cmap=cmap)[0]
    return ColoredPoints(xyz, rgb, values, np.stack([rows, cols], axis=1).astype(np.int64))
