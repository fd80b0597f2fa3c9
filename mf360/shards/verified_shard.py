"""Verified shard reading: every byte a reader uses is checked against the manifest first.

A shard's manifest entry records, besides its size and whole-file `sha256`, a `digests` block:

```
"digests": {"algorithm": "xxh3_128",
            "row_group_ends": [e0, e1, ...],   # byte offset where row group g ends
            "row_groups": ["..", ...],          # digest of bytes [e(g-1), e(g)) (e(-1) = 0)
            "footer": ".."}                     # digest of bytes [e(last), size): Parquet footer
```

The ranges tile the file, so the row-group digests plus the footer digest cover every byte. A
reader checks the size and the footer digest when it opens a shard (before Parquet parses the
footer) and a row group's digest just before decoding it. The digests live in the manifest, not in
the shard, so a shard swapped in from another conversion fails as surely as a damaged one. xxh3-128
runs at memory speed (sha256 would cost ~9 % of the loader's time on one core). Parquet page
checksums (CRC-32, written by `ShardWriter`) protect readers that do not know the manifest (pyarrow,
DuckDB); mf360 verifies them in `inspect --verify`, where a manifest has no digests, and when asked
(`page_checksums=True`): on top of the digests they cost the loader more than they add
(docs/benchmarks.md).

The shard is memory-mapped; after each row group its pages are dropped from the process
(`MADV_DONTNEED`, the page cache keeps them) and the map is closed with the shard, so the
loader's resident memory does not grow with the number of shards read.

A shard given by URL (`s3://...`; `mf360.shards.fs`) is read by byte ranges instead: an anonymous
map of the shard's size (no memory until written) receives the footer when the shard opens and
each row group's bytes just before their digest is checked, and gives them back after the row
group as for a local file. Everything downstream reads the map as it reads a local shard's.
"""

from __future__ import annotations

import hashlib
import itertools
import mmap
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import xxhash

from mf360.shards.fs import RemoteError, filesystem, is_url, shard_base
from mf360.shards.pages import decode_tensor_chunk
from mf360.shards.record import (
    SchemaVersionError,
    TensorSpec,
    check_schema_version,
    column_to_numpy,
)

DIGEST_ALGORITHM = "xxh3_128"
_CHUNK_BYTES = 1 << 22
_PAGE = mmap.PAGESIZE


class IntegrityError(ValueError):
    """A shard's bytes are not the ones its manifest recorded; the message names the file and the fix."""


def _digest(data: Any) -> str:
    return xxhash.xxh3_128(data).hexdigest()


def row_group_ends(metadata: pq.FileMetaData) -> list[int]:
    """Byte offset where each row group's column chunks end (increasing)."""
    ends = []
    for g in range(metadata.num_row_groups):
        group = metadata.row_group(g)
        end = 0
        for c in range(group.num_columns):
            col = group.column(c)
            start = col.dictionary_page_offset if col.has_dictionary_page else col.data_page_offset
            end = max(end, int(start) + int(col.total_compressed_size))
        ends.append(end)
    return ends


