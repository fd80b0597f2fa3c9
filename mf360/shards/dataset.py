"""Streaming one split of converted shards as batches of tensors (a torch `IterableDataset`).

Sample ids number the rows of a split 0 .. N-1 in manifest shard order. The unit of sharding is
the Parquet row group:

- Per epoch, the split's row groups are permuted by `default_rng([seed, epoch])` (the same in every
  process) and dealt to S = world_size x max(num_workers, 1) streams, each to the stream with the
  fewest rows so far (`mf360.shards.reader.deal`, the one DDP split), so every row group is read
  by exactly one DataLoader worker of one rank.
- A stream reads its row groups in that order through a bounded shuffle buffer of `shuffle_buffer`
  rows (`default_rng([seed, epoch, stream])`) and cuts the result into batches. With `drop_last`
  every stream yields the same number of batches, the minimum over streams, so every DDP rank
  takes the same number of steps (uneven ranks hang DDP); the few rows left over change per epoch.
- A DataLoader visits its workers round-robin, so a rank's batch t comes from worker t % W. The
  order of ids is computed first (no I/O); resuming after k batches of an epoch rotates the
  workers and skips ids without reading row groups that hold only skipped rows.

The whole stream is a pure function of (seed, epoch, world_size, num_workers, batch_size,
shuffle_buffer) and the shards. The row groups are read through the one shard reader
(`mf360.shards.reader.SplitReader`: digests checked, tensor columns decoded from the Parquet data
pages into numpy without Python per-row work), copied once into a slot pool (the shuffle buffer)
and gathered once into each batch.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from mf360 import _malloc
from mf360.shards.manifest import Manifest
from mf360.shards.reader import BatchLayout, Columns, DataError, SplitReader, deal
from mf360.shards.record import TensorSpec
from mf360.shards.sampling import shuffle_buffer_order


class _SlotPool:
    """The shuffle buffer: preallocated rows for loaded samples, addressed by sample id; grows by
    doubling when full (bounded by the buffer)."""

    def __init__(
        self, specs: dict[str, TensorSpec], layout: BatchLayout, capacity: int, samples: int
    ) -> None:
        self.specs = specs
        self.layout = layout
        self.capacity = 0
        self.arrays: dict[str, np.ndarray] = {}
        self.frames = np.zeros(0, dtype=np.int64)
        self.sequences: list[str] = []
        self.free: list[int] = []
        self.slot_of_id = np.full(samples, -1, dtype=np.int64)
        self._grow(max(capacity, 1))

    def _grow(self, capacity: int) -> None:
        pano = self.specs[self.layout.lidar[0]]
        shapes = {"lidar": ((len(self.layout.lidar), *pano.shape), "float32")}
        shapes.update({n: (self.specs[n].shape, self.specs[n].dtype) for n in self.layout.others})
        for name, (shape, dtype) in shapes.items():
            new = np.empty((capacity, *shape), dtype=dtype)
            if name in self.arrays:
                new[: self.capacity] = self.arrays[name]
            self.arrays[name] = new
        self.frames = np.concatenate(
            [self.frames, np.zeros(capacity - self.capacity, dtype=np.int64)]
        )
        self.sequences.extend([""] * (capacity - self.capacity))
        # Pop from the end: lowest slots first.
        self.free = list(range(capacity - 1, self.capacity - 1, -1)) + self.free
        self.capacity = capacity

    def _take(self, count: int) -> np.ndarray:
        if count > len(self.free):
            self._grow(max(2 * self.capacity, self.capacity + count))
        slots = [self.free.pop() for _ in range(count)]
        return np.asarray(slots, dtype=np.int64)

    def put(self, ids: np.ndarray, keep: np.ndarray, columns: Columns) -> None:
        """Copy rows `keep` (bool, one per row) of a decoded row group whose rows are sample ids `ids`."""
        slots = self._take(int(keep.sum()))
        rows = slice(None) if keep.all() else np.flatnonzero(keep)
        for c, name in enumerate(self.layout.lidar):
            self.arrays["lidar"][slots, c] = columns[name][rows]
        for name in self.layout.others:
            self.arrays[name][slots] = columns[name][rows]
        self.frames[slots] = columns["frame"][rows]
        sequences = columns["sequence"]
        for slot, row in zip(slots.tolist(), np.flatnonzero(keep).tolist(), strict=True):
            self.sequences[slot] = sequences[row]
        self.slot_of_id[ids[keep]] = slots

    def batch(self, ids: np.ndarray) -> dict[str, Any]:
        """The batch of sample ids `ids` (all put before); their slots are free after."""
        slots = self.slot_of_id[ids]
        out = {
            # Fancy indexing copies: the batch owns its memory and the slots can be reused.
            name: torch.from_numpy(self.arrays[name][slots])
            for name in ("lidar", *self.layout.others)
        }
        out |= {
            "sample_id": torch.from_numpy(ids.astype(np.int64)),
            "frame": torch.from_numpy(self.frames[slots]),
            "sequence": [self.sequences[s] for s in slots.tolist()],
        }
        self.slot_of_id[ids] = -1
        self.free.extend(reversed(slots.tolist()))
        return out


class ShardDataset(IterableDataset):
    """Batches of one split, for `DataLoader(dataset, batch_size=None, num_workers=num_workers)`.

    Each item is a dict holding every tensor column of the shards (`BatchLayout`):
        lidar: (B, C, H, W) float32, the stored model-input channels in registry order
            (`self.layout.lidar`; by default range_m, intensity, height_m) in physical units
            (0 = empty).
        camera: (B, Hc, Wc, 3) uint8 RGB; camera_valid: (B, Hc, Wc) uint8, 1 where a camera saw
            the pixel (absent for shards converted without cameras).
        every other stored column under its name, e.g. label: (B, H, W) uint8, index:
            (B, H, W) int32.
        sample_id: (B,) int64 row of the split (manifest shard order).
        frame: (B,) int64 frame id; sequence: list of B sequence names.

    Normalise on the training device with `mf360.shards.normalize` (the uint8 camera stays small
    in transit).

    Args:
        root: dataset folder (manifest.json + shards).
        split: "train", "val" or "test".
        batch_size: samples per batch B.
        seed: seeds row-group order and shuffle buffer (with the epoch).
        shuffle: permute row groups and shuffle through the buffer; off: shard order.
        shuffle_buffer: rows the shuffle buffer holds (memory: about 1 MB per row at 64 x 1024).
        drop_last: only full batches, the same count for every stream (training); off: every row
            once, the last batch of a stream possibly smaller (evaluation).
        rank, world_size: this process's DDP rank and the number of ranks.
        num_workers: DataLoader workers this dataset will be iterated with (0: in-process).
        manifest: the parsed manifest, if already read.
        use_threads: let Arrow decompress with its thread pool (off: one core per stream).
        allow_incomplete: stream the shards of an interrupted conversion (off: DataError).
        verify: check every row group against the manifest's digests before decoding it (off
            only to measure its cost: tools/bench_loader.py).
        page_checksums: also verify the Parquet page CRC-32s (see `mf360.shards.verified_shard`).
        remote: for a dataset URL, "stage" (copy the split into the local cache first) or
            "stream" (read row groups by byte ranges, no local copy); None: ``$MF360_REMOTE_READ``,
            else "stage" (`mf360.shards.fs`).

    Raises:
        DataError: incomplete conversion, missing, damaged or foreign shard (names the file and
            the fix), too few rows for the layout.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        batch_size: int,
        *,
        seed: int = 0,
        shuffle: bool = True,
        shuffle_buffer: int = 64,
        drop_last: bool = True,
        rank: int = 0,
        world_size: int = 1,
        num_workers: int = 0,
        manifest: Manifest | dict[str, Any] | None = None,
        use_threads: bool = False,
        allow_incomplete: bool = False,
        verify: bool = True,
        page_checksums: bool | None = None,
        remote: str | None = None,
    ) -> None:
        super().__init__()
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in 0..{world_size - 1}")
        if shuffle_buffer < 0 or num_workers < 0:
            raise ValueError("shuffle_buffer and num_workers must be >= 0")
        # A URL: staged locally, or streamed by byte ranges (mf360/shards/fs.py). A stream opens a
        # shard at its first row group and releases it after its last (`_decode`).
        self.reader = SplitReader(
            root,
            split,
            manifest=manifest,
            allow_incomplete=allow_incomplete,
            verify=verify,
            page_checksums=page_checksums,
            remote=remote,
            open_shards=None,
        )
        self.root = self.reader.root
        self.manifest = self.reader.manifest
        self.split = split
        self.specs = self.manifest.specs
        self.layout = self.reader.layout
        self.paths, self.row_groups = self.reader.paths, self.reader.row_groups
        self.batch_size = batch_size
        self.seed = seed
        self.shuffle = shuffle
        self.shuffle_buffer = shuffle_buffer
        self.drop_last = drop_last
        self.rank = rank
        self.world_size = world_size
        self.num_workers = num_workers
        self.use_threads = use_threads
        self.epoch = 0
        self.skip_batches = 0
        self._rows = np.array([g.rows for g in self.row_groups], dtype=np.int64)
        self._group_of_id = np.repeat(np.arange(len(self.row_groups)), self._rows)
        if drop_last:
            self.batches_in_epoch(0)  # fail early with a clear message

    # -- the plan (no I/O) ------------------------------------------------------------------

    @property
    def num_samples(self) -> int:
        """Rows in the split."""
        return int(self._rows.sum())

    @property
    def streams_per_rank(self) -> int:
        return max(self.num_workers, 1)

    def set_epoch(self, epoch: int, skip_batches: int = 0) -> None:
        """Select the epoch to stream next, resuming after `skip_batches` batches of this rank."""
        if skip_batches < 0:
            raise ValueError(f"skip_batches must be >= 0, got {skip_batches}")
        self.epoch = int(epoch)
        self.skip_batches = int(skip_batches)

    def stream_groups(self, epoch: int) -> list[list[int]]:
        """Row groups (indices into `row_groups`) of every stream s = rank * W + worker, in reading order."""
        count = len(self.row_groups)
        if self.shuffle:
            order = np.random.default_rng([self.seed, epoch]).permutation(count)
        else:
            order = np.arange(count)
        return deal(self._rows, order, self.world_size * self.streams_per_rank)

    def _stream_ids(self, epoch: int, stream: int, groups: list[int]) -> np.ndarray:
        blocks = [self.row_groups[g].first_id + np.arange(self.row_groups[g].rows) for g in groups]
        if not blocks:
            return np.zeros(0, dtype=np.int64)
        if not self.shuffle:
            return np.concatenate(blocks)
        rng = np.random.default_rng([self.seed, epoch, stream])
        return shuffle_buffer_order(blocks, self.shuffle_buffer, rng)

    def batches_per_stream(self, epoch: int) -> int:
        """With `drop_last`: batches every stream yields in `epoch`."""
        groups = self.stream_groups(epoch)
        return int(min(self._rows[g].sum() for g in groups) // self.batch_size)

    def batches_in_epoch(self, epoch: int) -> int:
        """Batches this rank yields in `epoch` (with `drop_last`, the same on every rank)."""
        if not self.drop_last:
            groups = self.stream_groups(epoch)
            base = self.rank * self.streams_per_rank
            return sum(
                -(-int(self._rows[groups[s]].sum()) // self.batch_size)
                for s in range(base, base + self.streams_per_rank)
            )
        per_stream = self.batches_per_stream(epoch)
        if per_stream == 0:
            streams = self.world_size * self.streams_per_rank
            raise DataError(
                f"{self.root}: split {self.split!r} has {self.num_samples} rows in {len(self.row_groups)} row "
                f"group(s); dealt to {streams} stream(s) (world_size x workers) some stream gets fewer than "
                f"batch_size={self.batch_size} rows. Use fewer workers or ranks, a smaller batch, or "
                f"convert with smaller row groups."
            )
        return per_stream * self.streams_per_rank

    def stream_batches(self, epoch: int, stream: int) -> tuple[list[int], list[np.ndarray]]:
        """Row groups and batches (arrays of sample ids) of one stream in `epoch`."""
        groups = self.stream_groups(epoch)[stream]
        ids = self._stream_ids(epoch, stream, groups)
        if self.drop_last:
            count = self.batches_per_stream(epoch)
            batches = list(ids[: count * self.batch_size].reshape(count, self.batch_size))
        else:
            batches = [ids[i : i + self.batch_size] for i in range(0, len(ids), self.batch_size)]
        return groups, batches

    # -- iteration ---------------------------------------------------------------------------

    def _worker(self) -> int:
        info = get_worker_info()
        if info is None:
            if self.num_workers > 1:
                raise RuntimeError(
                    f"this dataset was built for {self.num_workers} DataLoader workers but is iterated in-process"
                )
            return 0
        if info.num_workers != self.streams_per_rank:
            raise RuntimeError(
                f"this dataset was built for num_workers={self.num_workers}, the DataLoader has {info.num_workers}"
            )
        return info.id

    def __iter__(self) -> Iterator[dict[str, Any]]:
        workers = self.streams_per_rank
        k = self.skip_batches
        # Batch t of the rank comes from worker t % W; after k batches worker w continues
        # stream (w + k) % W so that the DataLoader's round-robin keeps the original order.
        logical = (self._worker() + k) % workers
        skip = (k - logical + workers - 1) // workers if k > logical else 0
        groups, batches = self.stream_batches(self.epoch, self.rank * workers + logical)
        yield from self._decode(groups, batches[skip:])

    def _decode(self, groups: list[int], batches: list[np.ndarray]) -> Iterator[dict[str, Any]]:
        """Read `groups` in order, each just before the first batch that needs one of its rows."""
        if not batches:
            return
        needed, last_read = self._read_plan(groups, batches)
        position = np.full(len(self.row_groups), -1, dtype=np.int64)
        position[np.asarray(groups, dtype=np.int64)] = np.arange(len(groups))
        capacity = self.shuffle_buffer + self.batch_size + int(self._rows.max())
        pool = _SlotPool(self.specs, self.layout, capacity, self.num_samples)
        next_pos = 0
        try:
            for yielded, batch in enumerate(batches, start=1):
                last = int(position[self._group_of_id[batch]].max())
                for pos in range(next_pos, last + 1):
                    self._load(pool, groups[pos], needed)
                    shard = self.row_groups[groups[pos]].shard
                    if last_read.get(shard) == pos:
                        self.reader.release(shard)  # its last row group in this stream
                next_pos = max(next_pos, last + 1)
                out = pool.batch(batch)
                if _malloc.TRIM_EVERY and yielded % _malloc.TRIM_EVERY == 0:
                    _malloc.trim()  # the heap the batches and their consumers share (mf360/_malloc.py)
                yield out
        finally:
            self.reader.close()

    def _read_plan(
        self, groups: list[int], batches: list[np.ndarray]
    ) -> tuple[np.ndarray, dict[int, int]]:
        """(num_samples,) bool, True for the ids the batches hold; shard -> position in `groups` of
        its last row group that holds one (a shard is open from its first such row group to it,
        then unmapped: memory does not grow with the shards)."""
        needed = np.zeros(self.num_samples, dtype=bool)
        needed[np.concatenate(batches)] = True
        last_read: dict[int, int] = {}
        for pos, g in enumerate(groups):
            group = self.row_groups[g]
            if needed[group.first_id : group.first_id + group.rows].any():
                last_read[group.shard] = pos
        return needed, last_read

    def _load(self, pool: _SlotPool, g: int, needed: np.ndarray) -> None:
        """Row group `g`'s needed rows into the pool; one holding only skipped or dropped rows is
        never read."""
        group = self.row_groups[g]
        ids = group.first_id + np.arange(group.rows)
        keep = needed[ids]
        if keep.any():
            columns = self.reader.read_group(
                g, self.layout.columns, use_threads=self.use_threads, cache=False
            )
            pool.put(ids, keep, columns)
