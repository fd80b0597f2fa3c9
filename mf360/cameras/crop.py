"""`crop` mode: calibrated camera crops side by side (`CropPlan`).

For each camera a pixel box of its image, resized to (H, W / n) and placed side by side in the order
of the cameras. A camera that shares the circle with others (`azimuth_sector_rad`, the fish-eyes) is
cropped to the box of the LiDAR's vertical-FOV band over its sector (`sector_box`); a camera that sees
only part of the circle (a forward perspective camera) to the box of its pixels whose rays fall in
the band (`band_box`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from mf360.cameras.geometry import (
    ASSUMED_DEPTH_M,
    as_rig,
    check_depth,
    check_ego_mask,
    check_geometry,
    check_image,
    check_scale,
)
from mf360.cameras.model import RigCamera


@dataclass(frozen=True)
class PixelBox:
    """A half-open pixel rectangle `[row0, row1) x [col0, col1)` of a camera image."""

    row0: int
    row1: int
    col0: int
    col1: int

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return self.row1 - self.row0, self.col1 - self.col0


@dataclass(frozen=True, eq=False)
class CropPlan:
    """Calibrated camera crops side by side (`crop` mode).

    Attributes:
        height, width: output size (`scale` times the panorama's); each of the n cameras fills
            width / n, in `cameras` order.
        boxes: camera id -> the pixel box of its image (`sector_box` or `band_box`).
        source_valid: camera id -> (box rows, box cols) bool, pixels with a ray (inside the image's
            model domain) and off the ego mask; the others are set to 0 before resizing.
        valid: (height, width) bool, output pixels made only of `source_valid` pixels.
        image_sizes: camera id -> (H_img, W_img) expected input size.
        cameras: the rig cameras, in `apply`'s argument order.
    """

    height: int
    width: int
    boxes: dict[int, PixelBox]
    source_valid: dict[int, np.ndarray]
    valid: np.ndarray
    image_sizes: dict[int, tuple[int, int]]
    cameras: tuple[RigCamera, ...] = ()

    @classmethod
    def build(
        cls,
        cameras: Sequence[RigCamera],
        height: int,
        width: int,
        fov_up_deg: float,
        fov_down_deg: float,
        *,
        assumed_depth_m: float = ASSUMED_DEPTH_M,
        scale: int = 1,
        ego_masks: Mapping[int, np.ndarray] | None = None,
    ) -> CropPlan:
        """Compute the crop boxes from calibration (arguments as `PanoramaRemap.build`)."""
        rig = as_rig(cameras)
        check_scale(scale)
        check_geometry(height, width, fov_up_deg, fov_down_deg)
        out_h, out_w = height * scale, width * scale
        n = len(rig)
        if out_w % n:
            raise ValueError(
                f"crop mode needs an output width divisible by the {n} cameras "
                f"(an even output width for two), got {out_w}"
            )
        boxes: dict[int, PixelBox] = {}
        source_valid: dict[int, np.ndarray] = {}
        valid_parts = []
        for cam in rig:
            if cam.azimuth_sector_rad is not None:
                box = sector_box(
                    cam, cam.azimuth_sector_rad, fov_up_deg, fov_down_deg, assumed_depth_m
                )
            else:
                box = band_box(cam, fov_up_deg, fov_down_deg, assumed_depth_m)
            src = _box_valid(cam, box)
            mask = check_ego_mask(ego_masks, cam)
            if mask is not None:
                src = src & ~mask[box.row0 : box.row1, box.col0 : box.col1]
            boxes[cam.id] = box
            source_valid[cam.id] = src
            # Same INTER_AREA mapping as the image; an output pixel is valid only if every
            # source pixel it averages is (a fraction of 1 up to float rounding).
            frac = cv2.resize(
                src.astype(np.float32), (out_w // n, out_h), interpolation=cv2.INTER_AREA
            )
            valid_parts.append(frac > 1.0 - 1e-4)
        return cls(
            height=out_h,
            width=out_w,
            boxes=boxes,
            source_valid=source_valid,
            valid=np.concatenate(valid_parts, axis=1),
            image_sizes={cam.id: cam.image_size for cam in rig},
            cameras=rig,
        )

    def apply(self, *images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Crop, blank, resize (INTER_AREA) and place the cameras side by side.

        Args:
            images: one (H_img, W_img, C) RGB image per camera, in `cameras` order (uint8; float32
                also works).

        Returns:
            camera: (height, width, C) same dtype; valid: (height, width) bool (a copy).
        """
        if len(images) != len(self.cameras):
            names = ", ".join(c.name for c in self.cameras)
            raise ValueError(f"need {len(self.cameras)} image(s) ({names}), got {len(images)}")
        part_w = self.width // len(self.cameras)
        parts = []
        for cam, image in zip(self.cameras, images, strict=True):
            image = check_image(image, cam)
            box = self.boxes[cam.id]
            crop = blank_invalid(
                image[box.row0 : box.row1, box.col0 : box.col1], self.source_valid[cam.id]
            )
            part = cv2.resize(crop, (part_w, self.height), interpolation=cv2.INTER_AREA)
            parts.append(part.reshape(self.height, part_w, -1))
        return np.concatenate(parts, axis=1), self.valid.copy()

    def source_rows(self) -> dict[str, int]:
        """Camera name -> R: `apply` reads rows [0, R) of that image only (the bottom of its box)."""
        return {cam.name: self.boxes[cam.id].row1 for cam in self.cameras}


def blank_invalid(crop: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(h, w, C) crop with the pixels where (h, w) `valid` is False set to 0 (a new array)."""
    if crop.dtype in (np.uint8, np.float32):  # cv2: ~50x faster than np.where, same bytes
        mask = np.ascontiguousarray(valid).view(np.uint8)
        return cv2.bitwise_and(crop, crop, mask=mask).reshape(crop.shape)
    return np.where(valid[..., None], crop, 0).astype(crop.dtype)


def sector_box(
    cam: RigCamera,
    sector_rad: tuple[float, float],
    fov_up_deg: float,
    fov_down_deg: float,
    assumed_depth_m: float = ASSUMED_DEPTH_M,
    samples_per_deg: int = 4,
) -> PixelBox:
    """Pixel box of `cam` covering the LiDAR's FOV band over the panorama yaw interval `sector_rad`.

    The region yaw in [lo, hi] x pitch in [fov_down, fov_up] is sampled on a grid that includes its
    boundary (`samples_per_deg` per degree, 180 * samples_per_deg + 1 yaw samples), taken to
    `assumed_depth_m`, projected, and bounded; rays outside the model's domain are left out and the
    box is clipped to the image.

    Returns:
        The half-open box of the nearest pixels of those projections.
    """
    if fov_up_deg <= fov_down_deg:
        raise ValueError(f"fov_up_deg ({fov_up_deg}) must exceed fov_down_deg ({fov_down_deg})")
    yaw_lo, yaw_hi = sector_rad
    yaw = np.linspace(yaw_lo, yaw_hi, 180 * samples_per_deg + 1)
    n_pitch = max(2, math.ceil((fov_up_deg - fov_down_deg) * samples_per_deg) + 1)
    pitch = np.radians(np.linspace(fov_down_deg, fov_up_deg, n_pitch))
    pitch_grid, yaw_grid = np.meshgrid(pitch, yaw, indexing="ij")
    azimuth = -yaw_grid
    rays = np.stack(
        [
            np.cos(pitch_grid) * np.cos(azimuth),
            np.cos(pitch_grid) * np.sin(azimuth),
            np.sin(pitch_grid),
        ],
        axis=-1,
    ).reshape(-1, 3)
    uv, _ = cam.project_velo(rays * assumed_depth_m)
    uv = uv[np.isfinite(uv).all(axis=1)]
    if uv.shape[0] == 0:
        raise ValueError(f"camera {cam.id} sees none of the panorama's FOV band")
    idx = np.floor(uv + 0.5)
    w, h = cam.model.width, cam.model.height
    col0 = int(np.clip(idx[:, 0].min(), 0, w))
    col1 = int(np.clip(idx[:, 0].max() + 1, 0, w))
    row0 = int(np.clip(idx[:, 1].min(), 0, h))
    row1 = int(np.clip(idx[:, 1].max() + 1, 0, h))
    if row1 <= row0 or col1 <= col0:
        raise ValueError(f"camera {cam.id}: the panorama's FOV band falls outside the image")
    return PixelBox(row0=row0, row1=row1, col0=col0, col1=col1)


def band_box(
    cam: RigCamera, fov_up_deg: float, fov_down_deg: float, assumed_depth_m: float = ASSUMED_DEPTH_M
) -> PixelBox:
    """Pixel box of the image pixels of `cam` whose rays fall in the LiDAR's vertical FOV.

    Every pixel centre with a ray is back-projected, taken `assumed_depth_m` along its ray from the
    camera, moved to the Velodyne frame, and kept when its elevation seen from the LiDAR,
    `asin(z / |p|)`, lies in [fov_down, fov_up]; the box bounds the kept pixels.
    """
    check_depth(assumed_depth_m)
    return PixelBox(*_bounds(band_pixels(cam, fov_up_deg, fov_down_deg, assumed_depth_m), cam))


def band_pixels(
    cam: RigCamera, fov_up_deg: float, fov_down_deg: float, assumed_depth_m: float = ASSUMED_DEPTH_M
) -> np.ndarray:
    """(H_img, W_img) bool: pixels with a ray whose point at `assumed_depth_m` is in the band."""
    h, w = cam.image_size
    rows, cols = np.mgrid[0:h, 0:w]
    uv = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(np.float64)
    rays, has_ray = cam.model.unproject(uv)
    points = cam.to_velo(np.where(has_ray[:, None], rays, 0.0) * assumed_depth_m)
    with np.errstate(invalid="ignore"):
        pitch = np.degrees(np.arcsin(points[:, 2] / np.linalg.norm(points, axis=1)))
    inside = has_ray & (pitch >= fov_down_deg) & (pitch <= fov_up_deg)
    return inside.reshape(h, w)


def _bounds(pixels: np.ndarray, cam: RigCamera) -> tuple[int, int, int, int]:
    rows = np.flatnonzero(pixels.any(axis=1))
    cols = np.flatnonzero(pixels.any(axis=0))
    if rows.size == 0:
        raise ValueError(f"{cam.name}: no pixel of the image sees the LiDAR's vertical FOV")
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def _box_valid(cam: RigCamera, box: PixelBox) -> np.ndarray:
    """(box rows, box cols) bool: pixel centres of `box` that have a ray."""
    rows, cols = np.mgrid[box.row0 : box.row1, box.col0 : box.col1]
    uv = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(np.float64)
    return cam.model.unproject(uv)[1].reshape(box.shape)
