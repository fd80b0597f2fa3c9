"""Camera images matched to the LiDAR panorama's field of view, for any set of rig cameras.

Two modes (`mf360 convert --camera-mode crop|panorama`), written once against `RigCamera` /
`CameraModel` and built once per calibration:

- `panorama` (`PanoramaRemap`): every panorama pixel's ray, taken to a point at a fixed assumed
  depth, is projected into every camera; the image of the camera that sees the ray closest to its
  optical axis is resampled (bilinear) onto the panorama grid.
- `crop` (`CropPlan`): for each camera a pixel box of its image, resized to (H, W / n) and placed side
  by side in the order of the cameras. A camera that shares the circle with others
  (`azimuth_sector_rad`, the fish-eyes) is cropped to the box of the LiDAR's vertical-FOV band over
  its sector (`sector_box`); a camera that sees only part of the circle (a forward perspective
  camera) to the box of its pixels whose rays fall in the band (`band_box`).

Both are built from calibration only and are the same for every frame: the camera tensor and its
validity never depend on the scan (the model's target). tests/cameras/test_camera_leak.py proves it.

Panorama geometry (DESIGN.md, as `mf360.projection.spherical.SphericalProjection`): Velodyne frame
x forward, y left, z up; `yaw = -atan2(y, x)`, `col = floor(0.5 (1 + yaw / pi) W)`,
`pitch = asin(z / r)`, `row = floor((1 - (pitch - fov_down) / fov) H)`. Column 0 looks backwards,
columns increase through the left (W/4), forwards (W/2) and the right (3W/4).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal, Protocol

import numpy as np

from mf360.cameras.crop import CropPlan
from mf360.cameras.geometry import ASSUMED_DEPTH_M
from mf360.cameras.model import RigCamera
from mf360.cameras.panorama import PanoramaRemap

__all__ = ["CAMERA_MODES", "CameraMatcher", "CameraMode", "apply_named", "build_matcher"]

CameraMode = Literal["crop", "panorama"]
CAMERA_MODES: tuple[str, ...] = ("crop", "panorama")


class CameraMatcher(Protocol):
    """What `mf360 convert` needs: one image per camera in, one FOV-matched camera image out."""

    height: int
    width: int
    cameras: tuple[RigCamera, ...]

    def apply(self, *images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H_img, W_img, 3) uint8 RGB per camera -> camera (height, width, 3), valid (height, width) bool."""
        ...

    def source_rows(self) -> dict[str, int]:
        """Camera name -> R: `apply` reads rows [0, R) of that image only (a decoder may stop there)."""
        ...


def apply_named(
    matcher: PanoramaRemap | CropPlan, images: Mapping[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """`matcher.apply` with images keyed by camera name.

    Args:
        matcher: a built matcher.
        images: camera name -> (H_img, W_img, 3) uint8 RGB image, for every camera of the matcher.
    Raises:
        ValueError: an image of a matcher camera is missing.
    """
    missing = [cam.name for cam in matcher.cameras if cam.name not in images]
    if missing:
        raise ValueError(f"no image for camera(s) {', '.join(missing)}")
    return matcher.apply(*(images[cam.name] for cam in matcher.cameras))


def build_matcher(
    mode: CameraMode,
    cameras: Sequence[RigCamera],
    height: int,
    width: int,
    fov_up_deg: float,
    fov_down_deg: float,
    scale: int = 1,
    ego_masks: Mapping[int, np.ndarray] | None = None,
    assumed_depth_m: float = ASSUMED_DEPTH_M,
) -> PanoramaRemap | CropPlan:
    """The camera matcher for `mode` ("crop" or "panorama"); see the module docstring."""
    kwargs = dict(assumed_depth_m=assumed_depth_m, scale=scale, ego_masks=ego_masks)
    if mode == "panorama":
        return PanoramaRemap.build(cameras, height, width, fov_up_deg, fov_down_deg, **kwargs)
    if mode == "crop":
        return CropPlan.build(cameras, height, width, fov_up_deg, fov_down_deg, **kwargs)
    raise ValueError(f"camera mode must be one of {CAMERA_MODES}, got {mode!r}")
