"""numba kernel reversing the PNG scanline filters of an 8-bit RGB image (ISO 15948 sec. 9).

Imported only through `mf360._png.unfilter_kernel()`, which reports the kernel missing when numba
is absent (the caller then takes another decoder). Each filtered byte is its pixel's byte minus a
prediction from the byte to its left (a), above (b) and above-left (c), modulo 256; the first row
predicts from a row of zeros. Paeth's choice is computed without its three absolute values: with
t = 3c - (a + b), lo = min(a, b) and hi = max(a, b), the predictor is hi when t <= lo, else lo
when hi <= t, else c (the same choice for every a, b, c in 0..255: tests/test_imageio.py checks
all 2^24). That form, the three channels in separate variables (their chains run side by side)
and row views indexed from 0 (numba then drops its negative-index checks) are what make the loop
fast (docs/benchmarks.md). Compiled once per machine (`cache=True`).
"""

from __future__ import annotations

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True, error_model="numpy", boundscheck=False)


@_jit
def unfilter_rgb8(raw: np.ndarray, out: np.ndarray) -> int:
    """Reverse the filters of `raw`'s rows into `out`.

    Args:
        raw: (R, 1 + 3 W) uint8 scanlines as inflated: a filter type byte, then the row's bytes.
        out: (>= R, W, 3) uint8; rows [0, R) are written.
    Returns:
        -1, or the first row whose filter type is not 0 - 4 (rows from it on are not written).
    """
    width = out.shape[1]
    zeros = np.zeros((width, 3), np.uint8)
    for r in range(raw.shape[0]):
        src = raw[r]
        cur = out[r]
        prev = out[r - 1] if r > 0 else zeros
        kind = src[0]
        if kind == 0:  # None
            for x in range(width):
                for k in range(3):
                    cur[x, k] = src[1 + 3 * x + k]
        elif kind == 2:  # Up
            for x in range(width):
                for k in range(3):
                    cur[x, k] = src[1 + 3 * x + k] + prev[x, k]  # uint8: wraps modulo 256
        elif kind == 1:  # Sub
            a0 = a1 = a2 = np.int32(0)
            for x in range(width):
                a0 = (np.int32(src[1 + 3 * x]) + a0) & 0xFF
                a1 = (np.int32(src[2 + 3 * x]) + a1) & 0xFF
                a2 = (np.int32(src[3 + 3 * x]) + a2) & 0xFF
                cur[x, 0], cur[x, 1], cur[x, 2] = a0, a1, a2
        elif kind == 3:  # Average
            a0 = a1 = a2 = np.int32(0)
            for x in range(width):
                a0 = (np.int32(src[1 + 3 * x]) + ((a0 + np.int32(prev[x, 0])) >> 1)) & 0xFF
                a1 = (np.int32(src[2 + 3 * x]) + ((a1 + np.int32(prev[x, 1])) >> 1)) & 0xFF
                a2 = (np.int32(src[3 + 3 * x]) + ((a2 + np.int32(prev[x, 2])) >> 1)) & 0xFF
                cur[x, 0], cur[x, 1], cur[x, 2] = a0, a1, a2
        elif kind == 4:  # Paeth
            a0 = a1 = a2 = np.int32(0)
            c0 = c1 = c2 = np.int32(0)
            for x in range(width):
                b0, b1, b2 = np.int32(prev[x, 0]), np.int32(prev[x, 1]), np.int32(prev[x, 2])
                a0 = (np.int32(src[1 + 3 * x]) + _paeth(a0, b0, c0)) & 0xFF
                a1 = (np.int32(src[2 + 3 * x]) + _paeth(a1, b1, c1)) & 0xFF
                a2 = (np.int32(src[3 + 3 * x]) + _paeth(a2, b2, c2)) & 0xFF
                cur[x, 0], cur[x, 1], cur[x, 2] = a0, a1, a2
                c0, c1, c2 = b0, b1, b2
        else:
            return r
    return -1


@_jit
def _paeth(a: int, b: int, c: int) -> int:
    """The Paeth predictor of left `a`, above `b`, above-left `c` (module docstring)."""
    t = 3 * c - (a + b)
    lo, hi = min(a, b), max(a, b)
    return hi if t <= lo else (lo if hi <= t else c)


@_jit
def paeth_table(values: np.ndarray) -> np.ndarray:
    """`_paeth` of every (a, b, c) in `values` x `values` x `values`, for the tests."""
    n = values.shape[0]
    out = np.empty((n, n, n), np.int32)
    for i in range(n):
        for j in range(n):
            for k in range(n):
                out[i, j, k] = _paeth(np.int32(values[i]), np.int32(values[j]), np.int32(values[k]))
    return out
