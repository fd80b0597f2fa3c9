"""The SemanticKITTI folder tree: sequences, frames paired by 6-digit id, times, poses, official split.

```
ROOT/
  sequences/NN/velodyne/000000.bin     Velodyne HDL-64E scan, float32 x, y, z, reflectance
  sequences/NN/labels/000000.label     uint32 per point (sequences 00-10 only; see labels.py)
  sequences/NN/image_2/000000.png      left colour camera (optional)
  sequences/NN/calib.txt               P0..P3 (3x4 projections), Tr (Velodyne -> camera 0); optional
  sequences/NN/poses.txt               3x4 pose of camera 0 per frame, in frame 0's camera 0 (optional)
  sequences/NN/times.txt               seconds since the sequence's first frame, one line per frame
```

`NN` is two digits. Frames are paired by their id, never by position in a listing: a scan without
its label file (in a sequence that has labels) or without its image (when images are asked for)
is reported with the reason, and so is a label file whose size does not fit its scan (4 bytes per
label, 16 per point). Line i of `times.txt` / `poses.txt` belongs to frame i.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mf360.datasets.base import SourceError, UnpairedFrame
from mf360.datasets.semantickitti.labels import load_class_map

SEQUENCE_PATTERN = re.compile(r"^\d{2}$")
FRAME_DIGITS = 6
SPLITS = {"train": "train", "valid": "val", "test": "test"}  # official name -> mf360 split name
_POINT_BYTES, _LABEL_BYTES = 16, 4


def official_split(sequence: str | int) -> str | None:
    """mf360 split name ("train", "val", "test") of a sequence in the official split, else None.

    Official: train 00-07, 09, 10; val 08; test 11-21 (the test split has no public labels).
    """
    number = int(sequence)
    for official, ours in SPLITS.items():
        if number in load_class_map().split[official]:
            return ours
    return None


def sequence_dir(root: Path, sequence: str) -> Path:
    return root / "sequences" / sequence


@dataclass(frozen=True)
class SemanticKittiFrame:
    """One frame of a sequence and where its files are.

    Attributes:
        sequence: two digits, e.g. "08".
        frame: frame id (the 6-digit file stem).
        scan_path: the `.bin` scan.
        label_path: its `.label` file, None when the sequence has no labels.
        image_path: its `image_2` PNG, None when not present.
        time_s: seconds since the sequence's first frame (`times.txt`), NaN when unknown.
    """

    sequence: str
    frame: int
    scan_path: Path
    label_path: Path | None
    image_path: Path | None
    time_s: float

    @property
    def key(self) -> str:
        return f"{self.sequence}:{self.frame:06d}"


# A frame id that cannot be used as asked, with the reason (names the file at fault).
SkippedFrame = UnpairedFrame


@dataclass(frozen=True)
class SequenceFrames:
    """Result of pairing one sequence.

    Attributes:
        sequence: two digits.
        has_labels: the sequence has a `labels/` folder.
        frames: usable frames, sorted by id.
        skipped: frame ids left out, with the reason.
        problems: malformed lines of `times.txt`.
    """

    sequence: str
    has_labels: bool
    frames: tuple[SemanticKittiFrame, ...]
    skipped: tuple[SkippedFrame, ...]
    problems: tuple[str, ...] = field(default=())


def _frame_files(directory: Path, suffix: str) -> dict[int, Path]:
    """{frame id: path} of the `NNNNNN.<suffix>` files of `directory` (6-digit stems only)."""
    if not directory.is_dir():
        return {}
    return {
        int(p.stem): p
        for p in directory.glob(f"*.{suffix}")
        if len(p.stem) == FRAME_DIGITS and p.stem.isdigit()
    }


def read_times(path: str | Path) -> tuple[np.ndarray, tuple[str, ...]]:
    """`times.txt` -> ((M,) float64 seconds, NaN for a malformed line; problems as `file:line: why`).

    A missing file gives an empty array and no problem (times are optional).
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        return np.zeros(0), ()
    except (OSError, UnicodeDecodeError) as err:
        return np.zeros(0), (f"{path}: unreadable: {err}",)
    while lines and not lines[-1].strip():
        lines.pop()
    times = np.full(len(lines), np.nan)
    problems = []
    for i, line in enumerate(lines):
        try:
            times[i] = float(line)
        except ValueError:
            problems.append(f"{path}:{i + 1}: malformed time {line.strip()[:40]!r}")
            continue
        if not math.isfinite(times[i]):
            times[i] = np.nan
            problems.append(f"{path}:{i + 1}: non-finite time {line.strip()[:40]!r}")
    return times, tuple(problems)


