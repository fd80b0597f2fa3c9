"""What reading one split needs before any data: its manifest, the batch layout, its row groups.

Shared by the streaming loader (`mf360.shards.dataset.ShardDataset`) and the map-style view
(`mf360.shards.view.FrameView`), so both yield the same keys for the same shards.
"""

from __future__ import annotations

from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mf360.shards.fs import PARALLEL_DOWNLOADS
from mf360.shards.manifest import (
    Manifest,
    ManifestError,
    as_manifest,
    check_complete,
    load_manifest,
    shard_paths,
)
from mf360.shards.record import CAMERA_COLUMNS, TensorSpec, read_specs
from mf360.shards.verified_shard import IntegrityError, VerifiedShard, fix_hint

KEY_COLUMNS = ("sequence", "frame")


@dataclass(frozen=True)
class BatchLayout:
    """Which tensor columns of a dataset a batch (or a frame) holds, and under which keys.

    Attributes:
        lidar: the stored model-input channels (`Manifest.lidar_channels`), stacked in this order
            as one (C, H, W) float32 array under the key "lidar".
        others: every other tensor column (camera, camera_valid, label, index, ...), each under
            its own name with its stored dtype.
    """

    lidar: tuple[str, ...]
    others: tuple[str, ...]

    @classmethod
    def of(cls, manifest: Manifest) -> BatchLayout:
        if not manifest.lidar_channels:
            raise DataError(f"{manifest.path}: the shards hold no model-input channel")
        lidar = manifest.lidar_channels
        return cls(lidar, tuple(n for n in manifest.specs if n not in lidar))

    @property
    def columns(self) -> tuple[str, ...]:
        """Every tensor column to read."""
        return (*self.lidar, *self.others)

    @property
    def has_camera(self) -> bool:
        return all(c in self.others for c in CAMERA_COLUMNS)


class DataError(ValueError):
    """A split cannot be streamed as asked (missing or inconsistent shards, too few rows); names the file."""


@dataclass(frozen=True)
class RowGroup:
    """One Parquet row group of a split.

    Attributes:
        shard: index into `ShardDataset.paths`.
        index: row group number within the shard.
        rows: rows it holds.
        first_id: sample id of its first row.
    """

    shard: int
    index: int
    rows: int
    first_id: int


def scan_row_groups(
    root: str | Path, manifest: Manifest | dict[str, Any], split: str, verify: bool = True
) -> tuple[list[Path], list[RowGroup]]:
    """Shard paths of `split` and their row groups, from the Parquet footers (no data read).

    Each shard's size and footer must match its manifest entry (digests, `mf360.shards.verified_shard`),
    its schema must hold exactly the manifest's tensor columns and shapes and its row count the
    manifest's.
    """
    manifest = as_manifest(manifest)
    paths = shard_paths(root, manifest, split)
    entries = manifest.entries(split)
    specs = manifest.specs
    hint = fix_hint(root, manifest)
    groups: list[RowGroup] = []
    first_id = 0

    def footer(path: Path | str, entry: Any) -> tuple[Any, dict[str, TensorSpec]]:
        try:
            with VerifiedShard(path, entry, hint, verify) as opened:
                return opened.file.metadata, read_specs(opened.file.schema_arrow)
        except IntegrityError as err:
            raise DataError(str(err)) from None

    if any(isinstance(p, str) for p in paths):  # URLs: a round trip per footer, several at once
        with ThreadPoolExecutor(max_workers=PARALLEL_DOWNLOADS) as pool:
            footers: Iterable[Any] = list(pool.map(footer, paths, entries))
    else:
        footers = map(footer, paths, entries)
    for shard, (path, entry, (meta, file_specs)) in enumerate(
        zip(paths, entries, footers, strict=True)
    ):
        for name in {**specs, **file_specs}:
            if file_specs.get(name) != specs.get(name):
                raise DataError(
                    f"{path}: column {name} is {file_specs.get(name)}, the manifest says {specs.get(name)}"
                )
        if meta.num_rows != entry.rows:
            raise DataError(f"{path}: {meta.num_rows} rows, the manifest says {entry.rows}")
        for index in range(meta.num_row_groups):
            rows = meta.row_group(index).num_rows
            if rows:
                groups.append(RowGroup(shard, index, rows, first_id))
                first_id += rows
    return paths, groups


def open_manifest(
    root: Path, manifest: Manifest | dict[str, Any] | None, allow_incomplete: bool
) -> Manifest:
    """The manifest of `root` (read unless given), complete unless `allow_incomplete` (DataError)."""
    manifest = load_manifest(root) if manifest is None else as_manifest(manifest)
    try:
        check_complete(manifest, root, allow_incomplete)
    except ManifestError as err:
        raise DataError(str(err)) from None
    return manifest
