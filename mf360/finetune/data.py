"""Batches for the fine-tuning loop, in a seeded order per epoch: from memory or from labelled shards.

`EpochBatches` batches frames held in memory. `LabelledSplit` reads the LiDAR channels, the
`label` column, (when present) the `index` column and, for a backbone that fuses the camera, the
camera columns of converted shards on demand through the
one shard reader (`mf360.shards.reader.SplitReader`: labels are just other columns), and
`ShardBatches` cuts chosen frames of it into the same batches for the same epoch, split over DDP
ranks by the reader's one split (`mf360.shards.reader.deal`); its batches (`LazyBatch`) are read
only when used, so a resumed run skips an epoch's first batches without reading them.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mf360.shards.manifest import Manifest
from mf360.shards.normalize import NormStats, normalize_camera, normalize_lidar
from mf360.shards.reader import DataError, SplitReader, deal, open_manifest
from mf360.shards.record import CAMERA_COLUMNS

BATCH_KEYS = ("lidar", "valid", "label")


class EpochBatches:
    """`batches(epoch)` for `finetune`: the frames in a shuffled order that depends on (seed, epoch) only.

    Args:
        frames: one dict per frame with "lidar" (C, H, W) float normalised, "valid" (H, W) bool,
            "label" (H, W) integer class ids.
        batch_size: frames per batch.
        seed: the order's seed.
        drop_last: leave out the last, smaller batch of an epoch.
    """

    def __init__(
        self,
        frames: Sequence[Mapping[str, Tensor]],
        batch_size: int,
        seed: int = 0,
        drop_last: bool = True,
    ):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        missing = [k for k in BATCH_KEYS if frames and k not in frames[0]]
        if missing:
            raise ValueError(f"frames lack {missing}")
        self.frames, self.batch_size, self.seed, self.drop_last = (
            frames,
            batch_size,
            seed,
            drop_last,
        )

    def order(self, epoch: int) -> list[int]:
        """Frame indices of `epoch`, in training order."""
        state = np.random.SeedSequence([self.seed, epoch]).generate_state(1)[0]
        return torch.randperm(
            len(self.frames), generator=torch.Generator().manual_seed(int(state))
        ).tolist()

    def __call__(self, epoch: int) -> list[dict[str, Tensor]]:
        order = self.order(epoch)
        stop = len(order) - len(order) % self.batch_size if self.drop_last else len(order)
        return [
            {
                k: torch.stack([self.frames[i][k] for i in order[s : s + self.batch_size]])
                for k in BATCH_KEYS
            }
            for s in range(0, stop, self.batch_size)
        ]


# -- labelled shards ------------------------------------------------------------------------------

LABEL_COLUMN = "label"
INDEX_COLUMN = "index"
_KEY_COLUMNS = ("sequence", "frame", "scan_file")


class LabelledDataError(ValueError):
    """Shards that cannot give labelled frames as asked; names the folder or file."""


@contextmanager
def _labelled_errors() -> Iterator[None]:
    try:
        yield
    except DataError as err:
        raise LabelledDataError(str(err)) from None


@dataclass(frozen=True)
class FrameRow:
    """The keys of one frame of a split (`LabelledSplit.rows[i]` is sample id i).

    Attributes:
        key: "sequence:frame", unique in the split (the label fraction ranks these).
        sequence, frame: the frame's keys; scan_file: its scan relative to the source root.
    """

    key: str
    sequence: str
    frame: int
    scan_file: str


class LabelledSplit:
    """One split of converted shards that hold a `label` column, read frame by frame on demand.

    Reads the LiDAR channels, `label` and (when the shards hold it) `index` of the rows asked for
    through the one shard reader (`mf360.shards.reader.SplitReader`), each row group checked
    against the manifest's digests. Decoded row groups are kept in the reader's cache up to
    `cache_bytes`, so a label-fraction subset is read from disk about once.

    Args:
        root: dataset folder (manifest.json + shards).
        split: split name.
        manifest: the parsed manifest, if already read.
        allow_incomplete: read the shards of an interrupted conversion.
        cache_bytes: decoded row groups kept in memory (about 0.85 MB per 64 x 1024 frame).
    Raises:
        LabelledDataError: no `label` column, an unknown split, a damaged or missing shard.
    """

    def __init__(
        self,
        root: str | Path,
        split: str,
        manifest: Manifest | dict[str, Any] | None = None,
        allow_incomplete: bool = False,
        cache_bytes: int = 4 << 30,
    ) -> None:
        self.root = Path(root)
        try:
            self.manifest = open_manifest(self.root, manifest, allow_incomplete)
            self.manifest.split_rows(split)  # an unknown split: ManifestError naming the known ones
        except ValueError as err:
            raise LabelledDataError(str(err)) from None
        self.split = split
        self.specs = self.manifest.specs
        # The model's input channels the shards hold (the MAE's LIDAR_INPUT by default).
        self.lidar_channels = self.manifest.lidar_channels
        if LABEL_COLUMN not in self.specs or not self.lidar_channels:
            raise LabelledDataError(
                f"{self.root}: the shards hold no label column; convert a labelled source "
                "(SemanticKITTI, or a KITTI-360 tree with label files) to fine-tune on it"
            )
        self.has_index = INDEX_COLUMN in self.specs
        self.has_camera = all(c in self.specs for c in CAMERA_COLUMNS)
        self.shape = tuple(self.specs[self.lidar_channels[0]].shape)
        self._names = [*self.lidar_channels, LABEL_COLUMN] + (
            [INDEX_COLUMN] if self.has_index else []
        )
        try:  # sizes, footers and columns of every shard against the manifest, as open_dataset
            self.reader = SplitReader(
                self.root,
                split,
                manifest=self.manifest,
                allow_incomplete=allow_incomplete,
                cache_bytes=cache_bytes,
            )
        except ValueError as err:
            raise LabelledDataError(str(err)) from None
        self.paths = self.reader.paths
        self.rows = self._scan_keys()

    def _scan_keys(self) -> list[FrameRow]:
        rows: list[FrameRow] = []
        with _labelled_errors():
            for g in range(len(self.reader.row_groups)):
                keys = self.reader.peek_group(g, _KEY_COLUMNS)
                for seq, frame, scan in zip(*(keys[c].tolist() for c in _KEY_COLUMNS), strict=True):
                    rows.append(FrameRow(f"{seq}:{frame}", seq, frame, scan))
        keys = [r.key for r in rows]
        if len(set(keys)) != len(keys):
            raise LabelledDataError(f"{self.root}: split {self.split!r} holds a frame twice")
        return rows

    def __len__(self) -> int:
        return len(self.rows)

    def read_column(self, name: str, rows: Sequence[int]) -> np.ndarray:
        """(len(rows), H, W) values of one tensor column, not cached (e.g. labels for statistics).

        Reads only that column's pages (`SplitReader.peek_group`): the footer is checked, the
        row-group digests (which cover every column) are not, so counting labels does not read
        the whole dataset. Frames trained or scored on are read through `load`, which checks them.
        """
        with _labelled_errors():
            return self.reader.read_rows(rows, [name], checked=False)[name]

    def load(self, rows: Sequence[int], camera: bool = False) -> dict[str, np.ndarray]:
        """Frames `rows` (indices into `self.rows`) in that order.

        Args:
            rows: the frames.
            camera: read the camera columns too (`LabelledDataError` when the shards hold none).

        Returns:
            "lidar" (B, C, H, W) float32 in physical units (`lidar_channels`), "label" (B, H, W)
            uint8 (the shard's dtype), "index" (B, H, W) int32 when the shards hold it, and with
            `camera` "camera" (B, Hc, Wc, 3) uint8 and "camera_valid" (B, Hc, Wc) as stored.
        """
        if not len(rows):
            return {}
        names = self._names
        if camera:
            self.require_camera()
            names = [*names, *CAMERA_COLUMNS]
        with _labelled_errors():
            columns = self.reader.read_rows(rows, names)
        out = {
            "lidar": np.stack([columns[n] for n in self.lidar_channels], axis=1),
            LABEL_COLUMN: columns[LABEL_COLUMN],
        }
        if self.has_index:
            out[INDEX_COLUMN] = columns[INDEX_COLUMN]
        if camera:
            out.update({c: columns[c] for c in CAMERA_COLUMNS})
        return out

    def require_camera(self) -> None:
        """Raises `LabelledDataError` (naming the folder) when the shards hold no camera image."""
        if not self.has_camera:
            raise LabelledDataError(
                f"{self.root}: the shards hold no camera image (converted with --cameras none?); "
                "a backbone that fuses the camera needs one"
            )

    def inputs(
        self, rows: Sequence[int], stats: NormStats, camera: bool = False
    ) -> dict[str, Tensor]:
        """The network inputs of frames `rows`: "lidar" (B, C, H, W) and "valid" (B, H, W)
        normalised by `stats`, and with `camera` the (B, 3, Hc, Wc) normalised "camera"."""
        raw = self.load(rows, camera)
        return _inputs(raw, stats, camera)


def _inputs(raw: Mapping[str, np.ndarray], stats: NormStats, camera: bool) -> dict[str, Tensor]:
    lidar, valid = normalize_lidar(torch.from_numpy(raw["lidar"]), stats)
    out = {"lidar": lidar, "valid": valid[:, 0]}
    if camera:
        cam_valid = torch.from_numpy(np.asarray(raw["camera_valid"]))
        out["camera"] = normalize_camera(torch.from_numpy(raw["camera"]), cam_valid, stats)
    return out


class LazyBatch(Mapping[str, Tensor]):
    """A batch read from the shards only when one of its tensors is first used.

    A resumed run skips the batches of the epoch it already trained on without reading them.
    Keys: "lidar" (B, C, H, W) float32 normalised, "valid" (B, H, W) bool, "label" (B, H, W)
    int64, "rows" (B,) int64 indices into `LabelledSplit.rows`, "index" (B, H, W) int32 when
    the shards hold it, and with `camera` "camera" (B, 3, Hc, Wc) float32 normalised.
    """

    def __init__(
        self, data: LabelledSplit, rows: list[int], stats: NormStats, camera: bool = False
    ) -> None:
        self.data, self.row_ids, self.stats, self.camera = data, rows, stats, camera
        self._tensors: dict[str, Tensor] | None = None
        names = ["lidar", "valid", LABEL_COLUMN, "rows"]
        self._names = names + ([INDEX_COLUMN] if data.has_index else [])
        if camera:
            self._names.append("camera")

    def _load(self) -> dict[str, Tensor]:
        if self._tensors is None:
            raw = self.data.load(self.row_ids, self.camera)
            self._tensors = {
                **_inputs(raw, self.stats, self.camera),
                LABEL_COLUMN: torch.from_numpy(raw[LABEL_COLUMN].astype(np.int64)),
                "rows": torch.tensor(self.row_ids, dtype=torch.int64),
            }
            if self.data.has_index:
                self._tensors[INDEX_COLUMN] = torch.from_numpy(raw[INDEX_COLUMN])
        return self._tensors

    def __getitem__(self, key: str) -> Tensor:
        if key not in self._names:
            raise KeyError(key)
        return self._load()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)


class ShardBatches:
    """`batches(epoch)` over chosen frames of a `LabelledSplit`, the same on every call, split over ranks.

    Training (`shuffle`, `drop_last`): each epoch permutes the frames by (seed, epoch), the same
    permutation on every rank, keeps `B x world_size x floor(n / (B x world_size))` of them, and
    rank r takes the batches r, r + world_size, ...: the ranks see disjoint frames and take the
    same number of steps. Evaluation (no shuffle, no drop_last, one rank): every frame once, in
    the order given.

    Args:
        data: the split.
        rows: indices into `data.rows` to use (e.g. the label-fraction subset).
        batch_size: frames per batch per rank.
        stats: normalisation statistics (the pre-training run's).
        seed: the order's seed.
        shuffle, drop_last: see above.
        rank, world_size: this process's DDP rank and the number of ranks.
        camera: the batches hold the normalised camera image (a backbone that fuses it).
    """

    def __init__(
        self,
        data: LabelledSplit,
        rows: Sequence[int],
        batch_size: int,
        stats: NormStats,
        seed: int = 0,
        shuffle: bool = True,
        drop_last: bool = True,
        rank: int = 0,
        world_size: int = 1,
        camera: bool = False,
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if camera:
            data.require_camera()
        self.camera = camera
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in 0..{world_size - 1}")
        self.data, self.rows, self.batch_size, self.stats = data, list(rows), batch_size, stats
        self.seed, self.shuffle, self.drop_last = seed, shuffle, drop_last
        self.rank, self.world_size = rank, world_size
        if drop_last and self.batches_in_epoch() == 0:
            raise LabelledDataError(
                f"{data.root}: {len(self.rows)} training frame(s) of split {data.split!r} do not fill "
                f"one batch of {batch_size} on each of {world_size} process(es); use a smaller "
                "--batch-size or a larger --label-fraction"
            )

    def batches_in_epoch(self) -> int:
        """Batches this rank yields per epoch."""
        if self.drop_last:
            return len(self.rows) // (self.batch_size * self.world_size)
        return -(-len(self._mine(len(self.rows), 1)) // self.batch_size)

    def order(self, epoch: int) -> list[int]:
        """Rows of `epoch` in training order (all ranks)."""
        if not self.shuffle:
            return list(self.rows)
        state = np.random.SeedSequence([self.seed, epoch]).generate_state(1)[0]
        perm = np.random.default_rng(int(state)).permutation(len(self.rows))
        return [self.rows[i] for i in perm]

    def _mine(self, count: int, size: int) -> list[int]:
        """This rank's share of `count` items of `size` rows each, dealt in order (round-robin)."""
        return deal(np.full(count, size), np.arange(count), self.world_size)[self.rank]

    def __call__(self, epoch: int) -> list[LazyBatch]:
        order = self.order(epoch)
        b = self.batch_size
        if self.drop_last:  # whole batches to the ranks: each takes the same number of steps
            stop = self.batches_in_epoch() * b * self.world_size
            chunks = [order[s : s + b] for s in range(0, stop, b)]
            mine = [chunks[i] for i in self._mine(len(chunks), b)]
        else:  # frames to the ranks, then batches
            own = [order[i] for i in self._mine(len(order), 1)]
            mine = [own[s : s + b] for s in range(0, len(own), b)]
        return [LazyBatch(self.data, chunk, self.stats, self.camera) for chunk in mine]
