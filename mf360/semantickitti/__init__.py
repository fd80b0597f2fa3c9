"""Reading SemanticKITTI: the folder layout, point labels, the official class map and split, calibration."""

from mf360.semantickitti.calibration import OdometryCalibration, read_calib
from mf360.semantickitti.frames import LabelledScan, read_frame
from mf360.semantickitti.labels import (
    ClassMap,
    LabelError,
    load_class_map,
    read_labels,
    read_training_labels,
    split_label,
)
from mf360.semantickitti.layout import (
    SemanticKittiFrame,
    SemanticKittiRoot,
    SequenceFrames,
    SkippedFrame,
    is_semantickitti_root,
    official_split,
    open_root,
    read_poses,
    read_times,
)

__all__ = [
    "ClassMap",
    "LabelError",
    "LabelledScan",
    "OdometryCalibration",
    "SemanticKittiFrame",
    "SemanticKittiRoot",
    "SequenceFrames",
    "SkippedFrame",
    "is_semantickitti_root",
    "load_class_map",
    "official_split",
    "open_root",
    "read_calib",
    "read_frame",
    "read_labels",
    "read_poses",
    "read_times",
    "read_training_labels",
    "split_label",
]
