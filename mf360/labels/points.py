"""Per-point training labels of a converted frame's scan, for point-level scores.

A shard row names its scan relative to the source root (`scan_file`); the label file sits beside
it in the dataset's layout:

- SemanticKITTI: `sequences/NN/velodyne/NNNNNN.bin` -> `sequences/NN/labels/NNNNNN.label`,
  mapped to training ids by the official learning map (`mf360.semantickitti`).
- KITTI-360 (mf360's extension): `data_3d_raw/SEQ/velodyne_points/data/N.bin` ->
  `data_3d_raw/SEQ/velodyne_points/labels/N.label`; its class table comes with the KITTI-360
  source (not in this module yet: such frames are reported as unsupported).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mf360.kitti360.scan import read_scan
from mf360.labels.classes import is_semantickitti_scan


class PointLabelError(ValueError):
    """A frame's scan or label file cannot be used for point-level scores; names the file."""


def label_path(scan_path: Path) -> Path:
    """The label file beside a scan in its dataset's layout."""
    parts = scan_path.parts
    if len(parts) >= 2 and parts[-2] in ("velodyne", "data"):
        folder = "labels"
        return Path(*parts[:-2], folder, scan_path.stem + ".label")
    raise PointLabelError(f"{scan_path}: not a SemanticKITTI or KITTI-360 scan path")


def read_scan_and_labels(root: Path, scan_file: str) -> tuple[np.ndarray, np.ndarray]:
    """The scan of a shard row and the training id of each of its points.

    Args:
        root: the source root the shards were converted from.
        scan_file: the row's `scan_file`, relative to `root`.
    Returns:
        (N, 4) float32 points and (N,) uint8 training ids (0 = ignore).
    Raises:
        PointLabelError: missing or unreadable scan or label file, a count mismatch, or a layout
            whose class table this module does not read.
    """
    from mf360.kitti360.scan import ScanError
    from mf360.semantickitti.labels import LabelError, read_training_labels

    scan_path = root / scan_file
    if not is_semantickitti_scan(scan_file):
        raise PointLabelError(
            f"{scan_path}: point-level scores read SemanticKITTI label files only so far"
        )
    try:
        points = read_scan(scan_path)
    except ScanError as err:
        raise PointLabelError(str(err)) from None
    except OSError as err:
        raise PointLabelError(f"{scan_path}: {err.strerror or err}") from None
    try:
        labels = read_training_labels(root / label_path(Path(scan_file)), len(points))
    except LabelError as err:
        raise PointLabelError(str(err)) from None
    return points, labels
