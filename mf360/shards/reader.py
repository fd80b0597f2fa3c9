"""The one shard reader: one split of converted shards, read through the manifest's digests.

`SplitReader` opens a split (its manifest, the footers of its shards checked against the manifest,
its row groups numbered by sample id), reads any set of columns of chosen rows (the LiDAR
channels, the camera, `label`, `index`: a label is just another column), and keeps one bounded
cache of decoded row groups. `deal` is the one rule that splits an ordered list over DDP ranks
(and DataLoader workers). The streaming loader (`mf360.shards.dataset.ShardDataset`), the
map-style view (`mf360.shards.view.FrameView`), the fine-tuning batches
(`mf360.finetune.data`) and the pictures (`mf360.viz.frames`) are thin layers over it, so they
yield the same keys and the same bytes for the same shards.

Sample ids number the rows of a split 0 .. N-1 in manifest shard order (shards in manifest
order, row groups and rows in file order); every layer addresses rows by them.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from mf360.shards.fs import PARALLEL_DOWNLOADS, localize
from mf360.shards.manifest import (
    Manifest,
    ManifestError,
    as_manifest,
    check_complete,
    load_manifest,
    shard_paths,
)
from mf360.shards.record import CAMERA_COLUMNS, TensorSpec, column_to_numpy, read_specs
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
        shard: index into `SplitReader.paths`.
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


def deal(sizes: np.ndarray, order: Sequence[int] | np.ndarray, parts: int) -> list[list[int]]:
    """The one DDP split: items taken in `order`, each to the part with the fewest rows so far
    (ties: the lowest part).

    The streaming loader deals the row groups of an epoch to the streams of every rank and worker
    (sizes: their rows); the fine-tuning batches deal batches, or frames, of one size to the
    ranks, which makes the rule round-robin (the i-th item to part i % parts).

    Args:
        sizes: (G,) rows per item, > 0.
        order: the items (indices into `sizes`) in the order they are dealt.
        parts: number of parts S (ranks x workers).

    Returns:
        S lists of items, each in dealing order.
    """
    order = np.asarray(order, dtype=np.int64)
    sizes = np.asarray(sizes, dtype=np.int64)
    if order.size and (sizes[order] == sizes[order[0]]).all():
        return [order[p::parts].tolist() for p in range(parts)]  # one size: round-robin
    load = np.zeros(parts, dtype=np.int64)
    out: list[list[int]] = [[] for _ in range(parts)]
    for item in order.tolist():
        part = int(np.argmin(load))
        out[part].append(item)
        load[part] += sizes[item]
    return out


Columns = dict[str, np.ndarray]


@dataclass(frozen=True)
class _Cached:
    """Decoded rows of one row group: `rows` (sorted rows within the group), each column's values
    at them (the whole group after `read_group`, the rows asked so far after `read_rows`)."""

    rows: np.ndarray
    columns: Columns
    nbytes: int


class SplitReader:
    """One split of converted shards: any columns of any rows, read through the manifest's digests.

    Opening checks every shard's size, footer digest, schema and row count against the manifest
    (`scan_row_groups`; no data read). `read_group` decodes one row group after checking its
    digest (`VerifiedShard.read_frames`); `read_rows` gathers chosen rows of chosen columns from
    the row groups that hold them. One cache of `cache_bytes` keeps decoded row groups: whole
    after `read_group` (reading the frames of a row group in turn decodes it once), only the rows
    asked for after `read_rows` (a sparse subset of frames costs its own memory, not its row
    groups'); least recently used out first, the newest entry stays even when larger. Shards stay
    mapped between reads, at most `open_shards` at once (None: until `release` or `close`).

    Args:
        root: dataset folder (manifest.json + shards), or a dataset URL (`mf360.shards.fs`).
        split: a split of the manifest.
        manifest: the parsed manifest, if already read.
        allow_incomplete: read the shards of an interrupted conversion (off: DataError).
        verify: check the digests (off only to measure their cost: tools/bench_loader.py).
        page_checksums: also verify the Parquet page CRC-32s (`mf360.shards.verified_shard`).
        remote: for a dataset URL, "stage" or "stream" (`mf360.shards.fs.localize`).
        cache_bytes: decoded rows kept in memory (0: only those of the last row group read).
        open_shards: shards kept mapped at once (None: no bound).

    Raises:
        DataError: incomplete conversion, missing, damaged or foreign shard (names the file and
            the fix), no model-input channel.
        ManifestError: no or unreadable manifest, no such split.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        *,
        manifest: Manifest | dict[str, Any] | None = None,
        allow_incomplete: bool = False,
        verify: bool = True,
        page_checksums: bool | None = None,
        remote: str | None = None,
        cache_bytes: int = 0,
        open_shards: int | None = 1,
    ) -> None:
        if open_shards is not None and open_shards < 1:
            raise ValueError(f"open_shards must be >= 1 or None, got {open_shards}")
        self.root = localize(root, (split,), remote)
        self.manifest = open_manifest(self.root, manifest, allow_incomplete)
        self.split = split
        self.verify = verify
        self.page_checksums = page_checksums
        self.specs = self.manifest.specs
        self.layout = BatchLayout.of(self.manifest)
        self.paths, self.row_groups = scan_row_groups(self.root, self.manifest, split, verify)
        self.cache_bytes = int(cache_bytes)
        self.open_shards = open_shards
        self._entries = self.manifest.entries(split)
        self._hint = fix_hint(self.root, self.manifest)
        self._first_ids = np.array([g.first_id for g in self.row_groups], dtype=np.int64)
        self._rows = sum(g.rows for g in self.row_groups)
        self._open: dict[int, VerifiedShard] = {}  # least recently used first
        self._cache: OrderedDict[tuple[Any, ...], _Cached] = OrderedDict()  # least recent first
        self._cached_bytes = 0

    def __len__(self) -> int:
        """Rows in the split."""
        return self._rows

    def locate(self, ids: Sequence[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row group, row within it) of each sample id: two (N,) int64 arrays."""
        ids = np.asarray(ids, dtype=np.int64)
        groups = np.searchsorted(self._first_ids, ids, side="right") - 1
        return groups, ids - self._first_ids[groups]

    # -- shards ------------------------------------------------------------------------------

    def shard(self, shard: int) -> VerifiedShard:
        """Shard `shard` (index into `paths`) mapped, its size and footer checked; the reader
        keeps it open for the next reads and closes it."""
        opened = self._open.pop(shard, None)
        if opened is None:
            try:
                opened = VerifiedShard(
                    self.paths[shard],
                    self._entries[shard],
                    self._hint,
                    self.verify,
                    self.page_checksums,
                )
            except IntegrityError as err:
                raise DataError(str(err)) from None
        self._open[shard] = opened
        while self.open_shards is not None and len(self._open) > self.open_shards:
            self._open.pop(next(iter(self._open))).close()
        return opened

    def release(self, shard: int) -> None:
        """Unmap shard `shard` if it is open (reading it again reopens it)."""
        opened = self._open.pop(shard, None)
        if opened is not None:
            opened.close()

    def close(self) -> None:
        """Unmap every open shard and empty the cache (reading again reopens)."""
        self._cache.clear()
        self._cached_bytes = 0
        while self._open:
            self._open.pop(next(iter(self._open))).close()

    # -- reading -----------------------------------------------------------------------------

    def read_group(
        self,
        g: int,
        tensors: Sequence[str],
        keys: Sequence[str] = KEY_COLUMNS,
        *,
        use_threads: bool = False,
        cache: bool = True,
    ) -> Columns:
        """Row group `g` (index into `row_groups`) after its digest check.

        Args:
            g: the row group.
            tensors: tensor columns to decode (from the data pages where the layout allows).
            keys: scalar columns (e.g. sequence, frame, timestamp_ns, scan_file).
            use_threads: let Arrow decompress with its thread pool.
            cache: keep the result in the cache (off for a stream that reads it once).

        Returns:
            Each tensor column as a (rows, *shape) array of its stored dtype, each key column as a
            (rows,) array (strings as Python str objects). Do not write into them: they may be
            cached.
        """
        key = (g, tuple(tensors), tuple(keys))
        every = np.arange(self.row_groups[g].rows)
        hit = self._lookup(key, every)
        if hit is not None:
            return hit.columns
        columns = self._decode(g, tensors, keys, use_threads)
        if cache:
            self._remember(key, every, columns)
        return columns

    def _decode(
        self, g: int, tensors: Sequence[str], keys: Sequence[str], use_threads: bool = False
    ) -> Columns:
        group = self.row_groups[g]
        specs = {name: self.specs[name] for name in tensors}
        try:
            table, columns = self.shard(group.shard).read_frames(
                group.index, specs, keys, use_threads=use_threads
            )
        except IntegrityError as err:
            raise DataError(str(err)) from None
        for name in keys:
            columns[name] = table.column(name).to_numpy()
        return columns

    def peek_group(self, g: int, columns: Sequence[str]) -> Columns:
        """Row group `g` of `columns` as `read_group` gives them, without the row group's digest
        check (the footer is checked): counting labels or listing keys then reads only those
        columns' pages, not the whole split. What is trained or scored on is read checked.

        Raises:
            DataError: the pages cannot be decoded (names the file).
        """
        group = self.row_groups[g]
        opened = self.shard(group.shard)
        try:
            table = opened.read_row_group(group.index, list(columns), check_digest=False)
        except (IntegrityError, OSError, pa.ArrowException) as err:
            raise DataError(f"{self.paths[group.shard]}: {err}") from None
        return {
            name: column_to_numpy(table.column(name), self.specs[name])
            if name in self.specs
            else table.column(name).to_numpy()
            for name in columns
        }

    def read_rows(
        self,
        ids: Sequence[int] | np.ndarray,
        tensors: Sequence[str],
        keys: Sequence[str] = (),
        *,
        checked: bool = True,
    ) -> Columns:
        """Rows `ids` (sample ids; any order, repeats allowed) of the `tensors` and `keys` columns.

        Each row group involved is read once, in file order, unless the cache holds the rows asked
        of it (checked as `read_group`; with `checked` off as `peek_group`, not cached).

        Returns:
            Each column as a (len(ids), ...) array, rows in the order of `ids`.

        Raises:
            IndexError: an id outside 0 .. len - 1.
        """
        ids = np.asarray(ids, dtype=np.int64)
        if ids.size and not (0 <= int(ids.min()) and int(ids.max()) < self._rows):
            raise IndexError(
                f"{self.root}: split {self.split!r} has {self._rows} rows, asked for {ids.tolist()}"
            )
        groups, rows = self.locate(ids)
        out: Columns = {
            name: np.empty((len(ids), *self.specs[name].shape), dtype=self.specs[name].dtype)
            for name in tensors
        }
        for g in np.unique(groups).tolist():
            at = np.flatnonzero(groups == g)
            want = rows[at]
            if checked:
                entry = self._rows_of(g, want, tensors, keys)
                columns, where = entry.columns, np.searchsorted(entry.rows, want)
            else:
                columns, where = self.peek_group(g, (*tensors, *keys)), want
            for name in (*tensors, *keys):
                column = columns[name]
                if name not in out:
                    out[name] = np.empty((len(ids), *column.shape[1:]), dtype=column.dtype)
                out[name][at] = column[where]
        return out

    def _rows_of(
        self, g: int, want: np.ndarray, tensors: Sequence[str], keys: Sequence[str]
    ) -> _Cached:
        """The cache entry of row group `g` holding rows `want`, decoded and added if missing."""
        key = (g, tuple(tensors), tuple(keys))
        hit = self._lookup(key, want)
        if hit is not None:
            return hit
        columns = self._decode(g, tensors, keys)
        old = self._cache.get(key)
        kept = np.union1d(want, old.rows) if old is not None else np.unique(want)
        return self._remember(key, kept, {name: c[kept] for name, c in columns.items()})

    def _lookup(self, key: tuple[Any, ...], rows: np.ndarray) -> _Cached | None:
        entry = self._cache.get(key)
        if entry is None or not np.isin(rows, entry.rows).all():
            return None
        self._cache.move_to_end(key)
        return entry

    def _remember(self, key: tuple[Any, ...], rows: np.ndarray, columns: Columns) -> _Cached:
        old = self._cache.pop(key, None)
        if old is not None:
            self._cached_bytes -= old.nbytes
        entry = _Cached(rows, columns, sum(a.nbytes for a in columns.values()))
        self._cache[key] = entry
        self._cached_bytes += entry.nbytes
        while self._cached_bytes > self.cache_bytes and len(self._cache) > 1:
            _, dropped = self._cache.popitem(last=False)
            self._cached_bytes -= dropped.nbytes
        return entry

    def __getstate__(self) -> dict[str, Any]:
        # DataLoader workers get a copy without maps or cache; each opens its own.
        state = self.__dict__.copy()
        state["_open"] = {}
        state["_cache"] = OrderedDict()
        state["_cached_bytes"] = 0
        return state

    def __enter__(self) -> SplitReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
