"""numba kernels of the projection: a pass over the points in blocks, then passes over the pixels.

Imported only through `mf360.projection.spherical._kernels()`, which falls back to the numpy path
when numba is absent. Per block of `_BLOCK` points: a branch-free loop that LLVM vectorises
computes each point's range (float32 of the float64 square root, as `spherical._range_m`) and its
two table bins (float32, the operations of `pixels.pixel_ids` in the same order, so the same
bins); a scalar loop looks the bins up in the int16 / int8 tables of `pixels.compact_tables` and
keeps the nearest point of each pixel (a uint64 key minimum in a scratch array). The
few points the tables cannot place take the float64 formula (libm `asin` / `atan2`, the operations
of `pixels.formula_pixel_ids` in the same order), only the part of it the tables left open; tests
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
_EMPTY = np.uint64(0xFFFFFFFFFFFFFFFF)  # the key of a pixel no point reached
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
            `pixels.pixel_ids` computes it, in [0, M] (float32(r) >= |z| always; a NaN s gives
            0); M + 1 (an unsafe entry) where the range bits are rare (0, below 2^-100, inf or
            NaN), which sends the point to `_rare`.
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
        b = r.view(np.uint32) if math.isfinite(flat[4 * k + 3]) else _INF_BITS
        bits[k] = b
        u = z / r * half + half  # s in [-1, 1] (r >= |z|), bin in [0, M] for finite r > 0
        row = np.int32(u) if u >= 0 else np.int32(0)
        # A rare range (0, tiny, inf or NaN: one unsigned comparison) takes the unsafe bin, so
        # that the scalar loop tests only the table entries.
        row_bin[k] = row if np.uint32(b - _TINY_BITS) < _RARE_SPAN else np.int32(m + 1)
        t = np.float32(math.copysign(one - x / (abs(x) + abs(y)), y)) * minus_quarter + half
        col_bin[k] = np.int32(t) if t >= 0 else np.int32(m + 1)  # t in [0, M] unless NaN


@_jit
def _rare(points, i, bits, row, col, height, width, fov_up_rad, fov_down_rad):
    """(pixel or -1, what happened) for a point the tables did not place, or a dropped one.

    Args:
        points: the scan; i: the point's index.
        bits: its range bits from `_block_bins` (+inf's where the intensity is not finite).
        row, col: its entries in the tables (the row entry is the unsafe one for a rare range).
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
def _unpack(keys, size, range_m, index, valid):
    """Range, index and valid of each pixel from its key; 0 / -1 / False where empty (no key).

    Three outputs and one input: few enough that LLVM's alias checks allow it to vectorise.

    Args:
        keys: (>= size,) uint64 (range bits << 32) | index of each pixel's winner, all ones empty.
        size: pixels; range_m: (>= size,) float32 out; index: (>= size,) int32 out;
        valid: (>= size,) bool out.
    """
    range_bits = range_m.view(np.uint32)
    for q in range(size):
        key = keys[q]
        full = key != _EMPTY
        index[q] = np.uint32(key & _LOW32).view(np.int32)  # empty: all ones, -1
        range_bits[q] = np.uint32(key >> _SHIFT) if full else np.uint32(0)
        valid[q] = full


@_jit
def _gather(points, index, size, intensity, height_m):
    """Intensity and z of each pixel's winning point, 0 where empty, in one 8-byte load per pixel:
    the point's second half read as a uint64 (z in the low 32 bits on a little-endian machine,
    which `spherical._compiled_kernels` requires).

    Empty pixels read point 0 and mask the result with an all-zeros mask made from the index's
    sign bit: arithmetic, not a select, because LLVM turns a select around a load into a branch,
    and whether a pixel is empty is a coin toss on a sparse panorama (64 x 2048: a third empty).

    Args:
        points: (N >= 1, 4) float32 scan, C-contiguous; index: (>= size,) int32 winner, -1 empty.
        size: pixels; intensity, height_m: (>= size,) float32 out.
    """
    halves = points.view(np.uint64).reshape(-1)  # (2 N,): x | y, z | intensity of each point
    intensity_bits = intensity.view(np.uint32)
    height_bits = height_m.view(np.uint32)
    for q in range(size):
        i = np.int64(index[q])
        mask = ~(i >> np.int64(63))  # 0 where i = -1, all ones otherwise
        zi = halves[np.uint64(2) * np.uint64(i & mask) + np.uint64(1)]
        mask32 = np.uint32(np.uint64(mask) & _LOW32)
        height_bits[q] = np.uint32(zi & _LOW32) & mask32
        intensity_bits[q] = np.uint32(zi >> _SHIFT) & mask32


@_jit
def _channels(points, keys, pano):
    """The panorama's channels from the winners' keys (`_unpack`, then `_gather`).

    Args:
        points: (N, 4) float32 scan, C-contiguous; keys: (>= H * W,) uint64 from the scatter.
        pano: (range_m, intensity, height_m, index, valid) out, (H, W) each, C-contiguous.
    """
    range_m, intensity, height_m, index, valid = pano
    size = index.size
    _unpack(keys, size, range_m.reshape(size), index.reshape(size), valid.reshape(size))
    if points.shape[0]:
        _gather(points, index.reshape(size), size, intensity.reshape(size), height_m.reshape(size))
    else:  # no point 0 to read: every pixel is empty
        intensity[:] = 0
        height_m[:] = 0


@_jit
def project_points(points, setup, keys, pano):
    """Range, drop reason, pixel and nearest-wins for every point, then the channels per pixel.

    Each point offers the key (float32 range bits << 32) | point index to its pixel, and the pixel
    keeps the smaller key: bits of a positive float32 order like its value, so one unsigned
    comparison picks the nearest point and, among equal ranges, the lower index. The keys live in
    a scratch array of 8 bytes per pixel (one cache line per point; the range and index arrays
    as the key took two), filled with all ones (empty: every kept point beats it). Dropped points
    go to a spare slot (index H * W) and the minimum is taken without a branch, so the loop only
    branches on rare events (drops, points the tables cannot place, tiny ranges).

    Args:
        points: (N, 4) float32 x, y, z, intensity, C-contiguous.
        setup: (col_table, row_table, m, height, width, fov_up_rad, fov_down_rad), one tuple
            (a numba call's cost grows with its arguments: ~10 us less with the caches cold):
            `pixels.compact_tables(H, W, ...)` (M + 2 entries each), the table bins M
            (`pixels._LUT_BINS`), panorama rows H and columns W, the vertical field of view.
        keys: (H * W + 1,) uint64 scratch, any content on entry.
        pano: (range_m, intensity, height_m, index, valid) out, (H, W) each, C-contiguous, any
            content on entry: float32 x 3, int32, bool. On return the winning point's values
            per pixel, 0 / -1 / False where empty.
    Returns:
        (dropped outside the FOV, at the origin, non-finite).
    """
    col_table, row_table, m, height, width, fov_up_rad, fov_down_rad = setup
    spare = height * width
    keys[:] = _EMPTY
    # Touch every cache line of both tables in order, a stream the prefetcher follows, instead of
    # missing them one by one in the first ring's order (2 - 8 % less time after the caches were
    # cleared by other work, e.g. the benchmark's conventional run; as fast when they are warm).
    touched = np.int64(0)
    for j in range(0, col_table.shape[0], 32):
        touched += col_table[j]
    for j in range(0, row_table.shape[0], 64):
        touched += row_table[j]
    keys[spare] = np.uint64(touched)  # kept alive; the spare slot's key is never a result
    counts = np.zeros(4, np.int64)
    n = points.shape[0]
    flat = points.reshape(-1)
    bits = np.empty(_BLOCK, np.uint32)
    row_bin = np.empty(_BLOCK, np.int32)
    col_bin = np.empty(_BLOCK, np.int32)
    for start in range(0, n, _BLOCK):
        size = min(_BLOCK, n - start)
        _block_bins(flat[4 * start : 4 * (start + size)], m, bits, row_bin, col_bin)
        for k in range(size):
            # Unsigned bins: no negative-index wraparound code.
            row = row_table[np.uint32(row_bin[k])]
            col = col_table[np.uint32(col_bin[k])]
            b = bits[k]
            p = np.uint64(np.int64(row) * np.int64(width) + np.int64(col))
            # The tables place the point unless an entry is unsafe / outside (also for a rare
            # range: `_block_bins` gave it the unsafe bin).
            if (row | col) < 0:
                exact, what = _rare(
                    points, start + k, b, row, col, height, width, fov_up_rad, fov_down_rad
                )
                counts[what] += 1
                p = np.uint64(spare) if exact < 0 else np.uint64(exact)
            key = (np.uint64(b) << _SHIFT) | np.uint64(start + k)
            kept = keys[p]
            # A select, not a branch: winners are unpredictable.
            keys[p] = key if key < kept else kept
    _channels(points, keys, pano)
    return counts[_FOV], counts[_ORIGIN], counts[_NONFINITE]


@_jit
def scatter(points, pix, range_m, point_index, keys, pano):
    """Nearest wins (ties: lower point index) for points with known pixel ids; returns pix < 0 count.

    The same uint64 key minimum as `project_points`, in the same scratch array, without a branch
    on "does it win", and the same passes over the pixels.

    Args:
        points: (N, 4) float32 scan, C-contiguous (intensity and z of the winners are read from it).
        pix: (K,) int32 pixel id, -1 outside the FOV.
        range_m: (K,) float32 range of each point, finite and > 0, contiguous.
        point_index: (K,) uint64 index of each point in the scan, increasing.
        keys: (H * W,) uint64 scratch, any content on entry.
        pano: (range_m, intensity, height_m, index, valid) out, as in `project_points`.
    """
    keys[:] = _EMPTY
    bits = range_m.view(np.uint32)
    n_fov = 0
    for k in range(pix.shape[0]):
        p = pix[k]
        if p < 0:
            n_fov += 1
            continue
        key = (np.uint64(bits[k]) << _SHIFT) | point_index[k]
        kept = keys[p]
        keys[p] = key if key < kept else kept
    _channels(points, keys, pano)
    return n_fov


@_jit
def range_m(points, out):
    """`spherical._range_m` in one loop: float32(sqrt(x^2 + y^2 + z^2) in float64), same order.

    Args:
        points: (N, 4) float32; out: (N,) float32.
    """
    for k in range(points.shape[0]):
        x = np.float64(points[k, 0])
        y = np.float64(points[k, 1])
        z = np.float64(points[k, 2])
        out[k] = np.float32(math.sqrt(x * x + y * y + z * z))


@_jit
def ring_pixels(ring, yaw, width, out):
    """ring * W + `pixels.column_of_yaw(yaw, W)` as int32, the same float64 operations.

    Args:
        ring: (N,) intp ring (row) of each point; yaw: (N,) float64 azimuth; out: (N,) int32.
    """
    for k in range(ring.shape[0]):
        col = math.floor(0.5 * (1.0 + yaw[k] / math.pi) * width)
        col = 0 if col == width else col
        out[k] = np.int32(ring[k] * width + col)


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


@_jit
def wrapped_steps(yaw, step):
    """`rings.unfold_rings`' azimuth steps: np.diff(yaw), then -2 pi above pi, then +2 pi below -pi
    (the same float64 operations in the same order).

    Args:
        yaw: (N,) float64; step: (N - 1,) float64 out.
    """
    two_pi = 2.0 * np.pi
    for i in range(step.shape[0]):
        s = yaw[i + 1] - yaw[i]
        if s > np.pi:
            s -= two_pi
        if s < -np.pi:
            s += two_pi
        step[i] = s


@_jit
def count_backward(step, direction):
    """How many steps go against the sweep: `np.count_nonzero(direction * step < 0)`."""
    count = 0
    for i in range(step.shape[0]):
        count += direction * step[i] < 0
    return count


@_jit
def seam_candidates(ring, past_seam, sin_pitch, clip, movable, gain):
    """`rings._refine_seam`'s candidate points and the gain of moving the seam past each.

    Candidates: i > 0 later in rotation than the last point and not in the last ring; the gain
    is jump[i - 1] - jump[i], jump[j] = min(|sin_pitch[j + 1] - sin_pitch[j]|, clip) (the numpy
    operations; a candidate is never the last point, so jump[i] exists).

    Args:
        ring: (N,) intp; past_seam, sin_pitch: (N,) float64; clip: float64.
        movable: (N,) intp out; gain: (N,) float64 out.
    Returns:
        The number of candidates (the first entries of `movable` and `gain`).
    """
    last_past, last_ring = past_seam[-1], ring[-1]
    count = 0
    for i in range(1, ring.shape[0]):
        if past_seam[i] > last_past and ring[i] < last_ring:
            before = min(abs(sin_pitch[i] - sin_pitch[i - 1]), clip)
            after = min(abs(sin_pitch[i + 1] - sin_pitch[i]), clip)
            movable[count] = i
            gain[count] = before - after
            count += 1
    return count


@_jit
def seam_move(ring, past_seam, threshold, move):
    """1 where the point joins the next ring (past `threshold`, not in the last ring), else 0.

    Args:
        ring: (N,) intp; past_seam: (N,) float64; threshold: float64; move: (N,) intp out.
    """
    last_ring = ring[-1]
    for i in range(ring.shape[0]):
        move[i] = (past_seam[i] >= threshold) & (ring[i] != last_ring)


@_jit
def end_ring_means(ring, sin_pitch):
    """Mean sin(pitch) of ring 0 and of the last ring (`ring[-1]`), summed in scan order as
    `np.bincount(ring, weights=sin_pitch) / np.bincount(ring)` sums them."""
    last = ring[-1]
    first_sum = last_sum = 0.0
    first_count = last_count = 0
    for i in range(ring.shape[0]):
        if ring[i] == 0:
            first_sum += sin_pitch[i]
            first_count += 1
        if ring[i] == last:
            last_sum += sin_pitch[i]
            last_count += 1
    return first_sum / first_count, last_sum / last_count
