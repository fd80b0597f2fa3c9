"""The driver of a conversion: open the dataset, plan, keep finished shards, write the rest, the manifest.

How it stays deterministic and resumable:
- The plan (which frame goes to which split and shard) is a pure function of the dataset listing and
  the options (`plan.py`). A frame's split is drawn from a hash of (seed, sequence, frame), so
  converting sequences in separate jobs gives the same split as one job.
- Shard boundaries are the plan's; a shard is written by one process from its frames in plan order
  (`shard.py`): by a worker converting the whole shard (while later shards keep the other workers
  busy, `_worker_shards`), else by the parent from the frames the workers convert. Either way the
  bytes do not depend on `--workers`. Each shard is written under a temporary name and renamed
  when complete.
- After every shard, `manifest.json` (with `"complete": false`) records it with its checksum, its
  skipped frames and its statistics sums. A rerun keeps every recorded shard whose file still has
  that checksum and redoes the rest.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from mf360 import __version__
from mf360._imageio import check_decoder
from mf360.channels import CHANNELS, continuous, ordered
from mf360.datasets import open_source
from mf360.datasets.base import FrameSource, SourceError
from mf360.shards.convert.config import ConvertConfig, ConvertError, Skip
from mf360.shards.convert.frame import FrameConverter, _work, _work_shard, convert_frame
from mf360.shards.convert.outdir import (
    _prepare_out_dir,
    _remove_unplanned,
    _reusable,
)
from mf360.shards.convert.plan import Plan, PlannedShard, make_plan
from mf360.shards.convert.pool import WorkerPool
from mf360.shards.convert.shard import staged_path, write_shard
from mf360.shards.manifest import (
    SPLITS,
    ChannelSums,
    skip_summary,
    stats_from_sums,
    write_manifest,
)
from mf360.shards.record import (
    SCHEMA_VERSION,
    TensorSpec,
    tensor_specs,
)


@dataclass
class ConvertResult:
    manifest: dict[str, Any]
    shards_written: int
    shards_kept: int
    skipped: list[Skip]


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
    try:
        check_decoder()  # the environment's choice, before any work
    except ValueError as err:
        raise ConvertError(str(err)) from None
    source = _open_source(config)
    config = config.for_source(source)
    previous = _prepare_out_dir(config)
    try:
        plan = make_plan(config, source)
    except SourceError as err:
        raise ConvertError(str(err)) from None
    if plan.num_frames == 0:
        raise ConvertError(
            f"{config.root}: no convertible frames (all unpaired, or no sequence in the chosen splits)"
        )
    keep = _reusable(config.out_dir, previous, plan)
    if previous is not None or config.overwrite:
        _remove_unplanned(config.out_dir, plan)
    probe = _build_converter(config, source, plan)
    cam_h, cam_w = probe.camera_shape() or (None, None)  # None: LiDAR only, no camera columns
    specs = tensor_specs(config.height, config.width, cam_h, cam_w, config.channels)
    cameras = probe.coverage()
    classes = _class_table(config, source)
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
        return _build_manifest(config, plan, specs, entries, complete, cameras, classes)

    write_manifest(config.out_dir, manifest(complete=False))
    metadata = _shard_metadata(config, classes)

    def record(shard: PlannedShard, entry: dict[str, Any]) -> None:
        entries[shard.file] = entry
        write_manifest(config.out_dir, manifest(complete=False))

    _convert_shards(config, probe, todo, specs, metadata, on_frame, record)
    final = manifest(complete=True)
    write_manifest(config.out_dir, final)
    check_skips(final, config.max_skip_fraction)
    return ConvertResult(
        final, len(todo), len(plan.shards) - len(todo), [Skip(**s) for s in final["skipped"]]
    )


def _open_source(config: ConvertConfig) -> FrameSource:
    """The dataset of `config.root` (`config.dataset`, or detected); a bad root is a `ConvertError`."""
    try:
        return open_source(config.root, config.dataset)
    except SourceError as err:
        raise ConvertError(str(err)) from None


def _build_converter(config: ConvertConfig, source: FrameSource, plan: Plan) -> FrameConverter:
    """The per-frame converter, with one camera matcher per calibration group of the plan.

    A projection or camera set-up that cannot work is a `ConvertError` naming the calibration.
    """
    groups = list(dict.fromkeys(source.calibration_group(r) for s in plan.shards for r in s.frames))
    try:
        return FrameConverter(config, source, groups)
    except ValueError as err:  # e.g. a FOV that a camera does not see, an impossible size
        where = ", ".join(str(source.calibration_path(g)) for g in groups[:3])
        raise ConvertError(
            f"{where}: cannot set up the projection or camera matching: {err}"
        ) from None


def _worker_shards(shards: Sequence[PlannedShard], workers: int) -> int:
    """How many of `shards` (from the first) workers convert whole; the rest go frame by frame.

    A shard goes to one worker only while the frames after it keep the other `workers - 1` busy
    at least as long (frames after shard i >= (workers - 1) x its frames). From the first shard
    that fails, the shards' frames are shared by all workers: the end of a conversion keeps every
    worker busy, and a conversion of few shards is as parallel as its frames.
    """
    after = sum(len(s.frames) for s in shards)
    for i, shard in enumerate(shards):
        after -= len(shard.frames)
        if after < (workers - 1) * len(shard.frames):
            return i
    return len(shards)


def _convert_shards(
    config: ConvertConfig,
    probe: FrameConverter,
    todo: list[PlannedShard],
    specs: dict[str, TensorSpec],
    metadata: dict[str, Any],
    on_frame: Callable[[], None] | None,
    record: Callable[[PlannedShard, dict[str, Any]], None],
) -> None:
    """Convert and write the shards `todo`; `record(shard, entry)` as each one is in place.

    - 1 worker: everything in this process (the shard writer's thread compresses meanwhile).
    - Else the first `_worker_shards` shards are whole-shard tasks: a worker converts and writes
      the shard (statistics, encoding and compression included) under a staged name and returns
      only its entry; this process renames the file into place and records it, in whatever order
      they finish. The remaining shards are written by this process from frames that the workers
      convert (in plan order, at most 4 per worker in flight), queued after the shard tasks.
    Shard boundaries are the plan's and each shard is written from its frames in order by one
    process, so the bytes do not depend on `--workers`.
    """
    if not todo:
        return
    if config.workers <= 1:
        results = (convert_frame(probe, ref, shard.split) for shard in todo for ref in shard.frames)
        for shard in todo:
            record(shard, write_shard(config, shard, specs, metadata, results, on_frame))
        return
    whole = _worker_shards(todo, config.workers)
    with WorkerPool(config.workers, probe) as pool:
        running = {
            shard.file: (shard, pool.submit(_work_shard, (shard, specs, metadata), shard.frames[0]))
            for shard in todo[:whole]
        }
        reported = 0

        def poll() -> None:
            """Record the finished whole-shard tasks; progress of their frames."""
            nonlocal reported
            for file, (shard, future) in list(running.items()):
                if future.done():
                    entry = pool.result(future, shard.frames[0])
                    if entry["rows"]:
                        os.replace(staged_path(config.out_dir, file), config.out_dir / file)
                    del running[file]
                    record(shard, entry)
            if on_frame is not None:
                now = pool.frames_done
                for _ in range(now - reported):
                    on_frame()
                reported = max(reported, now)

        tail = [(ref, shard.split) for shard in todo[whole:] for ref in shard.frames]
        window = max(4, 4 * config.workers)
        results = pool.ordered(_work, tail, window, lambda task: task[0], poll)
        for shard in todo[whole:]:
            record(shard, write_shard(config, shard, specs, metadata, results, on_frame))
        while running:
            shard, future = next(iter(running.values()))
            pool.result(future, shard.frames[0], poll)
            poll()


def _class_table(config: ConvertConfig, source: FrameSource) -> dict[str, Any] | None:
    """The class table of the `label` channel (names, raw -> training ids, colours, source), if stored.

    Raises:
        ConvertError: `label` asked for from a dataset without labels.
    """
    assert config.channels is not None
    if "label" not in config.channels:
        return None
    if source.class_map is None:
        raise ConvertError(f"{config.root}: the label channel needs labels; {source.name} has none")
    return source.class_map.to_json()


def _shard_metadata(config: ConvertConfig, classes: dict[str, Any] | None) -> dict[str, Any]:
    """What every shard file records about its making.

    Shards carry the options that define their content (and the class table of a `label`
    channel); the partition (`sequences`) is left out so that partitioned jobs write the same
    bytes as one job.
    """
    content_options = {k: v for k, v in config.recorded_options().items() if k != "sequences"}
    extra = {} if classes is None else {"classes": classes}
    return {"options": content_options, "mf360_version": __version__, **extra}


def _build_manifest(
    config: ConvertConfig,
    plan: Plan,
    specs: dict[str, TensorSpec],
    entries: dict[str, dict[str, Any]],
    complete: bool,
    cameras: dict[str, Any],
    classes: dict[str, Any] | None = None,
) -> dict[str, Any]:
    splits: dict[str, Any] = {}
    lidar = ChannelSums.zeros(len(continuous(config.channels)))
    camera = ChannelSums.zeros(3) if config.cameras else None
    skipped = [s.to_json() for s in plan.skipped]
    for split in SPLITS:
        shards = [entries[s.file] for s in plan.shards if s.split == split and s.file in entries]
        for entry in shards:
            skipped.extend(entry["skipped"])
            if split == "train":
                lidar = lidar.merge(ChannelSums.from_json(entry["lidar_sums"]))
                if camera is not None:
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
        **({} if classes is None else {"classes": classes}),
        "skipped": skipped,
        "planned": {
            "shards": len(plan.shards),
            "frames": sum(len(s.frames) for s in plan.shards),
        },
        "complete": complete,
    }