def read_poses(path: str | Path) -> np.ndarray:
    """`poses.txt` -> (M, 4, 4) float64 pose of camera 0 per frame, in frame 0's camera 0 frame.

    Raises:
        SourceError: missing or unreadable file, or a line that is not 12 numbers (names the line).
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise SourceError(f"{path}: cannot read poses: {err}") from None
    poses = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            raise SourceError(f"{path}:{i + 1}: not a line of numbers") from None
        if len(values) != 12 or not all(map(math.isfinite, values)):
            raise SourceError(f"{path}:{i + 1}: expected 12 finite numbers, found {len(values)}")
        pose = np.eye(4)
        pose[:3, :4] = np.reshape(values, (3, 4))
        poses.append(pose)
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def _size_problem(scan: Path, label: Path) -> str | None:
    """Why `label` cannot belong to `scan`, judged from the file sizes alone; None if it can."""
    scan_bytes, label_bytes = scan.stat().st_size, label.stat().st_size
    if scan_bytes % _POINT_BYTES:
        return f"{scan}: size {scan_bytes} bytes is not a multiple of {_POINT_BYTES}"
    if label_bytes % _LABEL_BYTES or label_bytes // _LABEL_BYTES != scan_bytes // _POINT_BYTES:
        return (
            f"{label}: {label_bytes / _LABEL_BYTES:g} labels for a scan of "
            f"{scan_bytes // _POINT_BYTES} points ({scan.name})"
        )
    return None


@dataclass(frozen=True)
class SemanticKittiRoot:
    """A SemanticKITTI dataset root on disk (`ROOT/sequences/NN/...`, any subset of sequences)."""

    root: Path

    def sequences(self) -> list[str]:
        """Two-digit sequences that hold a `velodyne/` folder, sorted."""
        parent = self.root / "sequences"
        if not parent.is_dir():
            return []
        return sorted(
            p.name
            for p in parent.iterdir()
            if SEQUENCE_PATTERN.match(p.name) and (p / "velodyne").is_dir()
        )

    def pair_frames(
        self, sequence: str, need_labels: bool = False, need_image: bool = False
    ) -> SequenceFrames:
        """The frames of `sequence`, each with its label and image when present.

        Args:
            sequence: two digits.
            need_labels: skip scans without a (well-sized) label file even in a sequence without
                `labels/` (otherwise such a sequence simply gives frames with `label_path` None).
            need_image: skip scans without their `image_2` PNG.
        Returns:
            The usable frames and the skipped ones with their reason. In a sequence with a
            `labels/` folder a scan whose label file is missing or does not fit it is always
            skipped: silently training it as unlabelled would be wrong.
        """
        seq_dir = sequence_dir(self.root, sequence)
        scans = _frame_files(seq_dir / "velodyne", "bin")
        labels = _frame_files(seq_dir / "labels", "label")
        images = _frame_files(seq_dir / "image_2", "png")
        has_labels = (seq_dir / "labels").is_dir()
        times, problems = read_times(seq_dir / "times.txt")
        frames: list[SemanticKittiFrame] = []
        skipped: list[SkippedFrame] = []
        for frame in sorted(set(scans) | set(labels)):
            reason = None
            if frame not in scans:
                reason = f"{labels[frame]}: label file without a scan"
            elif (has_labels or need_labels) and frame not in labels:
                reason = f"{scans[frame]}: no label file labels/{frame:06d}.label"
            elif frame in labels:
                reason = _size_problem(scans[frame], labels[frame])
            if reason is None and need_image and frame not in images:
                reason = f"{scans[frame]}: no image image_2/{frame:06d}.png"
            if reason is not None:
                skipped.append(SkippedFrame(sequence, frame, reason))
                continue
            frames.append(
                SemanticKittiFrame(
                    sequence=sequence,
                    frame=frame,
                    scan_path=scans[frame],
                    label_path=labels.get(frame),
                    image_path=images.get(frame),
                    time_s=float(times[frame]) if frame < times.size else math.nan,
                )
            )
        return SequenceFrames(sequence, has_labels, tuple(frames), tuple(skipped), problems)


def is_semantickitti_root(root: str | Path) -> bool:
    """True when `root/sequences/NN/velodyne/` exists for some two-digit NN."""
    return bool(SemanticKittiRoot(Path(root)).sequences())


def open_root(root: str | Path) -> SemanticKittiRoot:
    """Check that `root` looks like a SemanticKITTI root and return it.

    Raises:
        SourceError: `root` does not exist or holds no `sequences/NN/velodyne/`.
    """
    root = Path(root)
    if not root.is_dir():
        raise SourceError(f"{root}: SemanticKITTI root not found")
    dataset = SemanticKittiRoot(root)
    if not dataset.sequences():
        hint = ""
        if root.name == "sequences" or (root / "velodyne").is_dir():
            hint = " (point at the folder that holds sequences/, not at a sequence)"
        raise SourceError(
            f"{root}: no sequences found (expected sequences/NN/velodyne/NNNNNN.bin){hint}"
        )
    return dataset
