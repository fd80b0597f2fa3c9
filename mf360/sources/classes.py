"""A dataset's class table: raw per-point semantic ids -> training ids (0 = ignore), names, colours."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

SEMANTIC_IDS = 1 << 16  # raw semantic ids are the lower 16 bits of a label


@dataclass(frozen=True, eq=False)
class ClassTable:
    """The classes of a dataset's labels.

    Attributes:
        raw_names: {raw semantic id: name}, e.g. SemanticKITTI 10 -> "car", KITTI-360 26 -> "car".
        learning_map: {raw semantic id: training id in 0..K-1}, 0 = ignore.
        names: (K,) training class names, index = training id; names[0] = "unlabeled".
        colors_rgb: (K, 3) uint8 colour of each training class.
        source: where the table comes from (repository, path, commit, licence).
    """

    raw_names: dict[int, str]
    learning_map: dict[int, int]
    names: tuple[str, ...]
    colors_rgb: np.ndarray
    source: dict[str, str]

    @property
    def num_classes(self) -> int:
        """Training ids 0..K-1 including the ignore class 0."""
        return len(self.names)

    @functools.cached_property
    def lookup(self) -> np.ndarray:
        """(65536,) uint8: training id of every raw semantic id; ids not in the table give 0."""
        table = np.zeros(SEMANTIC_IDS, dtype=np.uint8)
        for raw, train_id in self.learning_map.items():
            table[raw] = train_id
        table.setflags(write=False)
        return table

    def to_training(self, semantic: np.ndarray) -> np.ndarray:
        """(N,) uint16 raw semantic ids -> (N,) uint8 training ids (0 = ignore)."""
        semantic = np.asarray(semantic)
        if semantic.dtype.kind not in "iu" or (
            semantic.size and (semantic.min() < 0 or semantic.max() >= SEMANTIC_IDS)
        ):
            raise ValueError("raw semantic ids must be integers in 0..65535")
        return np.take(self.lookup, semantic.astype(np.intp, copy=False))

    def unknown_ids(self, semantic: np.ndarray) -> list[int]:
        """Raw ids present in `semantic` that the class table does not know (they map to 0)."""
        present = np.unique(np.asarray(semantic))
        return [int(v) for v in present if int(v) not in self.learning_map]

    def to_json(self) -> dict[str, object]:
        """Names, colours, the raw -> training map and the source, for manifests and schemas."""
        return {
            "names": list(self.names),
            "colors_rgb": self.colors_rgb.tolist(),
            "learning_map": {str(k): v for k, v in sorted(self.learning_map.items())},
            "source": dict(self.source),
        }
