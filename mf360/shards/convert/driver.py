"""The driver of a conversion: open the dataset, plan, keep finished shards, write the rest, the manifest.

How it stays deterministic and resumable:
- The plan (which frame goes to which split and shard) is a pure function of the dataset listing and
  the options (`plan.py`). A frame's split is drawn from a hash of (seed, sequence, frame), so
  converting sequences in separate jobs gives the same split as one job.
- Workers only compute rows (`frame.py`); the parent writes them in plan order, so bytes do not
  depend on `--workers`. Each shard is written under a temporary name and renamed when complete.
- After every shard, `manifest.json` (with `"complete": false`) records it with its checksum, its
  skipped frames and its statistics sums. A rerun keeps every recorded shard whose file still has
  that checksum and redoes the rest.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mf360 import __version__
from mf360.channels import CHANNELS, DEFAULT_STORED, continuous, ordered
from mf360.kitti360.calibration import Calibration, CalibrationError, load_calibration
from mf360.kitti360.layout import FrameRef, Kitti360Root, open_root
from mf360.shards.convert.config import ConvertConfig, ConvertError, Skip
from mf360.shards.convert.frame import FrameConverter, _init_worker
from mf360.shards.convert.plan import Plan, PlannedShard, make_plan
from mf360.shards.convert.pool import _ordered_results, _stop_executor
from mf360.shards.integrity import describe_shard
from mf360.shards.manifest import (
    MANIFEST_NAME,
    SPLITS,
    ChannelSums,
    frame_sums,
    read_manifest,
    skip_summary,
    stats_from_sums,
    write_manifest,
)
from mf360.shards.record import (
    SCHEMA_VERSION,
    FrameRecord,
    TensorSpec,
    tensor_specs,
)
from mf360.shards.writer import ShardWriter


@dataclass
class ConvertResult:
    manifest: dict[str, Any]
    shards_written: int
    shards_kept: int
    skipped: list[Skip]


def _frame_sums(
    record: FrameRecord, channels: tuple[str, ...] = DEFAULT_STORED
) -> tuple[ChannelSums, ChannelSums | None]:
    """One record's statistics sums (`mf360.shards.manifest.frame_sums`)."""
    return frame_sums(record.tensors, channels)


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


def check_out_dir(config: ConvertConfig) -> None:
    """OUT must not be the source root or inside it (its shards would mix with the data), unless `force`."""
    root, out = config.root.resolve(), config.out_dir.resolve()
    if not config.force and (out == root or root in out.parents):
        raise ConvertError(
            f"{config.out_dir}: the output folder is inside the source root {config.root}; "
            "choose another folder (or pass --force)"
        )


