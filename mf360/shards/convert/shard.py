"""Writing one planned shard from its frames' results: the shard file, its skips and statistics sums.

The same function runs in the parent (frame-parallel conversion, one worker) or in a worker that
converts a whole shard (shard-parallel conversion): the bytes are the same either way. A worker
writes under a staged name (`staged_path`) and the parent renames the file into place just before
it records the shard in the manifest, so a shard file in place is always one the parent knows of.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mf360.channels import continuous
from mf360.shards.convert.config import ConvertConfig, Skip
from mf360.shards.convert.plan import PlannedShard
from mf360.shards.record import FrameRecord, TensorSpec
from mf360.shards.stats import ChannelSums
from mf360.shards.writer import ShardWriter


@dataclass(frozen=True)
class Converted:
    """A converted frame and its statistics sums, computed where it was converted (a worker)."""

    record: FrameRecord
    lidar: ChannelSums  # the stored continuous channels over pixels with a point
    camera: ChannelSums | None  # R, G, B over `camera_valid`; None without cameras


def staged_path(out_dir: Path, file: str) -> Path:
    """Where a worker writes the shard `file` (relative to `out_dir`) before the parent renames it.

    Hidden (leading dot), so a glob for ``shard-*.parquet`` never sees it.
    """
    path = out_dir / file
    return path.with_name(f".{path.name}.staged")


def stale_staged(out_dir: Path) -> list[Path]:
    """A killed run's staged shards and their writers' temporary files (never valid)."""
    return [*out_dir.glob("*/.shard-*.parquet.staged"), *out_dir.glob("*/..shard-*.staged.partial")]


def write_shard(
    config: ConvertConfig,
    shard: PlannedShard,
    specs: dict[str, TensorSpec],
    metadata: dict[str, Any],
    results: Iterator[Converted | Skip],
    on_frame: Callable[[], None] | None,
    staged: bool = False,
) -> dict[str, Any]:
    """Write one planned shard from the next `len(shard.frames)` results; returns its manifest entry.

    A shard whose frames were all skipped writes no file (an entry with 0 rows). The entry's
    `file` is `shard.file` even when `staged` (the file then lies at `staged_path`).
    """
    out_dir = config.out_dir
    path = staged_path(out_dir, shard.file) if staged else out_dir / shard.file
    writer = ShardWriter(
        path,
        specs,
        config.row_group_size,
        metadata,
        cameras=config.cameras,
        encoding=config.tensor_encoding,
    )
    lidar = ChannelSums.zeros(len(continuous(config.channels)))
    camera = ChannelSums.zeros(3) if config.cameras else None
    skipped: list[Skip] = []
    try:
        for _ in shard.frames:
            result = next(results)
            if isinstance(result, Skip):
                skipped.append(result)
            else:
                writer.add(result.record)
                lidar = lidar.merge(result.lidar)
                if camera is not None and result.camera is not None:
                    camera = camera.merge(result.camera)
            if on_frame:
                on_frame()
    except BaseException:
        writer.abort()
        raise
    if writer.num_rows == 0:
        writer.abort()
        info = None
    else:
        info = {**writer.close(relative_to=out_dir).to_json(), "file": shard.file}
    return {
        **(info or {"file": shard.file, "rows": 0, "row_groups": 0, "bytes": 0, "sha256": ""}),
        "frames_digest": shard.frames_digest,
        "skipped": [s.to_json() for s in skipped],
        "lidar_sums": lidar.to_json(),
        "camera_sums": None if camera is None else camera.to_json(),
    }
