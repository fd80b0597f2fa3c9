"""Panorama pixel of a direction: the exact formula of record and a guarded lookup-table fast path.

The formula (docs/conventions.md) is evaluated in float64:

    yaw = -atan2(y, x)            col = floor(0.5 * (1 + yaw / pi) * W)    (col == W wraps to 0)
    pitch = asin(z / r)           row = floor((1 - (pitch - fov_down) / fov) * H)

`pixel_ids` returns exactly what the formula gives, but evaluates it only for the points in table
bins that straddle a row or column border: in the real sample `velodyne_0000003000.bin`, 1.3 % of
the points at 64 x 1024 and 2.2 % at 64 x 2048 (the column share grows with W, about W / 1024 %);
a further 1.1 % lie in bins wholly outside the vertical FOV and are dropped without the formula. The others are classified with float32
arithmetic, no trigonometry and two table look-ups: the column from the pseudo-angle
t = copysign(1 - x / (|x| + |y|), y), which is monotone in atan2(y, x), the row from s = z / r,
monotone in the pitch. A table bin stores the pixel only if the formula gives the same answer
everywhere in the bin widened by `_MARGIN` bins on both sides, several times the worst float32
error of the computed bin position; other bins say "unsafe" and their points take the float64
formula. The result therefore never depends on float32 rounding (tests check it point by point
near every border).
"""

from __future__ import annotations

import functools

import numpy as np

# Bins per table. The float32 bin position is off by at most about 2.5e-7 * _LUT_BINS bins
# (0.03 here: a few float32 roundings of t or s in [-2, 2], scaled by M / 4 or M / 2, plus the
# rounding of the scaled value below M); that must stay well below _MARGIN.
_LUT_BINS = 1 << 17
_MARGIN = 0.1  # widening of each bin, in bins, when deciding whether it is safe
_UNSAFE = -1  # table entry: the formula must decide
_OUTSIDE = -2  # row-table entry: every pitch in the bin is outside the vertical FOV
_TINY = 2.0**-100  # |x| + |y| below this: float32 relative errors are unbounded (subnormals)


