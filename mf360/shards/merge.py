"""Join conversions of disjoint sequence partitions (`mf360 convert --sequences ...`) into one dataset.

Each part must be complete and made with the same options apart from `sequences`. Shards are
hard-linked (copied across file systems) into `OUT/<split>/shard-NNNNN.parquet`, numbered in the
order of the parts' first sequence; their bytes are unchanged, and the normalisation statistics are
recombined exactly from the per-shard sums. Every part's shards are checked against their manifest
before anything is written, and the merged manifest's checksums and digests are computed from the
files it lists (never copied). The manifest is written last: a failed merge leaves no manifest.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from mf360.channels import continuous
from mf360.shards.manifest import (
    MANIFEST_NAME,
    SPLITS,
    ChannelSums,
    Manifest,
    ShardEntry,
    load_manifest,
    stats_from_sums,
    write_manifest,
)
from mf360.shards.verified_shard import describe_shard, fix_hint


class MergeError(ValueError):
    """The parts cannot be joined; the message names the part."""


def merge_datasets(parts: list[Path], out_dir: Path) -> dict[str, Any]:
    """Merge the converted datasets in `parts` into `out_dir`; returns the merged manifest."""
    if not parts:
        raise MergeError("nothing to merge: give at least one converted folder")
    for part in parts:
        if part.resolve() == out_dir.resolve():
            raise MergeError(f"{out_dir}: the output folder must not be one of the parts")
    manifests = [(part, load_manifest(part)) for part in parts]
    for part, manifest in manifests:
        if not manifest.complete:
            raise MergeError(
                f"{part}: conversion is incomplete; run its convert command again first"
            )
    base_part, base = manifests[0]
    base_opts = {k: v for k, v in base.options.items() if k != "sequences"}
    seen: dict[str, Path] = {}
    for part, manifest in manifests:
        opts = {k: v for k, v in manifest.options.items() if k != "sequences"}
        if opts != base_opts or manifest["tensors"] != base["tensors"]:
            diff = sorted(k for k in set(opts) | set(base_opts) if opts.get(k) != base_opts.get(k))
            raise MergeError(
                f"{part}: made with other options than {base_part} ({', '.join(diff) or 'tensor shapes'})"
            )
        if not manifest["options"].get("sequences") and len(manifests) > 1:
            raise MergeError(
                f"{part}: converted without --sequences, so it holds every sequence; nothing can be merged into it"
            )
        for seq in _sequences(manifest):
            if seq in seen:
                raise MergeError(f"{part}: sequence {seq} is also in {seen[seq]}")
            seen[seq] = part

    manifests.sort(key=lambda pm: min(_sequences(pm[1]), default=""))
    for part, manifest in manifests:
        for entries in manifest.splits.values():
            for entry in entries:
                _check_source(part, manifest, entry)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / MANIFEST_NAME).unlink(missing_ok=True)  # it would describe the old files
    splits: dict[str, Any] = {}
    stats_channels = continuous(base.channels)
    lidar = ChannelSums.zeros(len(stats_channels))
    camera = ChannelSums.zeros(3) if base.has_camera else None
    for split in SPLITS:
        shards = []
        for part, manifest in manifests:
            for entry in manifest.splits.get(split, ()):
                name = f"{split}/shard-{len(shards):05d}.parquet"
                _link(part / entry.file, out_dir / name)
                written = describe_shard(out_dir / name)
                if written["sha256"] != entry.sha256:
                    (out_dir / name).unlink()
                    raise MergeError(
                        f"{part / entry.file}: changed while it was merged; {fix_hint(part, manifest)}"
                    )
                shards.append({**entry.raw, **written, "file": name})
                if split == "train":
                    entry_lidar, entry_camera = entry.sums()
                    lidar = lidar.merge(entry_lidar) if entry_lidar else lidar
                    if camera is not None and entry_camera is not None:
                        camera = camera.merge(entry_camera)
        splits[split] = {"frames": sum(s["rows"] for s in shards), "shards": shards}
    listed = {s["file"] for split in splits.values() for s in split["shards"]}
    for stale in out_dir.glob("*/shard-*.parquet"):
        if stale.relative_to(out_dir).as_posix() not in listed:
            stale.unlink()  # left by an earlier, larger merge into the same folder
    merged = {
        **base.raw,
        "source_root": sorted({m["source_root"] for _, m in manifests})[0],
        "options": {**base.options, "sequences": sorted(seen)},
        "merged_from": [str(p) for p, _ in manifests],
        "splits": splits,
        "stats": stats_from_sums(lidar, camera, stats_channels),
        "skipped": sorted(
            (s for _, m in manifests for s in m["skipped"]),
            key=lambda s: (s["sequence"], s["frame"]),
        ),
        "planned": {
            "shards": sum(len(v["shards"]) for v in splits.values()),
            "frames": sum(v["frames"] for v in splits.values()),
        },
        "complete": True,
    }
    write_manifest(out_dir, merged)
    return merged


def _check_source(part: Path, manifest: Manifest, entry: ShardEntry) -> None:
    """A part's shard must be the file its manifest describes (size and sha256 of every byte)."""
    path = part / entry.file
    hint = fix_hint(part, manifest)
    if not path.is_file():
        raise MergeError(f"{path}: shard listed in {part / MANIFEST_NAME} is missing; {hint}")
    try:
        described = describe_shard(path)
    except (OSError, ValueError) as err:  # not Parquet at all
        raise MergeError(f"{path}: unreadable shard ({err}); {hint}") from None
    if described["bytes"] != entry.bytes or described["sha256"] != entry.sha256:
        raise MergeError(
            f"{path}: content differs from its manifest: the shard is damaged or comes from another "
            f"conversion; {hint}"
        )


def _sequences(manifest: Manifest) -> set[str]:
    return set(manifest.options.get("sequences") or [])


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.partial")
    tmp.unlink(missing_ok=True)
    try:
        try:
            os.link(src, tmp)
        except OSError:
            shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
    except BaseException:
        tmp.unlink(missing_ok=True)  # disk full, Ctrl-C: no partial file
        raise
