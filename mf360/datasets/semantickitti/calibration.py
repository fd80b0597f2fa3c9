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

from mf360.cameras.limits import MAX_IMAGE_SIDE, pinhole_problem
from mf360.datasets.calib_text import (
    CalibrationError,
    parse_numbers,
    read_keyed_lines,
    rigid_transform,
)

PROJECTION_KEYS = ("P0", "P1", "P2", "P3")
# The largest translation a `calib.txt` may hold: a stereo baseline (`P[:, 3] / fx`; KITTI 0.54 m)
# or the Velodyne -> camera offset of `Tr` (0.3 m). A rig is a car, not a street.
MAX_OFFSET_M = 10.0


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
    for key, (numbers, lineno) in values.items():
        problem = _projection_problem(numbers.reshape(3, 4))
        if problem:
            raise CalibrationError(f"{path}:{lineno}: {key}: {problem}")
    if not np.abs(tr.reshape(3, 4)[:, 3]).max() <= MAX_OFFSET_M:
        raise CalibrationError(
            f"{path}:{tr_line}: Tr: a translation beyond {MAX_OFFSET_M:g} m is no rig"
        )
    return OdometryCalibration(
        projections={k: v.reshape(3, 4) for k, (v, _) in values.items()},
        velo_to_cam0=rigid_transform(path, tr_line, tr),
        source=path,
    )


def _projection_problem(p: np.ndarray) -> str | None:
    """Why a rectified (3, 4) projection `[[fx, 0, cx, tx], [0, fy, cy, ty], [0, 0, 1, tz]]` is no
    camera, or None. The image size is not in `calib.txt`, so the largest image mf360 accepts
    bounds the focal length and principal point (the image itself is checked when read)."""
    if not np.allclose(p[2, :3], [0.0, 0.0, 1.0], atol=1e-3):  # p[2, 3]: a depth offset in m
        return "the last row does not start 0 0 1 (not a rectified projection)"
    side = MAX_IMAGE_SIDE
    problem = pinhole_problem((p[0, 0], p[1, 1]), (p[0, 2], p[1, 2]), side, side)
    if problem:
        return problem
    offsets = (p[0, 3] / p[0, 0], p[1, 3] / p[1, 1], p[2, 3])
    if not all(abs(o) <= MAX_OFFSET_M for o in offsets):
        return f"a baseline beyond {MAX_OFFSET_M:g} m is no stereo rig"
    return None