def yaw_rad(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Azimuth `-atan2(y, x)` in float64 radians, in [-pi, pi]; 0 looks forward (+x), +pi/2 right (-y)."""
    return -np.arctan2(np.asarray(y, np.float64), np.asarray(x, np.float64))


def column_of_yaw(yaw: np.ndarray, width: int) -> np.ndarray:
    """Column `floor(0.5 * (1 + yaw / pi) * W)` (intp); yaw == pi (col == W) wraps to column 0.

    yaw = +pi and yaw = -pi are the same direction (straight back), the left edge of column 0.
    """
    col = np.floor(0.5 * (1.0 + yaw / np.pi) * width).astype(np.intp)
    col[col == width] = 0
    return col


def row_of_pitch(
    pitch: np.ndarray, height: int, fov_up_rad: float, fov_down_rad: float
) -> np.ndarray:
    """Row `floor((1 - (pitch - fov_down) / fov) * H)` as float64; inside the FOV iff 0 <= row < H.

    `fov = fov_up_rad - fov_down_rad`. Mathematically the kept pitches are (fov_down, fov_up]:
    pitch == fov_up is row 0, pitch == fov_down would be row H and is outside.
    """
    fov = fov_up_rad - fov_down_rad
    return np.floor((1.0 - (pitch - fov_down_rad) / fov) * height)


def formula_pixel_ids(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    height: int,
    width: int,
    fov_up_rad: float,
    fov_down_rad: float,
) -> np.ndarray:
    """Linear pixel id `row * W + col` by the float64 formula, -1 outside the vertical FOV.

    Args:
        x, y, z: (N,) coordinates in metres (any float dtype; promoted to float64), finite, r > 0.
    Returns:
        (N,) int32 pixel ids.
    """
    x, y, z = (np.asarray(a, np.float64) for a in (x, y, z))
    r = np.sqrt(x * x + y * y + z * z)
    row = row_of_pitch(np.arcsin(z / r), height, fov_up_rad, fov_down_rad)
    col = column_of_yaw(yaw_rad(x, y), width)
    inside = (row >= 0) & (row < height)
    return np.where(inside, row * width + col, -1).astype(np.int32)


@functools.lru_cache(maxsize=16)
def _column_table(width: int) -> np.ndarray:
    """(M + 1,) int32: column per bin of the pseudo-angle t (see `pixel_ids`); -1 = unsafe."""
    m = _LUT_BINS
    j = np.arange(m + 1, dtype=np.float64)
    ends = []
    for u in (j - _MARGIN, j + 1.0 + _MARGIN):
        t = np.clip(2.0 - 4.0 * u / m, -2.0, 2.0)
        # A direction with pseudo-angle t: x / (|x| + |y|) = 1 - |t|, y of the sign of t.
        v = 1.0 - np.abs(t)
        ends.append(column_of_yaw(yaw_rad(v, np.copysign(1.0 - np.abs(v), t)), width))
    table = np.where(ends[0] == ends[1], ends[0], _UNSAFE).astype(np.int32)
    table.setflags(write=False)
    return table


@functools.lru_cache(maxsize=16)
def _row_table(height: int, fov_up_rad: float, fov_down_rad: float) -> np.ndarray:
    """(M + 1,) int32: row per bin of s = z / r in [-1, 1]; -1 = unsafe, -2 = outside the FOV."""
    m = _LUT_BINS
    j = np.arange(m + 1, dtype=np.float64)
    rows = [
        row_of_pitch(
            np.arcsin(np.clip(2.0 * u / m - 1.0, -1.0, 1.0)), height, fov_up_rad, fov_down_rad
        )
        for u in (j - _MARGIN, j + 1.0 + _MARGIN)
    ]
    same_row = (rows[0] == rows[1]) & (rows[0] >= 0) & (rows[0] < height)
    above = (rows[0] < 0) & (rows[1] < 0)
    below = (rows[0] >= height) & (rows[1] >= height)
    table = np.where(same_row, rows[0], np.where(above | below, _OUTSIDE, _UNSAFE)).astype(np.int32)
    table.setflags(write=False)
    return table


def pixel_ids(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    range_m: np.ndarray,
    height: int,
    width: int,
    fov_up_rad: float,
    fov_down_rad: float,
) -> np.ndarray:
    """Linear pixel id `row * W + col`, -1 outside the vertical FOV; equal to `formula_pixel_ids`.

    Args:
        x, y, z: (N,) float32 coordinates in metres, finite, not all zero.
        range_m: (N,) float32 3-D range, float32(sqrt(x^2 + y^2 + z^2) in float64); |z| <= range_m.
    Returns:
        (N,) int32 pixel ids.
    """
    m = _LUT_BINS
    # Pseudo-angle t = copysign(1 - x / (|x| + |y|), y) in [-2, 2]: monotone in atan2(y, x) on
    # (-pi, pi], its jump at the back (t = +-2) is the column wrap. Bin u = (2 - t) * M / 4.
    den = np.abs(x)
    den += np.abs(y)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = x / den  # NaN for x = y = 0 (straight up or down): those take the formula
        np.subtract(1.0, t, out=t)
        np.copysign(t, y, out=t)
        t *= np.float32(-m / 4)
        t += np.float32(m / 2)
        col = np.take(_column_table(width), t.astype(np.int32), mode="clip")
    u = z / range_m  # s in [-1, 1] (float32(r) >= |z|); bin (s + 1) * M / 2
    u *= np.float32(m / 2)
    u += np.float32(m / 2)
    row = np.take(_row_table(height, fov_up_rad, fov_down_rad), u.astype(np.int32), mode="clip")
    pix = row * width
    pix += col
    # np.take rather than fancy indexing: several times faster for 1-D gathers.
    undecided = np.flatnonzero(((row | col) < 0) | (den <= _TINY))
    if undecided.size:
        r, c = np.take(row, undecided), np.take(col, undecided)
        exact = (np.take(den, undecided) <= _TINY) | (r == _UNSAFE) | ((r >= 0) & (c == _UNSAFE))
        pix[undecided] = -1  # rows marked outside stay -1
        e = undecided[exact]
        pix[e] = formula_pixel_ids(
            np.take(x, e), np.take(y, e), np.take(z, e), height, width, fov_up_rad, fov_down_rad
        )
    return pix


@functools.lru_cache(maxsize=16)
def compact_tables(
    height: int, width: int, fov_up_rad: float, fov_down_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    """`_column_table` and `_row_table` for the compiled kernel: in the smallest integer types that
    hold them (int16 / int8 for every usual size, a quarter of the cache footprint), with one more
    entry, bin M + 1, that says "unsafe" (the kernel's bin for a NaN pseudo-angle, x = y = 0)."""
    out = []
    for table, limit in (
        (_column_table(width), width),
        (_row_table(height, fov_up_rad, fov_down_rad), height),
    ):
        dtype = next(d for d in (np.int8, np.int16, np.int32) if limit <= np.iinfo(d).max)
        small = np.append(table, _UNSAFE).astype(dtype)
        small.setflags(write=False)
        out.append(small)
    return out[0], out[1]
