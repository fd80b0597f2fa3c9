"""The pinhole perspective camera: KITTI-360's rectified `image_00` / `image_01`.

A point `p` of the rectified camera frame (x right, y down, z forward) maps to the pixel
`(u, v) = (K p)_{xy} / p_z` with `K = P_rect[:, :3]`, defined for `p_z > 0`. The rectified frame is
`R_rect` times the unrectified camera frame; the Velodyne -> rectified camera k transform is
`R_rect_k @ velo_to_cam(k)`, as in the KITTI-360 devkit (`projectVeloToImage`), which also takes only
the 3x3 part of `P_rect` (the baseline in `P_rect_01[0, 3]` is already in the camera's pose).
For `image_00` this is the README's `P_rect_00 @ R_rect_00 @ inv(cam_to_velo)`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mf360.cameras.intrinsics import PinholeIntrinsics
from mf360.cameras.model import in_image


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """A distortion-free pinhole camera (a rectified image).

    Attributes:
        camera_name: for messages.
        matrix: (3, 3) float64 intrinsic matrix K (pixels), upper triangular, K[2, 2] > 0.
        image_width, image_height: image size in pixels.
    """

    camera_name: str
    matrix: np.ndarray
    image_width: int
    image_height: int

    @classmethod
    def from_rectified(cls, intr: PinholeIntrinsics) -> PinholeCamera:
        """The rectified camera of `perspective.txt` (`K = P_rect[:, :3]`, size `S_rect`)."""
        return cls(intr.camera_name, intr.projection[:, :3].copy(), intr.width, intr.height)

    @property
    def width(self) -> int:
        """Image width in pixels."""
        return self.image_width

    @property
    def height(self) -> int:
        """Image height in pixels."""
        return self.image_height

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) float camera-frame points -> uv (N, 2) float64, valid (N,) bool.

        uv is NaN where `z <= 0` or the point is not finite; valid where defined and in the image.
        """
        points = np.asarray(points_cam, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points_cam must have shape (N, 3), got {points.shape}")
        with np.errstate(invalid="ignore"):
            defined = np.isfinite(points).all(axis=1) & (points[:, 2] > 0)
        homog = points @ self.matrix.T
        z = np.where(defined, homog[:, 2], 1.0)
        uv = homog[:, :2] / z[:, None]
        uv[~defined] = np.nan
        return uv, defined & in_image(uv, self.width, self.height)

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) float pixels -> unit rays (N, 3) float64 with z > 0, valid (N,) bool (in the image)."""
        uv = np.asarray(uv, dtype=np.float64)
        if uv.ndim != 2 or uv.shape[1] != 2:
            raise ValueError(f"uv must have shape (N, 2), got {uv.shape}")
        homog = np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1)
        rays = np.linalg.solve(self.matrix, homog.T).T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        valid = np.isfinite(uv).all(axis=1) & in_image(uv, self.width, self.height)
        rays[~np.isfinite(uv).all(axis=1)] = np.nan
        return rays, valid
