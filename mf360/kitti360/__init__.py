"""Reading KITTI-360: the folder layout, frame pairing, timestamps, calibration and scans."""

from mf360.kitti360.calibration import (
    Calibration,
    CalibrationError,
    FisheyeIntrinsics,
    load_calibration,
    read_fisheye_yaml,
)
from mf360.kitti360.layout import (
    DatasetError,
    FrameRef,
    Kitti360Root,
    SequencePairing,
    open_root,
    read_timestamps,
)

__all__ = [
    "Calibration",
    "CalibrationError",
    "DatasetError",
    "FisheyeIntrinsics",
    "FrameRef",
    "Kitti360Root",
    "SequencePairing",
    "load_calibration",
    "open_root",
    "read_fisheye_yaml",
    "read_timestamps",
]
