"""The two fish-eyes matched to the LiDAR panorama's field of view (the paper's set-up).

The camera modes themselves are camera-agnostic and live in `mf360.cameras.modes`; this module keeps
the fish-eye view of them. Built from a `Calibration`, `PanoramaRemap`, `CropPlan` and
`build_matcher` use the default cameras, `image_02` and `image_03`, keyed by their number (2, 3):

- `panorama`: every panorama pixel's ray, taken to `ASSUMED_DEPTH_M`, is projected into both
  fish-eyes and resampled from the one that sees it closer to its optical axis; calibration only.
- `crop`: for each fish-eye the box of the fish-eye band that the LiDAR's vertical FOV covers over
  the half of the azimuth that camera sees (`fov_box`), resized to (H, W/2), image_02 first.

The left half of the panorama (columns [0, W/2), yaw in [-pi, 0]) is what `image_02` (looking left)
sees and the right half is `image_03`'s; inside each crop the fish-eye's u axis already runs in the
panorama's column order (looking left, the image's right is forwards; looking right, backwards).
"""

from __future__ import annotations

import numpy as np

from mf360.cameras.modes import (
    ASSUMED_DEPTH_M,
    CAMERA_MODES,
    CameraMatcher,
    CameraMode,
    CropPlan,
    PanoramaRemap,
    PixelBox,
    build_matcher,
    panorama_rays,
    sector_box,
)
from mf360.datasets.kitti360.calibration import FISHEYE_CAMERAS, Calibration

__all__ = [
    "ASSUMED_DEPTH_M",
    "CAMERA_MODES",
    "CameraMatcher",
    "CameraMode",
    "CropPlan",
    "PanoramaRemap",
    "PixelBox",
    "build_matcher",
    "fov_box",
    "panorama_rays",
    "velo_to_camera_points",
]


def velo_to_camera_points(calib: Calibration, k: int, points_velo: np.ndarray) -> np.ndarray:
    """(N, 3) float64 Velodyne-frame points -> (N, 3) float64 in (unrectified) camera k's frame."""
    transform = calib.velo_to_cam(k)
    return points_velo @ transform[:3, :3].T + transform[:3, 3]


def fov_box(
    calib: Calibration,
    k: int,
    fov_up_deg: float,
    fov_down_deg: float,
    *,
    assumed_depth_m: float = ASSUMED_DEPTH_M,
    samples_per_deg: int = 4,
) -> PixelBox:
    """Fish-eye pixel box of camera k (2 or 3) covering the LiDAR's FOV band over its azimuth half.

    `mf360.cameras.modes.sector_box` over yaw [-pi, 0] (image_02) or [0, pi] (image_03).
    """
    if k not in FISHEYE_CAMERAS:
        raise ValueError(f"fish-eye camera must be 2 or 3, got {k}")
    from mf360.datasets.kitti360.cameras import camera_spec

    cam = camera_spec(f"image_{k:02d}").build(calib)
    assert cam.azimuth_sector_rad is not None
    return sector_box(
        cam, cam.azimuth_sector_rad, fov_up_deg, fov_down_deg, assumed_depth_m, samples_per_deg
    )
