"""numba kernels of the projection: one fused pass over the points, one over the pixels.

Imported only through `mf360.projection.spherical._kernels()`, which falls back to the numpy path
when numba is absent. The kernels use the lookup tables of `pixels.pixel_ids` (in int16 / int8,
`pixels.compact_tables`) and leave every point the tables cannot decide to
`pixels.formula_pixel_ids` (numpy), so both paths give the same pixels by construction; tests
compare them point by point. Compiled once per machine
(`cache=True` stores the machine code beside this file, or in `NUMBA_CACHE_DIR`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from mf360.projection.pixels import _OUTSIDE, _UNSAFE


@numba.njit(cache=True, nogil=True)
def project_points(points, col_table, row_table, m, width, best_r, best_i, undecided, undecided_r):
    """Range, drop reasons, pixel by table look-up and nearest-wins for every point, in one pass.

    Args:
        points: (N, 4) float32 x, y, z, intensity, C-contiguous.
        col_table, row_table: `pixels.compact_tables(H, W, ...)` (M + 1 entries each).
        m: table bins M (`pixels._LUT_BINS`).
        width: panorama columns W.
        best_r: (H * W,) float32, +inf on entry; range of the winning point per pixel on return.
        best_i: (H * W,) int32, -1 on entry; index of the winning point per pixel.
        undecided: (N,) int64 out: indices of the points the tables cannot place (first k used).
        undecided_r: (N,) float32 out: their ranges.
    Returns:
        (k undecided, dropped outside the FOV, at the origin, non-finite).
    """
    n_undecided = n_fov = n_origin = n_nonfinite = 0
    quarter = m / 4.0
    half = m / 2.0
    for i in range(points.shape[0]):
        x = np.float64(points[i, 0])
        y = np.float64(points[i, 1])
        z = np.float64(points[i, 2])
        # float32(sqrt(x^2 + y^2 + z^2) in float64): the stored range, as `spherical._range_m`.
        r64 = math.sqrt(x * x + y * y + z * z)
        r = np.float32(r64)
        if not (math.isfinite(r) and math.isfinite(points[i, 3])):
            n_nonfinite += 1  # NaN or inf anywhere, or a range beyond float32
            continue
        if r == 0:
            n_origin += 1
            continue
        # Table bins in float64, more accurate than the numpy path's float32 (both stay far inside
        # the tables' margin): s = z / r for the row, the pseudo-angle t for the column. No clamp
        # is needed: a sum of squares never rounds below z * z, so s is in [-1, 1], |x| / den is
        # at most 1, so t is in [-2, 2]; the bins' end points are exact and rounding is monotone,
        # so both bins lie in [0, M].
        row = row_table[int((z / r64 + 1.0) * half)]
        if row == _OUTSIDE:
            n_fov += 1
            continue
        den = abs(x) + abs(y)
        col = _UNSAFE
        if den > 0.0:  # x = y = 0 (straight up or down): the formula decides
            t = math.copysign(1.0 - x / den, y)
            col = col_table[int(half - t * quarter)]
        if row == _UNSAFE or col == _UNSAFE:
            undecided[n_undecided] = i
            undecided_r[n_undecided] = r
            n_undecided += 1
            continue
        p = np.int64(row) * width + col
        if r < best_r[p]:  # points come in index order: on a tie the earlier one stays
            best_r[p] = r
            best_i[p] = i
    return n_undecided, n_fov, n_origin, n_nonfinite


@numba.njit(cache=True, nogil=True)
def scatter(pix, range_m, point_index, best_r, best_i):
    """Nearest wins (ties: lower point index) for points with known pixel ids; returns pix < 0 count.

    Args:
        pix: (K,) int32 pixel id, -1 outside the FOV.
        range_m: (K,) float32 range of each point.
        point_index: (K,) integer index of each point in the scan (any order).
        best_r, best_i: as in `project_points`, updated in place.
    """
    n_fov = 0
    for k in range(pix.shape[0]):
        p = pix[k]
        if p < 0:
            n_fov += 1
            continue
        r = range_m[k]
        i = np.int32(point_index[k])
        if r < best_r[p] or (r == best_r[p] and i < best_i[p]):
            best_r[p] = r
            best_i[p] = i
    return n_fov


@numba.njit(cache=True, nogil=True)
def finish(points, best_r, best_i, range_m, intensity, height_m, valid):
    """Per-pixel channels of the winners: (H * W,) outputs, 0 / False where no point landed."""
    for p in range(best_i.shape[0]):
        i = best_i[p]
        if i >= 0:
            range_m[p] = best_r[p]
            intensity[p] = points[i, 3]
            height_m[p] = points[i, 2]
            valid[p] = True
        else:
            range_m[p] = 0.0
            intensity[p] = 0.0
            height_m[p] = 0.0
            valid[p] = False


@numba.njit(cache=True, nogil=True)
def sweep_rings(yaw, step, direction, max_rings, ring, past_seam):
    """`rings.unfold_rings`' sweep in one loop: the same float64 operations in the same order.

    Args:
        yaw: (N,) float64 azimuth in scan order.
        step: (N - 1,) float64 azimuth steps wrapped to [-pi, pi] (as `unfold_rings` computes them).
        direction: +1.0 or -1.0, the rotation sense.
        max_rings: give up past this many rings.
        ring: (N,) intp out: ring index of each point.
        past_seam: (N,) float64 out: rotation past the seam, in [0, 2 pi).
    Returns:
        The number of rings, or -1 when there are more than `max_rings`.
    """
    two_pi = 2.0 * np.pi
    rotation = 0.0  # turned since the first point (numpy: a running cumsum, same order)
    rotation_at_start = 0.0
    rings = 1
    ring[0] = 0
    past_seam[0] = 0.0 * direction  # direction * (yaw[0] - yaw[0])
    for i in range(1, yaw.shape[0]):
        rotation += direction * step[i - 1]
        p = direction * (yaw[i] - yaw[0])
        if p < 0:
            p += two_pi
        past_seam[i] = p
        if p - past_seam[i - 1] < -np.pi and rotation - rotation_at_start > np.pi:
            rings += 1
            if rings > max_rings:
                return -1
            rotation_at_start = rotation
        ring[i] = rings - 1
    return rings
