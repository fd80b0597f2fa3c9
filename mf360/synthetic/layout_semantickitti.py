"""The synthetic world in the SemanticKITTI layout (`mf360 synth OUT --layout semantickitti`).

```
ROOT/
  sequences/NN/velodyne/%06d.bin      the scan, float32 x, y, z, intensity (as the KITTI-360 layout)
  sequences/NN/labels/%06d.label      uint32 per point: SemanticKITTI raw id | instance id << 16
  sequences/NN/image_2/%06d.png       rectified image_00 (only with `perspective`)
  sequences/NN/image_3/%06d.png       rectified image_01 (only with `perspective`)
  sequences/NN/calib.txt              P0..P3, Tr
  sequences/NN/poses.txt              camera 0 pose per frame in frame 0's camera 0 frame
  sequences/NN/times.txt              seconds since the sequence's first scan
```

Sequences: the synthetic world's training sequences become SemanticKITTI's training sequences in
order (00, 01, ..., 07, 09, 10) and its test sequences 08 (the official validation sequence,
so a fine-tuning run finds labelled val frames) and then 11. Every sequence has labels.

Camera 0 is the rectified frame of KITTI-360's `image_00` (`R_rect_00`): `Tr` = `R_rect_00 @
inv(calib_cam_to_velo)` maps Velodyne points into it, `P0` / `P2` = `P_rect_00` and `P1` / `P3` =
`P_rect_01` (scaled to the image size as `perspective.txt`), so `P2 @ Tr` projects a scan onto
`image_2`. Scans, images and the points' order are byte-identical to the KITTI-360 layout of the
same world (same seed and options); the fish-eyes are rendered but not written.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mf360._io import write_bytes_atomic, write_text_atomic
from mf360.datasets.kitti360.calibration import PERSPECTIVE_CAMERAS
from mf360.synthetic import perspective, rig
from mf360.synthetic.config import TEST_NUMBERS, TRAIN_NUMBERS, SynthConfig
from mf360.synthetic.encode import encode_png, label_bytes, scan_bytes
from mf360.synthetic.frame import RenderedFrame
from mf360.synthetic.scene import Scene
from mf360.synthetic.semantics import semantickitti_labels
from mf360.synthetic.timing import SequenceTiming

# SemanticKITTI sequence of the i-th KITTI-360 training / test sequence number.
TRAIN_TARGETS = (0, 1, 2, 3, 4, 5, 6, 7, 9, 10)
TEST_TARGETS = (8, 11)
# image_2 / image_3 show the rectified perspective cameras image_00 / image_01.
IMAGE_FOLDERS = {0: "image_2", 1: "image_3"}


def semantickitti_sequence(number: int) -> str:
    """Two-digit SemanticKITTI sequence of KITTI-360 sequence number `number`."""
    if number in TRAIN_NUMBERS:
        return f"{TRAIN_TARGETS[TRAIN_NUMBERS.index(number)]:02d}"
    return f"{TEST_TARGETS[TEST_NUMBERS.index(number)]:02d}"


def velo_to_cam0() -> np.ndarray:
    """(4, 4) float64 `Tr`: Velodyne -> rectified camera 0 (`R_rect_00 @ inv(cam0_to_velo)`)."""
    rect = np.eye(4)
    rect[:3, :3] = perspective.pinhole_intrinsics(0).rect
    return rect @ np.linalg.inv(rig.cam0_to_velo())


def _numbers(values: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(values, dtype=np.float64).ravel() + 0.0)


def calib_text(image_size: int) -> str:
    """`calib.txt`: `P0`..`P3` (3x4, rectified camera 0 -> pixels) and `Tr` (3x4)."""
    p = {k: perspective.pinhole_intrinsics(k, image_size).projection for k in PERSPECTIVE_CAMERAS}
    rows = [("P0", p[0]), ("P1", p[1]), ("P2", p[0]), ("P3", p[1]), ("Tr", velo_to_cam0()[:3])]
    return "".join(f"{key}: {_numbers(m)}\n" for key, m in rows)


def poses_text(scene: Scene, timing: SequenceTiming) -> str:
    """`poses.txt`: 12 floats (3x4) per frame, camera 0 at the scan's time in frame 0's camera 0."""
    cam0_to_velo = np.linalg.inv(velo_to_cam0())
    street = [
        scene.ego.street_from_velo(timing.scene_time_s(ns)) @ cam0_to_velo
        for ns in timing.velodyne_ns
    ]
    first = np.linalg.inv(street[0])
    return "".join(f"{_numbers((first @ pose)[:3])}\n" for pose in street)


def times_text(timing: SequenceTiming) -> str:
    """`times.txt`: seconds since the sequence's first scan, one line per frame."""
    seconds = (timing.velodyne_ns - timing.velodyne_ns[0]) * 1e-9
    return "".join(f"{t:.9e}\n" for t in seconds)


def frame_paths(root: Path, sequence: str, frame: int) -> dict[str, Path]:
    """Where the files of one frame go (`image_2` / `image_3` only with perspective cameras)."""
    base, name = root / "sequences" / sequence, f"{frame:06d}"
    paths = {"scan": base / "velodyne" / f"{name}.bin", "label": base / "labels" / f"{name}.label"}
    for folder in IMAGE_FOLDERS.values():
        paths[folder] = base / folder / f"{name}.png"
    return paths


class SemanticKittiLayout:
    """Writes a synthetic world in the SemanticKITTI layout (see the module docstring)."""

    name = "semantickitti"
    owned = ("sequences",)

    def sequence_name(self, number: int) -> str:
        return semantickitti_sequence(number)

    def write_calibration(self, root: Path, config: SynthConfig) -> None:
        """Nothing: each sequence has its own `calib.txt`."""

    def write_sequence(
        self, root: Path, config: SynthConfig, number: int, scene: Scene, timing: SequenceTiming
    ) -> None:
        base = root / "sequences" / semantickitti_sequence(number)
        write_text_atomic(base / "calib.txt", calib_text(config.image_size))
        write_text_atomic(base / "poses.txt", poses_text(scene, timing))
        write_text_atomic(base / "times.txt", times_text(timing))

    def write_frame(
        self, root: Path, config: SynthConfig, number: int, frame: int, rendered: RenderedFrame
    ) -> None:
        paths = frame_paths(root, semantickitti_sequence(number), frame)
        scan = rendered.scan
        moving = rendered.scene.classes.surface_moving[scan.surface]
        write_bytes_atomic(paths["scan"], scan_bytes(scan.points))
        words = semantickitti_labels(scan.classes, scan.surface, moving)
        write_bytes_atomic(paths["label"], label_bytes(words))
        for k, image in rendered.perspective.items():
            write_bytes_atomic(paths[IMAGE_FOLDERS[k]], encode_png(image.rgb))

    def finished_points(
        self, root: Path, config: SynthConfig, number: int, frame: int
    ) -> int | None:
        """Points in a frame's scan if all its files exist (atomic writes: existing = complete)."""
        paths = frame_paths(root, semantickitti_sequence(number), frame)
        names = ["scan", "label", *(IMAGE_FOLDERS.values() if config.perspective else ())]
        if not all(paths[n].is_file() for n in names):
            return None
        return paths["scan"].stat().st_size // 16
