"""The datasets `mf360 convert` can read: one registry line per dataset, `open_source`, detection.

Each dataset lives in its own folder (`mf360/datasets/<name>/`: layout, calibration, labels, its
camera table and the `FrameSource` in `source.py`) and is known to the rest of mf360 only through
this registry. The shared pieces are in this package: `base` (the `FrameSource` protocol, the frame
types, `SourceError`, `ClassTable`), `scan` (the KITTI scan and label files) and `calib_text` (the
`KEY: numbers` calibration text). A dataset module is imported only when it is opened or detected,
so the dataset folders may import this package freely (docs/architecture.md, "How to add a
dataset").
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib import import_module
from pathlib import Path

from mf360.datasets.base import FrameSource, SourceError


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

    @classmethod
    def of_module(cls, name: str, module: str, layout: str) -> SourceSpec:
        """The dataset whose module (imported by name, on first use) defines
        `open_source(root, check)` and `is_root(root)`."""

        def open_(root: Path, check: bool) -> FrameSource:
            return import_module(module).open_source(root, check)

        def detect(root: Path) -> bool:
            return bool(import_module(module).is_root(root))

        return cls(name, open_, detect, layout)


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


# The built-in datasets, one line each.
register_source(SourceSpec.of_module("kitti360", "mf360.datasets.kitti360.source", "KITTI-360 (data_3d_raw/2013_05_28_drive_XXXX_sync/...)"))  # fmt: skip
register_source(SourceSpec.of_module("semantickitti", "mf360.datasets.semantickitti.source", "SemanticKITTI (sequences/NN/velodyne/...)"))  # fmt: skip


def detect_dataset(root: str | Path) -> str:
    """The name of the registered dataset whose layout `root` holds (`kitti360`, `semantickitti`, ...).

    KITTI-360: `data_3d_raw/` or `data_2d_raw/` holding `2013_05_28_drive_XXXX_sync` folders.
    SemanticKITTI: `sequences/NN/velodyne/`. Other sources bring their own test (`SourceSpec.detect`).

    Raises:
        SourceError: `root` is missing, matches no layout, or several (then the caller must say
            which, e.g. `--dataset`).
    """
    root = Path(root)
    if not root.is_dir():
        raise SourceError(f"{root}: dataset root not found")
    found = [spec for spec in SOURCES.values() if spec.detect(root)]
    if len(found) == 1:
        return found[0].name
    names = [spec.name for spec in found]
    if found:
        raise SourceError(
            f"{root}: holds the layouts of {' and '.join(names)}; say which one to read "
            f"(--dataset {'|'.join(names)})"
        )
    raise SourceError(
        f"{root}: not a known dataset layout: expected "
        + " or ".join(spec.layout for spec in SOURCES.values())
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
        dataset = detect_dataset(root)
    if dataset not in SOURCES:
        raise SourceError(f"unknown dataset {dataset!r}; known: auto, {', '.join(SOURCES)}")
    return SOURCES[dataset].open(root, check)


__all__ = [
    "SOURCES",
    "SourceSpec",
    "detect_dataset",
    "open_source",
    "register_source",
    "unregister_source",
]
