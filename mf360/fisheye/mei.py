"""The MEI unified (catadioptric) camera model of the KITTI-360 fish-eye cameras.

Mei & Rives 2007, as in OpenCV's `cv::omnidir` and KITTI-360's `image_02.yaml` / `image_03.yaml`.
A point `p` in the camera frame (x right, y down, z along the optical axis) maps to a pixel by

1. the unit sphere: `s = p / |p|`;
2. the shifted pinhole: `x_u = s_x / (s_z + xi)`, `y_u = s_y / (s_z + xi)`;
3. distortion, `r^2 = x_u^2 + y_u^2`, radial `1 + k1 r^2 + k2 r^4`, and, when `tangential`,
   OpenCV's terms `x_d = x_u radial + 2 p1 x_u y_u + p2 (r^2 + 2 x_u^2)`,
   `y_d = y_u radial + p1 (r^2 + 2 y_u^2) + 2 p2 x_u y_u`;
4. pixels: `u = gamma1 x_d + u0`, `v = gamma2 y_d + v0`.

Pixel convention (OpenCV's, also that of `cv2.remap`): pixel (column i, row j) has its centre at
`(u, v) = (i, j)` and covers `[i - 0.5, i + 0.5) x [j - 0.5, j + 0.5)`. A projection lies in the
image when its nearest pixel `(floor(u + 0.5), floor(v + 0.5))` is in `[0, W) x [0, H)`.

The model is defined only on part of the sphere. The shifted pinhole's radius
`r_u(theta) = sin(theta) / (cos(theta) + xi)` grows with the off-axis angle `theta` only while
`1 + xi cos(theta) > 0` (for `xi > 1`: up to `s_z = -1/xi`, the mirror's limit); the radial
distortion `r_d = r_u (1 + k1 r_u^2 + k2 r_u^4)` may stop growing earlier (where its derivative
`1 + 3 k1 r_u^2 + 5 k2 r_u^4` vanishes). Past the first of the two limits the image folds back onto
itself (two directions, one pixel); `MEICamera.max_angle_deg` is that fold-back angle, and points
beyond it are invalid. For both real cameras the mirror limit decides (k1, k2 > 0):
116.86 deg for image_02 and 113.05 deg for image_03. The fold-back uses the radial mapping; the
tangential terms (|p| ~ 1e-3) shift it by well under a pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from mf360.cameras.intrinsics import FisheyeIntrinsics
from mf360.cameras.model import as_points, in_image, unit_sphere

# Undistortion: Newton steps are bounded; each stops early once every point has converged.
_MAX_NEWTON_STEPS = 30
# Newton converges quadratically: after a step below 1e-10 (normalised plane, ~1.5e-7 px) the
# remaining error is ~1e-20, far below float64 resolution; the final residual check catches failures.
_NEWTON_TOL = 1e-10
_CONVERGED_TOL = 1e-10  # residual above this after the last step -> no solution (invalid)


@dataclass(frozen=True)
class MEICamera:
    """One MEI fish-eye camera.

    Attributes:
        intrinsics: the calibration (`xi`, `k1, k2, p1, p2`, `gamma1, gamma2, u0, v0` in pixels, size).
        tangential: apply `p1, p2`. False reproduces the KITTI-360 devkit's
            `CameraFisheye.cam2image`, which ignores them.
    """

    intrinsics: FisheyeIntrinsics
    tangential: bool = True

    @property
    def width(self) -> int:
        """Image width in pixels."""
        return self.intrinsics.width

    @property
    def height(self) -> int:
        """Image height in pixels."""
        return self.intrinsics.height

    # ------------------------------------------------------------------ fold-back limit

    @cached_property
    def _fold(self) -> tuple[float, float, float]:
        """(max off-axis angle in rad, r_u at it, r_d at it) on the normalised plane."""
        intr = self.intrinsics
        xi, k1, k2 = intr.xi, intr.k1, intr.k2
        if xi < 0:
            raise ValueError(f"{intr.camera_name}: mirror parameter xi must be >= 0, got {xi}")
        # Mirror limit: r_u(theta) = sin / (cos + xi) increases while 1 + xi cos > 0 and the
        # denominator stays positive; its supremum is 1 / sqrt(xi^2 - 1) for xi > 1, else infinite.
        if xi > 1.0:
            theta_mirror = math.acos(-1.0 / xi)
            ru_mirror = 1.0 / math.sqrt(xi * xi - 1.0)
        else:
            theta_mirror = math.acos(-xi)
            ru_mirror = math.inf
        # Distortion limit: smallest positive root s = r_u^2 of 5 k2 s^2 + 3 k1 s + 1 = 0.
        roots = np.roots([5.0 * k2, 3.0 * k1, 1.0]) if (k1 or k2) else np.array([])
        positive = [r.real for r in np.atleast_1d(roots) if abs(r.imag) < 1e-12 and r.real > 0]
        ru_dist = math.sqrt(min(positive)) if positive else math.inf
        if ru_dist < ru_mirror:
            ru_max = ru_dist
            theta_max = math.acos(float(_lift(np.array([ru_max]), np.array([0.0]), xi)[0][0, 2]))
        else:
            ru_max, theta_max = ru_mirror, theta_mirror
        if not math.isfinite(ru_max):
            # xi <= 1 without distortion fold: r_d grows without bound up to theta_mirror.
            return theta_max, math.inf, math.inf
        rd_max = ru_max * (1.0 + k1 * ru_max**2 + k2 * ru_max**4)
        return theta_max, ru_max, rd_max

    @cached_property
    def max_angle_deg(self) -> float:
        """Fold-back off-axis angle in degrees: the radial mapping r_d(theta) increases up to it."""
        return math.degrees(self._fold[0])

    @cached_property
    def fold_radius(self) -> float:
        """Distorted radius r_d on the normalised plane at `max_angle_deg` (inf if none)."""
        return self._fold[2]

    # ------------------------------------------------------------------ projection

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project points to pixels.

        Args:
            points_cam: (N, 3) float x, y, z in this camera's frame (metres; only direction matters).

        Returns:
            uv: (N, 2) float64 pixel coordinates (see the module's pixel convention). NaN where the
                projection is undefined (non-finite input, the origin, past the fold-back angle);
                finite for defined points outside the image.
            valid: (N,) bool, True where the projection is defined and lands in the image.
        """
        points = as_points(points_cam, 3, "points_cam")
        uv, defined = self._project_defined(points)
        return uv, defined & self.in_image(uv)

    def _project_defined(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) float64 -> uv (N,2) NaN where undefined, defined (N,) bool (image bounds ignored)."""
        intr = self.intrinsics
        sphere, defined = unit_sphere(points)
        # Strictly inside the fold-back cone; this also keeps s_z + xi > 0.
        defined &= sphere[:, 2] > math.cos(self._fold[0])
        denom = np.where(defined, sphere[:, 2] + intr.xi, 1.0)
        xu = sphere[:, 0] / denom
        yu = sphere[:, 1] / denom
        xd, yd = self._distort(xu, yu)
        uv = np.empty((points.shape[0], 2), dtype=np.float64)
        uv[:, 0] = intr.gamma1 * xd + intr.u0
        uv[:, 1] = intr.gamma2 * yd + intr.v0
        uv[~defined] = np.nan
        return uv, defined

    def _distort(self, xu: np.ndarray, yu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normalised undistorted -> distorted plane coordinates (radial, then tangential)."""
        intr = self.intrinsics
        r2 = xu * xu + yu * yu
        radial = 1.0 + r2 * (intr.k1 + intr.k2 * r2)
        xd = xu * radial
        yd = yu * radial
        if self.tangential:
            xy = xu * yu
            xd = xd + 2.0 * intr.p1 * xy + intr.p2 * (r2 + 2.0 * xu * xu)
            yd = yd + intr.p1 * (r2 + 2.0 * yu * yu) + 2.0 * intr.p2 * xy
        return xd, yd

    def in_image(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixel coordinates -> (N,) bool: the nearest pixel lies inside the image."""
        return in_image(uv, self.width, self.height)

    # ------------------------------------------------------------------ back-projection

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Back-project pixels to unit rays.

        Undistortion is Newton's method (radial first, on r_u, then, with `tangential`, a 2-D Newton
        refinement with the analytic Jacobian), bounded to 30 steps with an early stop; the lift to
        the sphere is then closed-form. The re-projection error over the valid image of both real
        cameras is below 1e-12 px (tests/fisheye/test_fisheye.py asserts 1e-6 px; docs/fisheye.md).

        Args:
            uv: (N, 2) float pixel coordinates (the module's pixel convention).

        Returns:
            rays: (N, 3) float64 unit vectors in the camera frame; NaN where `valid` is False and
                the pixel has no ray (beyond the fold-back radius, or non-finite).
            valid: (N,) bool, True where the pixel is in the image and inside the fold-back circle,
                i.e. exactly where `project(rays)` is valid and maps back to `uv`.
        """
        uv = as_points(uv, 2, "uv")
        intr = self.intrinsics
        xd = (uv[:, 0] - intr.u0) / intr.gamma1
        yd = (uv[:, 1] - intr.v0) / intr.gamma2
        defined = np.isfinite(xd) & np.isfinite(yd)
        xd = np.where(defined, xd, 0.0)
        yd = np.where(defined, yd, 0.0)
        xu, yu, converged = self._undistort(xd, yd)
        _, ru_max, _ = self._fold
        defined &= converged & (xu * xu + yu * yu < ru_max * ru_max)
        rays, _ = _lift(xu, yu, intr.xi)
        defined &= rays[:, 2] > math.cos(self._fold[0])
        rays[~defined] = np.nan
        return rays, defined & self.in_image(uv)

    def _undistort(
        self, xd: np.ndarray, yd: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distorted -> undistorted normalised plane; (xu, yu, converged)."""
        intr = self.intrinsics
        k1, k2 = intr.k1, intr.k2
        _, ru_max, rd_max = self._fold
        rd = np.hypot(xd, yd)
        # Radial part: solve f(r) = r (1 + k1 r^2 + k2 r^4) = rd on [0, ru_max], f increasing there.
        ru = np.minimum(rd, ru_max)
        for _ in range(_MAX_NEWTON_STEPS):
            r2 = ru * ru
            f = ru * (1.0 + r2 * (k1 + k2 * r2)) - rd
            df = 1.0 + r2 * (3.0 * k1 + 5.0 * k2 * r2)
            new = np.clip(ru - f / np.where(df > 1e-12, df, 1e-12), 0.0, ru_max)
            # The change after clipping: radii past the fold stall at ru_max and stop counting.
            change = np.max(np.abs(new - ru), initial=0.0)
            ru = new
            if change < _NEWTON_TOL:
                break
        scale = np.divide(ru, rd, out=np.ones_like(rd), where=rd > 0)
        xu = xd * scale
        yu = yd * scale
        if self.tangential and (intr.p1 or intr.p2):
            # Each tangential component is at most 3 (|p1| + |p2|) r_u^2: beyond that margin past the
            # fold radius no r_u <= ru_max can match, so those points skip the 2-D refinement.
            margin = 5.0 * (abs(intr.p1) + abs(intr.p2)) * min(ru_max, 1e3) ** 2
            near = rd <= rd_max + margin
            xu[near], yu[near] = self._newton_tangential(xu[near], yu[near], xd[near], yd[near])
        ex, ey = self._distort(xu, yu)
        # Radii past the fold have no preimage below ru_max: the clipped radial Newton stalls at
        # ru_max with a residual, and the tangential one lands past ru_max (rejected by the caller).
        converged = np.hypot(ex - xd, ey - yd) < _CONVERGED_TOL
        return xu, yu, converged

    def _newton_tangential(
        self, xu: np.ndarray, yu: np.ndarray, xd: np.ndarray, yd: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """2-D Newton on distort(xu, yu) = (xd, yd) with the analytic 2x2 Jacobian."""
        intr = self.intrinsics
        k1, k2, p1, p2 = intr.k1, intr.k2, intr.p1, intr.p2
        for _ in range(_MAX_NEWTON_STEPS):
            r2 = xu * xu + yu * yu
            xy = xu * yu
            radial = 1.0 + r2 * (k1 + k2 * r2)
            fx = xu * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xu * xu) - xd
            fy = yu * radial + p1 * (r2 + 2.0 * yu * yu) + 2.0 * p2 * xy - yd
            dradial = 2.0 * k1 + 4.0 * k2 * r2  # d radial / d x_u = x_u * dradial
            a = radial + xu * xu * dradial + 2.0 * p1 * yu + 6.0 * p2 * xu  # d xd / d xu
            b = xy * dradial + 2.0 * p1 * xu + 2.0 * p2 * yu  # d xd / d yu = d yd / d xu
            d = radial + yu * yu * dradial + 6.0 * p1 * yu + 2.0 * p2 * xu  # d yd / d yu
            det = a * d - b * b
            det = np.where(np.abs(det) > 1e-12, det, 1e-12)
            sx = (d * fx - b * fy) / det
            sy = (a * fy - b * fx) / det
            xu = xu - sx
            yu = yu - sy
            if np.max(np.abs(sx) + np.abs(sy), initial=0.0) < _NEWTON_TOL:
                break
        return xu, yu

    # ------------------------------------------------------------------ helpers

    def valid_pixel_mask(self) -> np.ndarray:
        """(H, W) bool: pixels whose centre has a ray (inside the fold-back circle)."""
        rows, cols = np.mgrid[0 : self.height, 0 : self.width]
        uv = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(np.float64)
        _, valid = self.unproject(uv)
        return valid.reshape(self.height, self.width)


def _lift(xu: np.ndarray, yu: np.ndarray, xi: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form MEI lift of undistorted plane points to the unit sphere.

    The sphere point is `(f x_u, f y_u, f - xi)` with `f = (xi + sqrt(1 + (1 - xi^2) r^2)) / (1 + r^2)`,
    the root of `|(f x_u, f y_u, f - xi)| = 1` on the side `s_z >= -1/xi`.

    Returns:
        rays: (N, 3) float64 unit vectors; ok: (N,) bool where the square root is real.
    """
    r2 = xu * xu + yu * yu
    disc = 1.0 + (1.0 - xi * xi) * r2
    ok = disc >= 0
    f = (xi + np.sqrt(np.maximum(disc, 0.0))) / (1.0 + r2)
    rays = np.stack([f * xu, f * yu, f - xi], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays, ok
