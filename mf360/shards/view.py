"""Random access to the frames of one split (a map-style dataset), read through the digests.

`FrameView` is what `mf360.open_dataset` returns: ``len(view)`` frames, ``view[i]`` one frame as a
dict of numpy arrays, usable as is with ``torch.utils.data.DataLoader(view, batch_size=B)``
(default collation stacks the arrays into tensors). Frame ``i`` is sample id ``i`` of the
streaming loader (`mf360.shards.dataset.ShardDataset`, rows numbered in manifest shard order);
``view.iterable(batch_size)`` builds that loader for the same split.

Every row group is checked against the manifest's digests before it is decoded
(`mf360.shards.verified_shard.VerifiedShard`), as in the streaming loader. A read decodes a whole row
group; the last one decoded is kept, so reading frames in order costs one decode per row group.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mf360.shards.fs import localize
from mf360.shards.manifest import Manifest
from mf360.shards.reading import (
    KEY_COLUMNS,
    BatchLayout,
    DataError,
    open_manifest,
    scan_row_groups,
)
from mf360.shards.verified_shard import IntegrityError, VerifiedShard, fix_hint


class FrameView:
    """The frames of one split, by index.

    ``view[i]`` is a dict holding every tensor column of the shards (`BatchLayout`):
        lidar: (C, H, W) float32, the stored model-input channels (``view.layout.lidar``; by
            default range_m in metres, intensity as recorded (0..1), height_m in metres), in
            physical units; 0 in every channel where no point landed.
        camera: (Hc, Wc, 3) uint8 RGB; camera_valid: (Hc, Wc) uint8, 1 where a camera saw the
            pixel (both absent for shards converted without cameras).
        every other stored column under its name, e.g. label: (H, W) uint8, index: (H, W) int32.
        sample_id: int, ``i`` (the row of the split in manifest shard order).
        frame: int, the KITTI-360 frame id; sequence: str, its sequence name.

    Normalise with `mf360.shards.normalize` and ``view.stats`` (the manifest's train-split
    statistics) or, for a trained model, with the statistics stored in its checkpoint.

    Args:
        root: dataset folder (manifest.json + shards).
        split: a split of the manifest ("train", "val", "test").
        manifest: the parsed manifest, if already read.
        allow_incomplete: read the shards of an interrupted conversion (off: DataError).
        remote: for a dataset URL, "stage" or "stream" (`ShardDataset`; None:
            ``$MF360_REMOTE_READ``, else "stage").

    Raises:
        DataError: unknown split, incomplete conversion, missing, damaged or foreign shard
            (names the file and the fix).
        ManifestError: no or unreadable manifest.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        *,
        manifest: Manifest | dict[str, Any] | None = None,
        allow_incomplete: bool = False,
        remote: str | None = None,
    ) -> None:
        # A URL: staged locally, or streamed by byte ranges (mf360/shards/fs.py).
        self.root = localize(root, (split,), remote)
        self.manifest = open_manifest(self.root, manifest, allow_incomplete)
        known = sorted(self.manifest.get("splits", {}))
        if split not in known:
            raise DataError(f"{self.root}: no split {split!r}; the manifest has {known}")
        self.split = split
        self.specs = self.manifest.specs
        self.layout = BatchLayout.of(self.manifest)
        self.paths, self.row_groups = scan_row_groups(self.root, self.manifest, split)
        self._entries = self.manifest.entries(split)
        self._hint = fix_hint(self.root, self.manifest)
        self._first_ids = np.array([g.first_id for g in self.row_groups], dtype=np.int64)
        self._length = sum(g.rows for g in self.row_groups)
        self._open: tuple[int, VerifiedShard] | None = None
        self._cached: tuple[int, dict[str, Any]] | None = None

    def __len__(self) -> int:
        return self._length

    @property
    def stats(self) -> Any:
        """The manifest's normalisation statistics (`mf360.shards.normalize.NormStats`)."""
        from mf360.shards.normalize import NormStats

        return NormStats.from_manifest(self.manifest)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not isinstance(index, (int, np.integer)) or isinstance(index, bool):
            raise TypeError(f"frame index must be an int, got {type(index).__name__}")
        i = int(index) + (self._length if index < 0 else 0)
        if not 0 <= i < self._length:
            raise IndexError(f"frame {index} out of range for {self._length} frames")
        g = int(np.searchsorted(self._first_ids, i, side="right")) - 1
        columns = self._row_group(g)
        row = i - self.row_groups[g].first_id
        # Copies: the frame owns its memory (the cached row group is replaced later).
        out = {"lidar": np.stack([columns[name][row] for name in self.layout.lidar])}
        out |= {name: columns[name][row].copy() for name in self.layout.others}
        return out | {
            "sample_id": i,
            "frame": int(columns["frame"][row]),
            "sequence": columns["sequence"][row],
        }

    def _row_group(self, g: int) -> dict[str, Any]:
        if self._cached is not None and self._cached[0] == g:
            return self._cached[1]
        group = self.row_groups[g]
        try:
            if self._open is None or self._open[0] != group.shard:
                self.close()
                self._open = (group.shard, self.open_shard(group.shard))
            specs = {name: self.specs[name] for name in self.layout.columns}
            table, tensors = self._open[1].read_frames(group.index, specs, KEY_COLUMNS)
        except IntegrityError as err:
            raise DataError(str(err)) from None
        columns: dict[str, Any] = dict(tensors)
        columns["frame"] = table.column("frame").to_numpy()
        columns["sequence"] = table.column("sequence").to_pylist()
        self._cached = (g, columns)
        return columns

    def open_shard(self, shard: int) -> VerifiedShard:
        """Shard `shard` of the split (index into ``self.paths``), mapped and checked against the
        manifest's digests; the caller closes it.

        Raises:
            IntegrityError: the file is missing, damaged or foreign (names it and the fix).
        """
        return VerifiedShard(self.paths[shard], self._entries[shard], self._hint)

    def iterable(self, batch_size: int, **options: Any) -> Any:
        """The streaming loader of this split: `ShardDataset` (batches, for ``DataLoader(ds, batch_size=None)``).

        Args:
            batch_size: frames per batch.
            **options: `ShardDataset` options (``shuffle``, ``seed``, ``drop_last``, ``num_workers``,
                ``rank``, ``world_size``, ...).
        """
        from mf360.shards.dataset import ShardDataset

        return ShardDataset(self.root, self.split, batch_size, manifest=self.manifest, **options)

    def close(self) -> None:
        """Unmap the open shard and drop the cached row group (reading again reopens)."""
        self._cached = None
        if self._open is not None:
            self._open[1].close()
            self._open = None

    def __getstate__(self) -> dict[str, Any]:
        # DataLoader workers get a copy without the open map; each opens its own.
        state = self.__dict__.copy()
        state["_open"] = None
        state["_cached"] = None
        return state

    def __enter__(self) -> FrameView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"FrameView({str(self.root)!r}, split={self.split!r}, frames={self._length})"
