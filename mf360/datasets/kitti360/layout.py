"""The KITTI-360 folder tree: sequences, frames paired by (sequence, frame id), timestamps.

```
ROOT/
  calibration/                      calib_cam_to_pose.txt, calib_cam_to_velo.txt, image_0{2,3}.yaml, ...
  data_3d_raw/<seq>/velodyne_points/data/0000000000.bin   + velodyne_points/timestamps.txt
  data_2d_raw/<seq>/image_02/data_rgb/0000000000.png      + image_02/timestamps.txt
  data_2d_raw/<seq>/image_03/data_rgb/0000000000.png      + image_03/timestamps.txt
  data_2d_raw/<seq>/image_00/data_rect/0000000000.png     (rectified perspective, image_01 alike)
  data_poses/<seq>/poses.txt                              (optional)
  data_3d_raw/<seq>/velodyne_points/labels/0000000000.label  (mf360's extension, optional; see
                                                          mf360/datasets/kitti360/labels.py)
```

`<seq>` is `2013_05_28_drive_%04d_sync`. Frames are paired by their 10-digit id, never by the
position of a file in a sorted listing: a scan without its images (or the reverse) is reported.
Which cameras are paired is the caller's choice (`image_folders`; default the two fish-eyes).
Line i of a `timestamps.txt` belongs to frame i. In a sequence with a `velodyne_points/labels/`
folder every scan needs its label file too (training it as unlabelled would be wrong).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from mf360.datasets.base import FrameRef, SequenceListing, SourceError, UnpairedFrame
from mf360.datasets.kitti360.calibration import FISHEYE_CAMERAS

SEQUENCE_PATTERN = re.compile(r"^2013_05_28_drive_(\d{4})_sync$")
FRAME_PATTERN = re.compile(r"^(\d{10})\.(bin|png|label)$")
# KITTI-360's official split of the sequences with raw data.
TRAIN_SEQUENCES = tuple(f"2013_05_28_drive_{n:04d}_sync" for n in (0, 2, 3, 4, 5, 6, 7, 9, 10))
TEST_SEQUENCES = tuple(f"2013_05_28_drive_{n:04d}_sync" for n in (8, 18))
FISHEYE_NAMES = tuple(f"image_{k:02d}" for k in FISHEYE_CAMERAS)
# Where the frames of each KITTI-360 camera live below data_2d_raw/<seq>/<camera>/.
IMAGE_FOLDERS = {
    "image_00": "data_rect",
    "image_01": "data_rect",
    "image_02": "data_rgb",
    "image_03": "data_rgb",
}


def sequence_name(number: int) -> str:
    """`2013_05_28_drive_%04d_sync` for a sequence number."""
    return f"2013_05_28_drive_{number:04d}_sync"


def scan_dir(root: Path, sequence: str) -> Path:
    return root / "data_3d_raw" / sequence / "velodyne_points"


def image_dir(root: Path, sequence: str, camera: str) -> Path:
    return root / "data_2d_raw" / sequence / camera


@dataclass(frozen=True)
class Timestamps:
    """One `timestamps.txt`: `ns[i]` is frame i's time in ns since the Unix epoch (UTC), -1 if unknown.

    `problems` lists the malformed lines (file:line: reason); missing lines at the end simply make
    `ns` shorter than the number of frames.
    """

    path: Path
    ns: np.ndarray
    problems: tuple[str, ...] = ()

    def get(self, frame: int) -> int:
        """Frame `frame`'s timestamp in ns, or -1 when the file has no valid line for it."""
        return int(self.ns[frame]) if 0 <= frame < self.ns.size else -1


def parse_timestamp_ns(text: str) -> int:
    """`2013-05-28 09:57:31.995970538` -> integer ns since the Unix epoch (read as UTC).

    Parsed by hand because datetime keeps only microseconds and KITTI-360 stores nanoseconds.
    """
    date_part, _, frac = text.strip().partition(".")
    base = datetime.strptime(date_part, "%Y-%m-%d %H:%M:%S").replace(tzinfo=timezone.utc)
    if frac and (not frac.isdigit() or len(frac) > 9):
        raise ValueError(f"bad fractional seconds {frac!r}")
    return int(base.timestamp()) * 1_000_000_000 + int(frac.ljust(9, "0") or 0)


def format_timestamp_ns(ns: int) -> str:
    """Inverse of `parse_timestamp_ns`: ns since the epoch -> `YYYY-MM-DD HH:MM:SS.fffffffff`."""
    seconds, frac = divmod(int(ns), 1_000_000_000)
    base = datetime.fromtimestamp(seconds, tz=timezone.utc)
    return f"{base:%Y-%m-%d %H:%M:%S}.{frac:09d}"


