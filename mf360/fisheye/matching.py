"""Fish-eye camera images matched to the LiDAR panorama's field of view, from calibration only.

Two modes (`mf360 convert --camera-mode crop|panorama`), both built once per calibration and
applied to every frame; neither ever looks at a scan:

- `panorama` (`PanoramaRemap`): every panorama pixel's ray, taken to a point at a fixed assumed
  depth, is projected into both fish-eye cameras; the camera image is resampled (`cv2.remap`,
  bilinear) onto the panorama grid, from the camera that sees the ray closer to its optical axis.
  The result is pixel-aligned with the LiDAR panorama (up to parallax, see `ASSUMED_DEPTH_M`).
- `crop` (`CropPlan`): the paper's set-up done with calibration: for each camera the bounding box
  of the fish-eye band that the LiDAR's vertical FOV covers over the half of the azimuth that camera
  sees, resized to (H, W/2) and placed side by side.

Panorama geometry (DESIGN.md, as `mf360.projection.spherical.SphericalProjection`): Velodyne frame
x forward, y left, z up; `yaw = -atan2(y, x)`, `col = floor(0.5 (1 + yaw / pi) W)`,
`pitch = asin(z / r)`, `row = floor((1 - (pitch - fov_down) / fov) H)`. Column 0 looks backwards,
columns increase through the left (W/4), forwards (W/2) and the right (3W/4). So the left half of the
panorama is what `image_02` (looking left) sees and the right half is `image_03`'s: in crop mode
image_02's crop comes first, and inside each crop the fish-eye's u axis already runs in the
panorama's column order (looking left, the image's right is forwards; looking right, backwards).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal, Protocol

import cv2
import numpy as np

from mf360.fisheye.mei import MEICamera, angle_off_axis_deg
from mf360.kitti360.calibration import Calibration

CameraMode = Literal["crop", "panorama"]
CAMERA_MODES: tuple[str, ...] = ("crop", "panorama")
FISHEYE_CAMERAS: tuple[int, int] = (2, 3)

# Depth at which panorama rays meet the scene when looked up in a camera. The cameras sit
# b ~ 0.51 m from the LiDAR, so a point at true depth D appears off by about
# b * sin(angle(ray, baseline)) * |1/10 - 1/D| rad: at most 1.5 deg for D >= 20 m (or D = 6.7 m),
# 2.9 deg for D -> infinity or D = 5 m; exact at 10 m, a typical distance to the scene in KITTI-360.
ASSUMED_DEPTH_M = 10.0
_OUTSIDE = -1e4  # remap coordinate far outside any image: BORDER_CONSTANT gives 0 there


class CameraMatcher(Protocol):
    """What `mf360 convert` needs: both fish-eye images in, one FOV-matched camera image out."""

    height: int
    width: int

    def apply(self, image_02: np.ndarray, image_03: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H_img, W_img, 3) uint8 RGB x2 -> camera (height, width, 3) uint8, valid (height, width) bool."""
        ...

    def source_rows(self) -> dict[int, int]:
        """Camera k -> R: `apply` reads rows [0, R) of image k only (a decoder may stop there)."""
        ...


def panorama_rays(height: int, width: int, fov_up_deg: float, fov_down_deg: float) -> np.ndarray:
    """Unit rays through the centres of the panorama's pixels.

    Returns:
        (height, width, 3) float64 unit vectors in the Velodyne frame (x forward, y left, z up),
        the inverse of the DESIGN.md pixel formulas at (row + 0.5, col + 0.5).
    """
    _check_geometry(height, width, fov_up_deg, fov_down_deg)
    fov_deg = fov_up_deg - fov_down_deg
    pitch = np.radians(fov_down_deg + (1.0 - (np.arange(height) + 0.5) / height) * fov_deg)
    yaw = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * math.pi
    azimuth = -yaw  # atan2(y, x)
    cos_p = np.cos(pitch)[:, None]
    rays = np.empty((height, width, 3), dtype=np.float64)
    rays[..., 0] = cos_p * np.cos(azimuth)[None, :]
    rays[..., 1] = cos_p * np.sin(azimuth)[None, :]
    rays[..., 2] = np.sin(pitch)[:, None]
    return rays


def velo_to_camera_points(calib: Calibration, k: int, points_velo: np.ndarray) -> np.ndarray:
    """(N, 3) float64 Velodyne-frame points -> (N, 3) float64 in fish-eye camera k's frame."""
    transform = calib.velo_to_cam(k)
    return points_velo @ transform[:3, :3].T + transform[:3, 3]


