"""Which dataset a root folder holds, from its layout alone (for `mf360 convert ROOT`)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from mf360.kitti360.layout import DatasetError, Kitti360Root
from mf360.semantickitti.layout import is_semantickitti_root

DatasetKind = Literal["kitti360", "semantickitti"]
DATASETS: tuple[DatasetKind, ...] = ("kitti360", "semantickitti")


def detect_dataset(root: str | Path) -> DatasetKind:
    """ "kitti360" or "semantickitti", from the folders under `root`.

    KITTI-360: `data_3d_raw/` or `data_2d_raw/` holding `2013_05_28_drive_XXXX_sync` folders.
    SemanticKITTI: `sequences/NN/velodyne/`.

    Raises:
        DatasetError: `root` is missing, matches neither layout, or matches both (then the caller
            must say which, e.g. `--dataset`).
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: dataset root not found")
    found = [
        kind
        for kind, present in (
            ("kitti360", bool(Kitti360Root(root).sequences())),
            ("semantickitti", is_semantickitti_root(root)),
        )
        if present
    ]
    if len(found) == 1:
        return found[0]
    if found:
        raise DatasetError(
            f"{root}: holds both a KITTI-360 and a SemanticKITTI layout; say which one to read "
            "(--dataset kitti360|semantickitti)"
        )
    raise DatasetError(
        f"{root}: not a known dataset layout: expected KITTI-360 "
        "(data_3d_raw/2013_05_28_drive_XXXX_sync/...) or SemanticKITTI (sequences/NN/velodyne/...)"
    )
