"""`manifest.json`: what a converted dataset holds, how it was made, and its normalisation statistics.

```
{
  "schema_version": 2, "mf360_version": "0.1.0", "source_root": "/data/KITTI-360",
  "options": {...every conversion option, "channels": ["range_m", "intensity", "height_m"]...},
  "tensors": {"range_m": {"shape": [64, 1024], "dtype": "float32"}, ...},
  "channels": [{"name": "range_m", "unit": "m", "dtype": "float32", "kind": "continuous", ...}, ...],
  "cameras": {"names": ["image_02", "image_03"], "mode": "crop", ...coverage...},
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

`stats` has one entry per stored continuous channel; `camera` only when the shards hold cameras
(absent: converted with `--cameras none`). `Manifest` and `ShardEntry` are the typed views
readers use (`load_manifest`, `as_manifest`); they also answer `manifest["key"]` like the JSON
dict they wrap (`.raw`), which `read_manifest` returns for code that edits it.

Each shard entry also holds `digests` (per row group and footer, see mf360/shards/verified_shard.py),
which every reader checks. Readers use only complete conversions unless told otherwise
(`check_complete`).

Statistics are over valid pixels of the train split only (LiDAR: range > 0; camera: camera_valid),
in physical units (metres, intensity as recorded, camera in 0..255).
"""

from __future__ import annotations

import json
import re
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mf360._io import write_text_atomic
from mf360.channels import CHANNELS, model_inputs
from mf360.shards.fs import shard_base, shard_location
from mf360.shards.record import (
    SCHEMA_VERSION,
    TensorSpec,
    schema_version_message,
)
from mf360.shards.stats import ChannelSums, frame_sums, stats_from_sums  # noqa: F401 (re-exported)

if TYPE_CHECKING:
    from mf360.projection.spherical import SphericalProjection

MANIFEST_NAME = "manifest.json"
SPLITS = ("train", "val", "test")


class ManifestError(ValueError):
    """A manifest is missing, unreadable, or from an incompatible schema version; names the file."""


def write_manifest(out_dir: str | Path, manifest: Mapping[str, Any]) -> Path:
    path = Path(out_dir) / MANIFEST_NAME
    write_text_atomic(path, json.dumps(raw_manifest(manifest), indent=2, sort_keys=False) + "\n")
    return path


class _RawView(Mapping[str, Any]):
    """`view["key"]`, `view.get`, `{**view}`: the JSON dict behind a typed view."""

    raw: dict[str, Any]

    def __getitem__(self, key: str) -> Any:
        return self.raw[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.raw)

    def __len__(self) -> int:
        return len(self.raw)

    def to_json(self) -> dict[str, Any]:
        """The JSON dict (the same object: do not modify it)."""
        return self.raw


@dataclass(frozen=True, eq=False)
class ShardEntry(_RawView):
    """One shard of a split as the manifest records it.

    Attributes:
        file: path relative to the dataset folder.
        rows, row_groups, bytes: counts of the file.
        sha256: of the whole file; `digests`: per row group and footer (mf360.shards.verified_shard).
        frames_digest: fingerprint of the frames planned into it (resume).
        skipped: frames of its plan that were not converted, with the reasons.
        raw: the JSON dict.
    """

    file: str
    rows: int
    row_groups: int
    bytes: int
    sha256: str
    digests: dict[str, Any] | None
    frames_digest: str
    skipped: tuple[dict[str, Any], ...]
    raw: dict[str, Any] = field(repr=False)

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> ShardEntry:
        raw = dict(data.raw if isinstance(data, ShardEntry) else data)
        return cls(
            file=raw["file"],
            rows=int(raw["rows"]),
            row_groups=int(raw.get("row_groups", 0)),
            bytes=int(raw.get("bytes", 0)),
            sha256=raw.get("sha256", ""),
            digests=raw.get("digests"),
            frames_digest=raw.get("frames_digest", ""),
            skipped=tuple(raw.get("skipped", ())),
            raw=raw,
        )

    def sums(self) -> tuple[ChannelSums | None, ChannelSums | None]:
        """Its statistics sums (continuous channels, camera); None where not recorded."""
        lidar, camera = self.raw.get("lidar_sums"), self.raw.get("camera_sums")
        return (
            ChannelSums.from_json(lidar) if lidar else None,
            ChannelSums.from_json(camera) if camera else None,
        )


