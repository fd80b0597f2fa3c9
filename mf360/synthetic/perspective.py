"""The synthetic world's forward perspective cameras `image_00` / `image_01` (rectified pinholes).

The cameras are KITTI-360's: `perspective.txt`'s `P_rect_0k`, `R_rect_0k`, `S_rect_0k` (bundled in
`mf360.synthetic.rig.PERSPECTIVE`) and their poses in `calib_cam_to_pose.txt`. An image is rendered
in the rectified frame: pixel (i, j) shows the scene along `R_rect^T K^-1 (i, j, 1)` of the
unrectified camera, with the fish-eyes' shading, sky, haze and noise (`render_view`). Below the
native fish-eye size (1400 px) the images shrink by the same factor (1408 x 376 at 1400) and
`perspective.txt` says so (`S_rect`, `P_rect` scaled). Written only with `SynthConfig.perspective`:
`data_2d_raw/<seq>/image_0k/data_rect/%010d.png` and `image_0k/timestamps.txt`.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mf360.cameras.intrinsics import PinholeIntrinsics
from mf360.cameras.pinhole import PinholeCamera
from mf360.datasets.kitti360.calibration import PERSPECTIVE_CAMERAS
from mf360.synthetic import rig
from mf360.synthetic.camera import FisheyeView, camera_view

if TYPE_CHECKING:
    from mf360.synthetic.render import FisheyeImage
    from mf360.synthetic.scene import Scene

# Trigger delay of the perspective cameras after the scan's timestamp (no jitter).
PERSPECTIVE_DELAY_NS = {0: 2_900_000, 1: 2_950_000}
_NATIVE = dict(rig.PERSPECTIVE)


def pinhole_intrinsics(k: int, image_size: int = rig.NATIVE_IMAGE_SIZE) -> PinholeIntrinsics:
    """Rectified `image_0k` at `image_size / 1400` of its native 1408 x 376 pixels."""
    s = image_size / rig.NATIVE_IMAGE_SIZE
    width, height = _NATIVE[f"S_rect_{k:02d}"]
    projection = np.array(_NATIVE[f"P_rect_{k:02d}"], dtype=np.float64).reshape(3, 4)
    if s != 1.0:
        projection = projection.copy()
        projection[:2] *= s  # focal lengths, principal point and the baseline term, in pixels
        width, height = round(width * s), round(height * s)
    return PinholeIntrinsics(
        camera_name=f"image_{k:02d}",
        width=int(width),
        height=int(height),
        rect=np.array(_NATIVE[f"R_rect_{k:02d}"], dtype=np.float64).reshape(3, 3),
        projection=projection,
    )


def perspective_text(image_size: int = rig.NATIVE_IMAGE_SIZE) -> str:
    """`perspective.txt` for images at `image_size` (the bundled text at 1400)."""
    scaled = {}
    for k in PERSPECTIVE_CAMERAS:
        intr = pinhole_intrinsics(k, image_size)
        scaled[f"S_rect_{k:02d}"] = (float(intr.width), float(intr.height))
        scaled[f"P_rect_{k:02d}"] = tuple(float(v) for v in intr.projection.ravel())
    lines = [f"{line}\n" for line in rig.PERSPECTIVE_HEADER]
    for key, values in rig.PERSPECTIVE:
        numbers = scaled.get(key, values)
        lines.append(f"{key}: {' '.join(f'{v:.6f}' for v in numbers)}\n")
    return "".join(lines)


@functools.lru_cache(maxsize=4)
def perspective_view(k: int, image_size: int) -> FisheyeView:
    """The (cached) pixel rays of rectified `image_0k` as a view `render_view` can draw."""
    intr = pinhole_intrinsics(k, image_size)
    model = PinholeCamera.from_rectified(intr)
    rows, cols = np.mgrid[0 : intr.height, 0 : intr.width]
    uv = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(np.float64)
    rays_rect, _ = model.unproject(uv)
    rays = rays_rect @ intr.rect  # rectified -> unrectified camera frame: R_rect^T r
    # A mild lens fall-off towards the corners (cos^4 of the off-axis angle, softened).
    vignette = 1.0 - 0.3 * (1.0 - rays_rect[:, 2] ** 4)
    pixel = np.arange(uv.shape[0])
    return camera_view(k, intr.width, intr.height, pixel, rays, vignette, noise_seed=10 + k)


def image_path(root: Path, sequence: str, k: int, frame: int) -> Path:
    """Where rectified `image_0k` of `frame` goes."""
    return root / "data_2d_raw" / sequence / f"image_{k:02d}" / "data_rect" / f"{frame:010d}.png"


def camera_ns(velodyne_ns: np.ndarray, k: int) -> np.ndarray:
    """(F,) int64 timestamps of `image_0k`: the scan's plus a fixed trigger delay."""
    return velodyne_ns + PERSPECTIVE_DELAY_NS[k]


def render_perspective(
    scene: Scene, k: int, image_size: int, t_s: float, rng: np.random.Generator
) -> FisheyeImage:
    """Rectified `image_0k` at scene time `t_s` (sizes as `pinhole_intrinsics(k, image_size)`)."""
    from mf360.synthetic.render import render_view

    return render_view(scene, perspective_view(k, image_size), t_s, rng)
