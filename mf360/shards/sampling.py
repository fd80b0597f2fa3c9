"""The order of an epoch's samples, before any I/O: row groups dealt to streams, shuffle buffers.

Pure functions of their arguments (the rng included); `mf360.shards.dataset` drives them per
epoch and stream (the module docstring there describes the whole stream).
"""

from __future__ import annotations

import numpy as np


def assign_row_groups(rows: np.ndarray, order: np.ndarray, streams: int) -> list[list[int]]:
    """Deal row groups, taken in `order`, each to the stream with the fewest rows (ties: lowest).

    Args:
        rows: (G,) rows per row group.
        order: (G,) permutation of row-group indices.
        streams: number of streams S.

    Returns:
        S lists of row-group indices, each in reading order.
    """
    load = np.zeros(streams, dtype=np.int64)
    out: list[list[int]] = [[] for _ in range(streams)]
    for g in order.tolist():
        s = int(np.argmin(load))
        out[s].append(g)
        load[s] += rows[g]
    return out


def shuffle_buffer_order(
    id_blocks: list[np.ndarray], buffer_rows: int, rng: np.random.Generator
) -> np.ndarray:
    """The order in which a bounded shuffle buffer emits samples.

    Blocks (a row group's ids each) enter the buffer in order; whenever it holds more than
    `buffer_rows` ids, random ones leave it until it holds `buffer_rows`; at the end the rest leave
    in random order. With `buffer_rows` = 0 each block is only permuted within itself.

    Returns:
        (sum of block sizes,) int64 ids.
    """
    out: list[np.ndarray] = []
    buf = np.empty(0, dtype=np.int64)
    for block in id_blocks:
        buf = np.concatenate([buf, block])
        excess = len(buf) - buffer_rows
        if excess > 0:
            pick = rng.choice(
                len(buf), size=excess, replace=False
            )  # random positions, random order
            out.append(buf[pick])
            buf = np.delete(buf, pick)
    out.append(rng.permutation(buf))
    return np.concatenate(out)
