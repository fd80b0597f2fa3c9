"""KITTI-360 calibration files, parsed exactly as they are on disk.

Files in `calibration/` (see the KITTI-360 devkit and `docs/conventions.md`):

- `calib_cam_to_pose.txt`: lines `image_0X: 12 floats` (3x4 row-major, camera X -> GPS/IMU pose frame),
  with a trailing space.
- `calib_cam_to_velo.txt`: one line of 12 floats, unrectified camera 0 -> Velodyne.
- `calib_sick_to_velo.txt`: one line of 12 floats, SICK -> Velodyne.
- `perspective.txt`: KITTI-style `KEY: numbers` lines for the two perspective cameras.
- `image_02.yaml`, `image_03.yaml`: OpenCV-YAML (`%YAML:1.0` first line, `key:value` without a space in
  places, nested sections by indentation) holding the MEI fish-eye model.

Every error names the file and, where one is at fault, the line.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mf360.cameras.intrinsics import FisheyeIntrinsics, PinholeIntrinsics
from mf360.datasets.calib_text import (
    CalibrationError,
    parse_numbers,
    read_keyed_lines,
    read_text,
    rigid_transform,
)
from mf360.datasets.kitti360.fisheye_yaml import read_fisheye_yaml

FISHEYE_CAMERAS = (2, 3)
PERSPECTIVE_CAMERAS = (0, 1)
ALL_CAMERAS = (0, 1, 2, 3)


def read_cam_to_pose(path: str | Path) -> dict[int, np.ndarray]:
    """`calib_cam_to_pose.txt` -> {camera k: (4,4) camera k -> GPS/IMU pose frame}."""
    path = Path(path)
    entries = read_keyed_lines(path)
    out: dict[int, np.ndarray] = {}
    for k in ALL_CAMERAS:
        key = f"image_{k:02d}"
        if key not in entries:
            raise CalibrationError(f"{path}: missing line '{key}:'")
        text, lineno = entries[key]
        out[k] = rigid_transform(path, lineno, parse_numbers(path, lineno, text, 12))
    return out


def read_single_transform(path: str | Path) -> np.ndarray:
    """A file holding one line of 12 floats (`calib_cam_to_velo.txt`) -> (4,4)."""
    path = Path(path)
    lines = [
        (i, line) for i, line in enumerate(read_text(path).splitlines(), start=1) if line.strip()
    ]
    if not lines:
        raise CalibrationError(f"{path}: file is empty, expected one line of 12 numbers")
    if len(lines) > 1:
        raise CalibrationError(f"{path}:{lines[1][0]}: expected a single line of 12 numbers")
    lineno, text = lines[0]
    return rigid_transform(path, lineno, parse_numbers(path, lineno, text, 12))


@dataclass(frozen=True)
class Calibration:
    """The KITTI-360 rig: camera -> pose, camera 0 -> Velodyne, the fish-eye and perspective models.

    Attributes:
        cam_to_pose: camera k in 0..3 -> (4,4) float64 transform camera k -> GPS/IMU pose frame.
        cam0_to_velo: (4,4) float64 transform unrectified camera 0 -> Velodyne.
        fisheye: k in {2, 3} -> intrinsics of the fish-eye camera `image_0k`.
        source: the calibration directory these were read from.
        perspective: k in {0, 1} -> rectified pinhole of `image_0k` (empty without `perspective.txt`).
    """

    cam_to_pose: dict[int, np.ndarray]
    cam0_to_velo: np.ndarray
    fisheye: dict[int, FisheyeIntrinsics]
    source: Path | None = None
    perspective: dict[int, PinholeIntrinsics] = dataclasses.field(default_factory=dict)

    def velo_to_cam(self, k: int) -> np.ndarray:
        """(4,4) float64: Velodyne frame -> camera k frame.

        `inv(cam_k_to_pose) @ cam_0_to_pose @ inv(cam_0_to_velo)`, as in the KITTI-360 devkit.
        """
        if k not in self.cam_to_pose:
            raise KeyError(f"no camera {k}; have {sorted(self.cam_to_pose)}")
        return (
            np.linalg.inv(self.cam_to_pose[k])
            @ self.cam_to_pose[0]
            @ np.linalg.inv(self.cam0_to_velo)
        )

    def cam_to_velo(self, k: int) -> np.ndarray:
        """(4,4) float64: camera k frame -> Velodyne frame."""
        return np.linalg.inv(self.velo_to_cam(k))


REQUIRED_FILES = (
    "calib_cam_to_pose.txt",
    "calib_cam_to_velo.txt",
    "image_02.yaml",
    "image_03.yaml",
)


def load_calibration(calib_dir: str | Path) -> Calibration:
    """Read `calib_cam_to_pose.txt`, `calib_cam_to_velo.txt`, `image_02.yaml`, `image_03.yaml`."""
    calib_dir = Path(calib_dir)
    if not calib_dir.is_dir():
        raise CalibrationError(f"{calib_dir}: calibration directory not found")
    missing = [name for name in REQUIRED_FILES if not (calib_dir / name).is_file()]
    if missing:
        raise CalibrationError(f"{calib_dir}: missing calibration file(s): {', '.join(missing)}")
    perspective_path = calib_dir / PERSPECTIVE_FILE
    return Calibration(
        cam_to_pose=read_cam_to_pose(calib_dir / "calib_cam_to_pose.txt"),
        cam0_to_velo=read_single_transform(calib_dir / "calib_cam_to_velo.txt"),
        fisheye={k: read_fisheye_yaml(calib_dir / f"image_{k:02d}.yaml") for k in FISHEYE_CAMERAS},
        source=calib_dir,
        perspective=read_pinhole_cameras(perspective_path) if perspective_path.is_file() else {},
    )


PERSPECTIVE_FILE = "perspective.txt"
_PERSPECTIVE_KEY = re.compile(r"^[A-Z]+(_rect)?_\d{2}$")


def read_perspective(path: str | Path) -> dict[str, np.ndarray]:
    """`perspective.txt` -> {"K_00": (9,), "P_rect_00": (12,), ...}; `calib_time` etc. are skipped."""
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    for key, (text, lineno) in read_keyed_lines(path).items():
        if _PERSPECTIVE_KEY.match(key):
            out[key] = parse_numbers(path, lineno, text, None)
    return out


def read_pinhole_cameras(path: str | Path) -> dict[int, PinholeIntrinsics]:
    """`perspective.txt` -> {k: rectified pinhole of `image_0k`} for k = 0, 1.

    Needs `S_rect_0k` (width height), `R_rect_0k` (9 numbers, a rotation) and `P_rect_0k` (12) of
    both cameras; every error names the file (and the key).
    """
    path = Path(path)
    values = read_perspective(path)
    out: dict[int, PinholeIntrinsics] = {}
    for k in PERSPECTIVE_CAMERAS:
        wanted = {f"S_rect_{k:02d}": 2, f"R_rect_{k:02d}": 9, f"P_rect_{k:02d}": 12}
        for key, count in wanted.items():
            if key not in values:
                raise CalibrationError(f"{path}: missing key '{key}'")
            if values[key].size != count:
                raise CalibrationError(
                    f"{path}: '{key}' has {values[key].size} numbers, expected {count}"
                )
        size = values[f"S_rect_{k:02d}"]
        if np.any(size <= 0) or np.any(size != np.round(size)):
            raise CalibrationError(f"{path}: 'S_rect_{k:02d}' must be two positive integers")
        rect = values[f"R_rect_{k:02d}"].reshape(3, 3)
        # perspective.txt rounds to 6 decimals: a rotation up to ~1e-5.
        if not np.allclose(rect @ rect.T, np.eye(3), atol=1e-4) or np.linalg.det(rect) < 0:
            raise CalibrationError(f"{path}: 'R_rect_{k:02d}' is not a rotation matrix")
        projection = values[f"P_rect_{k:02d}"].reshape(3, 4)
        if projection[0, 0] <= 0 or projection[1, 1] <= 0 or projection[2, 2] <= 0:
            raise CalibrationError(
                f"{path}: 'P_rect_{k:02d}' needs positive focal lengths and P[2, 2] > 0"
            )
        out[k] = PinholeIntrinsics(
            camera_name=f"image_{k:02d}",
            width=int(size[0]),
            height=int(size[1]),
            rect=rect,
            projection=projection,
        )
    return out


__all__ = [
    "ALL_CAMERAS",
    "FISHEYE_CAMERAS",
    "PERSPECTIVE_CAMERAS",
    "PERSPECTIVE_FILE",
    "REQUIRED_FILES",
    "Calibration",
    "load_calibration",
    "read_cam_to_pose",
    "read_perspective",
    "read_pinhole_cameras",
    "read_single_transform",
]
