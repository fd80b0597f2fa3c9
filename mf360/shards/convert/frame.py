"""The per-frame work of a conversion (runs in the worker processes): one frame -> one record or a skip."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mf360.cameras.registry import camera_spec
from mf360.channels import gather_channels
from mf360.kitti360.calibration import Calibration
from mf360.kitti360.layout import FrameRef
from mf360.shards.convert.config import ConvertConfig, ConvertError, Skip
from mf360.shards.record import FrameRecord

if TYPE_CHECKING:
    from mf360.cameras.model import RigCamera


class FrameConverter:
    """Turns one `FrameRef` into a `FrameRecord` (or a `Skip`); built once per worker process."""

    def __init__(self, config: ConvertConfig, calib: Calibration) -> None:
        from mf360.cameras.modes import PanoramaRemap, build_matcher
        from mf360.cameras.registry import rig_cameras
        from mf360.projection.spherical import SphericalProjection

        self.config = config
        self.calib = calib
        self.projection = SphericalProjection(
            height=config.height,
            width=config.width,
            fov_up_deg=config.fov_up_deg,
            fov_down_deg=config.fov_down_deg,
            rows=config.rows,
        )
        self.cameras = rig_cameras(calib, config.cameras)
        self.matcher = build_matcher(
            config.camera_mode,  # type: ignore[arg-type]
            self.cameras,
            height=config.height,
            width=config.width,
            fov_up_deg=config.fov_up_deg,
            fov_down_deg=config.fov_down_deg,
            scale=config.camera_scale,
            ego_masks=load_ego_masks(config.ego_mask_dir, self.cameras),
            assumed_depth_m=config.assumed_depth_m,
        )
        # Panorama mode looks pixels with a point up at that point when a camera asks for it
        # (the perspective cameras); the fish-eyes alone keep the calibration-only remap.
        self.at_points = isinstance(self.matcher, PanoramaRemap) and any(
            cam.sample_at_points for cam in self.cameras
        )
        self.image_sizes = {cam.name: cam.image_size for cam in self.cameras}
        # Decoding stops below the last image row the matcher reads (mf360/_imageio.py); a lookup
        # at the points themselves may read any row.
        rows = {} if self.at_points else self.matcher.source_rows()
        self.source_rows = {cam.name: rows.get(cam.name) for cam in self.cameras}

    def camera_shape(self) -> tuple[int, int]:
        return self.matcher.height, self.matcher.width

    def coverage(self) -> dict[str, Any]:
        """The panorama columns the cameras see (at the assumed depth), for the manifest."""
        from mf360.cameras.modes import PanoramaRemap, column_runs, seen_columns

        remap = (
            self.matcher
            if isinstance(self.matcher, PanoramaRemap) and self.matcher.scale == 1
            else PanoramaRemap.build(
                self.cameras,
                self.config.height,
                self.config.width,
                self.config.fov_up_deg,
                self.config.fov_down_deg,
                assumed_depth_m=self.config.assumed_depth_m,
            )
        )
        columns = seen_columns(remap)
        return {
            "names": [cam.name for cam in self.cameras],
            "kinds": [camera_spec(cam.name).kind for cam in self.cameras],
            "mode": self.config.camera_mode,
            "panorama_lookup": "points" if self.at_points else "assumed_depth",
            "assumed_depth_m": self.config.assumed_depth_m,
            "panorama_columns_seen": column_runs(columns),
            "panorama_column_fraction_seen": float(columns.mean()),
            "panorama_pixel_fraction_seen": float(remap.valid.mean()),
        }

    def _read_image(self, path: Path, name: str) -> np.ndarray:
        from mf360._imageio import ImageError, read_rgb

        try:
            image = read_rgb(path, rows=self.source_rows[name])
        except ImageError as err:
            raise FrameError(str(err)) from None
        size = self.image_sizes[name]
        if image.shape[:2] != size:
            raise FrameError(
                f"{path}: image is {image.shape[1]}x{image.shape[0]}, the calibration of {name} says {size[1]}x{size[0]}"
            )
        return image

    def __call__(self, ref: FrameRef, split: str) -> FrameRecord | Skip:
        from mf360.kitti360.scan import ScanError, read_scan

        try:
            points = read_scan(ref.scan_path)
            if points.shape[0] == 0:
                raise FrameError(f"{ref.scan_path}: the scan is empty")
            pano = self.projection.project(points)
            if not pano.valid.any():
                raise FrameError(
                    f"{ref.scan_path}: no point of the scan falls inside the panorama's field of view"
                )
            try:
                tensors = gather_channels(pano, {"points": points}, self.config.channels)
            except ValueError as err:
                raise FrameError(f"{ref.scan_path}: {err}") from None
            images = [self._read_image(ref.images[cam.name], cam.name) for cam in self.cameras]
            if self.at_points:
                winners = points[np.maximum(pano.index, 0), :3]
                camera, camera_valid = self.matcher.apply_at_points(  # type: ignore[union-attr]
                    images, winners, pano.valid
                )
            else:
                camera, camera_valid = self.matcher.apply(*images)
        except (ScanError, FrameError) as err:
            return Skip(ref.sequence, ref.frame, str(err))
        root = self.config.root
        files = {name: path.relative_to(root).as_posix() for name, path in ref.images.items()}
        return FrameRecord(
            sequence=ref.sequence,
            frame=ref.frame,
            timestamp_ns=ref.timestamp_ns,
            split=split,
            tensors={**tensors, "camera": camera, "camera_valid": camera_valid.astype(np.uint8)},
            num_valid=int(pano.valid.sum()),
            num_points=int(pano.num_points),
            num_dropped=int(pano.num_dropped),
            scan_file=ref.scan_path.relative_to(root).as_posix(),
            image_02_file=files.get("image_02", ""),
            image_03_file=files.get("image_03", ""),
            image_files=json.dumps(files, sort_keys=True),
        )


class FrameError(ValueError):
    """A frame-level problem: the frame is skipped and the reason recorded."""


def load_ego_masks(
    mask_dir: Path | None, cameras: tuple[RigCamera, ...]
) -> dict[int, np.ndarray] | None:
    """Optional ego-car masks `<camera>.png|npy` or `ego_mask_<camera>.png|npy` (non-zero = car body).

    Required for every chosen fish-eye (the car fills their lower part); optional for the others.
    """
    if mask_dir is None:
        return None
    import cv2

    masks = {}
    for cam in cameras:
        candidates = [
            mask_dir / f"{stem}{ext}"
            for stem in (cam.name, f"ego_mask_{cam.name}")
            for ext in (".npy", ".png")
        ]
        path = next((p for p in candidates if p.is_file()), None)
        if path is None:
            if camera_spec(cam.name).kind != "fisheye":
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


_WORKER: FrameConverter | None = None


def _init_worker(converter: FrameConverter) -> None:
    global _WORKER
    import signal

    import cv2

    # Ctrl-C reaches the whole process group; only the parent handles it (it terminates the pool).
    # A worker interrupted mid-task would lose that task and leave the parent waiting for it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    # One thread per worker process: the workers already use every core.
    cv2.setNumThreads(1)
    _WORKER = converter


def _work(task: tuple[FrameRef, str]) -> FrameRecord | Skip:
    assert _WORKER is not None
    return _WORKER(*task)
