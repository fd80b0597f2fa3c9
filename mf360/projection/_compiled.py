"""numba kernels of the projection: one fused pass over the points, one over the pixels.

Imported only through `mf360.projection.spherical._kernels()`, which falls back to the numpy path
when numba is absent. The point pass classifies with the lookup tables of `pixels.pixel_ids` (in
int16 / int8, `pixels.compact_tables`) and evaluates the float64 formula itself (libm `asin` /
`atan2`, the operations of `pixels.formula_pixel_ids` in the same order) for the few points the
tables cannot place; tests compare both paths point by point. Compiled once per machine
(`cache=True` stores the machine code beside this file, or in `NUMBA_CACHE_DIR`); `fastmath` stays
off so that every float operation rounds as written.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from mf360.projection.pixels import _OUTSIDE, _UNSAFE

_EMPTY = np.uint64(0xFFFFFFFFFFFFFFFF)  # key of an empty pixel: above every real key
_LOW32 = np.uint64(0xFFFFFFFF)
_SHIFT = np.uint64(32)


@numba.njit(cache=True, nogil=True)
def formula_pixel(x, y, z, r64, height, width, fov_up_rad, fov_down_rad):
    """`pixels.formula_pixel_ids` for one point (float64, same operations and order); -1 outside.

    Args:
        x, y, z: float64 coordinates in metres; r64: sqrt(x * x + y * y + z * z) in float64, > 0.
    """
    fov = fov_up_rad - fov_down_rad
    row = math.floor((1.0 - (math.asin(z / r64) - fov_down_rad) / fov) * height)
    if not 0 <= row < height:
        return -1
    col = math.floor(0.5 * (1.0 + -math.atan2(y, x) / math.pi) * width)
    if col == width:  # yaw == pi: straight back, column 0
        col = 0
    return row * width + col


@numba.njit(cache=True, nogil=True)
def project_points(
    points, col_table, row_table, m, height, width, fov_up_rad, fov_down_rad, best, pano
):
    """Range, drop reason, pixel and nearest-wins for every point, then the channels per pixel.

    Each point offers the key (float32 range bits << 32) | point index to its pixel, and the pixel
    keeps the smaller key: bits of a positive float32 order like its value, so one unsigned
    comparison picks the nearest point and, among equal ranges, the lower index. Dropped points
    go to a spare slot (index H * W) and the minimum is taken without a branch, so the loop only
    branches on rare events (drops, points the tables cannot place).

    Args:
        points: (N, 4) float32 x, y, z, intensity, C-contiguous.
        col_table, row_table: `pixels.compact_tables(H, W, ...)` (M + 1 entries each).
        m: table bins M (`pixels._LUT_BINS`).
        height, width: panorama rows H and columns W.
        fov_up_rad, fov_down_rad: the vertical field of view (for the formula).
        best: (H * W + 1,) uint64 scratch (any content on entry).
        pano: (range_m, intensity, height_m, index, valid) out: (H * W,) float32 x 3, int32, bool;
            the winning point's values per pixel, 0 / -1 / False where empty (any content on entry).
    Returns:
        (dropped outside the FOV, at the origin, non-finite).
    """
    range_m, intensity, height_m, index, valid = pano
    spare = height * width
    for q in range(spare + 1):
        best[q] = _EMPTY
    n_fov = n_origin = n_nonfinite = 0
    quarter = m / 4.0
    half = m / 2.0
    for i in range(points.shape[0]):
        x = np.float64(points[i, 0])
        y = np.float64(points[i, 1])
        z = np.float64(points[i, 2])
        # float32(sqrt(x^2 + y^2 + z^2) in float64): the stored range, as `spherical._range_m`.
        r64 = math.sqrt(x * x + y * y + z * z)
        r = np.float32(r64)
        p = spare
        if not (math.isfinite(r) and math.isfinite(points[i, 3])):
            n_nonfinite += 1  # NaN or inf anywhere, or a range beyond float32
        elif r == 0:
            n_origin += 1
        else:
            # Table bins in float64, more accurate than the numpy path's float32 (both stay far
            # inside the tables' margin): s = z / r for the row, the pseudo-angle t for the
            # column. No clamp is needed: a sum of squares never rounds below z * z, so s is in
            # [-1, 1], |x| / den is at most 1, so t is in [-2, 2]; the bins' end points are exact
            # and rounding is monotone, so both bins lie in [0, M].
            row = row_table[int((z / r64 + 1.0) * half)]
            den = abs(x) + abs(y)
            col = _UNSAFE
            if den > 0.0:  # x = y = 0 (straight up or down): the formula decides
                t = math.copysign(1.0 - x / den, y)
                col = col_table[int(half - t * quarter)]
            if row == _OUTSIDE:
                n_fov += 1
            elif row == _UNSAFE or col == _UNSAFE:
                exact = formula_pixel(x, y, z, r64, height, width, fov_up_rad, fov_down_rad)
                if exact < 0:
                    n_fov += 1
                else:
                    p = exact
            else:
                p = np.int64(row) * width + col
        key = (np.uint64(r.view(np.uint32)) << _SHIFT) | np.uint64(i)
        kept = best[p]
        best[p] = key if key < kept else kept  # a select, not a branch: winners are unpredictable
    zero = np.float32(0.0)
    for q in range(spare):
        key = best[q]
        full = key != _EMPTY
        i = np.int64(key & _LOW32) if full else 0
        index[q] = i if full else -1
        range_m[q] = np.uint32(key >> _SHIFT).view(np.float32) if full else zero
        intensity[q] = points[i, 3] if full else zero
        height_m[q] = points[i, 2] if full else zero
        valid[q] = full
    return n_fov, n_origin, n_nonfinite


@numba.njit(cache=True, nogil=True)
def scatter(points, pix, range_m, point_index, pano):
    """Nearest wins (ties: lower point index) for points with known pixel ids; returns pix < 0 count.

    Args:
        points: (N, 4) float32 scan (intensity and z of the winners are read from it).
        pix: (K,) int32 pixel id, -1 outside the FOV.
        range_m: (K,) float32 range of each point.
        point_index: (K,) integer index of each point in the scan (any order).
        pano: (range_m, intensity, height_m, index): (H * W,) float32 x 3, 0 on entry, and int32,
            -1 on entry; the winning point's values per pixel on return (untouched where empty).
    """
    best_r, intensity, height_m, best_i = pano
    n_fov = 0
    for k in range(pix.shape[0]):
        p = pix[k]
        if p < 0:
            n_fov += 1
            continue
        r = range_m[k]
        i = np.int32(point_index[k])
        if best_i[p] < 0 or r < best_r[p] or (r == best_r[p] and i < best_i[p]):
            best_r[p] = r
            best_i[p] = i
            intensity[p] = points[i, 3]
            height_m[p] = points[i, 2]
    return n_fov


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
