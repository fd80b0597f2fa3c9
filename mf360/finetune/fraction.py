"""`--label-fraction F`: a seeded, reproducible subset of the labelled training frames.

Each frame key gets a rank `sha256(seed, key)`; the subset is the `max(1, round(F * n))` frames of
lowest rank. The choice depends only on the seed and the set of keys (not on their order, the
machine or the number of workers), and for one seed a smaller fraction is a subset of a larger one,
so a 1 % / 10 % / 100 % study compares nested label sets.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence


def _rank(seed: int, key: str) -> bytes:
    return hashlib.sha256(f"{int(seed)}\0{key}".encode()).digest()


def select_label_fraction(keys: Sequence[str], fraction: float, seed: int) -> list[str]:
    """The frames to train on with labels.

    Args:
        keys: frame keys of the labelled training frames (e.g. "00:000123"), unique.
        fraction: F in (0, 1].
        seed: the subset's seed.
    Returns:
        The chosen keys, in the order of `keys`.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"label fraction must be in (0, 1], got {fraction}")
    if len(set(keys)) != len(keys):
        raise ValueError("frame keys must be unique")
    if not keys:
        return []
    count = max(1, round(fraction * len(keys)))
    chosen = set(sorted(keys, key=lambda k: _rank(seed, k))[:count])
    return [k for k in keys if k in chosen]
