"""What every camera model provides, and a camera placed on the rig.

A camera *model* maps points of its own frame to pixels and back; a `RigCamera` is a model plus the
rigid transform from the Velodyne frame into that camera's frame. The camera modes
(`mf360.cameras.modes`) and the overlay picture only use these two types, so a new camera model
needs no change there (docs/architecture.md, "How to add a camera").

Pixel convention (OpenCV's, also that of `cv2.remap` and of the KITTI-360 devkit): pixel (column i,
row j) has its centre at `(u, v) = (i, j)`; a projection lies in the image when its nearest pixel
`(floor(u + 0.5), floor(v + 0.5))` is in `[0, W) x [0, H)`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class CameraModel(Protocol):
    """A camera's intrinsics: image size, projection and back-projection.

    Camera frame: x right, y down, z along the optical axis (KITTI-360's).
    """

    @property
    def width(self) -> int:
        """Image width in pixels."""
        ...

    @property
    def height(self) -> int:
        """Image height in pixels."""
        ...

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) float camera-frame points -> uv (N, 2) float64 (NaN where undefined), valid (N,) bool.

        `valid`: the projection is defined (in front of / inside the model's domain) and its
        nearest pixel is in the image.
        """
        ...

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) float pixels -> unit rays (N, 3) float64 (NaN where none), valid (N,) bool.

        `valid`: the pixel is in the image and has a ray that `project` maps back onto it.
        """
        ...


def in_image(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N, 2) pixel coordinates -> (N,) bool: the nearest pixel lies in a `width` x `height` image."""
    col = np.floor(uv[:, 0] + 0.5)
    row = np.floor(uv[:, 1] + 0.5)
    with np.errstate(invalid="ignore"):
        return (col >= 0) & (col < width) & (row >= 0) & (row < height)


@dataclass(frozen=True, eq=False)
class RigCamera:
    """One camera of the rig, as the camera modes need it.

    Attributes:
        id: small integer naming the camera in per-pixel maps (KITTI-360: k of `image_0k`).
        name: the camera's name (`image_02`), used in messages and manifests.
        model: its intrinsics (any `CameraModel`).
        velo_to_cam: (4, 4) float64 rigid transform Velodyne frame -> this camera's frame (for a
            rectified camera, the rectified frame).
        azimuth_sector_rad: crop mode: the panorama yaw interval [lo, hi] this camera is cropped
            for, where it shares the circle with others (the two fish-eyes split it in halves);
            None: the camera's whole image (a forward perspective camera).
    """

    id: int
    name: str
    model: CameraModel
    velo_to_cam: np.ndarray
    azimuth_sector_rad: tuple[float, float] | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        """(H_img, W_img) expected input size."""
        return self.model.height, self.model.width

    def to_camera(self, points_velo: np.ndarray) -> np.ndarray:
        """(N, 3) float Velodyne-frame points -> (N, 3) float64 in this camera's frame."""
        rot, shift = self.velo_to_cam[:3, :3], self.velo_to_cam[:3, 3]
        return np.asarray(points_velo, dtype=np.float64) @ rot.T + shift

    def to_velo(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) float camera-frame points -> (N, 3) float64 in the Velodyne frame."""
        inv = np.linalg.inv(self.velo_to_cam)
        return np.asarray(points_cam, dtype=np.float64) @ inv[:3, :3].T + inv[:3, 3]

    def project_velo(self, points_velo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Velodyne-frame points -> (uv, valid) of `model.project`."""
        return self.model.project(self.to_camera(points_velo))


def angle_off_axis_deg(points_cam: np.ndarray) -> np.ndarray:
    """Angle between each point's direction and the optical axis (+z).

    Args:
        points_cam: (N, 3) float points in a camera frame.

    Returns:
        (N,) float64 degrees in [0, 180]; NaN for the origin and non-finite points.
    """
    sphere, ok = unit_sphere(as_points(points_cam, 3, "points_cam"))
    # atan2 of (lateral, axial) is accurate at every angle, unlike acos near 0 and 180 deg.
    angle = np.degrees(np.arctan2(np.hypot(sphere[:, 0], sphere[:, 1]), sphere[:, 2]))
    angle[~ok] = np.nan
    return angle


def unit_sphere(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) float64 -> unit vectors (N, 3) (zeros where not ok), ok (N,): finite and non-zero."""
    ok = np.isfinite(points).all(axis=1)
    # Divide by the largest component first so that huge coordinates cannot overflow the norm.
    peak = np.where(ok, np.abs(np.where(ok[:, None], points, 0.0)).max(axis=1), 0.0)
    ok &= peak > 0
    scaled = np.where(ok[:, None], points, 0.0) / np.where(ok, peak, 1.0)[:, None]
    norm = np.linalg.norm(scaled, axis=1)
    return scaled / np.where(ok, norm, 1.0)[:, None], ok


def as_points(array: np.ndarray, dim: int, name: str) -> np.ndarray:
    """Check an (N, dim) array and return it as float64 (a clear error instead of a numpy one)."""
    out = np.asarray(array)
    if out.ndim != 2 or out.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}), got {out.shape}")
    if not (np.issubdtype(out.dtype, np.floating) or np.issubdtype(out.dtype, np.integer)):
        raise ValueError(f"{name} must be a float array, got dtype {out.dtype}")
    return out.astype(np.float64, copy=False)