def read_timestamps(path: str | Path) -> Timestamps:
    """Read a KITTI-360 `timestamps.txt`; a missing file gives an empty table with one problem."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        return Timestamps(path, np.zeros(0, dtype=np.int64), (f"{path}: file not found",))
    except (OSError, UnicodeDecodeError) as err:
        return Timestamps(path, np.zeros(0, dtype=np.int64), (f"{path}: unreadable: {err}",))
    # Trailing empty lines are no frames; inner empty lines are frames without a time.
    while lines and not lines[-1].strip():
        lines.pop()
    ns = np.full(len(lines), -1, dtype=np.int64)
    problems = []
    for i, line in enumerate(lines):
        try:
            ns[i] = parse_timestamp_ns(line)
        except ValueError:
            problems.append(f"{path}:{i + 1}: malformed timestamp {line.strip()[:40]!r}")
    return Timestamps(path, ns, tuple(problems))


def _frame_files(directory: Path, suffix: str) -> dict[int, Path]:
    """{frame id: path} of `%010d.<suffix>` files; other names are ignored."""
    if not directory.is_dir():
        return {}
    out = {}
    for entry in directory.iterdir():
        match = FRAME_PATTERN.match(entry.name)
        if match and match.group(2) == suffix:
            out[int(match.group(1))] = entry
    return out


@dataclass(frozen=True)
class Kitti360Root:
    """A KITTI-360 dataset root on disk (possibly partial: any subset of the sequences)."""

    root: Path

    @property
    def calibration_dir(self) -> Path:
        return self.root / "calibration"

    def sequences(self) -> list[str]:
        """Sequences with raw scans or camera images, sorted by name."""
        found: set[str] = set()
        for parent in (self.root / "data_3d_raw", self.root / "data_2d_raw"):
            if parent.is_dir():
                found.update(
                    p.name
                    for p in parent.iterdir()
                    if p.is_dir() and SEQUENCE_PATTERN.match(p.name)
                )
        return sorted(found)

    def pair_frames(
        self, sequence: str, image_folders: Mapping[str, str] | None = None
    ) -> SequenceListing:
        """Pair the scan and the camera images of every frame id of `sequence`.

        Args:
            sequence: the sequence folder name.
            image_folders: camera name -> folder of its frames below `data_2d_raw/<seq>/<camera>/`;
                default the two fish-eyes (`image_02`, `image_03` in `data_rgb`).
        """
        if image_folders is None:
            image_folders = {cam: IMAGE_FOLDERS[cam] for cam in FISHEYE_NAMES}
        scans = _frame_files(scan_dir(self.root, sequence) / "data", "bin")
        images = {
            cam: _frame_files(image_dir(self.root, sequence, cam) / folder, "png")
            for cam, folder in image_folders.items()
        }
        stamps = read_timestamps(scan_dir(self.root, sequence) / "timestamps.txt")
        label_dir = scan_dir(self.root, sequence) / "labels"
        labels = _frame_files(label_dir, "label") if label_dir.is_dir() else None
        frames: list[FrameRef] = []
        unpaired: list[UnpairedFrame] = []
        for frame in sorted(set(scans).union(*images.values(), labels or ())):
            have = {"velodyne": frame in scans, **{cam: frame in images[cam] for cam in images}}
            if labels is not None:
                have["labels"] = frame in labels
            if all(have.values()):
                frames.append(
                    FrameRef(
                        sequence=sequence,
                        frame=frame,
                        scan_path=scans[frame],
                        images={cam: images[cam][frame] for cam in images},
                        timestamp_ns=stamps.get(frame),
                        label_path=None if labels is None else labels[frame],
                    )
                )
            else:
                missing = ", ".join(name for name, ok in have.items() if not ok)
                present = ", ".join(name for name, ok in have.items() if ok)
                unpaired.append(
                    UnpairedFrame(sequence, frame, f"missing {missing} (present: {present})")
                )
        return SequenceListing(sequence, tuple(frames), tuple(unpaired), stamps.problems)


def open_root(root: str | Path) -> Kitti360Root:
    """Check that `root` looks like a KITTI-360 root and return it.

    Raises:
        SourceError: `root` does not exist, has no `calibration/`, or no sequences.
    """
    root = Path(root)
    if not root.is_dir():
        raise SourceError(f"{root}: KITTI-360 root not found")
    dataset = Kitti360Root(root)
    if not dataset.calibration_dir.is_dir():
        raise SourceError(
            f"{dataset.calibration_dir}: no calibration directory (unzip calibration.zip into the root)"
        )
    if not dataset.sequences():
        raise SourceError(
            f"{root}: no sequences found under data_3d_raw/ or data_2d_raw/ "
            "(expected folders named 2013_05_28_drive_XXXX_sync)"
        )
    return dataset
