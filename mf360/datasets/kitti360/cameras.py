"""The cameras `mf360 convert --cameras` knows, each declared once.

A `CameraSpec` says how to build a `RigCamera` from the KITTI-360 calibration and where its frames
live on disk. KITTI-360 has two rectified perspective cameras looking forward (`image_00` left,
`image_01` right, 0.59 m apart) and two fish-eyes looking sideways (`image_02` left, `image_03`
right). `register_camera` adds another (docs/architecture.md, "How to add a camera").
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from mf360.cameras.crop import PixelBox, sector_box
from mf360.cameras.geometry import ASSUMED_DEPTH_M
from mf360.cameras.model import RigCamera
from mf360.cameras.pinhole import PinholeCamera
from mf360.datasets.calib_text import CalibrationError
from mf360.datasets.kitti360.calibration import (
    FISHEYE_CAMERAS,
    PERSPECTIVE_CAMERAS,
    PERSPECTIVE_FILE,
    Calibration,
)
from mf360.datasets.kitti360.layout import FISHEYE_NAMES, IMAGE_FOLDERS
from mf360.fisheye.mei import MEICamera


@dataclass(frozen=True)
class CameraSpec:
    """One camera of the registry.

    Attributes:
        name: the camera's name, as on the command line and in `data_2d_raw/<seq>/<name>/`.
        kind: the model family, for manifests and docs ("fisheye", "pinhole", ...).
        folder: the frames' folder below `data_2d_raw/<seq>/<name>/` (`data_rgb`, `data_rect`).
        build: calibration -> the placed camera.
        doc: one line for `--help` and docs.
    """

    name: str
    kind: str
    folder: str
    build: Callable[[Calibration], RigCamera]
    doc: str


CAMERAS: dict[str, CameraSpec] = {}


def register_camera(spec: CameraSpec) -> CameraSpec:
    """Add a camera to the registry (its name must be new)."""
    if spec.name in CAMERAS:
        raise ValueError(f"camera {spec.name!r} is already registered")
    CAMERAS[spec.name] = spec
    return spec


def unregister_camera(name: str) -> None:
    """Remove a camera (tests that register a toy camera clean up with this)."""
    CAMERAS.pop(name, None)


def camera_spec(name: str) -> CameraSpec:
    """The spec of `name`; a ValueError lists the known cameras."""
    try:
        return CAMERAS[name]
    except KeyError:
        raise ValueError(
            f"unknown camera {name!r}; known cameras: {', '.join(sorted(CAMERAS))}"
        ) from None


def parse_camera_list(text: str) -> tuple[str, ...]:
    """`image_00,image_01` -> ("image_00", "image_01"); checks names, duplicates and emptiness."""
    names = tuple(part.strip() for part in text.split(",") if part.strip())
    if not names:
        raise ValueError("give at least one camera, e.g. image_02,image_03 or image_00")
    if len(set(names)) != len(names):
        raise ValueError(f"camera listed twice in {text!r}")
    for name in names:
        camera_spec(name)
    return names


def rig_cameras(calib: Calibration, names: Iterable[str]) -> tuple[RigCamera, ...]:
    """The placed cameras `names`, in that order (raises CalibrationError / ValueError)."""
    return tuple(camera_spec(name).build(calib) for name in names)


def _fisheye(k: int) -> Callable[[Calibration], RigCamera]:
    # The two fish-eyes share the circle: image_02 (looking left) is cropped for panorama yaw
    # [-pi, 0], image_03 (looking right) for [0, pi] (docs/fisheye.md).
    sector = (-math.pi, 0.0) if k == 2 else (0.0, math.pi)

    def build(calib: Calibration) -> RigCamera:
        return RigCamera(
            id=k,
            name=f"image_{k:02d}",
            model=MEICamera(calib.fisheye[k]),
            velo_to_cam=calib.velo_to_cam(k),
            azimuth_sector_rad=sector,
        )

    return build


def _perspective(k: int) -> Callable[[Calibration], RigCamera]:
    def build(calib: Calibration) -> RigCamera:
        if k not in calib.perspective:
            where = calib.source / PERSPECTIVE_FILE if calib.source else PERSPECTIVE_FILE
            raise CalibrationError(f"{where}: not found, needed for camera image_{k:02d}")
        intr = calib.perspective[k]
        rect = np.eye(4)
        rect[:3, :3] = intr.rect
        return RigCamera(
            id=k,
            name=intr.camera_name,
            model=PinholeCamera.from_rectified(intr),
            velo_to_cam=rect @ calib.velo_to_cam(k),
            azimuth_sector_rad=None,
        )

    return build


for _k in PERSPECTIVE_CAMERAS:
    register_camera(
        CameraSpec(
            name=f"image_{_k:02d}",
            kind="pinhole",
            folder=IMAGE_FOLDERS[f"image_{_k:02d}"],
            build=_perspective(_k),
            doc=f"rectified perspective camera {'left' if _k == 0 else 'right'}, looking forward",
        )
    )
for _k in FISHEYE_CAMERAS:
    register_camera(
        CameraSpec(
            name=f"image_{_k:02d}",
            kind="fisheye",
            folder=IMAGE_FOLDERS[f"image_{_k:02d}"],
            build=_fisheye(_k),
            doc=f"MEI fish-eye looking {'left' if _k == 2 else 'right'}",
        )
    )

# What `mf360 convert` uses without --cameras: the two fish-eyes, as the paper.
DEFAULT_CAMERAS: tuple[str, ...] = FISHEYE_NAMES


def fisheye_rig(calib: Calibration) -> tuple[RigCamera, ...]:
    """The paper's set-up: the two fish-eyes `image_02` (looking left) then `image_03` (right)."""
    return rig_cameras(calib, DEFAULT_CAMERAS)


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

    `mf360.cameras.crop.sector_box` over yaw [-pi, 0] (image_02) or [0, pi] (image_03): the crop
    of `--camera-mode crop` for the default cameras.
    """
    if k not in FISHEYE_CAMERAS:
        raise ValueError(f"fish-eye camera must be 2 or 3, got {k}")
    cam = camera_spec(f"image_{k:02d}").build(calib)
    assert cam.azimuth_sector_rad is not None
    return sector_box(
        cam, cam.azimuth_sector_rad, fov_up_deg, fov_down_deg, assumed_depth_m, samples_per_deg
    )