def check_skips(manifest: dict[str, Any], max_fraction: float) -> None:
    """Fail a conversion that converted nothing, or lost more than `max_fraction` of its frames to one reason.

    Raises:
        ConvertError: with the most common reason(s) and counts.
    """
    skipped = manifest["skipped"]
    converted = sum(s["frames"] for s in manifest["splits"].values())
    total = converted + len(skipped)
    top = skip_summary(skipped, top=3)
    if converted == 0:
        reasons = "; ".join(f"{n} x {r}" for r, n in top) or "no frames"
        raise ConvertError(f"all {total} frames skipped: {reasons}")
    if top and top[0][1] > max_fraction * total:
        reason, count = top[0]
        raise ConvertError(
            f"{count} of {total} frames ({100 * count / total:.0f} %) skipped for one reason: {reason}; "
            f"the shards were written, but this looks like a problem with the data or calibration "
            f"(limit: --max-skip-fraction {max_fraction})"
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
        raise ConvertError(
            f"{out_dir} holds a conversion made with other options ({what}); pass --overwrite to replace it"
        )
    return previous


def run_conversion(
    config: ConvertConfig,
    on_frame: Callable[[], None] | None = None,
    on_plan: Callable[[int, int], None] | None = None,
) -> ConvertResult:
    """Convert `config.root` into `config.out_dir`; resumes an interrupted run of the same options.

    Args:
        config: every option.
        on_frame: called once per frame finished (converted or skipped), for progress bars.
        on_plan: called once with (frames to do now, frames already done in kept shards).
    """
    dataset, calib = _open_dataset(config)
    previous = _prepare_out_dir(config)
    plan = make_plan(config, dataset)
    if plan.num_frames == 0:
        raise ConvertError(
            f"{config.root}: no convertible frames (all unpaired, or no sequence in the chosen splits)"
        )
    keep = _reusable(config.out_dir, previous, plan)
    if previous is not None or config.overwrite:
        _remove_unplanned(config.out_dir, plan)
    probe = _build_converter(config, calib)
    cam_h, cam_w = probe.camera_shape()
    specs = tensor_specs(config.height, config.width, cam_h, cam_w, config.channels)
    cameras = probe.coverage()
    entries: dict[str, dict[str, Any]] = {
        s.file: keep[s.file] for s in plan.shards if s.file in keep
    }
    todo = [s for s in plan.shards if s.file not in entries]
    if on_plan:
        on_plan(
            sum(len(s.frames) for s in todo),
            sum(len(s.frames) for s in plan.shards) - sum(len(s.frames) for s in todo),
        )

    def manifest(complete: bool) -> dict[str, Any]:
        return _build_manifest(config, plan, specs, entries, complete, cameras)

    write_manifest(config.out_dir, manifest(complete=False))
    tasks = [(ref, shard.split) for shard in todo for ref in shard.frames]
    executor, results = _start_results(config, probe, tasks)
    metadata = _shard_metadata(config)
    try:
        for shard in todo:
            entries[shard.file] = _write_shard(config, shard, specs, metadata, results, on_frame)
            write_manifest(config.out_dir, manifest(complete=False))
    finally:
        if executor is not None:
            _stop_executor(executor)
    final = manifest(complete=True)
    write_manifest(config.out_dir, final)
    check_skips(final, config.max_skip_fraction)
    return ConvertResult(
        final, len(todo), len(plan.shards) - len(todo), [Skip(**s) for s in final["skipped"]]
    )


def _open_dataset(config: ConvertConfig) -> tuple[Kitti360Root, Calibration]:
    """The dataset root and its calibration; a bad root is a `ConvertError` naming the path."""
    try:
        dataset = open_root(config.root)
        calib = load_calibration(dataset.calibration_dir)
    except (CalibrationError, ValueError) as err:
        raise ConvertError(str(err)) from None
    return dataset, calib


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
    for stale in out_dir.glob("*/.shard-*.parquet.partial"):
        stale.unlink()  # leftovers of a killed run; never valid
    return previous


def _remove_unplanned(out_dir: Path, plan: Plan) -> None:
    """Remove the shards of an earlier run that the current plan no longer has.

    Frames came or went, or --overwrite changed the options: afterwards a glob over the folder
    sees only the shards the manifest lists.
    """
    planned_files = {s.file for s in plan.shards}
    for old in out_dir.glob("*/shard-*.parquet"):
        if old.relative_to(out_dir).as_posix() not in planned_files:
            old.unlink()


def _build_converter(config: ConvertConfig, calib: Calibration) -> FrameConverter:
    """The per-frame converter; a projection or camera set-up that cannot work is a `ConvertError`."""
    try:
        return FrameConverter(config, calib)
    except ValueError as err:  # e.g. a FOV that a camera does not see, an impossible size
        raise ConvertError(
            f"{calib.source}: cannot set up the projection or camera matching: {err}"
        ) from None


def _start_results(
    config: ConvertConfig, probe: FrameConverter, tasks: list[tuple[FrameRef, str]]
) -> tuple[ProcessPoolExecutor | None, Iterator[FrameRecord | Skip]]:
    """The results of `tasks` in plan order: from worker processes, or in this one with 1 worker."""
    if config.workers <= 1:
        return None, (probe(ref, split) for ref, split in tasks)
    # The converter is built once here and sent to the workers: its camera matcher costs seconds.
    executor = ProcessPoolExecutor(
        config.workers,
        mp_context=mp.get_context("spawn" if os.name == "nt" else "forkserver"),
        initializer=_init_worker,
        initargs=(probe,),
    )
    return executor, _ordered_results(executor, tasks, max(4, 4 * config.workers))


def _shard_metadata(config: ConvertConfig) -> dict[str, Any]:
    """What every shard file records about its making.

    Shards carry the options that define their content; the partition (`sequences`) is left out
    so that partitioned jobs write the same bytes as one job.
    """
    content_options = {k: v for k, v in config.recorded_options().items() if k != "sequences"}
    return {"options": content_options, "mf360_version": __version__}


def _write_shard(
    config: ConvertConfig,
    shard: PlannedShard,
    specs: dict[str, TensorSpec],
    metadata: dict[str, Any],
    results: Iterator[FrameRecord | Skip],
    on_frame: Callable[[], None] | None,
) -> dict[str, Any]:
    """Write one planned shard from the next results; returns its manifest entry.

    A shard whose frames were all skipped writes no file (an entry with 0 rows).
    """
    out_dir = config.out_dir
    writer = ShardWriter(
        out_dir / shard.file, specs, config.row_group_size, metadata, cameras=config.cameras
    )
    lidar, camera = ChannelSums.zeros(len(continuous(config.channels))), ChannelSums.zeros(3)
    skipped: list[Skip] = []
    try:
        for _ in shard.frames:
            result = next(results)
            if isinstance(result, Skip):
                skipped.append(result)
            else:
                writer.add(result)
                frame_lidar, frame_camera = _frame_sums(result, config.channels)
                lidar, camera = lidar.merge(frame_lidar), camera.merge(frame_camera)
            if on_frame:
                on_frame()
    except BaseException:
        writer.abort()
        raise
    if writer.num_rows == 0:
        writer.abort()
        info = None
    else:
        info = writer.close(relative_to=out_dir).to_json()
    return {
        **(info or {"file": shard.file, "rows": 0, "row_groups": 0, "bytes": 0, "sha256": ""}),
        "frames_digest": shard.frames_digest,
        "skipped": [s.to_json() for s in skipped],
        "lidar_sums": lidar.to_json(),
        "camera_sums": camera.to_json(),
    }


def _build_manifest(
    config: ConvertConfig,
    plan: Plan,
    specs: dict[str, TensorSpec],
    entries: dict[str, dict[str, Any]],
    complete: bool,
    cameras: dict[str, Any],
) -> dict[str, Any]:
    splits: dict[str, Any] = {}
    lidar, camera = ChannelSums.zeros(len(continuous(config.channels))), ChannelSums.zeros(3)
    skipped = [s.to_json() for s in plan.skipped]
    for split in SPLITS:
        shards = [entries[s.file] for s in plan.shards if s.split == split and s.file in entries]
        for entry in shards:
            skipped.extend(entry["skipped"])
            if split == "train":
                lidar = lidar.merge(ChannelSums.from_json(entry["lidar_sums"]))
                camera = camera.merge(ChannelSums.from_json(entry["camera_sums"]))
        written = [e for e in shards if e["rows"] > 0]
        splits[split] = {"frames": sum(e["rows"] for e in written), "shards": written}
    skipped.sort(key=lambda s: (s["sequence"], s["frame"]))
    return {
        "schema_version": SCHEMA_VERSION,
        "mf360_version": __version__,
        "source_root": str(config.root.resolve()),
        "options": config.recorded_options(),
        "tensors": {
            name: {"shape": list(spec.shape), "dtype": spec.dtype} for name, spec in specs.items()
        },
        "channels": [CHANNELS[name].describe() for name in ordered(config.channels)],
        "splits": splits,
        "stats": stats_from_sums(lidar, camera, continuous(config.channels)),
        "cameras": cameras,
        "skipped": skipped,
        "planned": {
            "shards": len(plan.shards),
            "frames": sum(len(s.frames) for s in plan.shards),
        },
        "complete": complete,
    }