def describe_shard(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Size, whole-file sha256 and the `digests` block of a finished shard (one pass over the file)."""
    path = Path(path)
    size = path.stat().st_size
    ends = row_group_ends(pq.read_metadata(path))
    bounds = [0, *ends, size]
    if any(b < a for a, b in itertools.pairwise(bounds)):
        raise IntegrityError(f"{path}: row groups are not laid out in file order")
    sha = hashlib.sha256()
    parts = []
    with open(path, "rb") as fh:
        for lo, hi in itertools.pairwise(bounds):
            part, remaining = xxhash.xxh3_128(), hi - lo
            while remaining:
                block = fh.read(min(_CHUNK_BYTES, remaining))
                if not block:
                    raise IntegrityError(f"{path}: the file shrank while it was read")
                sha.update(block)
                part.update(block)
                remaining -= len(block)
            parts.append(part.hexdigest())
    return {
        "bytes": size,
        "sha256": sha.hexdigest(),
        "digests": {
            "algorithm": DIGEST_ALGORITHM,
            "row_group_ends": ends,
            "row_groups": parts[:-1],
            "footer": parts[-1],
        },
    }


def fix_hint(root: str | os.PathLike[str] | None, manifest: dict[str, Any] | None) -> str:
    """What to do about a damaged or foreign shard: re-run the conversion that made the folder."""
    if root is not None:
        root = shard_base(root)  # a streamed cache folder: its URL
    source = (manifest or {}).get("source_root", "KITTI360_ROOT")
    if (manifest or {}).get("merged_from"):
        return (
            f"re-run the `mf360 convert` command of the part that held it (it keeps intact shards and "
            f"rewrites damaged ones), then `mf360 merge ... --out {root}` again"
        )
    return (
        f"re-run the same `mf360 convert {source} --out {root} ...` command: it keeps the intact shards "
        "and rewrites only damaged ones"
    )


class VerifiedShard:
    """One shard opened for verified reading (size and footer checked on open).

    Args:
        path: the shard file.
        entry: its manifest entry (`bytes`, `sha256`, `digests`).
        hint: what to do on a mismatch (see `fix_hint`), appended to every error.
        verify: False skips every check (benchmarks only).
        page_checksums: also verify the Parquet page CRC-32s. None: only where the manifest has
            no digests (the digests already cover every byte the CRCs cover, and more).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        entry: dict[str, Any],
        hint: str,
        verify: bool = True,
        page_checksums: bool | None = None,
    ) -> None:
        self.path: str | Path = os.fspath(path) if is_url(path) else Path(path)
        self.entry = entry
        self.hint = hint
        self.verify = verify
        self.file: pq.ParquetFile | None = None
        self._check_crc = False  # set by _open
        self._leaf_index: dict[str, tuple[int, int, int]] | None = None
        self._buffer: pa.Buffer | None = None
        self._map: mmap.mmap | None = None
        self._remote: pa.NativeFile | None = None  # a shard read by byte ranges
        if isinstance(self.path, str):
            size = self._open_remote()
        else:
            size = self._open_local()
        if verify and size != entry.get("bytes"):
            self.close()
            raise self._error(f"{size} bytes, the manifest says {entry.get('bytes')}")
        if self._map is None:
            self.close()
            raise self._error("the file is empty")
        try:
            if self._remote is not None:
                # The footer (its digest is checked next); without digests, the whole file.
                ends = (entry.get("digests") or {}).get("row_group_ends")
                self._fetch(int(ends[-1]) if ends and verify else 0, size)
            self._open(entry, verify, page_checksums)
        except BaseException:
            self.close()
            raise

    def _open_local(self) -> int:
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except FileNotFoundError:
            raise IntegrityError(
                f"{self.path}: shard listed in the manifest is missing; {self.hint}"
            ) from None
        except OSError as err:
            raise IntegrityError(f"{self.path}: cannot open the shard: {err.strerror}") from None
        try:
            size = os.fstat(fd).st_size
            self._map = mmap.mmap(fd, 0, access=mmap.ACCESS_READ) if size else None
        finally:
            os.close(fd)
        return size

    def _open_remote(self) -> int:
        try:
            fs, path = filesystem(str(self.path))
            self._remote = fs.open_input_file(path)
            size = self._remote.size()
        except FileNotFoundError:
            raise IntegrityError(
                f"{self.path}: shard listed in the manifest is missing; {self.hint}"
            ) from None
        except (OSError, pa.ArrowException) as err:
            if isinstance(err, RemoteError):
                raise IntegrityError(str(err)) from None
            raise IntegrityError(f"{self.path}: cannot open the shard: {err}") from None
        self._map = mmap.mmap(-1, size) if size else None  # anonymous: pages appear when written
        return size

    def _fetch(self, start: int, stop: int) -> None:
        """Copy bytes [start, stop) of a remote shard into its map (one range request)."""
        if self._remote is None or stop <= start:
            return
        try:
            data = self._remote.read_at(stop - start, start)
        except (OSError, pa.ArrowException) as err:
            raise IntegrityError(f"{self.path}: cannot read bytes {start}-{stop}: {err}") from None
        if len(data) != stop - start:
            raise self._error(f"bytes {start}-{stop} came back as {len(data)}")
        self._map[start:stop] = data

    def _open(self, entry: dict[str, Any], verify: bool, page_checksums: bool | None) -> None:
        digests = entry.get("digests")
        if verify and digests is None:
            # A manifest from before per-row-group digests: check the whole file once.
            if hashlib.sha256(self._map).hexdigest() != entry.get("sha256"):
                raise self._error("content differs from the manifest's sha256")
        elif verify:
            try:
                algorithm, ends, footer = (
                    digests["algorithm"],
                    digests["row_group_ends"],
                    digests["footer"],
                )
                footer_start = int(ends[-1]) if ends else 0
            except (KeyError, TypeError, IndexError, ValueError):
                raise self._error("its manifest entry holds malformed digests") from None
            if algorithm != DIGEST_ALGORITHM:
                raise self._error(f"unknown digest algorithm {algorithm!r}")
            if _digest(memoryview(self._map)[footer_start:]) != footer:
                raise self._error("Parquet footer differs from the one the manifest recorded")
        if page_checksums is None:
            page_checksums = digests is None
        self._check_crc = verify and page_checksums
        try:
            self._buffer = pa.py_buffer(self._map)
            self.file = pq.ParquetFile(
                pa.BufferReader(self._buffer),
                page_checksum_verification=verify and page_checksums,
            )
        except (OSError, pa.ArrowException) as err:
            raise self._error(f"unreadable Parquet: {err}") from None
        try:
            check_schema_version(self.file.schema_arrow, self.path)
        except SchemaVersionError as err:
            raise IntegrityError(str(err)) from None

    def _error(self, what: str) -> IntegrityError:
        return IntegrityError(
            f"{self.path}: {what}: the shard is damaged or comes from another conversion; {self.hint}"
        )

    @property
    def num_row_groups(self) -> int:
        return self.file.metadata.num_row_groups

    def read_row_group(
        self,
        index: int,
        columns: list[str] | None = None,
        use_threads: bool = False,
        check_digest: bool = True,
    ) -> pa.Table:
        """Decode row group `index` after checking its digest; its pages leave the process after.

        With `check_digest` off only the footer (checked on open) vouches for the pages read,
        so a few columns cost only their pages (`SplitReader.peek_group`)."""
        start, stop = self._check_group(index, check_digest)
        table = self._arrow_group(index, columns, use_threads)
        self._release(start, stop)
        return table

    def read_frames(
        self,
        index: int,
        tensors: Mapping[str, TensorSpec],
        columns: Sequence[str] = (),
        use_threads: bool = False,
    ) -> tuple[pa.Table, dict[str, np.ndarray]]:
        """Row group `index` after its digest check: the `columns` as an Arrow table and the
        `tensors` as (rows, *shape) arrays, decoded from the data pages (`mf360.shards.pages`)
        where the layout allows (both encodings as mf360 writes them), else by Arrow."""
        start, stop = self._check_group(index)
        meta = self.file.metadata
        rows = meta.row_group(index).num_rows
        out: dict[str, np.ndarray] = {}
        with memoryview(self._map) as data:
            for name, spec in tensors.items():
                leaf = self._leaves().get(name)
                if leaf is not None:
                    column, max_rep, max_def = leaf
                    try:
                        value = decode_tensor_chunk(
                            data,
                            meta.row_group(index).column(column),
                            max_rep,
                            max_def,
                            spec,
                            rows,
                            self._check_crc,
                        )
                    except (ValueError, OSError, pa.ArrowException) as err:  # CRC, zstd
                        raise self._error(f"row group {index} unreadable: {err}") from None
                    if value is not None:
                        out[name] = value
        rest = [n for n in tensors if n not in out]
        table = self._arrow_group(index, [*columns, *rest], use_threads)
        for name in rest:
            out[name] = column_to_numpy(table.column(name), tensors[name])
        self._release(start, stop)
        return table.select(list(columns)), out

    def _leaves(self) -> dict[str, tuple[int, int, int]]:
        """Top-level column -> (leaf column index, max repetition, max definition level), for
        the columns that have one leaf (every tensor column)."""
        if self._leaf_index is None:
            by_top: dict[str, list[tuple[int, int, int]]] = {}
            parquet_schema = self.file.schema
            for i in range(len(parquet_schema)):
                leaf = parquet_schema.column(i)
                by_top.setdefault(leaf.path.split(".")[0], []).append(
                    (i, leaf.max_repetition_level, leaf.max_definition_level)
                )
            self._leaf_index = {k: v[0] for k, v in by_top.items() if len(v) == 1}
        return self._leaf_index

    def _check_group(self, index: int, check_digest: bool = True) -> tuple[int, int]:
        """Check row group `index` against the manifest's digest (a remote shard's bytes fetched
        first); its byte range."""
        digests = self.entry.get("digests")
        ends = digests["row_group_ends"] if digests else None
        start = (ends[index - 1] if index else 0) if ends else 0
        stop = ends[index] if ends else 0
        if self.verify and ends is not None and index < len(ends):
            self._fetch(start, stop)
        if self.verify and check_digest and digests is not None:
            if index >= len(ends):
                raise self._error(f"row group {index} is not in the manifest")
            try:
                want = digests["row_groups"][index]
            except (KeyError, TypeError, IndexError):
                raise self._error("its manifest entry holds malformed digests") from None
            if _digest(memoryview(self._map)[start:stop]) != want:
                raise self._error(f"row group {index} differs from the manifest's digest")
        return start, stop

    def _arrow_group(self, index: int, columns: list[str] | None, use_threads: bool) -> pa.Table:
        try:
            return self.file.read_row_group(index, columns=columns, use_threads=use_threads)
        except (OSError, pa.ArrowException) as err:
            raise self._error(f"row group {index} unreadable: {err}") from None

    def _release(self, start: int, stop: int) -> None:
        # Decoded columns are new buffers (zstd), so the mapped pages are not needed any more;
        # dropping them keeps resident memory bounded (they stay in the page cache).
        if stop > start and hasattr(self._map, "madvise") and hasattr(mmap, "MADV_DONTNEED"):
            if self._remote is None:
                first = start // _PAGE * _PAGE
                self._map.madvise(mmap.MADV_DONTNEED, first, stop - first)
            elif self.verify:  # fetched again before each use; without checks, never again
                # Only whole pages: dropped anonymous pages read back as zeros (the footer's).
                first, last = -(-start // _PAGE) * _PAGE, stop // _PAGE * _PAGE
                if last > first:
                    self._map.madvise(mmap.MADV_DONTNEED, first, last - first)

    def close(self) -> None:
        """Unmap the shard (idempotent)."""
        self.file = None
        self._buffer = None
        if self._remote is not None:
            self._remote.close()
            self._remote = None
        if self._map is not None:
            try:
                self._map.close()
            except BufferError:
                pass  # an Arrow buffer still points into it; the map goes with that buffer
            self._map = None

    def __enter__(self) -> VerifiedShard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def verify_shard_bytes(path: str | os.PathLike[str], entry: dict[str, Any], hint: str) -> None:
    """`mf360 inspect --verify`: every byte of a shard against its manifest entry, and every page decoded.

    Raises:
        IntegrityError: the first mismatch found.
    """
    if is_url(path):  # streamed: the digests tile the object, so reading every group checks all
        with VerifiedShard(path, entry, hint, page_checksums=True) as shard:
            for g in range(shard.num_row_groups):
                shard.read_row_group(g)
        return
    path = Path(path)
    if not path.is_file():
        raise IntegrityError(f"{path}: shard listed in the manifest is missing; {hint}")
    described = describe_shard(path) if _parses(path) else None
    if described is None or described["sha256"] != entry.get("sha256"):
        raise IntegrityError(
            f"{path}: content differs from the manifest's sha256: the shard is damaged or comes from "
            f"another conversion; {hint}"
        )
    if entry.get("digests") is not None and described["digests"] != entry["digests"]:
        raise IntegrityError(f"{path}: the manifest's digests do not describe this file; {hint}")
    with VerifiedShard(path, entry, hint, page_checksums=True) as shard:
        for g in range(shard.num_row_groups):
            shard.read_row_group(g)


def verify_dataset(manifest: Mapping[str, Any], out_dir: Path) -> list[str]:
    """`mf360 inspect --verify`: every shard of every split through `verify_shard_bytes`.

    Returns:
        One line per damaged shard (the `IntegrityError` message), in manifest order; [] when
        every byte matches.
    """
    from mf360.shards.manifest import shard_paths

    hint = fix_hint(out_dir, dict(manifest))
    problems = []
    for split in manifest["splits"]:
        entries = manifest["splits"][split]["shards"]
        for path, entry in zip(shard_paths(out_dir, manifest, split), entries, strict=True):
            try:
                verify_shard_bytes(path, entry, hint)
            except IntegrityError as err:
                problems.append(str(err))
    return problems


def _parses(path: Path) -> bool:
    try:
        pq.read_metadata(path)
    except (OSError, pa.ArrowException):
        return False
    return True
