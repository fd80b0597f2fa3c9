"""The output folder of a conversion: where it may be, what an earlier run left, what is kept.

A rerun with the same options resumes: every shard that the earlier manifest records, that holds
the frames planned now and whose file still has its checksum is kept; leftovers are removed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mf360.shards.convert.config import ConvertConfig, ConvertError
from mf360.shards.convert.plan import Plan
from mf360.shards.convert.shard import stale_staged
from mf360.shards.manifest import MANIFEST_NAME, read_manifest
from mf360.shards.verified_shard import describe_shard


def check_out_dir(config: ConvertConfig) -> None:
    """OUT must not be the source root or inside it (its shards would mix with the data), unless `force`."""
    root, out = config.root.resolve(), config.out_dir.resolve()
    if not config.force and (out == root or root in out.parents):
        raise ConvertError(
            f"{config.out_dir}: the output folder is inside the source root {config.root}; "
            "choose another folder (or pass --force)"
        )


def _check_previous(config: ConvertConfig, out_dir: Path) -> dict[str, Any] | None:
    if not (out_dir / MANIFEST_NAME).exists():
        return None
    try:
        previous = read_manifest(out_dir)
    except ValueError as err:
        if config.overwrite:
            return None
        raise ConvertError(f"{err}; pass --overwrite to replace the dataset") from None
    if config.overwrite:
        return None
    old, new = previous.get("options", {}), config.recorded_options()
    changed = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if changed or previous.get("source_root") != str(config.root.resolve()):
        what = (
            ", ".join(f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in changed)
            or "the source root"
        )
        hint = (
            " or --tensor-encoding binary to resume one made with it (the default of earlier versions)"
            if "tensor_encoding" in changed and old.get("tensor_encoding") is None
            else ""
        )
        raise ConvertError(
            f"{out_dir} holds a conversion made with other options ({what}); pass --overwrite to "
            f"replace it{hint}"
        )
    return previous


def _prepare_out_dir(config: ConvertConfig) -> dict[str, Any] | None:
    """Create OUT, check an earlier conversion there, drop a killed run's leftovers.

    Returns:
        The earlier run's manifest when it may be resumed, else None.
    """
    out_dir = config.out_dir
    check_out_dir(config)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConvertError(f"{out_dir}: cannot create the output folder: {err.strerror}") from None
    previous = _check_previous(config, out_dir)
    for stale in [*out_dir.glob("*/.shard-*.parquet.partial"), *stale_staged(out_dir)]:
        stale.unlink()  # leftovers of a killed run; never valid
    return previous


def _reusable(
    out_dir: Path, previous: dict[str, Any] | None, plan: Plan
) -> dict[str, dict[str, Any]]:
    """Shards of an earlier run that hold the frames planned now and are intact (checksum).

    Their digests are recomputed from the file, so a damaged manifest entry is repaired too.
    """
    if previous is None:
        return {}
    planned = {s.file: s.frames_digest for s in plan.shards}
    keep = {}
    for split in previous.get("splits", {}).values():
        for entry in split["shards"]:
            path = out_dir / entry["file"]
            if (
                planned.get(entry["file"]) == entry.get("frames_digest")
                and path.is_file()
                and path.stat().st_size == entry["bytes"]
            ):
                try:
                    described = describe_shard(path)
                except (OSError, ValueError):
                    continue  # unreadable: redo it
                if described["sha256"] == entry["sha256"]:
                    keep[entry["file"]] = {**entry, **described}
    return keep


def _remove_unplanned(out_dir: Path, plan: Plan) -> None:
    """Remove the shards of an earlier run that the current plan no longer has.

    Frames came or went, or --overwrite changed the options: afterwards a glob over the folder
    sees only the shards the manifest lists.
    """
    planned_files = {s.file for s in plan.shards}
    for old in out_dir.glob("*/shard-*.parquet"):
        if old.relative_to(out_dir).as_posix() not in planned_files:
            old.unlink()
