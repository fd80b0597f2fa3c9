"""`panorama` mode: camera images resampled onto the panorama grid (`PanoramaRemap`).

Every panorama pixel's ray, taken to a point at a fixed assumed depth, is projected into every
camera; the image of the camera that sees the ray closest to its optical axis is resampled
(bilinear) onto the panorama grid. The remap is built from calibration only and is the same for
every frame: nothing the model sees through it depends on the scan it must reconstruct (a lookup
at each pixel's own LiDAR point would hand the model that point's range; docs/cameras.md gives the
parallax error the fixed depth costs instead).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from mf360.cameras.geometry import (
    ASSUMED_DEPTH_M,
    as_rig,
    check_depth,
    check_ego_mask,
    check_image,
    check_scale,
    lookup_mask,
    panorama_rays,
)
from mf360.cameras.model import RigCamera, angle_off_axis_deg

_OUTSIDE = -1e4  # remap coordinate far outside any image: BORDER_CONSTANT gives 0 there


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
        cameras: Sequence[RigCamera],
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
            cameras: the rig cameras.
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

    def source_rows(self) -> dict[str, int]:
        """Camera name -> R: `apply` reads rows [0, R) of that image only (bilinear taps reach
        floor(v) + 1)."""
        rows = {}
        for cam in self.cameras:
            h, w = self.image_sizes[cam.id]
            u, v = self.maps[cam.id][..., 0], self.maps[cam.id][..., 1]
            inside = (u > -1) & (u < w) & (v > -1) & (v < h)
            top = int(np.floor(v[inside].max())) + 2 if inside.any() else 1
            rows[cam.name] = min(h, max(1, top))
        return rows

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
            sees &= ~lookup_mask(mask, uv[cam.id], sees)
        angles[i] = np.where(sees, angle_off_axis_deg(points_cam), np.inf)
    best = np.argmin(angles, axis=0)
    valid = np.isfinite(angles.min(axis=0))
    ids = np.array([cam.id for cam in rig])
    camera = np.where(valid, ids[best], -1).astype(np.int8)
    return uv, camera, valid


def seen_columns(matcher: PanoramaRemap) -> np.ndarray:
    """(width,) bool: output columns where some pixel is seen by a camera (at the assumed depth)."""
    return matcher.valid.any(axis=0)


def column_runs(columns: np.ndarray) -> list[list[int]]:
    """(W,) bool -> half-open [start, stop) runs of True, e.g. [[440, 584]]."""
    padded = np.concatenate([[False], np.asarray(columns, dtype=bool), [False]])
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return [[int(a), int(b)] for a, b in zip(edges[::2], edges[1::2], strict=True)]
