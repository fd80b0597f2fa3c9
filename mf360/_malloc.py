"""glibc malloc settings for mf360's processes: one place for them (docs/benchmarks.md).

Both are no-ops off glibc (musl, macOS, Windows).

- `keep_freed_memory`, for conversion workers: freed frame buffers stay in the heap for the next
  frame instead of being unmapped and faulted in again.
- `trim`, called by the loader every `TRIM_EVERY` batches: a loader's batches and the
  normalisation temporaries of whoever consumes them, interleaved in one heap, fragment it, and
  the process's resident memory then grew with the epoch (2.4x over 6144 frames of CPU
  normalisation, 1.1x with the trim); `malloc_trim(0)` returns the free pages, at no measurable
  CPU cost every 16 batches (every batch: +36 %; tools/bench_loader.py).
"""

from __future__ import annotations

import ctypes
import functools
import sys
from typing import Any

TRIM_EVERY = 16  # batches between two trims (0: never)


@functools.cache
def _libc() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt, libc.malloc_trim  # noqa: B018  (glibc has both; musl lacks malloc_trim)
    except (OSError, AttributeError):
        return None
    return libc


def keep_freed_memory() -> None:
    """Let glibc's malloc reuse freed frame buffers in this process instead of unmapping them.

    In a fresh pool worker, glibc kept serving the frame's multi-MB buffers (decoded fish-eyes,
    point arrays) with mmap and returned them to the kernel on free: about 4,600 page faults and
    8 - 10 ms of CPU per frame (13 - 15 %), which the parent process (where the threshold had
    adapted) did not pay (tools/bench_convert.py). Fixing the mmap threshold at 32 MB (the most
    glibc's own dynamic threshold reaches) and the trim threshold at twice that (its own ratio)
    keeps them in the heap; a worker then holds at most 64 MB of freed memory.
    """
    libc = _libc()
    if libc is None:
        return
    m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's <malloc.h>
    libc.mallopt(m_mmap_threshold, 32 * 2**20)
    libc.mallopt(m_trim_threshold, 64 * 2**20)


def trim() -> None:
    """Return the heap's free pages to the kernel (glibc's `malloc_trim(0)`)."""
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)
