"""numba kernels of the projection: one fused pass over the points, one over the pixels.

Imported only through `mf360.projection.spherical._kernels()`, which falls back to the numpy path
when numba is absent. The point pass works in blocks of `_BLOCK` points: a branch-free loop that
LLVM vectorises computes each point's range (float32 of the float64 square root, as
`spherical._range_m`) and its two table bins (float32, the operations of `pixels.pixel_ids` in
the same order, so the same bins), then a scalar loop looks the bins up in the int16 / int8
tables of `pixels.compact_tables` and keeps the nearest point of each pixel. The few points the
tables cannot place take the float64 formula (libm `asin` / `atan2`, the operations of
`pixels.formula_pixel_ids` in the same order), only the part of it the tables left open; tests
compare both paths point by point. Compiled once per machine (`cache=True` stores the machine code
beside this file, or in `NUMBA_CACHE_DIR`). `fastmath` stays off so that every float operation
rounds as written; `error_model="numpy"` drops Python's zero-division checks (a division by zero
gives inf / NaN, which the kernel classifies itself), which is what lets LLVM vectorise.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from mf360.projection.pixels import _OUTSIDE, _UNSAFE

_LOW32 = np.uint64(0xFFFFFFFF)
_SHIFT = np.uint64(32)
_BLOCK = 512  # points per block: the block's bins stay in L1 between the two loops
# Range bits below 2^-100 (float32 0x0D800000): the float32 quotient z / r loses its relative
# accuracy among subnormals, so such points take the formula. Bits at or above 0x7F800000 are
# inf / NaN. One unsigned comparison `bits - _TINY_BITS >= _RARE_SPAN` catches all three (and 0).
_TINY_BITS = np.uint32(0x0D800000)
_RARE_SPAN = np.uint32(0x7F800000 - 0x0D800000)
_INF_BITS = np.uint32(0x7F800000)
_KEPT, _FOV, _ORIGIN, _NONFINITE = 0, 1, 2, 3  # what happened to a point

_jit = numba.njit(cache=True, nogil=True, error_model="numpy")


@_jit
def formula_row(z, r64, height, fov_up_rad, fov_down_rad):
    """The row of `pixels.formula_pixel_ids` for one point (float64); -1 outside the vertical FOV.

    Args:
        z: float64 z in metres; r64: sqrt(x * x + y * y + z * z) in float64, > 0.
    """
    fov = fov_up_rad - fov_down_rad
    row = math.floor((1.0 - (math.asin(z / r64) - fov_down_rad) / fov) * height)
    return row if 0 <= row < height else -1


@_jit
def formula_col(x, y, width):
    """The column of `pixels.formula_pixel_ids` for one point (float64 x, y, not both 0)."""
    col = math.floor(0.5 * (1.0 + -math.atan2(y, x) / math.pi) * width)
    return 0 if col == width else col  # yaw == pi: straight back, column 0


@_jit
def formula_pixel(x, y, z, r64, height, width, fov_up_rad, fov_down_rad):
    """`pixels.formula_pixel_ids` for one point (float64, same operations and order); -1 outside.

    Args:
        x, y, z: float64 coordinates in metres; r64: sqrt(x * x + y * y + z * z) in float64, > 0.
    """
    row = formula_row(z, r64, height, fov_up_rad, fov_down_rad)
    if row < 0:
        return -1
    return row * width + formula_col(x, y, width)


@_jit
def _block_bins(flat, m, bits, row_bin, col_bin):
    """Range bits and table bins of a block of points; no branches, so LLVM vectorises it.

    Args:
        flat: (4 B,) float32 x, y, z, intensity of B points, point after point (a block of the
            scan, flattened: constant-stride indexing is what LLVM turns into vector shuffles;
            2-D indexing here was 3x slower).
        m: table bins M.
        bits: (>= B,) uint32 out: bits of float32(sqrt(x^2 + y^2 + z^2) in float64); the bits of
            +inf where the intensity is not finite (the point is dropped as non-finite).
        row_bin: (>= B,) int32 out: bin of s = z / r in `pixels._row_table`, as
            `pixels.pixel_ids` computes it; always in [0, M]: float32(r) >= |z| always, and a
            NaN s (r = 0 or non-finite coordinates; the range bits send the point to `_rare`) gives 0.
        col_bin: (>= B,) int32 out: bin of the pseudo-angle t in `pixels._column_table`, as
            `pixels.pixel_ids` computes it; M + 1 (an unsafe entry) where t is NaN (x = y = 0).
    """
    half = np.float32(m / 2)
    minus_quarter = np.float32(-m / 4)
    one = np.float32(1.0)
    for k in range(flat.shape[0] // 4):
        x = flat[4 * k]
        y = flat[4 * k + 1]
        z = flat[4 * k + 2]
        x64, y64, z64 = np.float64(x), np.float64(y), np.float64(z)
        r = np.float32(math.sqrt(x64 * x64 + y64 * y64 + z64 * z64))
        bits[k] = r.view(np.uint32) if math.isfinite(flat[4 * k + 3]) else _INF_BITS
        u = z / r * half + half  # s in [-1, 1] (r >= |z|), bin in [0, M] for finite r > 0
        row_bin[k] = np.int32(u) if u >= 0 else np.int32(0)
        t = np.float32(math.copysign(one - x / (abs(x) + abs(y)), y)) * minus_quarter + half
        col_bin[k] = np.int32(t) if t >= 0 else np.int32(m + 1)  # t in [0, M] unless NaN


@_jit
def _block_pixels(size, bits, row_bin, col_bin, row_table, col_table, width, pix):
    """Pixel id of each point of a block from the tables, -1 where `_rare` must decide.

    Branch-free (one select per point), so the scalar loop after it only branches on the rare
    points. Unsigned bins: no negative-index wraparound code.

    Args:
        size: points in the block.
        bits, row_bin, col_bin: `_block_bins`' outputs.
        row_table, col_table: `pixels.compact_tables`.
        width: panorama columns W.
        pix: (>= size,) int32 out.
    """
    for k in range(size):
        row = row_table[np.uint32(row_bin[k])]
        col = col_table[np.uint32(col_bin[k])]
        ordinary = (np.uint32(bits[k] - _TINY_BITS) < _RARE_SPAN) & ((row | col) >= 0)
        pix[k] = np.int32(row) * np.int32(width) + np.int32(col) if ordinary else np.int32(-1)


@_jit
def _rare(points, i, bits, row, col, height, width, fov_up_rad, fov_down_rad):
    """(pixel or -1, what happened) for a point the tables did not place, or a dropped one.

    Args:
        points: the scan; i: the point's index.
        bits: its range bits from `_block_bins` (+inf's where the intensity is not finite).
        row, col: its entries in the tables (the row entry is meaningless for tiny ranges).
    """
    if bits >= _INF_BITS:
        return -1, _NONFINITE  # NaN or inf anywhere, or a range beyond float32
    if bits == 0:
        return -1, _ORIGIN
    if row == _OUTSIDE and bits >= _TINY_BITS:
        return -1, _FOV
    x = np.float64(points[i, 0])
    y = np.float64(points[i, 1])
    z = np.float64(points[i, 2])
    r64 = math.sqrt(x * x + y * y + z * z)
    if bits < _TINY_BITS:  # the float32 bins are not to be trusted: the whole formula
        pix = formula_pixel(x, y, z, r64, height, width, fov_up_rad, fov_down_rad)
        return pix, _FOV if pix < 0 else _KEPT
    if row == _UNSAFE:
        row = formula_row(z, r64, height, fov_up_rad, fov_down_rad)
        if row < 0:
            return -1, _FOV
    if col == _UNSAFE:  # also x = y = 0 (straight up or down), the formula's atan2(0, 0) = 0
        col = formula_col(x, y, width)
    return np.int64(row) * width + col, _KEPT


@_jit
def project_points(points, col_table, row_table, m, height, width, fov_up_rad, fov_down_rad, pano):
    """Range, drop reason, pixel and nearest-wins for every point, then the channels per pixel.

    Each point offers the key (float32 range bits << 32) | point index to its pixel, and the pixel
    keeps the smaller key: bits of a positive float32 order like its value, so one unsigned
    comparison picks the nearest point and, among equal ranges, the lower index. The key of a
    pixel lives in the output arrays themselves (range bits in `range_m`, index in `index`; an
    empty pixel holds +inf, -1, which every kept point beats), so there is no scratch array to
    fill and read back. Dropped points go to a spare slot (index H * W) and the minimum is taken
    without a branch, so the loop only branches on rare events (drops, points the tables cannot
    place, tiny ranges).

    Args:
        points: (N, 4) float32 x, y, z, intensity, C-contiguous.
        col_table, row_table: `pixels.compact_tables(H, W, ...)` (M + 2 entries each).
        m: table bins M (`pixels._LUT_BINS`).
        height, width: panorama rows H and columns W.
        fov_up_rad, fov_down_rad: the vertical field of view (for the formula).
        pano: (range_m, intensity, height_m, index, valid) out, any content on entry:
            range_m (H * W + 1,) float32, intensity and height_m (H * W,) float32, index
            (H * W + 1,) int32, valid (H * W,) bool. On return the first H * W entries hold the
            winning point's values per pixel, 0 / -1 / False where empty; the last entry of
            range_m and index is the spare slot's.
    Returns:
        (dropped outside the FOV, at the origin, non-finite).
    """
    range_m, intensity, height_m, index, valid = pano
    spare = height * width
    range_bits = range_m.view(np.uint32)
    range_bits[:] = _INF_BITS
    index[:] = -1
    counts = np.zeros(4, np.int64)
    n = points.shape[0]
    flat = points.reshape(-1)
    bits = np.empty(_BLOCK, np.uint32)
    row_bin = np.empty(_BLOCK, np.int32)
    col_bin = np.empty(_BLOCK, np.int32)
    pix = np.empty(_BLOCK, np.int32)
    for start in range(0, n, _BLOCK):
        size = min(_BLOCK, n - start)
        _block_bins(flat[4 * start : 4 * (start + size)], m, bits, row_bin, col_bin)
        _block_pixels(size, bits, row_bin, col_bin, row_table, col_table, width, pix)
        for k in range(size):
            p = np.int64(pix[k])
            if p < 0:
                row = row_table[row_bin[k]]
                col = col_table[col_bin[k]]
                exact, what = _rare(
                    points, start + k, bits[k], row, col, height, width, fov_up_rad, fov_down_rad
                )
                counts[what] += 1
                p = spare if exact < 0 else exact
            key = (np.uint64(bits[k]) << _SHIFT) | np.uint64(start + k)
            kept = (np.uint64(range_bits[p]) << _SHIFT) | np.uint64(np.uint32(index[p]))
            key = key if key < kept else kept  # a select, not a branch: winners are unpredictable
            range_bits[p] = np.uint32(key >> _SHIFT)
            index[p] = np.uint32(key & _LOW32).view(np.int32)
    # The pixels: valid and range 0 where empty; then z and intensity of the winners, 0 where
    # empty, in one 8-byte load per pixel: the point's second half read as a uint64 (z in the low
    # 32 bits on a little-endian machine, which `spherical._kernels` requires). Two loops: the
    # first one vectorises.
    for q in range(spare):
        full = index[q] >= 0
        valid[q] = full
        range_bits[q] = range_bits[q] if full else np.uint32(0)
    halves = points.view(np.uint64).reshape(-1)  # (2 N,): x | y, z | intensity of each point
    for q in range(spare):
        i = index[q]
        zi = halves[2 * np.int64(i) + 1] if i >= 0 else np.uint64(0)
        height_m[q] = np.uint32(zi & _LOW32).view(np.float32)
        intensity[q] = np.uint32(zi >> _SHIFT).view(np.float32)
    return counts[_FOV], counts[_ORIGIN], counts[_NONFINITE]


@_jit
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


@_jit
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
