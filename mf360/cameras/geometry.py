"""What both camera modes share: the panorama's pixel rays, the assumed depth, argument checks.

Panorama geometry (DESIGN.md, as `mf360.projection.spherical.SphericalProjection`): Velodyne frame
x forward, y left, z up; `yaw = -atan2(y, x)`, `col = floor(0.5 (1 + yaw / pi) W)`,
`pitch = asin(z / r)`, `row = floor((1 - (pitch - fov_down) / fov) H)`. Column 0 looks backwards,
columns increase through the left (W/4), forwards (W/2) and the right (3W/4).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from mf360.cameras.model import RigCamera

# Depth at which panorama rays meet the scene when looked up in a camera. The fish-eyes sit
# b ~ 0.51 m from the LiDAR, so a point at true depth D appears off by about
# b * sin(angle(ray, baseline)) * |1/10 - 1/D| rad: at most 1.5 deg for D >= 20 m (or D = 6.7 m),
# 2.9 deg for D -> infinity or D = 5 m; exact at 10 m, a typical distance to the scene in KITTI-360.
ASSUMED_DEPTH_M = 10.0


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


def as_rig(cameras: Sequence[RigCamera]) -> tuple[RigCamera, ...]:
    """The cameras as a tuple, checked: at least one, and no two with the same id."""
    rig = tuple(cameras)
    if not rig:
        raise ValueError("need at least one camera")
    if len({c.id for c in rig}) != len(rig):
        raise ValueError(f"camera ids must differ, got {[c.id for c in rig]}")
    return rig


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


def lookup_mask(mask: np.ndarray, uv: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(H, W) bool at the nearest pixel of each (N, 2) uv where `ok`; False elsewhere."""
    out = np.zeros(uv.shape[0], dtype=bool)
    idx = np.floor(uv[ok] + 0.5).astype(np.int64)
    out[ok] = mask[idx[:, 1], idx[:, 0]]
    return out
