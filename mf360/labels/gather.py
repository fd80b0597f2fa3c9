"""Per-point class labels onto the panorama (through the winning point) and predictions back to points.

Pixel <- point: a pixel takes the label of the point that won it in the projection (the nearest,
ties to the lower index: `Panorama.index`), exactly like range, intensity and height; an empty
pixel is 0 (unlabelled / ignore). Labels are categorical: never interpolated, never normalised.

Point <- pixel: every point of the scan, occluded ones included, takes the prediction of the pixel
it projects to (the nearest-pixel rule of range-image segmentation); points the projection drops
(outside the vertical FOV, at the origin, not finite) get no prediction and are reported as such.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mf360.projection.pixels import formula_pixel_ids
from mf360.projection.spherical import Panorama, SphericalProjection

IGNORE = 0  # class id of unlabelled / ignored pixels and points


@dataclass(frozen=True, eq=False)
class LabelPanorama:
    """The label channel of one scan and the point index that produced it.

    Attributes:
        label: (H, W) class id of each pixel's winning point (dtype of the point labels), 0 where
            empty.
        index: (H, W) int32 index of the winning point in the scan, -1 where empty.
    """

    label: np.ndarray
    index: np.ndarray


def gather_labels(panorama: Panorama, point_labels: np.ndarray) -> LabelPanorama:
    """The label panorama of a projected scan.

    Args:
        panorama: the projection of the scan the labels belong to.
        point_labels: (N,) unsigned integer class ids (training ids, 0 = ignore), one per input
            point of the scan, in the scan's order.
    Returns:
        The label channel and the per-pixel point index.
    Raises:
        ValueError: a label count that is not the scan's point count, or non-integer labels.
    """
    labels = np.asarray(point_labels)
    if labels.ndim != 1 or labels.shape[0] != panorama.num_points:
        raise ValueError(
            f"{labels.shape} labels for a scan of {panorama.num_points} points (need one per point)"
        )
    if labels.dtype.kind != "u":
        raise ValueError(f"labels must be unsigned integers, got {labels.dtype}")
    index = panorama.index
    out = np.zeros(index.shape, dtype=labels.dtype)
    if labels.size:
        np.take(labels, index, out=out, mode="wrap")  # -1 reads the last label; reset below
        out[~panorama.valid] = IGNORE
    return LabelPanorama(label=out, index=index.copy())


def point_pixels(projection: SphericalProjection, points: np.ndarray) -> np.ndarray:
    """The pixel every point of a scan projects to, occluded points included.

    Uses the float64 formula of record, which `SphericalProjection.project` reproduces exactly, so
    a winning point's pixel is always the pixel it won.

    Args:
        projection: an elevation-row projection.
        points: (N, 4) x, y, z, intensity in the Velodyne frame.
    Returns:
        (N,) int32 linear pixel id `row * W + col`, -1 for points the projection drops (outside
        the vertical FOV, at the origin, or not finite).
    """
    if projection.rows != "elevation":
        raise ValueError("point_pixels needs elevation rows (ring rows depend on the scan order)")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points must be (N, 4) x, y, z, intensity, got shape {points.shape}")
    xyz = points[:, :3].astype(np.float32, copy=False).astype(np.float64)
    intensity = points[:, 3].astype(np.float32, copy=False)
    with np.errstate(over="ignore"):
        range32 = np.sqrt((xyz * xyz).sum(axis=1)).astype(np.float32)  # as the projection stores it
    kept = np.isfinite(range32) & np.isfinite(intensity) & (range32 > 0)
    out = np.full(points.shape[0], -1, dtype=np.int32)
    if kept.any():
        x, y, z = xyz[kept].T
        out[kept] = formula_pixel_ids(
            x,
            y,
            z,
            projection.height,
            projection.width,
            projection.fov_up_rad,
            projection.fov_down_rad,
        )
    return out


def carry_to_points(pixel_values: np.ndarray, pixels: np.ndarray, fill: int = IGNORE) -> np.ndarray:
    """Pixel predictions back to points by the nearest-pixel rule.

    Args:
        pixel_values: (H, W) per-pixel prediction (class ids).
        pixels: (N,) int32 pixel id of every point (`point_pixels`), -1 = dropped.
        fill: value for dropped points.
    Returns:
        (N,) the prediction of each point's pixel, `fill` for dropped points.
    """
    flat = np.asarray(pixel_values).reshape(-1)
    pixels = np.asarray(pixels)
    if pixels.size and (pixels.max() >= flat.size or pixels.min() < -1):
        raise ValueError(f"pixel ids must be in -1..{flat.size - 1}")
    out = np.take(flat, np.where(pixels >= 0, pixels, 0))
    out[pixels < 0] = fill
    return out
