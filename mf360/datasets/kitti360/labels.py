"""KITTI-360's semantic classes and mf360's per-point label files for KITTI-360 scans.

KITTI-360 publishes its 3-D semantics as accumulated point clouds, not per scan; mf360 extends the
layout with one label file per scan (written by the synthetic world, read when present):
`data_3d_raw/<seq>/velodyne_points/labels/NNNNNNNNNN.label`, one little-endian uint32 per point of
the scan of the same name, in the scan's order, lower 16 bits the KITTI-360 semantic id
(kitti360Scripts `labels.py` `id`: road 7, building 11, car 26, ...), upper 16 the instance id:
the SemanticKITTI format, so it is read by the same function (`mf360.datasets.scan.read_labels`).

Training ids: the 19 Cityscapes classes of the table's `trainId` (0..18) become 1..19 and
`trainId` 255 (and every id the table does not know) becomes 0 = ignore. The table is
`mf360/data/kitti360_labels.json`, the facts of kitti360Scripts' `labels.py` (MIT licence,
`mf360/data/kitti360_labels.LICENSE`).
"""

from __future__ import annotations

import functools
import json
from importlib import resources

import numpy as np

from mf360.datasets.base import ClassTable


@functools.lru_cache(maxsize=1)
def load_kitti360_classes() -> ClassTable:
    """The class table shipped in `mf360/data/kitti360_labels.json` (read once)."""
    text = resources.files("mf360").joinpath("data/kitti360_labels.json").read_text("utf-8")
    data = json.loads(text)
    ignore = int(data["ignore_train_id"])
    labels = data["labels"]
    learning_map = {
        int(e["id"]): 0 if int(e["trainId"]) == ignore else int(e["trainId"]) + 1 for e in labels
    }
    num = max(learning_map.values()) + 1
    names, colors = ["unlabeled"], [[0, 0, 0]]
    for train_id in range(1, num):
        # Several ids share a trainId (garage -> building): the class is the first in the table.
        first = next(e for e in labels if learning_map[int(e["id"])] == train_id)
        names.append(str(first["name"]))
        colors.append(list(first["color_rgb"]))
    rgb = np.array(colors, dtype=np.uint8)
    rgb.setflags(write=False)
    return ClassTable(
        raw_names={int(e["id"]): str(e["name"]) for e in labels},
        learning_map=learning_map,
        names=tuple(names),
        colors_rgb=rgb,
        source=dict(data["source"]),
    )
