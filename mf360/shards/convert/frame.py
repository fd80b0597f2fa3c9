"""The per-frame work of a conversion (runs in the worker processes): one frame -> one record or a skip.

The frame is read through its `FrameSource`, projected, and its images matched by the `CameraSet` of
its calibration group.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from mf360._malloc import keep_freed_memory
from mf360.channels import CHANNELS, WinningPoint, gather_channels, import_plugins, plugin_modules
from mf360.datasets.base import FrameRef, FrameSkip, FrameSource
from mf360.shards.convert.cameras import CameraSet, FrameError
from mf360.shards.convert.config import ConvertConfig, Skip
from mf360.shards.convert.plan import PlannedShard
from mf360.shards.convert.shard import Converted, write_shard
from mf360.shards.record import FrameRecord, TensorSpec
from mf360.shards.stats import frame_sums

if TYPE_CHECKING:
    from mf360.projection.spherical import Panorama

__all__ = ["FrameConverter", "convert_frame"]


class FrameConverter:
    """Turns one `FrameRef` into a `FrameRecord` (or a `Skip`); built once, sent to every worker.

    Stored channels taken from a per-point attribute of the source (`label`) are gathered from
    `FrameSource.read_point_attrs`: a file that does not fit its scan skips the frame, a frame
    without one (a sequence without labels, like SemanticKITTI's test split) gets the channel's
    empty value (0 = ignore).

    Args:
        config: the conversion's options (dataset-dependent defaults are filled from `source`).
        source: the dataset.
        groups: the calibration groups of the frames to convert (`FrameSource.calibration_group`);
            one camera matcher is built per group.

    Raises:
        ValueError: a projection or camera set-up that cannot work (bad FOV, missing calibration).
    """

    def __init__(
        self,
        config: ConvertConfig,
        source: FrameSource,
        groups: Sequence[str] = ("",),
    ) -> None:
        from mf360.projection.spherical import SphericalProjection

        config = config.for_source(source)
        assert config.cameras is not None
        self.config = config
        self.source = source
        # Modules that registered channels at run time: the workers import them when they start.
        self.plugins = plugin_modules(config.channels or ())
        # Stored channels that need a per-point attribute of the source (not the scan itself).
        self.point_attrs = tuple(
            name
            for name in config.channels or ()
            if isinstance(CHANNELS[name].gather, WinningPoint)
            and CHANNELS[name].gather.attr != "points"
        )
        self.projection = SphericalProjection(
            height=config.height,
            width=config.width,
            fov_up_deg=config.fov_up_deg,
            fov_down_deg=config.fov_down_deg,
            rows=config.rows,
        )
        self.camera_sets: dict[str, CameraSet] = {}
        if config.cameras:
            for group in dict.fromkeys(groups):
                cameras = source.rig_cameras(config.cameras, group)
                self.camera_sets[group] = CameraSet.build(config, cameras, source.camera_kind)

    def camera_shape(self) -> tuple[int, int] | None:
        """(H, W) of the camera tensor (the same for every group), None without cameras."""
        if not self.camera_sets:
            return None
        matcher = next(iter(self.camera_sets.values())).matcher
        return matcher.height, matcher.width

    def coverage(self) -> dict[str, Any]:
        """The panorama columns the cameras see (at the assumed depth), for the manifest.

        With several calibration groups (SemanticKITTI's sequences) the top level describes the
        first group and `by_calibration` each of them.
        """
        if not self.camera_sets:
            return {"names": [], "kinds": [], "mode": None}
        kind = self.source.camera_kind
        per_group = {g: c.coverage(self.config, kind) for g, c in self.camera_sets.items()}
        first = next(iter(per_group.values()))
        if len(per_group) == 1:
            return first
        return {**first, "by_calibration": per_group}

    def _gather(self, ref: FrameRef, scan: np.ndarray, pano: Panorama) -> dict[str, np.ndarray]:
        """The stored channels of one frame, from the projection and the source's point attributes.

        A per-point attribute the frame lacks (no label file in a sequence without labels) gives
        the channel's empty value at every point (`label` 0 = ignore).
        """
        attrs: dict[str, np.ndarray] = {"points": scan}
        if self.point_attrs:
            attrs.update(self.source.read_point_attrs(ref, scan.shape[0]))
            for name in self.point_attrs:
                rule = CHANNELS[name].gather
                if isinstance(rule, WinningPoint) and rule.attr not in attrs:
                    attrs[rule.attr] = np.full(scan.shape[0], rule.empty, dtype=rule.dtype)
        try:
            return gather_channels(pano, attrs, self.config.channels or ())
        except ValueError as err:
            raise FrameError(f"{ref.scan_path}: {err}") from None

    def __call__(self, ref: FrameRef, split: str) -> FrameRecord | Skip:
        try:
            points, intensity = self.source.read_scan(ref)
            if points.shape[0] == 0:
                raise FrameError(f"{ref.scan_path}: the scan is empty")
            scan = np.concatenate([points, intensity[:, None]], axis=1, dtype=np.float32)
            pano = self.projection.project(scan)
            if not pano.valid.any():
                raise FrameError(
                    f"{ref.scan_path}: no point of the scan falls inside the panorama's field of view"
                )
            tensors = self._gather(ref, scan, pano)
            if self.camera_sets:
                cameras = self.camera_sets[self.source.calibration_group(ref)]
                camera, camera_valid = cameras.match(ref.images)
                tensors.update(camera=camera, camera_valid=camera_valid.astype(np.uint8))
        except (FrameSkip, FrameError) as err:
            return Skip(ref.sequence, ref.frame, str(err))
        root = self.config.root
        files = {name: path.relative_to(root).as_posix() for name, path in ref.images.items()}
        return FrameRecord(
            sequence=ref.sequence,
            frame=ref.frame,
            timestamp_ns=ref.timestamp_ns,
            split=split,
            tensors=tensors,
            num_valid=int(pano.valid.sum()),
            num_points=int(pano.num_points),
            num_dropped=int(pano.num_dropped),
            scan_file=ref.scan_path.relative_to(root).as_posix(),
            image_02_file=files.get("image_02", ""),
            image_03_file=files.get("image_03", ""),
            image_files=json.dumps(files, sort_keys=True),
        )


_WORKER: FrameConverter | None = None
# Shard-parallel conversion: set by the parent to stop the workers between two frames (Ctrl-C, an
# error); and the count of frames this pool has finished, which the parent's progress bar reads.
_STOP: Any = None
_DONE: Any = None


class Stopped(Exception):
    """A worker's shard was abandoned because the parent is stopping the conversion."""


def _init_worker(converter: FrameConverter, stop: Any = None, done: Any = None) -> None:
    """Set up a pool worker: the converter, and for shard tasks the parent's stop event and counter.

    Args:
        converter: built once in the parent (its camera matcher costs seconds).
        stop: a `multiprocessing.Event`; once set, `_work_shard` abandons its shard.
        done: a `multiprocessing.Value("q")` counting the frames finished by every worker.
    """
    global _WORKER, _STOP, _DONE
    import signal

    import cv2

    # Ctrl-C reaches the whole process group; only the parent handles it (it terminates the pool).
    # A worker interrupted mid-task would lose that task and leave the parent waiting for it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    # One thread per worker process: the workers already use every core.
    cv2.setNumThreads(1)
    keep_freed_memory()
    import_plugins(converter.plugins)
    _WORKER, _STOP, _DONE = converter, stop, done


def convert_frame(converter: FrameConverter, ref: FrameRef, split: str) -> Converted | Skip:
    """One frame converted, with its sums (`mf360.shards.stats.frame_sums`), or its skip."""
    result = converter(ref, split)
    if isinstance(result, Skip):
        return result
    lidar, camera = frame_sums(result.tensors, converter.config.channels)
    return Converted(result, lidar, camera)


def _work(task: tuple[FrameRef, str]) -> Converted | Skip:
    """One frame for the parent to write, with its statistics sums computed here."""
    assert _WORKER is not None
    return convert_frame(_WORKER, *task)


def _work_shard(task: tuple[PlannedShard, dict[str, TensorSpec], dict[str, Any]]) -> dict[str, Any]:
    """Convert and write one whole shard under its staged name; returns its manifest entry.

    Only the small entry goes back to the parent: no frame crosses the process boundary, and the
    statistics sums, encoding and compression run here, in parallel.

    Raises:
        Stopped: the parent set the stop event (the shard writer removes its partial file).
    """
    assert _WORKER is not None
    converter = _WORKER
    shard, specs, metadata = task

    def results() -> Iterator[Converted | Skip]:
        for ref in shard.frames:
            if _STOP is not None and _STOP.is_set():
                raise Stopped(shard.file)
            yield convert_frame(converter, ref, shard.split)

    def count() -> None:
        if _DONE is not None:
            with _DONE.get_lock():
                _DONE.value += 1

    return write_shard(converter.config, shard, specs, metadata, results(), count, staged=True)
