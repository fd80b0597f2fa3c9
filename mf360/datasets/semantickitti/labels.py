"""SemanticKITTI point labels and the official map from raw ids to the 19 training classes.

A `.label` file (read by `mf360.datasets.scan.read_labels`) holds one little-endian uint32 per point of the scan of the same name, in the
scan's order: the lower 16 bits are the semantic id (`labels` of the class table: 10 car, 40 road,
252 moving-car, ...), the upper 16 bits the instance id. Training uses the 19 classes of the
official `learning_map` plus 0 = unlabelled / ignore (outlier, other-structure, other-object and
unlabeled all map to 0; moving classes to their static class).

The class table is `mf360/data/semantic_kitti.json`, the tables of `config/semantic-kitti.yaml` of
PRBonn/semantic-kitti-api (MIT licence, `mf360/data/semantic_kitti.LICENSE`), read once.
"""

from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from mf360.datasets.base import ClassTable
from mf360.datasets.scan import read_labels, split_label


@dataclass(frozen=True, eq=False)
class ClassMap(ClassTable):
    """The official SemanticKITTI class table (`ClassTable`: 10 -> "car", 252 -> "moving-car", ...).

    Colours are RGB (the source stores BGR); `names[0]` = "unlabeled".

    Attributes:
        split: {"train": sequence numbers, "valid": ..., "test": ...} of the official split.
    """

    split: dict[str, tuple[int, ...]] = field(default_factory=dict)


@functools.lru_cache(maxsize=1)
def load_class_map() -> ClassMap:
    """The class table shipped in `mf360/data/semantic_kitti.json` (read once)."""
    text = resources.files("mf360").joinpath("data/semantic_kitti.json").read_text("utf-8")
    data = json.loads(text)
    learning_map = {int(k): int(v) for k, v in data["learning_map"].items()}
    inverse = {int(k): int(v) for k, v in data["learning_map_inv"].items()}
    raw_names = {int(k): str(v) for k, v in data["labels"].items()}
    bgr = {int(k): v for k, v in data["color_map_bgr"].items()}
    num = max(inverse) + 1
    if sorted(inverse) != list(range(num)):
        raise ValueError("semantic_kitti.json: learning_map_inv must cover 0..K-1")
    names = tuple(raw_names[inverse[i]] for i in range(num))
    colors = np.array([bgr[inverse[i]][::-1] for i in range(num)], dtype=np.uint8)
    colors.setflags(write=False)
    return ClassMap(
        raw_names=raw_names,
        learning_map=learning_map,
        names=names,
        colors_rgb=colors,
        split={k: tuple(int(s) for s in v) for k, v in data["split"].items()},
        source=dict(data["source"]),
    )


def read_training_labels(
    path: str | os.PathLike[str], num_points: int, class_map: ClassMap | None = None
) -> np.ndarray:
    """A label file straight to (N,) uint8 training ids (0 = ignore) for a scan of `num_points`."""
    semantic, _ = split_label(read_labels(path, num_points))
    return (class_map or load_class_map()).to_training(semantic)
