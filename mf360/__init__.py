"""mf360: KITTI-360 LiDAR panoramas and fish-eye crops as Parquet shards, and the MaskedFusion360 model.

The public API (docs/api.md) is imported on first use, so ``import mf360`` and ``python -m mf360
--help`` stay fast and load no torch: ``open_dataset``, ``load_model``, ``project_scan``,
``reconstruct`` (in `mf360.api`).
"""

from typing import Any

__version__ = "0.1.0"

_API = ("open_dataset", "load_model", "project_scan", "reconstruct")

__all__ = ["__version__", *_API]


def __getattr__(name: str) -> Any:
    if name in _API:
        from importlib import import_module

        return getattr(import_module("mf360.api"), name)
    raise AttributeError(f"module 'mf360' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_API])
