"""Which labelled frames a fine-tuning run trains on: per-frame class counts and the label fraction.

`choose_frames` keeps the frames of a `LabelledSplit` with at least one labelled pixel and takes
the seeded `--label-fraction` of them (`mf360.finetune.fraction`); `class_counts` gives the pixels
of each class per frame, reading only the `label` column.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mf360.finetune.data import LABEL_COLUMN, LabelledDataError, LabelledSplit
from mf360.finetune.fraction import select_label_fraction


def class_counts(data: LabelledSplit, rows: Sequence[int], num_classes: int) -> np.ndarray:
    """(len(rows), K) int64 labelled pixels of each class in each frame (reads only `label`).

    Raises:
        LabelledDataError: a label outside 0..K-1 (names the frame).
    """
    out = np.zeros((len(rows), num_classes), dtype=np.int64)
    step = 64  # frames per read: bounded memory
    for s in range(0, len(rows), step):
        chunk = list(rows[s : s + step])
        labels = data.read_column(LABEL_COLUMN, chunk)
        for j, r in enumerate(chunk):
            counts = np.bincount(labels[j].reshape(-1), minlength=num_classes)
            if counts.size > num_classes:
                raise LabelledDataError(
                    f"{data.root}: frame {data.rows[r].key} has label {counts.size - 1}, the class "
                    f"table has {num_classes} classes"
                )
            out[s + j] = counts
    return out


@dataclass(frozen=True)
class FrameSubset:
    """The labelled training frames a run uses.

    Attributes:
        labelled: rows (indices into `LabelledSplit.rows`) with at least one labelled pixel.
        rows: the chosen ones (`select_label_fraction` of `labelled`), in split order.
        keys: their frame keys, in the same order.
        pixel_counts: (K,) labelled pixels of each class over the chosen frames.
    """

    labelled: list[int]
    rows: list[int]
    keys: list[str]
    pixel_counts: np.ndarray


def choose_frames(data: LabelledSplit, num_classes: int, fraction: float, seed: int) -> FrameSubset:
    """The seeded `fraction` of the frames of `data` that hold labelled pixels (see `fraction`)."""
    counts = class_counts(data, range(len(data)), num_classes)
    labelled = [i for i in range(len(data)) if counts[i, 1:].sum() > 0]
    keys = select_label_fraction([data.rows[i].key for i in labelled], fraction, seed)
    chosen = set(keys)
    rows = [i for i in labelled if data.rows[i].key in chosen]
    return FrameSubset(labelled, rows, [data.rows[i].key for i in rows], counts[rows].sum(axis=0))