@dataclass(frozen=True, eq=False)
class Manifest(_RawView):
    """A converted dataset's `manifest.json`, typed (module docstring); `raw` is the JSON dict.

    Attributes:
        raw: the JSON dict (what `write_manifest` writes).
        path: the file it was read from (None for one built in memory).
    """

    raw: dict[str, Any] = field(repr=False)
    path: Path | None = None

    @property
    def schema_version(self) -> int | None:
        return self.raw.get("schema_version")

    @property
    def options(self) -> dict[str, Any]:
        return self.raw.get("options", {})

    @property
    def complete(self) -> bool:
        return bool(self.raw.get("complete"))

    @property
    def specs(self) -> dict[str, TensorSpec]:
        """Every tensor column's shape and dtype, in column order."""
        return {
            name: TensorSpec(tuple(t["shape"]), t["dtype"])
            for name, t in self.raw["tensors"].items()
        }

    @property
    def channels(self) -> tuple[str, ...]:
        """The registry channels the shards hold, in column order."""
        return tuple(name for name in self.raw["tensors"] if name in CHANNELS)

    @property
    def lidar_channels(self) -> tuple[str, ...]:
        """The stored model-input channels: the loader's stacked `lidar`, the model's input."""
        return model_inputs(self.channels)

    @property
    def has_camera(self) -> bool:
        return "camera" in self.raw["tensors"]

    @property
    def cameras(self) -> tuple[str, ...]:
        """Names of the converted cameras; () for LiDAR-only shards."""
        if not self.has_camera:
            return ()
        return tuple(self.raw.get("cameras", {}).get("names", ()))

    @property
    def projection(self) -> SphericalProjection | None:
        return manifest_projection(self)

    @property
    def splits(self) -> dict[str, tuple[ShardEntry, ...]]:
        """Split name -> its shards, in order."""
        return {
            name: tuple(ShardEntry.from_json(e) for e in split["shards"])
            for name, split in self.raw.get("splits", {}).items()
        }

    def entries(self, split: str) -> tuple[ShardEntry, ...]:
        """The shards of `split`; ManifestError naming the splits it has for another name."""
        if split not in self.raw.get("splits", {}):
            where = self.path or "the manifest"
            raise ManifestError(
                f"{where}: no split {split!r}; have {', '.join(self.raw.get('splits', {}))}"
            )
        return tuple(ShardEntry.from_json(e) for e in self.raw["splits"][split]["shards"])

    def split_rows(self, split: str) -> int:
        """Frames in `split` (0 for a split that conversion left empty)."""
        return sum(e.rows for e in self.entries(split))


def as_manifest(manifest: Mapping[str, Any]) -> Manifest:
    """A `Manifest` for a manifest dict (or the same `Manifest`)."""
    return manifest if isinstance(manifest, Manifest) else Manifest(dict(manifest))


def raw_manifest(manifest: Mapping[str, Any]) -> dict[str, Any]:
    """The JSON dict of a `Manifest` or a manifest dict."""
    return manifest.raw if isinstance(manifest, Manifest) else dict(manifest)


def read_manifest(out_dir: str | Path) -> dict[str, Any]:
    """The JSON dict of `load_manifest(out_dir)` (for code that edits or re-serialises it)."""
    return load_manifest(out_dir).raw


def load_manifest(out_dir: str | Path) -> Manifest:
    """Load and check `OUT_DIR/manifest.json` (or a manifest file given directly).

    Raises:
        ManifestError: missing, unreadable, or of another schema version ("re-convert").
    """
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
    if not isinstance(manifest, dict):
        raise ManifestError(f"{path}: not a manifest (the JSON is not an object)")
    version = manifest.get("schema_version")
    if version != SCHEMA_VERSION:
        raise ManifestError(schema_version_message(path, version))
    return Manifest(manifest, path)


def manifest_specs(manifest: Mapping[str, Any]) -> dict[str, TensorSpec]:
    return as_manifest(manifest).specs


def split_rows(out_dir: str | Path, manifest: Mapping[str, Any], split: str) -> int:
    """Frames in `split` (0 for a split that conversion left empty).

    Raises:
        ManifestError: the manifest has no split of that name (naming the ones it has).
    """
    if split not in manifest["splits"]:
        raise ManifestError(f"{out_dir}: no split {split!r}; have {', '.join(manifest['splits'])}")
    return as_manifest(manifest).split_rows(split)


def shard_paths(
    out_dir: str | Path, manifest: Mapping[str, Any], split: str
) -> list[Path] | list[str]:
    """Absolute paths of the shards of `split`, in order (URLs for a dataset URL or a streamed
    cache folder: `mf360.shards.fs.shard_base`)."""
    split_rows(out_dir, manifest, split)
    base = shard_base(out_dir)
    return [shard_location(base, e.file) for e in as_manifest(manifest).entries(split)]  # type: ignore[return-value]


def manifest_projection(manifest: Mapping[str, Any]) -> SphericalProjection | None:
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
    manifest: Mapping[str, Any], root: str | Path, allow_incomplete: bool = False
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
