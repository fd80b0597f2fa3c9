"""Writing one Parquet shard atomically, row group by row group (bounded memory)."""

from __future__ import annotations

import os
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mf360.shards.record import (
    DEFAULT_TENSOR_ENCODING,
    FrameRecord,
    TensorSpec,
    leaf_path,
    schema,
    to_table,
)
from mf360.shards.verified_shard import describe_shard

# Chosen by tools/bench_shards.py (docs/benchmarks.md): zstd level 3 keeps most of the gain of higher
# levels at a fraction of the write time; tensors skip dictionary encoding and min/max statistics,
# which only cost space and decode time for millions of distinct values. A 1-byte leaf of the array
# encoding is stored BYTE_STREAM_SPLIT: Parquet widens it to INT32, and split into byte streams the
# value bytes stay one contiguous run (what `mf360.shards.pages` copies) and the three zero
# streams compress to nothing.
COMPRESSION = "zstd"
COMPRESSION_LEVEL = 3
# Every writer option whose default shapes the bytes is pinned, so a new pyarrow cannot change the
# shards (same inputs, same bytes) or push them off the loader's fast path: pyarrow 27 switched the
# default data pages to v2, which `mf360.shards.pages` decodes too, but the golden digests and
# every shard written so far are v1.
PINNED_WRITER_OPTIONS: dict[str, Any] = {
    "version": "2.6",  # the file format (logical types); not the data page version
    "data_page_version": "1.0",
    "data_page_size": 1 << 20,
    "write_batch_size": 1024,
    "dictionary_pagesize_limit": 1 << 20,
    "use_compliant_nested_type": True,
    "store_schema": True,
    "write_page_index": False,
}


@dataclass(frozen=True)
class ShardInfo:
    """A finished shard as the manifest records it."""

    file: str  # relative to the dataset folder
    rows: int
    row_groups: int
    bytes: int
    sha256: str
    digests: dict[str, Any]  # per-row-group and footer digests (mf360.shards.verified_shard)

    def to_json(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "rows": self.rows,
            "row_groups": self.row_groups,
            "bytes": self.bytes,
            "sha256": self.sha256,
            "digests": self.digests,
        }


class ShardWriter:
    """Append rows to `path` in row groups of `row_group_size`; the file appears only on `close()`.

    Until then it lives under a temporary name beside `path`, so a reader (or a resumed job) never
    sees a partial shard; `abort()` removes it, and so does a failing `close()`. A full row group
    is encoded, compressed and written by a background thread (pyarrow releases the GIL while it
    compresses), so the caller goes on receiving rows meanwhile; at most one row group is in that
    thread while the next one fills, and row groups are written in the order they were added.
    `cameras`: the camera names the schema metadata records (when `specs` has camera columns).
    `encoding`: how tensor columns are stored (`mf360.shards.record.TENSOR_ENCODINGS`).
    Pages carry CRC-32 checksums that readers verify.
    """

    def __init__(
        self,
        path: Path,
        specs: dict[str, TensorSpec],
        row_group_size: int,
        metadata: dict[str, Any] | None = None,
        compression_level: int = COMPRESSION_LEVEL,
        cameras: tuple[str, ...] | list[str] = (),
        encoding: str = DEFAULT_TENSOR_ENCODING,
    ) -> None:
        self.path = path
        self.specs = specs
        self.row_group_size = row_group_size
        self.schema = schema(specs, metadata, cameras, encoding)
        self.rows = 0
        self.row_groups = 0
        self._pending: list[FrameRecord] = []
        self._in_flight: Future[None] | None = None
        path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = path.with_name(f".{path.name}.partial")
        self._writer = pq.ParquetWriter(
            self._tmp,
            self.schema,
            compression=COMPRESSION,
            compression_level=compression_level,
            use_dictionary=[f.name for f in self.schema if f.name not in specs],
            write_statistics=[f.name for f in self.schema if f.name not in specs],
            write_page_checksum=True,
            **PINNED_WRITER_OPTIONS,
            column_encoding={
                leaf_path(name, spec, encoding): "BYTE_STREAM_SPLIT"
                for name, spec in specs.items()
                if encoding == "array" and np.dtype(spec.dtype).itemsize == 1
            }
            or None,
        )
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="shard-writer")

    @property
    def num_rows(self) -> int:
        """Rows added so far, flushed or not."""
        return self.rows + len(self._pending)

    def add(self, record: FrameRecord) -> None:
        self._pending.append(record)
        if len(self._pending) >= self.row_group_size:
            self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        self._wait()  # the previous row group first: order, and memory bounded to two groups
        records, self._pending = self._pending, []
        self._in_flight = self._thread.submit(self._write, records)
        self.rows += len(records)
        self.row_groups += 1

    def _write(self, records: list[FrameRecord]) -> None:
        table: pa.Table = to_table(records, self.specs, self.schema)
        self._writer.write_table(table, row_group_size=len(records))

    def _wait(self) -> None:
        """Finish the row group in flight; re-raises its error here."""
        if self._in_flight is not None:
            future, self._in_flight = self._in_flight, None
            future.result()

    def close(self, relative_to: Path) -> ShardInfo:
        """Finish the file, fsync it, rename it into place, and describe it (digests of the bytes on disk)."""
        try:
            self._flush()
            self._wait()
            self._thread.shutdown()
            self._writer.close()
            with open(self._tmp, "rb") as fh:
                os.fsync(fh.fileno())
            described = describe_shard(self._tmp)
            os.replace(self._tmp, self.path)
        except BaseException:
            self._thread.shutdown(wait=True, cancel_futures=True)
            self._tmp.unlink(missing_ok=True)  # disk full, Ctrl-C: never leave a partial file
            raise
        return ShardInfo(
            self.path.relative_to(relative_to).as_posix(),
            self.rows,
            self.row_groups,
            described["bytes"],
            described["sha256"],
            described["digests"],
        )

    def abort(self) -> None:
        try:
            try:
                self._wait()
            except Exception:
                pass  # the shard is discarded anyway; the caller is handling the first error
            self._thread.shutdown()
            self._writer.close()
        except OSError:
            pass  # e.g. disk full while flushing the footer: the file goes anyway
        finally:
            self._tmp.unlink(missing_ok=True)
