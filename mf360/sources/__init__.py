"""Dataset sources for `mf360 convert`: the `FrameSource` protocol and its implementations.

`open_source(root, dataset)` opens KITTI-360 (`mf360.sources.kitti360`) or SemanticKITTI
(`mf360.sources.semantickitti`), detecting the layout for "auto". Implementations are imported
only when used, so the dataset packages may import `mf360.sources.base` freely.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mf360.sources.base import (
    FrameRef,
    FrameSkip,
    FrameSource,
    SequenceListing,
    SourceError,
    UnpairedFrame,
)
from mf360.sources.classes import ClassTable


@dataclass(frozen=True)
class SourceSpec:
    """One dataset `mf360 convert` can read.

    Attributes:
        name: as `--dataset` spells it.
        open: (root, check) -> the source; with `check` it validates the root (raises SourceError
            naming the path), without it it only lists (for usage checks before any work).
        detect: root -> whether the folder holds this dataset's layout (cheap, listing only).
        layout: one line of the expected folders, for "not a known layout" messages.
    """

    name: str
    open: Callable[[Path, bool], FrameSource]
    detect: Callable[[Path], bool]
    layout: str


SOURCES: dict[str, SourceSpec] = {}


def register_source(spec: SourceSpec) -> SourceSpec:
    """Add a dataset (its name must be new); `mf360 convert --dataset NAME` then reads it."""
    if spec.name in SOURCES or spec.name == "auto":
        raise ValueError(f"dataset {spec.name!r} is already registered")
    SOURCES[spec.name] = spec
    return spec


def unregister_source(name: str) -> None:
    """Remove a dataset (tests that register a toy source clean up with this)."""
    SOURCES.pop(name, None)


def _open_kitti360(root: Path, check: bool) -> FrameSource:
    from mf360.sources.kitti360 import open_kitti360

    return open_kitti360(root, check)


def _is_kitti360(root: Path) -> bool:
    from mf360.kitti360.layout import Kitti360Root

    return bool(Kitti360Root(root).sequences())


def _open_semantickitti(root: Path, check: bool) -> FrameSource:
    from mf360.sources.semantickitti import open_semantickitti

    return open_semantickitti(root, check)


def _is_semantickitti(root: Path) -> bool:
    from mf360.semantickitti.layout import is_semantickitti_root

    return is_semantickitti_root(root)


register_source(
    SourceSpec(
        "kitti360",
        _open_kitti360,
        _is_kitti360,
        "KITTI-360 (data_3d_raw/2013_05_28_drive_XXXX_sync/...)",
    )
)
register_source(
    SourceSpec(
        "semantickitti",
        _open_semantickitti,
        _is_semantickitti,
        "SemanticKITTI (sequences/NN/velodyne/...)",
    )
)


def open_source(root: str | Path, dataset: str = "auto", check: bool = True) -> FrameSource:
    """The source of `root`: `dataset` names it, or "auto" detects it from the folder layout.

    `check`: validate the root now (calibration, ...); without it the source only lists
    sequences and frames until it needs more.

    Raises:
        SourceError: unknown dataset name, a root of no known layout (or of several), or a bad
            root / calibration; names the path.
    """
    root = Path(root)
    if dataset == "auto":
        from mf360.detect import detect_dataset

        try:
            dataset = detect_dataset(root)
        except ValueError as err:
            raise SourceError(str(err)) from None
    if dataset not in SOURCES:
        raise SourceError(f"unknown dataset {dataset!r}; known: auto, {', '.join(SOURCES)}")
    return SOURCES[dataset].open(root, check)


__all__ = [
    "SOURCES",
    "ClassTable",
    "FrameRef",
    "FrameSkip",
    "FrameSource",
    "SequenceListing",
    "SourceError",
    "SourceSpec",
    "UnpairedFrame",
    "open_source",
    "register_source",
    "unregister_source",
]
