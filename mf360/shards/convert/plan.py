"""The plan of a conversion: which frame goes to which split and shard (a pure function of the listing)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

from mf360.datasets.base import FrameRef, FrameSource
from mf360.shards.convert.config import ConvertConfig, Skip, check_split_options
from mf360.shards.manifest import SPLITS


@dataclass(frozen=True)
class PlannedShard:
    split: str
    index: int
    frames: tuple[FrameRef, ...]

    @property
    def file(self) -> str:
        return f"{self.split}/shard-{self.index:05d}.parquet"

    @property
    def frames_digest(self) -> str:
        """Fingerprint of the frames planned into this shard: a kept shard must hold the same ones."""
        keys = "\n".join(ref.key for ref in self.frames)
        return hashlib.blake2b(keys.encode(), digest_size=16).hexdigest()


@dataclass(frozen=True)
class Plan:
    shards: tuple[PlannedShard, ...]
    skipped: tuple[Skip, ...]  # dataset-listing problems: unpaired frames, missing timestamps
    num_frames: int


def val_draw(seed: int, sequence: str, frame: int) -> float:
    """A uniform number in [0, 1) fixed by (seed, sequence, frame), independent of any other frame."""
    digest = hashlib.blake2b(f"{seed}/{sequence}/{frame}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") / 2**64


def assign_split(
    config: ConvertConfig, source: FrameSource, sequence: str, frame: int
) -> str | None:
    """The split of one frame; None when the rule leaves its sequence out.

    `paper`: the source's official test sequences are test, every other frame is val with
    probability `val_fraction` (`val_draw`), else train. `official`: the source's split of the
    sequence. `sequences`: the explicit lists.
    """
    if config.split == "paper":
        if source.official_split(sequence) == "test":
            return "test"
        return "val" if val_draw(config.seed, sequence, frame) < config.val_fraction else "train"
    if config.split == "official":
        return source.official_split(sequence)
    for name, members in (
        ("train", config.train_sequences),
        ("val", config.val_sequences),
        ("test", config.test_sequences),
    ):
        if sequence in members:
            return name
    return None


def make_plan(config: ConvertConfig, source: FrameSource) -> Plan:
    """List every frame, give it a split, and cut each split into shards of `rows_per_shard` frames."""
    config = config.for_source(source)
    assert config.split is not None and config.cameras is not None
    sequences = source.sequences()
    check_split_options(config.split, config.split_lists(), config.sequences, sequences)
    if config.sequences:
        sequences = [s for s in sequences if s in config.sequences]
    by_split: dict[str, list[FrameRef]] = {s: [] for s in SPLITS}
    skipped: list[Skip] = []
    for sequence in sequences:
        listing = source.frames(sequence, config.cameras)
        skipped.extend(Skip(u.sequence, u.frame, u.reason) for u in listing.unpaired)
        for ref in listing.frames:
            split = assign_split(config, source, sequence, ref.frame)
            if split is None:
                continue
            if ref.timestamp_ns < 0:
                reason = source.missing_timestamp(ref)
                if reason is not None:
                    skipped.append(Skip(sequence, ref.frame, reason))
                    continue
            by_split[split].append(ref)
    shards = []
    for split in SPLITS:
        refs = by_split[split]
        for i in range(0, len(refs), config.rows_per_shard):
            shards.append(
                PlannedShard(
                    split, i // config.rows_per_shard, tuple(refs[i : i + config.rows_per_shard])
                )
            )
    return Plan(tuple(shards), tuple(skipped), sum(len(v) for v in by_split.values()))
