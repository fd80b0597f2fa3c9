"""Converted shards: writing, verified reading, streaming and random access, normalisation.

The names below are imported on first use (`import mf360.shards` loads neither torch nor pyarrow).
"""

from importlib import import_module
from typing import Any

_EXPORTS = {
    "FrameView": "mf360.shards.view",
    "ShardDataset": "mf360.shards.dataset",
    "DataError": "mf360.shards.dataset",
    "IntegrityError": "mf360.shards.integrity",
    "ManifestError": "mf360.shards.manifest",
    "read_manifest": "mf360.shards.manifest",
    "NormStats": "mf360.shards.normalize",
    "normalize_lidar": "mf360.shards.normalize",
    "denormalize_lidar": "mf360.shards.normalize",
    "normalize_camera": "mf360.shards.normalize",
    "denormalize_camera": "mf360.shards.normalize",
    "LIDAR_CHANNELS": "mf360.shards.record",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'mf360.shards' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])
