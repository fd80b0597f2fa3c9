"""SemanticKITTI as a `FrameSource`: scans, official labels and split, the `image_2` camera.

Wraps the rest of this folder (layout, official class map and split, `calib.txt`); scans and
label files are read by `mf360.datasets.scan`.
Each sequence is its own calibration group: its `calib.txt` places `image_2`, a rectified pinhole
camera (`cameras.py`, SemanticKITTI's camera table); its image size is read from the sequence's
first image.
Timestamps are `times.txt` (seconds since the sequence's first frame) in ns; frames of a sequence
without `times.txt` keep -1 and are converted all the same.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from mf360.datasets.base import (
    ClassTable,
    FrameRef,
    SequenceListing,
    SourceError,
    UnpairedFrame,
)
from mf360.datasets.scan import read_label_attrs, read_scan_file
from mf360.datasets.semantickitti.cameras import CAMERA, image_2_camera

if TYPE_CHECKING:
    from mf360.cameras.model import RigCamera
    from mf360.datasets.semantickitti.layout import SemanticKittiRoot


@dataclass(frozen=True, eq=False)
class SemanticKittiSource:
    """A SemanticKITTI root (`ROOT/sequences/NN/...`, any subset of the sequences)."""

    name: ClassVar[str] = "semantickitti"
    default_split: ClassVar[str] = "official"
    default_cameras: ClassVar[tuple[str, ...]] = ()  # most copies hold no images: LiDAR only
    root: Path

    @property
    def class_map(self) -> ClassTable:
        """The official class table (`semantic_kitti.json`, semantic-kitti-api's learning map)."""
        from mf360.datasets.semantickitti.labels import load_class_map

        return load_class_map()

    def _root(self) -> SemanticKittiRoot:
        from mf360.datasets.semantickitti.layout import SemanticKittiRoot

        return SemanticKittiRoot(self.root)

    def sequences(self) -> list[str]:
        """Two-digit sequences with a `velodyne/` folder, sorted."""
        return self._root().sequences()

    def sequence_name(self, text: str) -> str:
        """ "8" or "08" -> "08"."""
        return f"{int(text):02d}" if text.isdigit() else text

    def cameras(self) -> tuple[str, ...]:
        return (CAMERA,)

    def camera_kind(self, name: str) -> str:
        self._check_camera(name)
        return "pinhole"

    def _check_camera(self, name: str) -> None:
        if name != CAMERA:
            raise SourceError(f"SemanticKITTI has no camera {name!r}; it offers {CAMERA}")

    def frames(self, sequence: str, cameras: Sequence[str]) -> SequenceListing:
        """Scans with their label file (where the sequence has `labels/`) and `image_2` if asked."""
        for name in cameras:
            self._check_camera(name)
        listing = self._root().pair_frames(sequence, need_image=CAMERA in cameras)
        frames = tuple(
            FrameRef(
                sequence=f.sequence,
                frame=f.frame,
                scan_path=f.scan_path,
                images={CAMERA: f.image_path} if CAMERA in cameras and f.image_path else {},
                timestamp_ns=round(f.time_s * 1e9) if math.isfinite(f.time_s) else -1,
                label_path=f.label_path,
                frame_digits=6,
            )
            for f in listing.frames
        )
        unpaired = tuple(UnpairedFrame(s.sequence, s.frame, s.reason) for s in listing.skipped)
        return SequenceListing(sequence, frames, unpaired, listing.problems)

    def official_split(self, sequence: str) -> str | None:
        """Train 00-07, 09, 10; val 08; test 11-21."""
        from mf360.datasets.semantickitti.layout import official_split

        return official_split(sequence)

    def missing_timestamp(self, ref: FrameRef) -> str | None:
        return None  # times.txt is optional

    def calibration_group(self, ref: FrameRef) -> str:
        return ref.sequence

    def calibration_path(self, group: str) -> Path:
        return self.root / "sequences" / group / "calib.txt"

    def rig_cameras(self, names: Sequence[str], group: str) -> tuple[RigCamera, ...]:
        """`image_2` of sequence `group`, from its `calib.txt` and the size of its first image."""
        for name in names:
            self._check_camera(name)
        if not names:
            return ()
        from mf360._imageio import read_rgb
        from mf360.datasets.semantickitti.calibration import read_calib

        try:
            calib = read_calib(self.calibration_path(group))
        except ValueError as err:
            raise SourceError(str(err)) from None
        images = sorted((self.root / "sequences" / group / CAMERA).glob("*.png"))
        if not images:
            raise SourceError(f"{self.root / 'sequences' / group / CAMERA}: no images")
        height, width = read_rgb(images[0]).shape[:2]
        return (image_2_camera(calib.projections["P2"], calib.velo_to_cam0, width, height),)

    def has_labels(self, sequences: Sequence[str]) -> bool:
        return any((self.root / "sequences" / s / "labels").is_dir() for s in sequences)

    def read_scan(self, ref: FrameRef) -> tuple[np.ndarray, np.ndarray]:
        """(points (N, 3) float32, reflectance (N,) float32) of the `.bin` scan."""
        return read_scan_file(ref)

    def read_point_attrs(self, ref: FrameRef, num_points: int) -> dict[str, np.ndarray]:
        """{"label": (N,) uint8 training ids of the official learning map}; {} without labels."""
        return read_label_attrs(ref, num_points, self.class_map)


def is_root(root: Path) -> bool:
    """Whether `root` holds `sequences/NN/velodyne/` (listing only)."""
    from mf360.datasets.semantickitti.layout import is_semantickitti_root

    return is_semantickitti_root(root)


def open_source(root: str | Path, check: bool = True) -> SemanticKittiSource:
    """Open a SemanticKITTI root (raises SourceError when it holds no `sequences/NN/velodyne/`)."""
    from mf360.datasets.semantickitti.layout import open_root

    if not check:
        return SemanticKittiSource(Path(root))
    try:
        return SemanticKittiSource(open_root(root).root)
    except ValueError as err:
        raise SourceError(str(err)) from None
