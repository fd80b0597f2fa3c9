"""One SemanticKITTI frame read from disk: its scan and, when it has them, its training labels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mf360.datasets.scan import read_labels, read_scan, split_label
from mf360.datasets.semantickitti.labels import ClassMap, load_class_map
from mf360.datasets.semantickitti.layout import SemanticKittiFrame


@dataclass(frozen=True, eq=False)
class LabelledScan:
    """A scan and its labels.

    Attributes:
        points: (N, 4) float32 x, y, z, reflectance in the Velodyne frame.
        labels: (N,) uint8 training ids (0 = ignore), None for a frame without a label file.
        instance: (N,) uint16 instance ids, None without a label file.
        unknown_ids: raw semantic ids the class table does not know (mapped to 0).
    """

    points: np.ndarray
    labels: np.ndarray | None
    instance: np.ndarray | None
    unknown_ids: tuple[int, ...] = ()


def read_frame(frame: SemanticKittiFrame, class_map: ClassMap | None = None) -> LabelledScan:
    """Read a frame's scan and labels (the label count is checked against the scan's).

    Raises:
        ScanError: unreadable scan; LabelError: unreadable label file or wrong count (both name
            the file: the frame is to be skipped with that reason).
    """
    points = read_scan(frame.scan_path)
    if frame.label_path is None:
        return LabelledScan(points, None, None)
    semantic, instance = split_label(read_labels(frame.label_path, points.shape[0]))
    class_map = class_map or load_class_map()
    return LabelledScan(
        points,
        class_map.to_training(semantic),
        instance,
        tuple(class_map.unknown_ids(semantic)),
    )
