"""Which dataset a root folder holds, from its layout alone (for `mf360 convert ROOT`)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from mf360.kitti360.layout import DatasetError

DatasetKind = Literal["kitti360", "semantickitti"]  # the built-in sources (`mf360.sources.SOURCES`)
DATASETS: tuple[DatasetKind, ...] = ("kitti360", "semantickitti")


def detect_dataset(root: str | Path) -> str:
    """The name of the registered dataset whose layout `root` holds (`kitti360`, `semantickitti`, ...).

    KITTI-360: `data_3d_raw/` or `data_2d_raw/` holding `2013_05_28_drive_XXXX_sync` folders.
    SemanticKITTI: `sequences/NN/velodyne/`. Other sources bring their own test (`SourceSpec.detect`).

    Raises:
        DatasetError: `root` is missing, matches no layout, or several (then the caller must say
            which, e.g. `--dataset`).
    """
    from mf360.sources import SOURCES

    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset root not found")
    found = [spec for spec in SOURCES.values() if spec.detect(root)]
    if len(found) == 1:
        return found[0].name
    names = [spec.name for spec in found]
    if found:
        raise DatasetError(
            f"{root}: holds the layouts of {' and '.join(names)}; say which one to read "
            f"(--dataset {'|'.join(names)})"
        )
    raise DatasetError(
        f"{root}: not a known dataset layout: expected "
        + " or ".join(spec.layout for spec in SOURCES.values())
    )
