"""A KITTI-360 tree made of the shared real pair: one scan and the `image_00` image of the same moment.

The scan and the image are hard-linked (copied across file systems) from ../shared/kitti360-real;
the calibration files too. The scan's sequence is not stated by its source: the tree files it under
`SEQUENCE` as frame `FRAME`, and its `timestamps.txt` is made up (10 Hz from an arbitrary start).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

SEQUENCE = "2013_05_28_drive_0000_sync"
FRAME = 3000


def link(src: Path, dst: Path) -> None:
    """Hard-link `src` to `dst` (a copy when the file systems differ)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def build_real_tree(real_dir: Path, root: Path, frames: tuple[int, ...] = (FRAME,)) -> Path:
    """Write the tree under `root`; every frame id in `frames` gets the same real scan and image."""
    for path in sorted((real_dir / "calibration").iterdir()):
        link(path, root / "calibration" / path.name)
    scans = root / "data_3d_raw" / SEQUENCE / "velodyne_points"
    images = root / "data_2d_raw" / SEQUENCE / "image_00"
    for frame in frames:
        link(real_dir / "samples" / "velodyne_0000003000.bin", scans / "data" / f"{frame:010d}.bin")
        link(
            real_dir / "samples" / "image_00_0000003000.png",
            images / "data_rect" / f"{frame:010d}.png",
        )
    last = max(frames)
    stamps = "".join(
        f"2013-05-28 10:{(i // 600) % 60:02d}:{(i // 10) % 60:02d}.{(i % 10) * 100_000_000:09d}\n"
        for i in range(last + 1)
    )
    (scans / "timestamps.txt").write_text(stamps, encoding="utf-8")
    return root


def build_fisheye_tree(real_dir: Path, root: Path) -> Path:
    """A one-frame tree for the fish-eyes: the real scan, the real image_02 as both fish-eyes.

    (Not a pair of the same moment: the shared fish-eye image is of another one. Enough to pin the
    bytes of a default conversion.)
    """
    for path in sorted((real_dir / "calibration").iterdir()):
        link(path, root / "calibration" / path.name)
    scans = root / "data_3d_raw" / SEQUENCE / "velodyne_points"
    link(real_dir / "samples" / "velodyne_0000003000.bin", scans / "data" / "0000000000.bin")
    (scans / "timestamps.txt").write_text("2013-05-28 10:00:00.000000000\n", encoding="utf-8")
    for cam in ("image_02", "image_03"):
        image = root / "data_2d_raw" / SEQUENCE / cam / "data_rgb" / "0000000000.png"
        link(real_dir / "samples" / "fisheye_image_02.png", image)
    return root
