"""Camera images matched to the LiDAR panorama's field of view, for any set of rig cameras.

Two modes (`mf360 convert --camera-mode crop|panorama`), written once against `RigCamera` /
`CameraModel` and built once per calibration:

- `panorama` (`PanoramaRemap`): every panorama pixel's ray, taken to a point at a fixed assumed
  depth, is projected into every camera; the image of the camera that sees the ray closest to its
  optical axis is resampled (bilinear) onto the panorama grid. `apply` uses only calibration.
  `apply_at_points` (used for cameras with `sample_at_points`, the perspective ones) looks a pixel
  that holds a LiDAR point up at *that point* instead, so LiDAR and camera align exactly whatever
  the parallax; empty pixels keep the assumed depth.
- `crop` (`CropPlan`): for each camera a pixel box of its image, resized to (H, W / n) and placed side
  by side in the order of the cameras. A camera that shares the circle with others
  (`azimuth_sector_rad`, the fish-eyes) is cropped to the box of the LiDAR's vertical-FOV band over
  its sector (`sector_box`); a camera that sees only part of the circle (a forward perspective
  camera) to the box of its pixels whose rays fall in the band (`band_box`).

Panorama geometry (DESIGN.md, as `mf360.projection.spherical.SphericalProjection`): Velodyne frame
x forward, y left, z up; `yaw = -atan2(y, x)`, `col = floor(0.5 (1 + yaw / pi) W)`,
`pitch = asin(z / r)`, `row = floor((1 - (pitch - fov_down) / fov) H)`. Column 0 looks backwards,
columns increase through the left (W/4), forwards (W/2) and the right (3W/4).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal, Protocol

import cv2
import numpy as np

from mf360.cameras.model import RigCamera, angle_off_axis_deg

if TYPE_CHECKING:
    from mf360.kitti360.calibration import Calibration

CameraMode = Literal["crop", "panorama"]
CAMERA_MODES: tuple[str, ...] = ("crop", "panorama")

# Depth at which panorama rays meet the scene when looked up in a camera. The fish-eyes sit
# b ~ 0.51 m from the LiDAR, so a point at true depth D appears off by about
# b * sin(angle(ray, baseline)) * |1/10 - 1/D| rad: at most 1.5 deg for D >= 20 m (or D = 6.7 m),
# 2.9 deg for D -> infinity or D = 5 m; exact at 10 m, a typical distance to the scene in KITTI-360.
ASSUMED_DEPTH_M = 10.0
_OUTSIDE = -1e4  # remap coordinate far outside any image: BORDER_CONSTANT gives 0 there


class CameraMatcher(Protocol):
    """What `mf360 convert` needs: one image per camera in, one FOV-matched camera image out."""

    height: int
    width: int
    cameras: tuple[RigCamera, ...]

    def apply(self, *images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H_img, W_img, 3) uint8 RGB per camera -> camera (height, width, 3), valid (height, width) bool."""
        ...


def panorama_rays(height: int, width: int, fov_up_deg: float, fov_down_deg: float) -> np.ndarray:
    """Unit rays through the centres of the panorama's pixels.

    Returns:
        (height, width, 3) float64 unit vectors in the Velodyne frame (x forward, y left, z up),
        the inverse of the DESIGN.md pixel formulas at (row + 0.5, col + 0.5).
    """
    check_geometry(height, width, fov_up_deg, fov_down_deg)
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


def as_rig(cameras: Calibration | Sequence[RigCamera]) -> tuple[RigCamera, ...]:
    """A calibration stands for its default cameras (the two fish-eyes); a sequence is kept."""
    from mf360.kitti360.calibration import Calibration

    if isinstance(cameras, Calibration):
        from mf360.cameras.registry import DEFAULT_CAMERAS, rig_cameras

        return rig_cameras(cameras, DEFAULT_CAMERAS)
    rig = tuple(cameras)
    if not rig:
        raise ValueError("need at least one camera")
    if len({c.id for c in rig}) != len(rig):
        raise ValueError(f"camera ids must differ, got {[c.id for c in rig]}")
    return rig


