"""Read one LiDAR scan: KITTI `.bin` (float32 x, y, z, intensity) or a `.pcd` / `.ply` point cloud."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

_POINT_BYTES = 16  # 4 little-endian float32 per point


class ScanError(ValueError):
    """A scan file that cannot be read; the message names the file."""


def read_scan(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a scan file.

    `.bin` is read with one `np.fromfile` (no intermediate copy); `.pcd` and `.ply` with open3d
    (imported only here), intensity taken from an `intensity` field, else from the first colour
    channel scaled to [0, 1], else 0. NaN and infinite points are kept (the projection counts them).

    Args:
        path: the scan file.
    Returns:
        (N, 4) float32 x, y, z, intensity in the Velodyne frame; (0, 4) for an empty `.bin`.
    Raises:
        ScanError: unknown suffix, a `.bin` size that is not a multiple of 16 bytes, or a file that
            cannot be read.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return _read_bin(path)
    if suffix in (".pcd", ".ply"):
        return _read_open3d(path)
    raise ScanError(f"{path}: unknown scan format {path.suffix!r} (expected .bin, .pcd or .ply)")


def _read_bin(path: Path) -> np.ndarray:
    try:
        size = path.stat().st_size
        if size % _POINT_BYTES:
            raise ScanError(
                f"{path}: size {size} bytes is not a multiple of {_POINT_BYTES} "
                "(4 float32 x, y, z, intensity per point); the file is truncated or not a KITTI scan"
            )
        return np.fromfile(path, dtype="<f4").astype(np.float32, copy=False).reshape(-1, 4)
    except OSError as err:
        raise ScanError(f"{path}: cannot read scan: {err.strerror or err}") from err


def _read_open3d(path: Path) -> np.ndarray:
    import open3d as o3d  # heavy; only for point-cloud files

    if not path.is_file():
        raise ScanError(f"{path}: no such file")
    cloud = o3d.t.io.read_point_cloud(
        str(path), remove_nan_points=False, remove_infinite_points=False
    )
    if "positions" not in cloud.point or len(cloud.point.positions) == 0:
        # open3d signals unreadable files with a warning and an empty cloud, not an exception.
        raise ScanError(f"{path}: open3d could not read any points from this file")
    xyz = cloud.point.positions.numpy()
    points = np.zeros((xyz.shape[0], 4), dtype=np.float32)
    points[:, :3] = xyz
    if "intensity" in cloud.point:
        points[:, 3] = cloud.point.intensity.numpy().reshape(xyz.shape[0], -1)[:, 0]
    elif "colors" in cloud.point:
        red = cloud.point.colors.numpy()[:, 0]
        # Integer colours are stored 0..max of their type (uint8 for open3d's own files); floats 0..1.
        scale = np.iinfo(red.dtype).max if np.issubdtype(red.dtype, np.integer) else 1.0
        points[:, 3] = red / scale
    return points
