"""What a dataset source gives the converter: its frames, scans, per-point attributes and cameras.

`mf360 convert` drives any `FrameSource` (docs/architecture.md, "How to add a dataset source"); it
never imports a dataset package itself. A source lists its sequences and, for a chosen set of
cameras, the frames that have a scan and an image of every camera (`FrameRef`), plus the frame
ids it had to leave out with the reason (`UnpairedFrame`). The worker processes then read each
frame through the source (`read_scan`, `read_point_attrs`) and match its images with the source's
placed cameras (`rig_cameras`), so a source must be picklable (plain paths and small tables).

Frames that share a calibration share a `calibration_group` (KITTI-360: one per root; SemanticKITTI:
one per sequence, each with its own `calib.txt`); the converter builds one camera matcher per group.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from mf360.cameras.model import RigCamera


SEMANTIC_IDS = 1 << 16  # raw semantic ids are the lower 16 bits of a label


@dataclass(frozen=True, eq=False)
class ClassTable:
    """The classes of a dataset's labels.

    Attributes:
        raw_names: {raw semantic id: name}, e.g. SemanticKITTI 10 -> "car", KITTI-360 26 -> "car".
        learning_map: {raw semantic id: training id in 0..K-1}, 0 = ignore.
        names: (K,) training class names, index = training id; names[0] = "unlabeled".
        colors_rgb: (K, 3) uint8 colour of each training class.
        source: where the table comes from (repository, path, commit, licence).
    """

    raw_names: dict[int, str]
    learning_map: dict[int, int]
    names: tuple[str, ...]
    colors_rgb: np.ndarray
    source: dict[str, str]

    @property
    def num_classes(self) -> int:
        """Training ids 0..K-1 including the ignore class 0."""
        return len(self.names)

    @functools.cached_property
    def lookup(self) -> np.ndarray:
        """(65536,) uint8: training id of every raw semantic id; ids not in the table give 0."""
        table = np.zeros(SEMANTIC_IDS, dtype=np.uint8)
        for raw, train_id in self.learning_map.items():
            table[raw] = train_id
        table.setflags(write=False)
        return table

    def to_training(self, semantic: np.ndarray) -> np.ndarray:
        """(N,) uint16 raw semantic ids -> (N,) uint8 training ids (0 = ignore)."""
        semantic = np.asarray(semantic)
        if semantic.dtype.kind not in "iu" or (
            semantic.size and (semantic.min() < 0 or semantic.max() >= SEMANTIC_IDS)
        ):
            raise ValueError("raw semantic ids must be integers in 0..65535")
        return np.take(self.lookup, semantic.astype(np.intp, copy=False))

    def unknown_ids(self, semantic: np.ndarray) -> list[int]:
        """Raw ids present in `semantic` that the class table does not know (they map to 0)."""
        present = np.unique(np.asarray(semantic))
        return [int(v) for v in present if int(v) not in self.learning_map]

    def to_json(self) -> dict[str, object]:
        """Names, colours, the raw -> training map and the source, for manifests and schemas."""
        return {
            "names": list(self.names),
            "colors_rgb": self.colors_rgb.tolist(),
            "learning_map": {str(k): v for k, v in sorted(self.learning_map.items())},
            "source": dict(self.source),
        }


class SourceError(ValueError):
    """A dataset or one of its files cannot be used; the message names the path."""


class FrameSkip(SourceError):
    """One frame cannot be converted (unreadable scan, a label file that does not fit, ...).

    Raised by `read_scan` / `read_point_attrs`; the converter skips the frame with this reason.
    """


@dataclass(frozen=True)
class FrameRef:
    """One frame of a source: where its files are and when it was taken.

    Attributes:
        sequence: the sequence name as the source spells it (`2013_05_28_drive_0000_sync`, `08`).
        frame: the frame id (the number in the file names).
        scan_path: the LiDAR scan.
        images: camera name (`image_02`, `image_00`, `image_2`, ...) -> that camera's image of this
            frame; only the cameras the frame was listed with.
        timestamp_ns: scan time in ns (KITTI-360: since the Unix epoch; SemanticKITTI: since the
            sequence's first frame), -1 when unknown.
        label_path: the per-point label file, None when the frame has none.
        frame_digits: digits of the frame id in file names (10 KITTI-360, 6 SemanticKITTI).
    """

    sequence: str
    frame: int
    scan_path: Path
    images: Mapping[str, Path]
    timestamp_ns: int
    label_path: Path | None = None
    frame_digits: int = 10

    @property
    def key(self) -> str:
        """`sequence:frame`, the frame id zero-padded as in the file names."""
        return f"{self.sequence}:{self.frame:0{self.frame_digits}d}"

    @property
    def image_02_path(self) -> Path:
        """The left fish-eye image (KeyError when the frame was listed without it)."""
        return self.images["image_02"]

    @property
    def image_03_path(self) -> Path:
        """The right fish-eye image (KeyError when the frame was listed without it)."""
        return self.images["image_03"]


@dataclass(frozen=True)
class UnpairedFrame:
    """A frame id that cannot be converted as asked (a sensor's file is missing, ...), and why."""

    sequence: str
    frame: int
    reason: str


@dataclass(frozen=True)
class SequenceListing:
    """The frames of one sequence for a set of cameras, and the frame ids left out.

    Attributes:
        problems: malformed lines of the sequence's timestamp file (`file:line: why`).
    """

    sequence: str
    frames: tuple[FrameRef, ...]
    unpaired: tuple[UnpairedFrame, ...]
    problems: tuple[str, ...] = field(default=())

    @property
    def timestamp_problems(self) -> tuple[str, ...]:
        """The malformed lines of the timestamp file (KITTI-360's name for `problems`)."""
        return self.problems


@runtime_checkable
class FrameSource(Protocol):
    """A dataset on disk, as `mf360 convert` reads it.

    Attributes:
        name: the dataset's name (`kitti360`, `semantickitti`), as `--dataset` spells it.
        root: the dataset root.
        default_cameras: what `--cameras` means when not given (may be empty: LiDAR only).
        default_split: the split rule `--split` means when not given ("paper", "official").
        class_map: the class table of its labels, None when the dataset has no labels at all.
    """

    name: str
    root: Path
    default_cameras: tuple[str, ...]
    default_split: str
    class_map: ClassTable | None

    def sequences(self) -> list[str]:
        """Sequence names, sorted."""
        ...

    def sequence_name(self, text: str) -> str:
        """A sequence as a user may type it ("3", "08") -> its folder name."""
        ...

    def cameras(self) -> tuple[str, ...]:
        """Names of the cameras this dataset can have (whether or not a sequence holds images)."""
        ...

    def camera_kind(self, name: str) -> str:
        """The model family of camera `name` ("fisheye", "pinhole"), for manifests and masks."""
        ...

    def frames(self, sequence: str, cameras: Sequence[str]) -> SequenceListing:
        """The frames of `sequence` that have a scan and an image of every camera in `cameras`."""
        ...

    def official_split(self, sequence: str) -> str | None:
        """ "train", "val" or "test" of `sequence` in the dataset's official split, None if none.

        The `paper` rule draws val from the frames of the non-test sequences instead.
        """
        ...

    def missing_timestamp(self, ref: FrameRef) -> str | None:
        """Why a frame with `timestamp_ns` -1 is to be skipped, or None when that is fine."""
        ...

    def calibration_group(self, ref: FrameRef) -> str:
        """Frames with the same group share their cameras' calibration."""
        ...

    def rig_cameras(self, names: Sequence[str], group: str) -> tuple[RigCamera, ...]:
        """The placed cameras `names` of calibration `group` (raises SourceError naming the file)."""
        ...

    def calibration_path(self, group: str) -> Path:
        """The calibration file or folder of `group`, for messages."""
        ...

    def has_labels(self, sequences: Sequence[str]) -> bool:
        """Whether any of `sequences` holds per-point label files."""
        ...

    def read_scan(self, ref: FrameRef) -> tuple[np.ndarray, np.ndarray]:
        """(points (N, 3) float32 x, y, z in metres, intensity (N,) float32); FrameSkip if unusable."""
        ...

    def read_point_attrs(self, ref: FrameRef, num_points: int) -> dict[str, np.ndarray]:
        """Per-point arrays of the frame, one value per scan point, e.g. {"label": (N,) uint8}.

        Empty when the frame has none; FrameSkip when a file is there but does not fit the scan.
        """
        ...
