"""A SemanticKITTI (KITTI odometry) `calib.txt`: camera projections P0..P3 and `Tr`.

Each line is `KEY: 12 numbers`, a 3x4 matrix row-major. `P0`..`P3` project points given in the
rectified camera-0 frame to the pixels of camera 0..3 (the baseline of cameras 1..3 sits in their
last column); `Tr` maps Velodyne coordinates to the camera-0 frame. A Velodyne point (x, y, z)
therefore lands in `image_2` at `(u, v, w) = P2 @ Tr @ (x, y, z, 1)`, pixel `(u / w, v / w)`,
visible when w > 0 and the pixel lies inside the image.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mf360.datasets.calib_text import CalibrationError, read_keyed_lines
from mf360.datasets.kitti360.calibration import parse_numbers, rigid_transform

PROJECTION_KEYS = ("P0", "P1", "P2", "P3")


@dataclass(frozen=True, eq=False)
class OdometryCalibration:
    """The matrices of one sequence's `calib.txt`.

    Attributes:
        projections: {"P0".."P3": (3, 4) float64}, rectified camera 0 -> pixels of camera k.
        velo_to_cam0: (4, 4) float64 rigid transform, Velodyne -> camera 0.
        source: the file read.
    """

    projections: dict[str, np.ndarray]
    velo_to_cam0: np.ndarray
    source: Path

    def velo_to_image(self, camera: str = "P2") -> np.ndarray:
        """(3, 4) float64 `P @ Tr`: homogeneous Velodyne points to homogeneous pixels of `camera`."""
        return self.projections[camera] @ self.velo_to_cam0


def read_calib(path: str | Path) -> OdometryCalibration:
    """Read a `calib.txt`.

    Raises:
        CalibrationError: missing file, a missing key, not 12 numbers, or a `Tr` whose 3x3 part is
            not a rotation; names the file and line.
    """
    path = Path(path)
    entries = read_keyed_lines(path)
    values = {}
    for key in (*PROJECTION_KEYS, "Tr"):
        if key not in entries:
            raise CalibrationError(f"{path}: missing line '{key}:'")
        text, lineno = entries[key]
        values[key] = (parse_numbers(path, lineno, text, 12), lineno)
    tr, tr_line = values.pop("Tr")
    return OdometryCalibration(
        projections={k: v.reshape(3, 4) for k, (v, _) in values.items()},
        velo_to_cam0=rigid_transform(path, tr_line, tr),
        source=path,
    )
