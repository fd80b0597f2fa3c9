"""Random access to single frames of converted shards (for pictures and point-cloud exports).

Frames are addressed like the streaming loader and `mf360 evaluate` address them: `index` is the
row of the split counted over its shards in manifest order, so index I here is sample id I there
(and gets the same evaluation mask). They are read through the one shard reader
(`mf360.shards.reader.SplitReader`), digests checked.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mf360.channels import CHANNELS, model_inputs
from mf360.shards.manifest import split_rows
from mf360.shards.reader import KEY_COLUMNS, SplitReader
from mf360.shards.record import CAMERA_COLUMNS

_KEYS = ("sequence", "frame", "timestamp_ns")


class FrameError(ValueError):
    """A frame asked for is not in the split; the message names the dataset and where to look."""


@dataclass(frozen=True, eq=False)
class ShardFrame:
    """One converted frame.

    Attributes:
        split, index: the split and the row within it (manifest shard order).
        sequence, frame, timestamp_ns: its keys.
        tensors: every tensor column of the row: the stored registry channels, (H, W) in physical
            units (e.g. range_m, intensity, height_m float32, 0 = empty; label uint8), and unless
            converted without cameras camera (Hc, Wc, 3) uint8 RGB and camera_valid (Hc, Wc)
            uint8, 1 where a camera saw the pixel. Each is also an attribute
            (``frame.range_m``).
    """

    split: str
    index: int
    sequence: str
    frame: int
    timestamp_ns: int
    tensors: dict[str, np.ndarray]

    def __getattr__(self, name: str) -> np.ndarray:
        tensors = self.__dict__.get("tensors")
        if tensors is not None and name in tensors:
            return tensors[name]
        raise AttributeError(f"the frame holds no {name!r} (stored: {sorted(tensors or ())})")

    @property
    def channels(self) -> tuple[str, ...]:
        """The stored registry channels, in registry order."""
        return tuple(n for n in CHANNELS if n in self.tensors)

    @property
    def has_camera(self) -> bool:
        return all(c in self.tensors for c in CAMERA_COLUMNS)

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool, True where a point landed (range > 0)."""
        return self.range_m > 0

    @property
    def lidar(self) -> np.ndarray:
        """(C, H, W) float32 stored model-input channels (the model's channel order)."""
        return np.stack([self.tensors[n] for n in model_inputs(self.channels)])

    @property
    def key(self) -> str:
        """`SEQUENCE:FRAME` with the 10-digit frame id."""
        return f"{self.sequence}:{self.frame:010d}"

    @property
    def stem(self) -> str:
        """File-name stem `IIII_SEQUENCE_FFFFFFFFFF`: a sorted listing follows the split's order."""
        return f"{self.index:04d}_{self.sequence}_{self.frame:010d}"


def spread_indices(size: int, count: int) -> list[int]:
    """`count` row indices spread evenly over a split of `size` rows, first and last included."""
    if size <= 0 or count <= 0:
        return []
    if count >= size:
        return list(range(size))
    return sorted({round(float(x)) for x in np.linspace(0, size - 1, count)})


def read_frames(
    shards_dir: str | Path, manifest: Mapping[str, Any], split: str, indices: list[int]
) -> list[ShardFrame]:
    """Read rows `indices` of `split`, each from the one row group that holds it.

    The caller decides about an incomplete conversion (the CLI warns); its shards are read as
    they are.

    Raises:
        ManifestError: no such split; IndexError: an index outside the split (the message says
            how many rows it has); DataError: a missing, damaged or foreign shard.
    """
    size = split_rows(shards_dir, manifest, split)
    bad = [i for i in indices if not 0 <= i < size]
    if bad and size == 0:
        raise IndexError(f"{shards_dir}: split {split!r} has no frames; choose another --split")
    if bad:
        raise IndexError(
            f"{shards_dir}: split {split!r} has {size} frames (indices 0..{size - 1}), asked for {bad}"
        )
    with SplitReader(shards_dir, split, manifest=manifest, allow_incomplete=True) as reader:
        tensors = list(reader.specs)
        columns = reader.read_rows(indices, tensors, _KEYS)
    return [
        ShardFrame(
            split=split,
            index=index,
            sequence=str(columns["sequence"][j]),
            frame=int(columns["frame"][j]),
            timestamp_ns=int(columns["timestamp_ns"][j]),
            tensors={name: columns[name][j] for name in tensors},
        )
        for j, index in enumerate(indices)
    ]


def find_frame(
    shards_dir: str | Path, manifest: Mapping[str, Any], split: str, sequence: str, frame: int
) -> int | None:
    """The row index of (`sequence`, `frame`) in `split`, or None (decodes only the key columns)."""
    with SplitReader(shards_dir, split, manifest=manifest, allow_incomplete=True) as reader:
        for g, group in enumerate(reader.row_groups):
            keys = reader.read_group(g, (), KEY_COLUMNS, cache=False)
            hit = np.flatnonzero((keys["sequence"] == sequence) & (keys["frame"] == frame))
            if hit.size:
                return group.first_id + int(hit[0])
    return None


def frame_row(
    shards_dir: str | Path, manifest: Mapping[str, Any], split: str, sequence: str, frame: int
) -> int:
    """The row of `split` that holds (`sequence`, `frame`).

    Raises:
        FrameError: no row does; the message names the split that holds the frame if another
            does, else says it is in none.
    """
    row = find_frame(shards_dir, manifest, split, sequence, frame)
    if row is not None:
        return row
    for other in manifest["splits"]:
        if other != split and find_frame(shards_dir, manifest, other, sequence, frame) is not None:
            raise FrameError(
                f"{shards_dir}: {sequence}:{frame:010d} is in split {other!r}, not {split!r}: add --split {other}"
            )
    raise FrameError(
        f"{shards_dir}: {sequence}:{frame:010d} is in no split (skipped by the conversion, or not converted)"
    )
