"""KITTI-360 as a `FrameSource`: scans, the fish-eye and perspective cameras, mf360's label files.

Wraps the rest of this folder (`layout`, `calibration`) and its camera table (`cameras`: each
camera's model, calibration and image folder); scans are read by `mf360.datasets.scan`. One
calibration serves the whole root. Per-point labels are mf360's extension of the layout
(`velodyne_points/labels/NNNNNNNNNN.label`, see `mf360.datasets.kitti360.labels`), mapped to the
training ids of `mf360/data/kitti360_labels.json`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from mf360.datasets.base import ClassTable, FrameRef, SequenceListing, SourceError
from mf360.datasets.scan import read_label_attrs, read_scan_file

if TYPE_CHECKING:
    from mf360.cameras.model import RigCamera
    from mf360.datasets.kitti360.calibration import Calibration


@dataclass(frozen=True, eq=False)
class Kitti360Source:
    """A KITTI-360 root (possibly partial) and its calibration.

    Attributes:
        root: the dataset root.
        preloaded: its calibration when the caller has read it already; otherwise
            `calibration` reads `ROOT/calibration/` on first use.
    """

    name: ClassVar[str] = "kitti360"
    default_split: ClassVar[str] = "paper"
    root: Path
    preloaded: Calibration | None = None

    @property
    def calibration(self) -> Calibration:
        """The root's `calibration/` folder, read once (raises CalibrationError naming the file)."""
        if self.preloaded is None:
            from mf360.datasets.kitti360.calibration import load_calibration

            object.__setattr__(self, "preloaded", load_calibration(self.root / "calibration"))
        assert self.preloaded is not None
        return self.preloaded

    @property
    def default_cameras(self) -> tuple[str, ...]:
        """The two fish-eyes, as the paper."""
        from mf360.datasets.kitti360.cameras import DEFAULT_CAMERAS

        return DEFAULT_CAMERAS

    @property
    def class_map(self) -> ClassTable:
        """KITTI-360's classes (`kitti360_labels.json`)."""
        from mf360.datasets.kitti360.labels import load_kitti360_classes

        return load_kitti360_classes()

    def sequences(self) -> list[str]:
        """Sequences with raw scans or camera images, sorted."""
        from mf360.datasets.kitti360.layout import Kitti360Root

        return Kitti360Root(self.root).sequences()

    def sequence_name(self, text: str) -> str:
        """ "3", "0003" or the full folder name -> `2013_05_28_drive_0003_sync`."""
        from mf360.datasets.kitti360.layout import sequence_name

        return sequence_name(int(text)) if text.isdigit() else text

    def cameras(self) -> tuple[str, ...]:
        """Every camera of the registry (`image_00`, `image_01`, the fish-eyes `image_02`, `image_03`)."""
        from mf360.datasets.kitti360.cameras import CAMERAS

        return tuple(CAMERAS)

    def camera_kind(self, name: str) -> str:
        from mf360.datasets.kitti360.cameras import camera_spec

        return camera_spec(name).kind

    def frames(self, sequence: str, cameras: Sequence[str]) -> SequenceListing:
        """Scans paired with an image of every camera (and a label file where the sequence has them)."""
        from mf360.datasets.kitti360.cameras import camera_spec
        from mf360.datasets.kitti360.layout import Kitti360Root

        folders = {name: camera_spec(name).folder for name in cameras}
        pairing = Kitti360Root(self.root).pair_frames(sequence, folders)
        return SequenceListing(
            sequence, pairing.frames, pairing.unpaired, pairing.timestamp_problems
        )

    def official_split(self, sequence: str) -> str | None:
        """KITTI-360's split of the sequences with raw data (no val sequences: `paper` draws val)."""
        from mf360.datasets.kitti360.layout import TEST_SEQUENCES, TRAIN_SEQUENCES

        if sequence in TEST_SEQUENCES:
            return "test"
        return "train" if sequence in TRAIN_SEQUENCES else None

    def missing_timestamp(self, ref: FrameRef) -> str | None:
        """A scan needs its line of `velodyne_points/timestamps.txt` (the shards key frames by time)."""
        stamps = ref.scan_path.parent.parent / "timestamps.txt"
        return f"no timestamp for this frame in {stamps} (line {ref.frame + 1})"

    def calibration_group(self, ref: FrameRef) -> str:
        return ""

    def rig_cameras(self, names: Sequence[str], group: str = "") -> tuple[RigCamera, ...]:
        from mf360.datasets.kitti360.cameras import rig_cameras

        return rig_cameras(self.calibration, names)

    def calibration_path(self, group: str = "") -> Path:
        source = self.preloaded.source if self.preloaded is not None else None
        return source or self.root / "calibration"

    def has_labels(self, sequences: Sequence[str]) -> bool:
        """Whether a sequence has mf360's `velodyne_points/labels/` folder."""
        from mf360.datasets.kitti360.layout import scan_dir

        return any((scan_dir(self.root, s) / "labels").is_dir() for s in sequences)

    def read_scan(self, ref: FrameRef) -> tuple[np.ndarray, np.ndarray]:
        """(points (N, 3) float32, intensity (N,) float32) of the frame's `.bin` / `.pcd` / `.ply`."""
        return read_scan_file(ref)

    def read_point_attrs(self, ref: FrameRef, num_points: int) -> dict[str, np.ndarray]:
        """{"label": (N,) uint8 training ids} from the frame's label file; {} without one."""
        return read_label_attrs(ref, num_points, self.class_map)


def is_root(root: Path) -> bool:
    """Whether `root` holds KITTI-360 sequences (`data_3d_raw/` or `data_2d_raw/`); listing only."""
    from mf360.datasets.kitti360.layout import Kitti360Root

    return bool(Kitti360Root(root).sequences())


def open_source(root: str | Path, check: bool = True) -> Kitti360Source:
    """Open a KITTI-360 root and read its calibration (`check`; else only on first use).

    Raises:
        SourceError: not a KITTI-360 root, or a calibration file is missing or malformed.
    """
    from mf360.datasets.kitti360.calibration import load_calibration
    from mf360.datasets.kitti360.layout import open_root

    if not check:
        return Kitti360Source(Path(root))
    try:
        dataset = open_root(root)
        return Kitti360Source(dataset.root, load_calibration(dataset.calibration_dir))
    except ValueError as err:
        raise SourceError(str(err)) from None
