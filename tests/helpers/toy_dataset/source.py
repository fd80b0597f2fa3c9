"""The toy dataset as a `FrameSource`: `ROOT/toy.txt`, scans `ROOT/<seq>/NNNN.npy`, images
`ROOT/<seq>/cam/NNNN.png`, one pinhole camera `cam`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mf360.datasets.base import FrameRef, FrameSkip

TOY_K = np.array([[60.0, 0.0, 80.0], [0.0, 60.0, 30.0], [0.0, 0.0, 1.0]])  # 160 x 60 pinhole
# Velodyne (x forward, y left, z up) -> camera (x right, y down, z forward), 0.2 m above the LiDAR.
TOY_VELO_TO_CAM = np.array(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.2], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
TOY_COLOUR = (10, 200, 30)


class ToySource:
    """A made-up dataset: `ROOT/toy.txt`, scans `ROOT/<seq>/NNNN.npy` ((N, 4) float32), images
    `ROOT/<seq>/cam/NNNN.png`; sequence `a` is train, every other one test."""

    name = "toy"
    default_split = "official"
    default_cameras = ("cam",)
    class_map = None

    def __init__(self, root: Path) -> None:
        self.root = root

    def sequences(self) -> list[str]:
        return sorted(p.name for p in self.root.iterdir() if p.is_dir())

    def sequence_name(self, text: str) -> str:
        return text

    def cameras(self) -> tuple[str, ...]:
        return ("cam",)

    def camera_kind(self, name: str) -> str:
        return "pinhole"

    def frames(self, sequence: str, cameras):
        from mf360.datasets.base import SequenceListing, UnpairedFrame

        frames, unpaired = [], []
        for scan in sorted((self.root / sequence).glob("*.npy")):
            frame = int(scan.stem)
            images = {c: self.root / sequence / c / f"{scan.stem}.png" for c in cameras}
            missing = [c for c, p in images.items() if not p.is_file()]
            if missing:
                unpaired.append(UnpairedFrame(sequence, frame, f"{scan}: no image for {missing}"))
                continue
            frames.append(FrameRef(sequence, frame, scan, images, frame * 100_000_000, None, 4))
        return SequenceListing(sequence, tuple(frames), tuple(unpaired))

    def official_split(self, sequence: str) -> str:
        return "train" if sequence == "a" else "test"

    def missing_timestamp(self, ref: FrameRef) -> None:
        return None

    def calibration_group(self, ref: FrameRef) -> str:
        return ""

    def calibration_path(self, group: str) -> Path:
        return self.root / "toy.txt"

    def rig_cameras(self, names, group: str):
        from mf360.cameras.model import RigCamera
        from mf360.cameras.pinhole import PinholeCamera

        model = PinholeCamera("cam", TOY_K, 160, 60)
        return tuple(RigCamera(7, n, model, TOY_VELO_TO_CAM, None) for n in names)

    def has_labels(self, sequences) -> bool:
        return False

    def read_scan(self, ref: FrameRef) -> tuple[np.ndarray, np.ndarray]:
        try:
            scan = np.load(ref.scan_path).astype(np.float32)
        except (OSError, ValueError) as err:
            raise FrameSkip(f"{ref.scan_path}: not a toy scan ({err})") from None
        return scan[:, :3], scan[:, 3]

    def read_point_attrs(self, ref: FrameRef, num_points: int) -> dict[str, np.ndarray]:
        return {}


def is_root(root: Path) -> bool:
    """A toy root holds `toy.txt`."""
    return (root / "toy.txt").is_file()


def open_source(root: Path, check: bool = True) -> ToySource:
    return ToySource(Path(root))
