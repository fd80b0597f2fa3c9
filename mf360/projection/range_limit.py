"""Points beyond the sensor's range are dropped before the projection, and counted.

A corrupt scan may hold points at x = 1e30: finite, inside the FOV, so the projection keeps them
and one such pixel makes the dataset's `range_m` standard deviation 1e27. No real return lies
beyond the sensor's maximum range (the Velodyne HDL-64E of KITTI, KITTI-360 and SemanticKITTI:
120 m, `DEFAULT_MAX_RANGE_M`), so `drop_beyond_range` drops points whose 3-D range (float64)
exceeds it and says how many. A dropped point keeps its place in the scan (its x, y, z become
NaN, which the projection drops): point indices, per-point labels and ring order stay aligned.

One pass over the points without allocating (a numba loop) finds that nothing
is to be dropped, the common case; only a scan with such points pays for a mask and a copy.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np

DEFAULT_MAX_RANGE_M = 120.0  # Velodyne HDL-64E S2/S3 data sheet: "120 m range"


def _count_far_numpy(points: np.ndarray, max_sq: float) -> int:
    return int(np.count_nonzero(_far_mask(points, max_sq)))


@functools.cache
def _count_far() -> Callable[[np.ndarray, float], int]:
    """The counting loop: numba when installed, else numpy."""
    try:
        import numba
    except ImportError:
        return _count_far_numpy

    @numba.njit(cache=True, nogil=True)
    def count_far(points: np.ndarray, max_sq: float) -> int:  # pragma: no cover (compiled)
        n = 0
        for i in range(points.shape[0]):
            x, y, z = np.float64(points[i, 0]), np.float64(points[i, 1]), np.float64(points[i, 2])
            sq = x * x + y * y + z * z
            if max_sq < sq < math.inf:
                n += 1
        return n

    return count_far


def _far_mask(points: np.ndarray, max_sq: float) -> np.ndarray:
    xyz = points[:, :3].astype(np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        sq = np.einsum("ij,ij->i", xyz, xyz)
    return (sq > max_sq) & np.isfinite(sq)


def drop_beyond_range(points: np.ndarray, max_range_m: float | None) -> tuple[np.ndarray, int]:
    """The scan with its finite points beyond `max_range_m` made NaN, and how many there were.

    Args:
        points: (N, 4) float32 x, y, z, intensity in the Velodyne frame, in scan order.
        max_range_m: the largest 3-D range kept, metres; None keeps every point.
    Returns:
        ((N, 4) the same array when nothing is dropped, else a copy with x, y, z = NaN at the
        dropped points; the number dropped).
    """
    if max_range_m is None or points.shape[0] == 0:
        return points, 0
    max_sq = float(max_range_m) ** 2
    far = _count_far()(np.ascontiguousarray(points), max_sq)
    if far == 0:
        return points, 0
    out = points.copy()
    out[_far_mask(points, max_sq), :3] = np.nan
    return out, far