@dataclass(frozen=True, eq=False)
class PanoramaRemap:
    """Camera images resampled onto the panorama grid (`panorama` mode).

    Attributes:
        height, width: output size in pixels (`scale` times the panorama's).
        maps: camera k -> (height, width, 2) float32 fish-eye (u, v) for `cv2.remap`; far outside the
            image where camera k is not the one used.
        camera: (height, width) int8, the camera used per pixel (2 or 3), -1 where none sees it.
        valid: (height, width) bool, False where neither camera sees the ray (inside the image, inside
            its fold-back circle, off the ego mask).
        image_sizes: camera k -> (H_img, W_img) expected input size.
        assumed_depth_m: depth of the point looked up along each ray.
    """

    height: int
    width: int
    maps: dict[int, np.ndarray]
    camera: np.ndarray
    valid: np.ndarray
    image_sizes: dict[int, tuple[int, int]]
    assumed_depth_m: float

    @classmethod
    def build(
        cls,
        calib: Calibration,
        height: int,
        width: int,
        fov_up_deg: float,
        fov_down_deg: float,
        *,
        assumed_depth_m: float = ASSUMED_DEPTH_M,
        scale: int = 1,
        ego_masks: Mapping[int, np.ndarray] | None = None,
    ) -> PanoramaRemap:
        """Build the remap for a `height` x `width` panorama with vertical FOV [fov_down, fov_up].

        Args:
            calib: the rig (Velodyne -> camera transforms and MEI intrinsics of cameras 2 and 3).
            height, width, fov_up_deg, fov_down_deg: the panorama geometry.
            assumed_depth_m: every ray is looked up at this depth (never at a scan's).
            scale: integer multiple of the panorama's resolution for the camera image.
            ego_masks: optional camera k -> (H_img, W_img) bool, True where the ego car covers the
                image; a pixel landing there counts as not seen by that camera.
        """
        _check_scale(scale)
        if not (math.isfinite(assumed_depth_m) and assumed_depth_m > 0):
            raise ValueError(f"assumed_depth_m must be positive, got {assumed_depth_m}")
        out_h, out_w = height * scale, width * scale
        points = (
            panorama_rays(out_h, out_w, fov_up_deg, fov_down_deg).reshape(-1, 3) * assumed_depth_m
        )
        uv: dict[int, np.ndarray] = {}
        sees: dict[int, np.ndarray] = {}
        angle: dict[int, np.ndarray] = {}
        for k in FISHEYE_CAMERAS:
            cam = MEICamera(calib.fisheye[k])
            points_cam = velo_to_camera_points(calib, k, points)
            uv[k], sees[k] = cam.project(points_cam)
            mask = _ego_mask(ego_masks, k, cam)
            if mask is not None:
                sees[k] &= ~_lookup(mask, uv[k], sees[k])
            angle[k] = np.where(sees[k], angle_off_axis_deg(points_cam), np.inf)
        use_02 = angle[2] <= angle[3]
        valid = sees[2] | sees[3]
        camera = np.where(valid, np.where(use_02, 2, 3), -1).astype(np.int8)
        maps = {}
        for k in FISHEYE_CAMERAS:
            chosen = camera == k
            m = np.full((out_h * out_w, 2), _OUTSIDE, dtype=np.float32)
            m[chosen] = uv[k][chosen]
            maps[k] = m.reshape(out_h, out_w, 2)
        return cls(
            height=out_h,
            width=out_w,
            maps=maps,
            camera=camera.reshape(out_h, out_w),
            valid=valid.reshape(out_h, out_w),
            image_sizes={
                k: (calib.fisheye[k].height, calib.fisheye[k].width) for k in FISHEYE_CAMERAS
            },
            assumed_depth_m=float(assumed_depth_m),
        )

    def apply(self, image_02: np.ndarray, image_03: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Resample both fish-eye images onto the panorama grid.

        Args:
            image_02, image_03: (H_img, W_img, C) RGB images (uint8; float32 also works).

        Returns:
            camera: (height, width, C) same dtype, 0 where not `valid`.
            valid: (height, width) bool, a copy of `self.valid`.
        """
        images = {2: image_02, 3: image_03}
        out = None
        for k in FISHEYE_CAMERAS:
            image = _check_image(images[k], self.image_sizes[k], k)
            # BORDER_CONSTANT: the unused camera's far-outside coordinates read as 0.
            warped = cv2.remap(
                image,
                self.maps[k],
                None,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
            warped = warped.reshape(self.height, self.width, -1)
            out = warped if out is None else np.where((self.camera == k)[..., None], warped, out)
        assert out is not None
        out[~self.valid] = 0
        return np.ascontiguousarray(out), self.valid.copy()

    def source_rows(self) -> dict[int, int]:
        """Camera k -> rows [0, R) that `apply` reads: bilinear taps reach floor(v) + 1."""
        rows = {}
        for k in FISHEYE_CAMERAS:
            h, w = self.image_sizes[k]
            u, v = self.maps[k][..., 0], self.maps[k][..., 1]
            inside = (u > -1) & (u < w) & (v > -1) & (v < h)
            top = int(np.floor(v[inside].max())) + 2 if inside.any() else 1
            rows[k] = min(h, max(1, top))
        return rows


@dataclass(frozen=True)
class PixelBox:
    """A half-open pixel rectangle `[row0, row1) x [col0, col1)` of a fish-eye image."""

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
    """Calibrated fish-eye crops side by side (`crop` mode).

    Attributes:
        height, width: output size (`scale` times the panorama's); each camera fills width / 2.
        boxes: camera k -> the fish-eye pixel box covering the LiDAR's vertical FOV over that
            camera's half of the azimuth (image_02: panorama columns [0, W/2); image_03: the rest).
        source_valid: camera k -> (box rows, box cols) bool, pixels inside the fold-back circle and
            off the ego mask; the others are set to 0 before resizing.
        valid: (height, width) bool, output pixels made only of `source_valid` pixels.
        image_sizes: camera k -> (H_img, W_img) expected input size.
    """

    height: int
    width: int
    boxes: dict[int, PixelBox]
    source_valid: dict[int, np.ndarray]
    valid: np.ndarray
    image_sizes: dict[int, tuple[int, int]]

    @classmethod
    def build(
        cls,
        calib: Calibration,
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
        _check_scale(scale)
        _check_geometry(height, width, fov_up_deg, fov_down_deg)
        out_h, out_w = height * scale, width * scale
        if out_w % 2:
            raise ValueError(f"crop mode needs an even output width, got {out_w}")
        boxes: dict[int, PixelBox] = {}
        source_valid: dict[int, np.ndarray] = {}
        valid_halves = []
        for k in FISHEYE_CAMERAS:
            cam = MEICamera(calib.fisheye[k])
            box = fov_box(calib, k, fov_up_deg, fov_down_deg, assumed_depth_m=assumed_depth_m)
            src = _box_valid(cam, box)
            mask = _ego_mask(ego_masks, k, cam)
            if mask is not None:
                src = src & ~mask[box.row0 : box.row1, box.col0 : box.col1]
            boxes[k] = box
            source_valid[k] = src
            # Same INTER_AREA mapping as the image; an output pixel is valid only if every
            # source pixel it averages is (a fraction of 1 up to float rounding).
            frac = cv2.resize(
                src.astype(np.float32), (out_w // 2, out_h), interpolation=cv2.INTER_AREA
            )
            valid_halves.append(frac > 1.0 - 1e-4)
        return cls(
            height=out_h,
            width=out_w,
            boxes=boxes,
            source_valid=source_valid,
            valid=np.concatenate(valid_halves, axis=1),
            image_sizes={
                k: (calib.fisheye[k].height, calib.fisheye[k].width) for k in FISHEYE_CAMERAS
            },
        )

    def apply(self, image_02: np.ndarray, image_03: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Crop, blank, resize (INTER_AREA) and place image_02 | image_03.

        Args:
            image_02, image_03: (H_img, W_img, C) RGB images (uint8; float32 also works).

        Returns:
            camera: (height, width, C) same dtype; valid: (height, width) bool (a copy).
        """
        images = {2: image_02, 3: image_03}
        halves = []
        for k in FISHEYE_CAMERAS:
            image = _check_image(images[k], self.image_sizes[k], k)
            box = self.boxes[k]
            crop = image[box.row0 : box.row1, box.col0 : box.col1]
            if crop.dtype in (np.uint8, np.float32):  # cv2: 50x faster than np.where here
                crop = cv2.bitwise_and(crop, crop, mask=self.source_valid[k].view(np.uint8))
            else:
                crop = np.where(self.source_valid[k][..., None], crop, 0).astype(image.dtype)
            half = cv2.resize(crop, (self.width // 2, self.height), interpolation=cv2.INTER_AREA)
            halves.append(half.reshape(self.height, self.width // 2, -1))
        return np.concatenate(halves, axis=1), self.valid.copy()

    def source_rows(self) -> dict[int, int]:
        """Camera k -> rows [0, R) that `apply` reads: the bottom of its crop box."""
        return {k: box.row1 for k, box in self.boxes.items()}


def fov_box(
    calib: Calibration,
    k: int,
    fov_up_deg: float,
    fov_down_deg: float,
    *,
    assumed_depth_m: float = ASSUMED_DEPTH_M,
    samples_per_deg: int = 4,
) -> PixelBox:
    """Fish-eye pixel box of camera k covering the LiDAR's FOV band over camera k's azimuth half.

    The region yaw in [-pi, 0] (image_02) or [0, pi] (image_03) x pitch in [fov_down, fov_up] is
    sampled on a grid that includes its boundary (`samples_per_deg` per degree), taken to
    `assumed_depth_m`, projected, and bounded; rays past the fold-back angle are left out and the
    box is clipped to the image.

    Returns:
        The half-open box of the nearest pixels of those projections.
    """
    if k not in FISHEYE_CAMERAS:
        raise ValueError(f"fish-eye camera must be 2 or 3, got {k}")
    if fov_up_deg <= fov_down_deg:
        raise ValueError(f"fov_up_deg ({fov_up_deg}) must exceed fov_down_deg ({fov_down_deg})")
    yaw_lo, yaw_hi = (-math.pi, 0.0) if k == 2 else (0.0, math.pi)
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
    cam = MEICamera(calib.fisheye[k])
    uv, _ = cam.project(velo_to_camera_points(calib, k, rays * assumed_depth_m))
    uv = uv[np.isfinite(uv).all(axis=1)]
    if uv.shape[0] == 0:
        raise ValueError(f"camera {k} sees none of the panorama's FOV band")
    idx = np.floor(uv + 0.5)
    col0 = int(np.clip(idx[:, 0].min(), 0, cam.width))
    col1 = int(np.clip(idx[:, 0].max() + 1, 0, cam.width))
    row0 = int(np.clip(idx[:, 1].min(), 0, cam.height))
    row1 = int(np.clip(idx[:, 1].max() + 1, 0, cam.height))
    if row1 <= row0 or col1 <= col0:
        raise ValueError(f"camera {k}: the panorama's FOV band falls outside the image")
    return PixelBox(row0=row0, row1=row1, col0=col0, col1=col1)


def build_matcher(
    mode: CameraMode,
    calib: Calibration,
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
        return PanoramaRemap.build(calib, height, width, fov_up_deg, fov_down_deg, **kwargs)
    if mode == "crop":
        return CropPlan.build(calib, height, width, fov_up_deg, fov_down_deg, **kwargs)
    raise ValueError(f"camera mode must be one of {CAMERA_MODES}, got {mode!r}")


def _check_geometry(height: int, width: int, fov_up_deg: float, fov_down_deg: float) -> None:
    if height <= 0 or width <= 0:
        raise ValueError(f"panorama size must be positive, got {height}x{width}")
    if (
        not (math.isfinite(fov_up_deg) and math.isfinite(fov_down_deg))
        or fov_up_deg <= fov_down_deg
    ):
        raise ValueError(f"need fov_up_deg > fov_down_deg, got {fov_up_deg} and {fov_down_deg}")
    if fov_up_deg > 90 or fov_down_deg < -90:
        raise ValueError(
            f"vertical FOV must lie within [-90, 90] deg, got [{fov_down_deg}, {fov_up_deg}]"
        )


def _check_scale(scale: int) -> None:
    if not isinstance(scale, int | np.integer) or scale < 1:
        raise ValueError(f"scale must be a positive integer, got {scale!r}")


def _check_image(image: np.ndarray, size: tuple[int, int], k: int) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[:2] != size:
        raise ValueError(
            f"image_{k:02d} must have shape ({size[0]}, {size[1]}, C), got {image.shape}"
        )
    return image


def _ego_mask(
    ego_masks: Mapping[int, np.ndarray] | None, k: int, cam: MEICamera
) -> np.ndarray | None:
    if ego_masks is None or ego_masks.get(k) is None:
        return None
    mask = np.asarray(ego_masks[k])
    if mask.shape != (cam.height, cam.width) or mask.dtype != np.bool_:
        raise ValueError(
            f"ego mask of image_{k:02d} must be ({cam.height}, {cam.width}) bool, got {mask.shape} {mask.dtype}"
        )
    return mask


def _box_valid(cam: MEICamera, box: PixelBox) -> np.ndarray:
    """(box rows, box cols) bool: pixel centres of `box` that have a ray (inside the fold-back)."""
    rows, cols = np.mgrid[box.row0 : box.row1, box.col0 : box.col1]
    uv = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(np.float64)
    return cam.unproject(uv)[1].reshape(box.shape)


def _lookup(mask: np.ndarray, uv: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(H, W) bool at the nearest pixel of each (N, 2) uv where `ok`; False elsewhere."""
    out = np.zeros(uv.shape[0], dtype=bool)
    idx = np.floor(uv[ok] + 0.5).astype(np.int64)
    out[ok] = mask[idx[:, 1], idx[:, 0]]
    return out
