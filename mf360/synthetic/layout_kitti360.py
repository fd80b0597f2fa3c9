"""The synthetic world in the KITTI-360 layout, with mf360's per-point label extension.

```
ROOT/
  calibration/   calib_cam_to_pose.txt calib_cam_to_velo.txt calib_sick_to_velo.txt perspective.txt
                 image_02.yaml image_03.yaml
  data_3d_raw/<seq>/velodyne_points/data/%010d.bin + velodyne_points/timestamps.txt
  data_3d_raw/<seq>/velodyne_points/labels/%010d.label    mf360's label extension (below)
  data_2d_raw/<seq>/image_0{2,3}/data_rgb/%010d.png + image_0{2,3}/timestamps.txt
  data_2d_raw/<seq>/image_0{0,1}/data_rect/%010d.png + timestamps.txt   (perspective only)
  data_poses/<seq>/poses.txt
  debug/<seq>/...                      only with `debug=True`: per-point and per-pixel surface ids
```

The label extension: one little-endian uint32 per point of the scan of the same name, in the
scan's order; the lower 16 bits the KITTI-360 semantic id (kitti360Scripts `labels.py` `id`:
road 7, sidewalk 8, building 11, ...), the upper 16 the instance id (`mf360.synthetic.semantics`).
"""

from __future__ import annotations

import json
from pathlib import Path

from mf360._io import write_bytes_atomic, write_text_atomic
from mf360.datasets.calib_text import format_matrix_line
from mf360.datasets.kitti360.calibration import PERSPECTIVE_CAMERAS
from mf360.datasets.kitti360.layout import sequence_name
from mf360.synthetic import perspective, rig
from mf360.synthetic.config import SynthConfig
from mf360.synthetic.encode import encode_png, label_bytes, npy_bytes, scan_bytes
from mf360.synthetic.frame import FISHEYE_CAMERAS, RenderedFrame
from mf360.synthetic.scene import Scene
from mf360.synthetic.semantics import kitti360_labels
from mf360.synthetic.timing import SequenceTiming, timestamps_text


def frame_paths(root: Path, sequence: str, frame: int) -> dict[str, Path]:
    """Where the files of one frame go."""
    name = f"{frame:010d}"
    velodyne = root / "data_3d_raw" / sequence / "velodyne_points"
    return {
        "scan": velodyne / "data" / f"{name}.bin",
        "label": velodyne / "labels" / f"{name}.label",
        "image_02": root / "data_2d_raw" / sequence / "image_02" / "data_rgb" / f"{name}.png",
        "image_03": root / "data_2d_raw" / sequence / "image_03" / "data_rgb" / f"{name}.png",
        "debug_scan": root / "debug" / sequence / "velodyne_points" / f"{name}.surface.npy",
        "debug_02": root / "debug" / sequence / "image_02" / f"{name}.surface.npy",
        "debug_03": root / "debug" / sequence / "image_03" / f"{name}.surface.npy",
        "depth_02": root / "debug" / sequence / "image_02" / f"{name}.depth.npy",
        "depth_03": root / "debug" / sequence / "image_03" / f"{name}.depth.npy",
    }


def poses_text(scene: Scene, timing: SequenceTiming) -> str:
    """`data_poses/<seq>/poses.txt`: `frame` + 12 floats (GPS/IMU -> world, 3x4) per frame."""
    lines = []
    for frame, ns in enumerate(timing.velodyne_ns):
        pose = scene.world_from_street @ scene.ego.street_from_imu(timing.scene_time_s(ns))
        lines.append(f"{frame} {format_matrix_line(pose + 0.0)}\n")  # + 0.0: no "-0.0000000000"
    return "".join(lines)


class Kitti360Layout:
    """Writes a synthetic world in the KITTI-360 layout (see the module docstring)."""

    name = "kitti360"
    owned = ("calibration", "data_3d_raw", "data_2d_raw", "data_poses")

    def sequence_name(self, number: int) -> str:
        return sequence_name(number)

    def write_calibration(self, root: Path, config: SynthConfig) -> None:
        for name, text in rig.calibration_texts(config.image_size).items():
            write_text_atomic(root / "calibration" / name, text)
        if config.perspective:
            text = perspective.perspective_text(config.image_size)
            write_text_atomic(root / "calibration" / "perspective.txt", text)

    def write_sequence(
        self, root: Path, config: SynthConfig, number: int, scene: Scene, timing: SequenceTiming
    ) -> None:
        """Poses, timestamps and (debug) the surface kinds of one sequence."""
        name = sequence_name(number)
        write_text_atomic(root / "data_poses" / name / "poses.txt", poses_text(scene, timing))
        write_text_atomic(
            root / "data_3d_raw" / name / "velodyne_points" / "timestamps.txt",
            timestamps_text(timing.velodyne_ns),
        )
        for k in FISHEYE_CAMERAS:
            write_text_atomic(
                root / "data_2d_raw" / name / f"image_0{k}" / "timestamps.txt",
                timestamps_text(timing.camera_ns[k]),
            )
        for k in PERSPECTIVE_CAMERAS if config.perspective else ():
            write_text_atomic(
                root / "data_2d_raw" / name / f"image_{k:02d}" / "timestamps.txt",
                timestamps_text(perspective.camera_ns(timing.velodyne_ns, k)),
            )
        if config.debug:
            kinds = {str(i): kind for i, kind in enumerate(scene.surface_kinds)}
            write_text_atomic(
                root / "debug" / name / "surfaces.json", json.dumps(kinds, indent=1) + "\n"
            )

    def write_frame(
        self, root: Path, config: SynthConfig, number: int, frame: int, rendered: RenderedFrame
    ) -> None:
        name = sequence_name(number)
        paths = frame_paths(root, name, frame)
        scan = rendered.scan
        write_bytes_atomic(paths["scan"], scan_bytes(scan.points))
        write_bytes_atomic(paths["label"], label_bytes(kitti360_labels(scan.classes, scan.surface)))
        if config.debug:
            write_bytes_atomic(paths["debug_scan"], npy_bytes(scan.surface))
        for k, image in rendered.fisheye.items():
            write_bytes_atomic(paths[f"image_0{k}"], encode_png(image.rgb))
            if config.debug:
                write_bytes_atomic(paths[f"debug_0{k}"], npy_bytes(image.surface))
                write_bytes_atomic(paths[f"depth_0{k}"], npy_bytes(image.depth_m))
        for k, image in rendered.perspective.items():
            path = perspective.image_path(root, name, frame=frame, k=k)
            write_bytes_atomic(path, encode_png(image.rgb))

    def finished_points(
        self, root: Path, config: SynthConfig, number: int, frame: int
    ) -> int | None:
        """Points in a frame's scan if all its files exist (atomic writes: existing = complete)."""
        name = sequence_name(number)
        paths = frame_paths(root, name, frame)
        names = ["scan", "label", "image_02", "image_03"]
        if config.debug:
            names += ["debug_scan", "debug_02", "debug_03", "depth_02", "depth_03"]
        if not all(paths[n].is_file() for n in names):
            return None
        if config.perspective and not all(
            perspective.image_path(root, name, k, frame).is_file() for k in PERSPECTIVE_CAMERAS
        ):
            return None
        return paths["scan"].stat().st_size // 16