@dataclass(frozen=True, eq=False)
class PanoramaRemap:
    """Camera images resampled onto the panorama grid (`panorama` mode).

    Attributes:
        height, width: output size in pixels (`scale` times the panorama's).
        maps: camera id -> (height, width, 2) float32 image (u, v) for `cv2.remap`; far outside the
            image where that camera is not the one used.
        camera: (height, width) int8, the camera id used per pixel, -1 where none sees it.
        valid: (height, width) bool, False where no camera sees the ray (inside its image, inside
            its model's domain, off its ego mask).
        image_sizes: camera id -> (H_img, W_img) expected input size.
        assumed_depth_m: depth of the point looked up along each ray.
        cameras: the rig cameras, in `apply`'s argument order.
        rays: (height, width, 3) float64 unit Velodyne rays of the output pixels.
        ego_masks: camera id -> (H_img, W_img) bool ego mask, or None.
        scale: output pixels per panorama pixel along each axis.
    """

    height: int
    width: int
    maps: dict[int, np.ndarray]
    camera: np.ndarray
    valid: np.ndarray
    image_sizes: dict[int, tuple[int, int]]
    assumed_depth_m: float
    cameras: tuple[RigCamera, ...] = ()
    rays: np.ndarray | None = None
    ego_masks: dict[int, np.ndarray | None] | None = None
    scale: int = 1

    @classmethod
    def build(
        cls,
        cameras: Calibration | Sequence[RigCamera],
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
            cameras: the rig cameras (a `Calibration`: its two fish-eyes).
            height, width, fov_up_deg, fov_down_deg: the panorama geometry.
            assumed_depth_m: every ray is looked up at this depth (never at a scan's).
            scale: integer multiple of the panorama's resolution for the camera image.
            ego_masks: optional camera id -> (H_img, W_img) bool, True where the ego car covers the
                image; a pixel landing there counts as not seen by that camera.
        """
        rig = as_rig(cameras)
        check_scale(scale)
        check_depth(assumed_depth_m)
        out_h, out_w = height * scale, width * scale
        rays = panorama_rays(out_h, out_w, fov_up_deg, fov_down_deg)
        masks = {cam.id: check_ego_mask(ego_masks, cam) for cam in rig}
        uv, camera, valid = _choose(rig, rays.reshape(-1, 3) * assumed_depth_m, masks)
        maps = {}
        for cam in rig:
            chosen = camera == cam.id
            m = np.full((out_h * out_w, 2), _OUTSIDE, dtype=np.float32)
            m[chosen] = uv[cam.id][chosen]
            maps[cam.id] = m.reshape(out_h, out_w, 2)
        return cls(
            height=out_h,
            width=out_w,
            maps=maps,
            camera=camera.reshape(out_h, out_w),
            valid=valid.reshape(out_h, out_w),
            image_sizes={cam.id: cam.image_size for cam in rig},
            assumed_depth_m=float(assumed_depth_m),
            cameras=rig,
            rays=rays,
            ego_masks=masks,
            scale=int(scale),
        )

    def apply(self, *images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Resample the camera images onto the panorama grid (calibration only).

        Args:
            images: one (H_img, W_img, C) RGB image per camera, in `cameras` order (uint8; float32
                also works).

        Returns:
            camera: (height, width, C) same dtype, 0 where not `valid`.
            valid: (height, width) bool, a copy of `self.valid`.
        """
        checked = self._images(images)
        out = None
        for cam, image in zip(self.cameras, checked, strict=True):
            # BORDER_CONSTANT: the unused camera's far-outside coordinates read as 0.
            warped = cv2.remap(
                image,
                self.maps[cam.id],
                None,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0,
            )
            warped = warped.reshape(self.height, self.width, -1)
            out = (
                warped if out is None else np.where((self.camera == cam.id)[..., None], warped, out)
            )
        assert out is not None
        out[~self.valid] = 0
        return np.ascontiguousarray(out), self.valid.copy()

    def apply_at_points(
        self, images: Sequence[np.ndarray], points_velo: np.ndarray, has_point: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Resample the images, looking a pixel that holds a LiDAR point up at that point.

        A panorama pixel with a point takes, at scale 1, the bilinear colour at the camera's
        projection of exactly that point; at a larger scale each of its output pixels is looked up
        along its own ray at the point's range. Empty pixels use the assumed depth, as `apply`.
        The camera is chosen per pixel as in `build` (smallest angle off the optical axis).

        Bilinear: `floor(sum of the four neighbours' weighted values + 0.5)` for uint8 images, the
        neighbours' indices clamped to the image (so a projection on the last half pixel reads the
        edge pixel); computed in float64.

        Args:
            images: one (H_img, W_img, C) image per camera, in `cameras` order (uint8 or float).
            points_velo: (H, W, 3) float Velodyne-frame point per panorama pixel (the winning point).
            has_point: (H, W) bool, True where the panorama pixel holds a point.

        Returns:
            camera: (height, width, C) same dtype as the images, 0 where not valid;
            valid: (height, width) bool.
        """
        checked = self._images(images)
        s = self.scale
        h, w = self.height // s, self.width // s
        points_velo = np.asarray(points_velo, dtype=np.float64)
        has_point = np.asarray(has_point, dtype=bool)
        if points_velo.shape != (h, w, 3) or has_point.shape != (h, w):
            raise ValueError(
                f"points_velo must be ({h}, {w}, 3) and has_point ({h}, {w}), got "
                f"{points_velo.shape} and {has_point.shape}"
            )
        assert self.rays is not None and self.ego_masks is not None
        has = np.repeat(np.repeat(has_point, s, axis=0), s, axis=1)
        if s == 1:
            targets = np.where(has[..., None], points_velo, self.rays * self.assumed_depth_m)
        else:
            range_m = np.linalg.norm(points_velo, axis=-1)
            depth = np.repeat(np.repeat(range_m, s, axis=0), s, axis=1)
            targets = self.rays * np.where(has, depth, self.assumed_depth_m)[..., None]
        uv, camera, valid = _choose(self.cameras, targets.reshape(-1, 3), self.ego_masks)
        channels = checked[0].shape[2]
        out = np.zeros((self.height * self.width, channels), dtype=checked[0].dtype)
        for cam, image in zip(self.cameras, checked, strict=True):
            use = camera == cam.id
            out[use] = bilinear(image, uv[cam.id][use])
        return out.reshape(self.height, self.width, channels), valid.reshape(
            self.height, self.width
        )

    def _images(self, images: Sequence[np.ndarray]) -> list[np.ndarray]:
        if len(images) != len(self.cameras):
            names = ", ".join(c.name for c in self.cameras)
            raise ValueError(f"need {len(self.cameras)} image(s) ({names}), got {len(images)}")
        return [check_image(im, cam) for im, cam in zip(images, self.cameras, strict=True)]


def _choose(
    rig: Sequence[RigCamera], points_velo: np.ndarray, masks: Mapping[int, np.ndarray | None]
) -> tuple[dict[int, np.ndarray], np.ndarray, np.ndarray]:
    """Project (N, 3) Velodyne points into every camera and pick one per point.

    Returns:
        uv: camera id -> (N, 2) float64; camera: (N,) int8 id of the camera that sees the point
        closest to its optical axis (ties to the earlier camera), -1 where none; valid: (N,) bool.
    """
    uv: dict[int, np.ndarray] = {}
    angles = np.empty((len(rig), points_velo.shape[0]))
    for i, cam in enumerate(rig):
        points_cam = cam.to_camera(points_velo)
        uv[cam.id], sees = cam.model.project(points_cam)
        mask = masks.get(cam.id)
        if mask is not None:
            sees &= ~_lookup(mask, uv[cam.id], sees)
        angles[i] = np.where(sees, angle_off_axis_deg(points_cam), np.inf)
    best = np.argmin(angles, axis=0)
    valid = np.isfinite(angles.min(axis=0))
    ids = np.array([cam.id for cam in rig])
    camera = np.where(valid, ids[best], -1).astype(np.int8)
    return uv, camera, valid


def bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(H, W, C) image sampled at (N, 2) float pixel coordinates -> (N, C) of the image's dtype.

    Float64 weights of the four neighbours, indices clamped to the image; uint8 results are
    rounded half up (`floor(x + 0.5)`) and clipped to [0, 255].
    """
    h, w = image.shape[:2]
    u, v = uv[:, 0], uv[:, 1]
    x0 = np.floor(u)
    y0 = np.floor(v)
    fx, fy = (u - x0)[:, None], (v - y0)[:, None]
    x0i = np.clip(x0.astype(np.int64), 0, w - 1)
    y0i = np.clip(y0.astype(np.int64), 0, h - 1)
    x1i = np.clip(x0.astype(np.int64) + 1, 0, w - 1)
    y1i = np.clip(y0.astype(np.int64) + 1, 0, h - 1)
    img = image.astype(np.float64, copy=False)
    value = (
        img[y0i, x0i] * (1 - fx) * (1 - fy)
        + img[y0i, x1i] * fx * (1 - fy)
        + img[y1i, x0i] * (1 - fx) * fy
        + img[y1i, x1i] * fx * fy
    )
    if image.dtype == np.uint8:
        return np.clip(np.floor(value + 0.5), 0, 255).astype(np.uint8)
    return value.astype(image.dtype)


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
        cameras: Calibration | Sequence[RigCamera],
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


def blank_invalid(crop: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(h, w, C) crop with the pixels where (h, w) `valid` is False set to 0 (a new array)."""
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


def seen_columns(matcher: PanoramaRemap) -> np.ndarray:
    """(width,) bool: output columns where some pixel is seen by a camera (at the assumed depth)."""
    return matcher.valid.any(axis=0)


def column_runs(columns: np.ndarray) -> list[list[int]]:
    """(W,) bool -> half-open [start, stop) runs of True, e.g. [[440, 584]]."""
    padded = np.concatenate([[False], np.asarray(columns, dtype=bool), [False]])
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return [[int(a), int(b)] for a, b in zip(edges[::2], edges[1::2], strict=True)]


def build_matcher(
    mode: CameraMode,
    cameras: Calibration | Sequence[RigCamera],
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


def check_geometry(height: int, width: int, fov_up_deg: float, fov_down_deg: float) -> None:
    """Raise ValueError for an impossible panorama size or vertical FOV."""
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


def check_scale(scale: int) -> None:
    """Raise ValueError unless `scale` is a positive integer."""
    if not isinstance(scale, int | np.integer) or scale < 1:
        raise ValueError(f"scale must be a positive integer, got {scale!r}")


def check_depth(assumed_depth_m: float) -> None:
    """Raise ValueError unless the assumed depth is finite and positive."""
    if not (math.isfinite(assumed_depth_m) and assumed_depth_m > 0):
        raise ValueError(f"assumed_depth_m must be positive, got {assumed_depth_m}")


def check_image(image: np.ndarray, cam: RigCamera) -> np.ndarray:
    """The image as an array, or a ValueError naming the camera when its size is not the model's."""
    image = np.asarray(image)
    size = cam.image_size
    if image.ndim != 3 or image.shape[:2] != size:
        raise ValueError(f"{cam.name} must have shape ({size[0]}, {size[1]}, C), got {image.shape}")
    return image


def check_ego_mask(ego_masks: Mapping[int, np.ndarray] | None, cam: RigCamera) -> np.ndarray | None:
    """Camera `cam`'s ego mask from `ego_masks` (by id), checked; None when it has none."""
    if ego_masks is None or ego_masks.get(cam.id) is None:
        return None
    mask = np.asarray(ego_masks[cam.id])
    h, w = cam.image_size
    if mask.shape != (h, w) or mask.dtype != np.bool_:
        raise ValueError(
            f"ego mask of {cam.name} must be ({h}, {w}) bool, got {mask.shape} {mask.dtype}"
        )
    return mask


def _box_valid(cam: RigCamera, box: PixelBox) -> np.ndarray:
    """(box rows, box cols) bool: pixel centres of `box` that have a ray."""
    rows, cols = np.mgrid[box.row0 : box.row1, box.col0 : box.col1]
    uv = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(np.float64)
    return cam.model.unproject(uv)[1].reshape(box.shape)


def _lookup(mask: np.ndarray, uv: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(H, W) bool at the nearest pixel of each (N, 2) uv where `ok`; False elsewhere."""
    out = np.zeros(uv.shape[0], dtype=bool)
    idx = np.floor(uv[ok] + 0.5).astype(np.int64)
    out[ok] = mask[idx[:, 1], idx[:, 0]]
    return out
