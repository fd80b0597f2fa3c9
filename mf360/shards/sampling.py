"""The order in which a stream's shuffle buffer emits samples, before any I/O.

A pure function of its arguments (the rng included), driven per epoch and stream by
`mf360.shards.dataset` (whose docstring describes the whole stream) after
`mf360.shards.reader.deal` has dealt the row groups to the streams.
"""

from __future__ import annotations

import numpy as np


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
