"""The cameras of one calibration, set up for a conversion: placed cameras, matcher, image reading."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mf360.shards.convert.config import ConvertConfig, ConvertError

if TYPE_CHECKING:
    from mf360.cameras.crop import CropPlan
    from mf360.cameras.model import RigCamera
    from mf360.cameras.panorama import PanoramaRemap


class FrameError(ValueError):
    """A frame-level problem: the frame is skipped and the reason recorded."""


@dataclass(frozen=True, eq=False)
class CameraSet:
    """The chosen cameras of one calibration group and their matcher.

    Attributes:
        cameras: the placed cameras, in `--cameras` order.
        matcher: the camera matcher of the chosen mode (calibration only, the same for every frame).
        source_rows: camera name -> rows of its image the matcher reads (None = all).
    """

    cameras: tuple[RigCamera, ...]
    matcher: PanoramaRemap | CropPlan
    source_rows: dict[str, int | None]

    @classmethod
    def build(
        cls, config: ConvertConfig, cameras: tuple[RigCamera, ...], kind: Callable[[str], str]
    ) -> CameraSet:
        """Build the matcher of `config.camera_mode` for `cameras` (raises ValueError if impossible)."""
        from mf360.cameras.modes import build_matcher

        matcher = build_matcher(
            config.camera_mode,  # type: ignore[arg-type]
            cameras,
            height=config.height,
            width=config.width,
            fov_up_deg=config.fov_up_deg,
            fov_down_deg=config.fov_down_deg,
            scale=config.camera_scale,
            ego_masks=load_ego_masks(config.ego_mask_dir, cameras, kind),
            assumed_depth_m=config.assumed_depth_m,
        )
        # Decoding stops below the last image row the matcher reads (mf360/_imageio.py).
        rows = matcher.source_rows()
        return cls(cameras, matcher, {cam.name: rows.get(cam.name) for cam in cameras})

    def read_image(self, path: Path, cam: RigCamera) -> np.ndarray:
        """The (H_img, W_img, 3) uint8 RGB image of `cam` (FrameError: unreadable or wrong size)."""
        from mf360._imageio import ImageError, ImageSizeError, read_rgb

        size = cam.image_size
        try:  # the header is checked against the calibration before anything is decoded
            return read_rgb(path, rows=self.source_rows[cam.name], size=size)
        except ImageSizeError as err:
            raise FrameError(
                f"{path}: image is {err.width}x{err.height}, the calibration of {cam.name} says {size[1]}x{size[0]}"
            ) from None
        except ImageError as err:
            raise FrameError(str(err)) from None

    def match(self, images: Mapping[str, Path]) -> tuple[np.ndarray, np.ndarray]:
        """The frame's camera tensor and its validity, from its image files and the calibration.

        The scan is deliberately not an argument: a camera input looked up at the scan's points
        would carry the ranges the model must reconstruct (tests/cameras/test_camera_leak.py).

        Args:
            images: camera name -> image file of this frame.
        """
        from mf360.cameras.modes import apply_named

        read = {cam.name: self.read_image(images[cam.name], cam) for cam in self.cameras}
        return apply_named(self.matcher, read)

    def coverage(self, config: ConvertConfig, kind: Callable[[str], str]) -> dict[str, Any]:
        """The panorama columns the cameras see (at the assumed depth), for the manifest."""
        from mf360.cameras.panorama import PanoramaRemap, column_runs, seen_columns

        remap = (
            self.matcher
            if isinstance(self.matcher, PanoramaRemap) and self.matcher.scale == 1
            else PanoramaRemap.build(
                self.cameras,
                config.height,
                config.width,
                config.fov_up_deg,
                config.fov_down_deg,
                assumed_depth_m=config.assumed_depth_m,
            )
        )
        columns = seen_columns(remap)
        return {
            "names": [cam.name for cam in self.cameras],
            "kinds": [kind(cam.name) for cam in self.cameras],
            "mode": config.camera_mode,
            # Kept for readers of older manifests, whose perspective cameras said "points".
            "panorama_lookup": "assumed_depth",
            "assumed_depth_m": config.assumed_depth_m,
            "panorama_columns_seen": column_runs(columns),
            "panorama_column_fraction_seen": float(columns.mean()),
            "panorama_pixel_fraction_seen": float(remap.valid.mean()),
        }


def load_ego_masks(
    mask_dir: Path | None,
    cameras: tuple[RigCamera, ...],
    kind: Callable[[str], str] | None = None,
) -> dict[int, np.ndarray] | None:
    """Optional ego-car masks `<camera>.png|npy` or `ego_mask_<camera>.png|npy` (non-zero = car body).

    Required for every chosen fish-eye (the car fills their lower part); optional for the others.
    `kind`: camera name -> model family (default: the KITTI-360 camera registry's).
    """
    if mask_dir is None:
        return None
    import cv2

    if kind is None:
        from mf360.datasets.kitti360.cameras import camera_spec

        def kind(name: str) -> str:
            return camera_spec(name).kind

    masks = {}
    for cam in cameras:
        candidates = [
            mask_dir / f"{stem}{ext}"
            for stem in (cam.name, f"ego_mask_{cam.name}")
            for ext in (".npy", ".png")
        ]
        path = next((p for p in candidates if p.is_file()), None)
        if path is None:
            if kind(cam.name) != "fisheye":
                continue
            raise ConvertError(
                f"{mask_dir}: no ego mask for {cam.name} (expected {cam.name}.png or .npy)"
            )
        mask = (
            np.load(path) if path.suffix == ".npy" else cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        )
        if mask is None:
            raise ConvertError(f"{path}: cannot read the ego mask")
        h, w = cam.image_size
        if mask.shape != (h, w):
            raise ConvertError(
                f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, the camera is {w}x{h}"
            )
        masks[cam.id] = mask.astype(bool)
    return masks
