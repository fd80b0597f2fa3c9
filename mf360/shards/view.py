"""Random access to the frames of one split (a map-style dataset), read through the digests.

`FrameView` is what `mf360.open_dataset` returns: ``len(view)`` frames, ``view[i]`` one frame as a
dict of numpy arrays, usable as is with ``torch.utils.data.DataLoader(view, batch_size=B)``
(default collation stacks the arrays into tensors). Frame ``i`` is sample id ``i`` of the
streaming loader (`mf360.shards.dataset.ShardDataset`, rows numbered in manifest shard order);
``view.iterable(batch_size)`` builds that loader for the same split.

It reads through the one shard reader (`mf360.shards.reader.SplitReader`), as the streaming loader
does: every row group is checked against the manifest's digests before it is decoded. A read
decodes a whole row group; decoded row groups are kept up to `cache_bytes` (at least the last
one), so reading frames in order costs one decode per row group.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mf360.shards.fs import localize
from mf360.shards.manifest import Manifest
from mf360.shards.reader import KEY_COLUMNS, DataError, SplitReader, open_manifest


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
        cache_bytes: decoded row groups kept in memory (0: the last one read).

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
        cache_bytes: int = 0,
    ) -> None:
        # A URL: staged locally, or streamed by byte ranges (mf360/shards/fs.py).
        root = localize(root, (split,), remote)
        manifest = open_manifest(root, manifest, allow_incomplete)
        known = sorted(manifest.get("splits", {}))
        if split not in known:
            raise DataError(f"{root}: no split {split!r}; the manifest has {known}")
        self.reader = SplitReader(
            root,
            split,
            manifest=manifest,
            allow_incomplete=allow_incomplete,
            cache_bytes=cache_bytes,
        )
        self.root, self.split, self.manifest = self.reader.root, split, self.reader.manifest
        self.specs, self.layout = self.reader.specs, self.reader.layout
        self.paths, self.row_groups = self.reader.paths, self.reader.row_groups

    def __len__(self) -> int:
        return len(self.reader)

    @property
    def stats(self) -> Any:
        """The manifest's normalisation statistics (`mf360.shards.normalize.NormStats`)."""
        from mf360.shards.normalize import NormStats

        return NormStats.from_manifest(self.manifest)

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not isinstance(index, (int, np.integer)) or isinstance(index, bool):
            raise TypeError(f"frame index must be an int, got {type(index).__name__}")
        length = len(self.reader)
        i = int(index) + (length if index < 0 else 0)
        if not 0 <= i < length:
            raise IndexError(f"frame {index} out of range for {length} frames")
        (g,), (row,) = self.reader.locate([i])
        columns = self.reader.read_group(int(g), self.layout.columns, KEY_COLUMNS)
        # Copies: the frame owns its memory (the cached row group is dropped later).
        out = {"lidar": np.stack([columns[name][row] for name in self.layout.lidar])}
        out |= {name: columns[name][row].copy() for name in self.layout.others}
        return out | {
            "sample_id": i,
            "frame": int(columns["frame"][row]),
            "sequence": str(columns["sequence"][row]),
        }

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
        """Unmap the open shard and drop the cached row groups (reading again reopens)."""
        self.reader.close()

    def __enter__(self) -> FrameView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"FrameView({str(self.root)!r}, split={self.split!r}, frames={len(self)})"
