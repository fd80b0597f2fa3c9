"""`manifest.json`: what a converted dataset holds, how it was made, and its normalisation statistics.

```
{
  "schema_version": 1, "mf360_version": "0.1.0", "source_root": "/data/KITTI-360",
  "options": {...every conversion option...},
  "tensors": {"range_m": {"shape": [64, 1024], "dtype": "float32"}, ...},
  "splits": {"train": {"frames": 70, "shards": [{"file": "train/shard-00000.parquet", "rows": 70,
             "row_groups": 5, "bytes": 123, "sha256": "...", "frames_digest": "...", "skipped": [...],
             "lidar_sums": {...}, "camera_sums": {...}}]}, "val": {...}, "test": {...}},
  "stats": {"range_m": {"mean": .., "std": .., "count": ..}, "intensity": {...}, "height_m": {...},
            "camera": {"mean": [r, g, b], "std": [r, g, b], "count": ..}},
  "skipped": [{"sequence": "...", "frame": 12, "reason": "..."}],
  "planned": {"shards": 12, "frames": 3000},
  "complete": true
}
```

Each shard entry also holds `digests` (per row group and footer, see mf360/shards/integrity.py),
which every reader checks. Readers use only complete conversions unless told otherwise
(`check_complete`).

Statistics are over valid pixels of the train split only (LiDAR: range > 0; camera: camera_valid),
in physical units (metres, intensity as recorded, camera in 0..255).
"""

from __future__ import annotations

import json
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mf360._io import write_text_atomic
from mf360.shards.record import LIDAR_CHANNELS, SCHEMA_VERSION, TensorSpec

MANIFEST_NAME = "manifest.json"
SPLITS = ("train", "val", "test")


class ManifestError(ValueError):
    """A manifest is missing, unreadable, or from an incompatible schema version; names the file."""


@dataclass
class ChannelSums:
    """Running count / sum / sum of squares per channel (float64), mergeable across shards and jobs."""

    count: np.ndarray
    total: np.ndarray
    total_sq: np.ndarray

    @classmethod
    def zeros(cls, channels: int) -> ChannelSums:
        return cls(np.zeros(channels), np.zeros(channels), np.zeros(channels))

    def add(self, values: np.ndarray, mask: np.ndarray) -> None:
        """Accumulate `values` (C, ...) at pixels where `mask` (...) is True and the value is finite."""
        for c in range(values.shape[0]):
            v = values[c][mask].astype(np.float64)
            v = v[np.isfinite(v)]
            self.count[c] += v.size
            self.total[c] += v.sum()
            self.total_sq[c] += np.square(v).sum()

    def merge(self, other: ChannelSums) -> ChannelSums:
        return ChannelSums(
            self.count + other.count, self.total + other.total, self.total_sq + other.total_sq
        )

    def to_json(self) -> dict[str, list[float]]:
        return {
            "count": self.count.tolist(),
            "sum": self.total.tolist(),
            "sum_sq": self.total_sq.tolist(),
        }

    @classmethod
    def from_json(cls, data: dict[str, list[float]]) -> ChannelSums:
        return cls(
            np.array(data["count"], float),
            np.array(data["sum"], float),
            np.array(data["sum_sq"], float),
        )

    def mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        count = np.maximum(self.count, 1)
        mean = self.total / count
        var = np.maximum(self.total_sq / count - mean**2, 0.0)
        return mean, np.sqrt(var)


def stats_from_sums(lidar: ChannelSums, camera: ChannelSums) -> dict[str, Any]:
    """The manifest's `stats` block from the train split's sums."""
    mean, std = lidar.mean_std()
    out: dict[str, Any] = {
        name: {"mean": float(mean[i]), "std": float(std[i]), "count": int(lidar.count[i])}
        for i, name in enumerate(LIDAR_CHANNELS)
    }
    cam_mean, cam_std = camera.mean_std()
    out["camera"] = {
        "mean": cam_mean.tolist(),
        "std": cam_std.tolist(),
        "count": int(camera.count[0]),
    }
    return out


def write_manifest(out_dir: str | Path, manifest: dict[str, Any]) -> Path:
    path = Path(out_dir) / MANIFEST_NAME
    write_text_atomic(path, json.dumps(manifest, indent=2, sort_keys=False) + "\n")
    return path


def read_manifest(out_dir: str | Path) -> dict[str, Any]:
    """Load and check `OUT_DIR/manifest.json` (or a manifest file given directly)."""
    path = Path(out_dir)
    if path.is_dir():
        path = path / MANIFEST_NAME
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ManifestError(
            f"{path}: no manifest (is this the output folder of `mf360 convert`?)"
        ) from None
    except (OSError, json.JSONDecodeError) as err:
        raise ManifestError(f"{path}: unreadable manifest: {err}") from None
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise ManifestError(
            f"{path}: schema version {version}, this mf360 reads version {SCHEMA_VERSION}; convert again"
        )
    return manifest


def manifest_specs(manifest: dict[str, Any]) -> dict[str, TensorSpec]:
    return {
        name: TensorSpec(tuple(t["shape"]), t["dtype"]) for name, t in manifest["tensors"].items()
    }


def split_rows(out_dir: str | Path, manifest: dict[str, Any], split: str) -> int:
    """Frames in `split` (0 for a split that conversion left empty).

    Raises:
        ManifestError: the manifest has no split of that name (naming the ones it has).
    """
    if split not in manifest["splits"]:
        raise ManifestError(f"{out_dir}: no split {split!r}; have {', '.join(manifest['splits'])}")
    return sum(s["rows"] for s in manifest["splits"][split]["shards"])


def shard_paths(out_dir: str | Path, manifest: dict[str, Any], split: str) -> list[Path]:
    """Absolute paths of the shards of `split`, in order."""
    split_rows(out_dir, manifest, split)
    return [Path(out_dir) / s["file"] for s in manifest["splits"][split]["shards"]]


def manifest_projection(manifest: dict[str, Any]) -> Any:
    """The `SphericalProjection` a dataset was converted with; None for ring rows (no fixed pitch)."""
    from mf360.projection.spherical import SphericalProjection

    options = manifest.get("options", {})
    if options.get("rows", "elevation") != "elevation" or "fov_up_deg" not in options:
        return None
    height, width = manifest["tensors"]["range_m"]["shape"]
    return SphericalProjection(
        int(height), int(width), float(options["fov_up_deg"]), float(options["fov_down_deg"])
    )


def check_complete(
    manifest: dict[str, Any], root: str | Path, allow_incomplete: bool = False
) -> str | None:
    """Refuse the shards of an interrupted conversion unless `allow_incomplete`.

    Returns:
        None for a complete conversion; with `allow_incomplete`, a warning with the counts.
    Raises:
        ManifestError: the conversion is incomplete and `allow_incomplete` is off.
    """
    if manifest.get("complete"):
        return None
    shards = sum(len(s["shards"]) for s in manifest.get("splits", {}).values())
    frames = sum(s.get("frames", 0) for s in manifest.get("splits", {}).values())
    planned = manifest.get("planned")
    counts = (
        f"{shards} of {planned['shards']} shard(s), {frames} of {planned['frames']} frame(s)"
        if planned
        else f"{shards} shard(s), {frames} frame(s) so far"
    )
    if not allow_incomplete:
        raise ManifestError(
            f"{root}: the conversion is incomplete ({counts}); run the same `mf360 convert` "
            "command again to finish it, or pass --allow-incomplete to use what is there"
        )
    return f"warning: {root}: using an incomplete conversion ({counts})"


def reason_kind(reason: str) -> str:
    """A skip reason without the frame-specific parts (paths, line numbers), so equal problems group."""
    head, sep, rest = reason.partition(": ")
    text = rest if sep and "/" in head else reason
    return re.sub(r"\S*/\S*|\(line \d+\)", "...", text)[:80]


def skip_summary(skipped: list[dict[str, Any]], top: int = 5) -> list[tuple[str, int]]:
    """(reason, frames) of the most common skip reasons, most frequent first.

    Reasons that differ only in numbers (file sizes, frame ids) count as one; the first one
    met stands for them.
    """
    counts: Counter[str] = Counter()
    example: dict[str, str] = {}
    for s in skipped:
        kind = reason_kind(s["reason"])
        key = re.sub(r"\d+(\.\d+)?", "#", kind)
        counts[key] += 1
        example.setdefault(key, kind)
    return [(example[key], n) for key, n in counts.most_common(top)]
