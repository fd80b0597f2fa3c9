"""`mf360 convert`: a KITTI-360 root -> Parquet shards + manifest.json (parallel, resumable, deterministic).

How it stays deterministic and resumable:
- The plan (which frame goes to which split and shard) is a pure function of the dataset listing and
  the options. A frame's split is drawn from a hash of (seed, sequence, frame), so converting
  sequences in separate jobs gives the same split as one job.
- Workers only compute rows; the parent writes them in plan order, so bytes do not depend on
  `--workers`. Each shard is written under a temporary name and renamed when complete.
- After every shard, `manifest.json` (with `"complete": false`) records it with its checksum, its
  skipped frames and its statistics sums. A rerun keeps every recorded shard whose file still has
  that checksum and redoes the rest.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mf360 import __version__
from mf360.cameras.registry import DEFAULT_CAMERAS, camera_spec
from mf360.channels import CHANNELS, DEFAULT_STORED, continuous, gather_channels, ordered
from mf360.kitti360.calibration import Calibration, CalibrationError, load_calibration
from mf360.kitti360.layout import TEST_SEQUENCES, FrameRef, Kitti360Root, open_root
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
    check_stored_channels,
    tensor_specs,
)
from mf360.shards.writer import ShardWriter

if TYPE_CHECKING:
    from mf360.cameras.model import RigCamera

# Options that change no byte of the output, so a resumed job may use other values.
_RUNTIME_OPTIONS = ("workers", "strict", "overwrite", "force", "max_skip_fraction")


class ConvertError(RuntimeError):
    """The conversion cannot start or continue (bad root, changed options, ...); names the path."""


class ConvertOptionError(ConvertError, ValueError):
    """The split options contradict each other or the dataset (a usage error, not a data error)."""


SPLIT_LISTS = {"train": "train_sequences", "val": "val_sequences", "test": "test_sequences"}
# How `check_split_options` names things; the CLI passes its own option names instead.
FIELD_NAMES = {"split": "split=", **{f: f for f in SPLIT_LISTS.values()}, "sequences": "sequences"}


def check_split_options(
    split: str,
    split_lists: Mapping[str, Sequence[str]],
    sequences: Sequence[str] = (),
    available: Sequence[str] | None = None,
    names: Mapping[str, str] = FIELD_NAMES,
) -> None:
    """Refuse split options that would be ignored, overlap, or name no sequence of the root.

    Args:
        split: "paper" or "sequences".
        split_lists: each `SPLIT_LISTS` field -> its sequences (`ConvertConfig.train_sequences`, ...).
        sequences: `ConvertConfig.sequences` (the partition to convert; empty = all).
        available: the root's sequences (`Kitti360Root.sequences()`); None skips that check.
        names: display name of `split`, `sequences` and each `SPLIT_LISTS` field (for `split` a
            prefix of the value, e.g. "--split ").

    Raises:
        ConvertOptionError: naming the option and the sequences concerned.
    """
    shown = names["split"]
    if split not in ("paper", "sequences"):
        raise ConvertOptionError(f"{shown}{split} is not one of: paper, sequences")
    if split != "sequences":
        for name, members in split_lists.items():
            if members:
                raise ConvertOptionError(
                    f"{names[name]} applies only to {shown}sequences "
                    f"(with {shown}{split} it would be ignored)"
                )
    elif not any(split_lists.values()):
        raise ConvertOptionError(
            f"{shown}sequences needs at least one of " + ", ".join(names[n] for n in split_lists)
        )
    seen: dict[str, str] = {}
    for name, members in split_lists.items():
        for sequence in members:
            if sequence in seen:
                raise ConvertOptionError(
                    f"sequence {sequence} is in both {names[seen[sequence]]} and {names[name]}; "
                    "a sequence belongs to one split"
                )
            seen[sequence] = name
    if available is None:
        return
    for name, members in (*split_lists.items(), ("sequences", sequences)):
        unknown = sorted(set(members) - set(available))
        if unknown:
            raise ConvertOptionError(
                f"{names[name]}: no sequence {', '.join(unknown)} in the root; "
                f"it has {', '.join(available) or 'none'}"
            )


@dataclass(frozen=True)
class ConvertConfig:
    """Every option of a conversion. All but the `_RUNTIME_OPTIONS` are recorded and checked on resume.

    `max_skip_fraction`: the conversion fails (after writing everything) when more than this share
    of the planned frames was skipped for one and the same reason, or when no frame was converted.
    `force`: allow OUT inside the source root.
    """

    root: Path
    out_dir: Path
    height: int = 64
    width: int = 1024
    fov_up_deg: float = 3.0
    fov_down_deg: float = -25.0
    rows: str = "elevation"
    camera_mode: str = "crop"
    cameras: tuple[str, ...] = DEFAULT_CAMERAS
    channels: tuple[str, ...] = DEFAULT_STORED  # registry channels stored (mf360/channels.py)
    camera_scale: int = 1
    assumed_depth_m: float = 10.0
    ego_mask_dir: Path | None = None
    split: str = "paper"
    val_fraction: float = 6 / 76
    train_sequences: tuple[str, ...] = ()
    val_sequences: tuple[str, ...] = ()
    test_sequences: tuple[str, ...] = ()
    sequences: tuple[str, ...] = ()  # convert only these (a partition of a bigger job); empty = all
    seed: int = 0
    rows_per_shard: int = 256
    row_group_size: int = 16
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)
    strict: bool = False
    overwrite: bool = False
    force: bool = False
    max_skip_fraction: float = 0.5

    def recorded_options(self) -> dict[str, Any]:
        """The options that define the output, as JSON-able values."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name in _RUNTIME_OPTIONS or f.name in ("root", "out_dir"):
                continue
            value = getattr(self, f.name)
            out[f.name] = (
                list(value)
                if isinstance(value, tuple)
                else (str(value) if isinstance(value, Path) else value)
            )
        return out

    def split_lists(self) -> dict[str, tuple[str, ...]]:
        """Each `SPLIT_LISTS` field -> its sequences."""
        return {name: getattr(self, name) for name in SPLIT_LISTS.values()}

    def __post_init__(self) -> None:
        check_split_options(self.split, self.split_lists())
        try:
            object.__setattr__(self, "channels", check_stored_channels(self.channels))
        except ValueError as err:
            raise ConvertOptionError(str(err)) from None


@dataclass(frozen=True)
class Skip:
    """A frame that was not converted, and why."""

    sequence: str
    frame: int
    reason: str

    def to_json(self) -> dict[str, Any]:
        return {"sequence": self.sequence, "frame": self.frame, "reason": self.reason}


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


def assign_split(config: ConvertConfig, sequence: str, frame: int) -> str | None:
    """The split of one frame; None when an explicit `--split sequences` list leaves it out."""
    if config.split == "paper":
        if sequence in TEST_SEQUENCES:
            return "test"
        return "val" if val_draw(config.seed, sequence, frame) < config.val_fraction else "train"
    for name, members in (
        ("train", config.train_sequences),
        ("val", config.val_sequences),
        ("test", config.test_sequences),
    ):
        if sequence in members:
            return name
    return None


def make_plan(config: ConvertConfig, dataset: Kitti360Root) -> Plan:
    """Pair every frame, give it a split, and cut each split into shards of `rows_per_shard` frames."""
    sequences = dataset.sequences()
    check_split_options(config.split, config.split_lists(), config.sequences, sequences)
    if config.sequences:
        sequences = [s for s in sequences if s in config.sequences]
    by_split: dict[str, list[FrameRef]] = {s: [] for s in SPLITS}
    skipped: list[Skip] = []
    folders = {name: camera_spec(name).folder for name in config.cameras}
    for sequence in sequences:
        pairing = dataset.pair_frames(sequence, folders)
        skipped.extend(Skip(u.sequence, u.frame, u.reason) for u in pairing.unpaired)
        for ref in pairing.frames:
            split = assign_split(config, sequence, ref.frame)
            if split is None:
                continue
            if ref.timestamp_ns < 0:
                stamps = ref.scan_path.parent.parent / "timestamps.txt"
                skipped.append(
                    Skip(
                        sequence,
                        ref.frame,
                        f"no timestamp for this frame in {stamps} (line {ref.frame + 1})",
                    )
                )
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


# --- per-frame work (runs in the worker processes) -------------------------------------------


class FrameConverter:
    """Turns one `FrameRef` into a `FrameRecord` (or a `Skip`); built once per worker process."""

    def __init__(self, config: ConvertConfig, calib: Calibration) -> None:
        from mf360.cameras.modes import PanoramaRemap, build_matcher
        from mf360.cameras.registry import rig_cameras
        from mf360.projection.spherical import SphericalProjection

        self.config = config
        self.calib = calib
        self.projection = SphericalProjection(
            height=config.height,
            width=config.width,
            fov_up_deg=config.fov_up_deg,
            fov_down_deg=config.fov_down_deg,
            rows=config.rows,
        )
        self.cameras = rig_cameras(calib, config.cameras)
        self.matcher = build_matcher(
            config.camera_mode,  # type: ignore[arg-type]
            self.cameras,
            height=config.height,
            width=config.width,
            fov_up_deg=config.fov_up_deg,
            fov_down_deg=config.fov_down_deg,
            scale=config.camera_scale,
            ego_masks=load_ego_masks(config.ego_mask_dir, self.cameras),
            assumed_depth_m=config.assumed_depth_m,
        )
        # Panorama mode looks pixels with a point up at that point when a camera asks for it
        # (the perspective cameras); the fish-eyes alone keep the calibration-only remap.
        self.at_points = isinstance(self.matcher, PanoramaRemap) and any(
            cam.sample_at_points for cam in self.cameras
        )
        self.image_sizes = {cam.name: cam.image_size for cam in self.cameras}
        # Decoding stops below the last image row the matcher reads (mf360/_imageio.py); a lookup
        # at the points themselves may read any row.
        rows = {} if self.at_points else self.matcher.source_rows()
        self.source_rows = {cam.name: rows.get(cam.name) for cam in self.cameras}

    def camera_shape(self) -> tuple[int, int]:
        return self.matcher.height, self.matcher.width

    def coverage(self) -> dict[str, Any]:
        """The panorama columns the cameras see (at the assumed depth), for the manifest."""
        from mf360.cameras.modes import PanoramaRemap, column_runs, seen_columns

        remap = (
            self.matcher
            if isinstance(self.matcher, PanoramaRemap) and self.matcher.scale == 1
            else PanoramaRemap.build(
                self.cameras,
                self.config.height,
                self.config.width,
                self.config.fov_up_deg,
                self.config.fov_down_deg,
                assumed_depth_m=self.config.assumed_depth_m,
            )
        )
        columns = seen_columns(remap)
        return {
            "names": [cam.name for cam in self.cameras],
            "kinds": [camera_spec(cam.name).kind for cam in self.cameras],
            "mode": self.config.camera_mode,
            "panorama_lookup": "points" if self.at_points else "assumed_depth",
            "assumed_depth_m": self.config.assumed_depth_m,
            "panorama_columns_seen": column_runs(columns),
            "panorama_column_fraction_seen": float(columns.mean()),
            "panorama_pixel_fraction_seen": float(remap.valid.mean()),
        }

    def _read_image(self, path: Path, name: str) -> np.ndarray:
        from mf360._imageio import ImageError, read_rgb

        try:
            image = read_rgb(path, rows=self.source_rows[name])
        except ImageError as err:
            raise FrameError(str(err)) from None
        size = self.image_sizes[name]
        if image.shape[:2] != size:
            raise FrameError(
                f"{path}: image is {image.shape[1]}x{image.shape[0]}, the calibration of {name} says {size[1]}x{size[0]}"
            )
        return image

    def __call__(self, ref: FrameRef, split: str) -> FrameRecord | Skip:
        from mf360.kitti360.scan import ScanError, read_scan

        try:
            points = read_scan(ref.scan_path)
            if points.shape[0] == 0:
                raise FrameError(f"{ref.scan_path}: the scan is empty")
            pano = self.projection.project(points)
            if not pano.valid.any():
                raise FrameError(
                    f"{ref.scan_path}: no point of the scan falls inside the panorama's field of view"
                )
            try:
                tensors = gather_channels(pano, {"points": points}, self.config.channels)
            except ValueError as err:
                raise FrameError(f"{ref.scan_path}: {err}") from None
            images = [self._read_image(ref.images[cam.name], cam.name) for cam in self.cameras]
            if self.at_points:
                winners = points[np.maximum(pano.index, 0), :3]
                camera, camera_valid = self.matcher.apply_at_points(  # type: ignore[union-attr]
                    images, winners, pano.valid
                )
            else:
                camera, camera_valid = self.matcher.apply(*images)
        except (ScanError, FrameError) as err:
            return Skip(ref.sequence, ref.frame, str(err))
        root = self.config.root
        files = {name: path.relative_to(root).as_posix() for name, path in ref.images.items()}
        return FrameRecord(
            sequence=ref.sequence,
            frame=ref.frame,
            timestamp_ns=ref.timestamp_ns,
            split=split,
            tensors={**tensors, "camera": camera, "camera_valid": camera_valid.astype(np.uint8)},
            num_valid=int(pano.valid.sum()),
            num_points=int(pano.num_points),
            num_dropped=int(pano.num_dropped),
            scan_file=ref.scan_path.relative_to(root).as_posix(),
            image_02_file=files.get("image_02", ""),
            image_03_file=files.get("image_03", ""),
            image_files=json.dumps(files, sort_keys=True),
        )


class FrameError(ValueError):
    """A frame-level problem: the frame is skipped and the reason recorded."""


def load_ego_masks(
    mask_dir: Path | None, cameras: tuple[RigCamera, ...]
) -> dict[int, np.ndarray] | None:
    """Optional ego-car masks `<camera>.png|npy` or `ego_mask_<camera>.png|npy` (non-zero = car body).

    Required for every chosen fish-eye (the car fills their lower part); optional for the others.
    """
    if mask_dir is None:
        return None
    import cv2

    masks = {}
    for cam in cameras:
        candidates = [
            mask_dir / f"{stem}{ext}"
            for stem in (cam.name, f"ego_mask_{cam.name}")
            for ext in (".npy", ".png")
        ]
        path = next((p for p in candidates if p.is_file()), None)
        if path is None:
            if camera_spec(cam.name).kind != "fisheye":
                continue
            raise ConvertError(
                f"{mask_dir}: no ego mask for {cam.name} (expected {cam.name}.png or .npy)"
            )
        mask = (
            np.load(path) if path.suffix == ".npy" else cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        )
        if mask is None:
            raise ConvertError(f"{path}: cannot read the ego mask")
        h, w = cam.image_size
        if mask.shape != (h, w):
            raise ConvertError(
                f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, the camera is {w}x{h}"
            )
        masks[cam.id] = mask.astype(bool)
    return masks


_WORKER: FrameConverter | None = None


def _init_worker(converter: FrameConverter) -> None:
    global _WORKER
    import signal

    import cv2

    # Ctrl-C reaches the whole process group; only the parent handles it (it terminates the pool).
    # A worker interrupted mid-task would lose that task and leave the parent waiting for it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    # One thread per worker process: the workers already use every core.
    cv2.setNumThreads(1)
    _WORKER = converter


def _work(task: tuple[FrameRef, str]) -> FrameRecord | Skip:
    assert _WORKER is not None
    return _WORKER(*task)


# --- the driver ---------------------------------------------------------------------------------


@dataclass
class ConvertResult:
    manifest: dict[str, Any]
    shards_written: int
    shards_kept: int
    skipped: list[Skip]


class WorkerDied(ConvertError):
    """A worker process ended abruptly (killed, e.g. by the out-of-memory killer, or crashed)."""


def _ordered_results(
    executor: ProcessPoolExecutor, tasks: list[tuple[FrameRef, str]], window: int
) -> Iterator[FrameRecord | Skip]:
    """Results of `tasks` in order, with at most `window` frames in flight (bounded memory).

    A worker that dies loses its task; `ProcessPoolExecutor` notices (unlike `multiprocessing.Pool`,
    which replaces the worker and waits for the lost result forever) and fails every pending future
    with BrokenProcessPool.
    """
    pending: collections.deque[tuple[FrameRef, Future]] = collections.deque()
    it = iter(tasks)
    ref = tasks[0][0] if tasks else None
    # The executor forgets its processes once broken; keep them to report how one ended.
    seen: dict[int, Any] = {}

    def submit(task: tuple[FrameRef, str]) -> None:
        pending.append((task[0], executor.submit(_work, task)))
        seen.update(getattr(executor, "_processes", None) or {})

    try:
        for task in it:
            submit(task)
            if len(pending) >= window:
                break
        while pending:
            ref, future = pending.popleft()
            result = _result_or_death(future, seen)
            task = next(it, None)
            if task is not None:
                submit(task)
            yield result
    except BrokenProcessPool:
        for process in seen.values():
            process.join(timeout=1)
        codes = sorted({p.exitcode for p in seen.values()} - {None, 0})
        # The executor SIGTERMs the surviving workers itself; report the one that died first.
        codes = [c for c in codes if c != -15] or codes
        how = ", ".join(f"killed by signal {-c}" if c < 0 else f"exit status {c}" for c in codes)
        where = f" while converting frames around {ref.scan_path}" if ref is not None else ""
        raise WorkerDied(
            f"a worker process died{f' ({how})' if how else ''}{where}; out of memory? The finished "
            "shards are kept: run the same command again to resume (fewer --workers need less memory)"
        ) from None


def _result_or_death(future: Future, processes: dict[int, Any]) -> Any:
    """`future.result()`, or BrokenProcessPool as soon as a worker is seen dead.

    The executor notices a dead worker by itself, except when the worker died halfway through
    sending a result: its reader thread then waits for the rest of the message forever.
    """
    while True:
        try:
            return future.result(timeout=1.0)
        except TimeoutError:
            if any(p.exitcode not in (None, 0) for p in processes.values()):
                raise BrokenProcessPool("a worker process died") from None


def _stop_executor(executor: ProcessPoolExecutor, grace_s: float = 10.0) -> None:
    """Stop the workers: frames not started are cancelled, the ones in hand finish (a second or so).

    Terminating a worker at once could kill it halfway through sending a result; the executor's
    reader thread would then wait for the rest of that message forever (the parent holds the
    pipe's write end too) and hang the interpreter's exit. So workers get `grace_s` to finish
    their frame and exit; only one that does not is terminated, and the pipe's write end in this
    process is closed so that the reader thread sees end-of-file.
    """
    processes = list((getattr(executor, "_processes", None) or {}).values())
    result_queue = getattr(executor, "_result_queue", None)
    executor.shutdown(wait=False, cancel_futures=True)
    deadline = time.monotonic() + grace_s
    for process in processes:
        process.join(timeout=max(0.0, deadline - time.monotonic()))
    stuck = [p for p in processes if p.is_alive()]
    for process in stuck:
        process.terminate()
    for process in stuck:
        process.join(timeout=5)
    if stuck and result_queue is not None:
        result_queue._writer.close()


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
    try:
        dataset = open_root(config.root)
        calib = load_calibration(dataset.calibration_dir)
    except (CalibrationError, ValueError) as err:
        raise ConvertError(str(err)) from None
    out_dir = config.out_dir
    check_out_dir(config)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConvertError(f"{out_dir}: cannot create the output folder: {err.strerror}") from None
    previous = _check_previous(config, out_dir)
    for stale in out_dir.glob("*/.shard-*.parquet.partial"):
        stale.unlink()  # leftovers of a killed run; never valid
    plan = make_plan(config, dataset)
    if plan.num_frames == 0:
        raise ConvertError(
            f"{config.root}: no convertible frames (all unpaired, or no sequence in the chosen splits)"
        )
    keep = _reusable(out_dir, previous, plan)
    if previous is not None or config.overwrite:
        # Shards of an earlier run that the current plan no longer has (frames came or went, or
        # --overwrite changed the options) are removed, so that a glob over the folder sees only
        # the shards the manifest lists.
        planned_files = {s.file for s in plan.shards}
        for old in out_dir.glob("*/shard-*.parquet"):
            if old.relative_to(out_dir).as_posix() not in planned_files:
                old.unlink()

    try:
        probe = FrameConverter(config, calib)
    except ValueError as err:  # e.g. a FOV that a camera does not see, an impossible size
        raise ConvertError(
            f"{calib.source}: cannot set up the projection or camera matching: {err}"
        ) from None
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

    write_manifest(out_dir, manifest(complete=False))
    tasks = [(ref, shard.split) for shard in todo for ref in shard.frames]
    executor: ProcessPoolExecutor | None = None
    if config.workers > 1:
        # The converter is built once here and sent to the workers: its camera matcher costs seconds.
        executor = ProcessPoolExecutor(
            config.workers,
            mp_context=mp.get_context("spawn" if os.name == "nt" else "forkserver"),
            initializer=_init_worker,
            initargs=(probe,),
        )
        results: Iterator[FrameRecord | Skip] = _ordered_results(
            executor, tasks, max(4, 4 * config.workers)
        )
    else:
        results = (probe(ref, split) for ref, split in tasks)
    # Shards carry the options that define their content; the partition (`sequences`) is left out
    # so that partitioned jobs write the same bytes as one job.
    content_options = {k: v for k, v in config.recorded_options().items() if k != "sequences"}
    metadata = {"options": content_options, "mf360_version": __version__}
    try:
        for shard in todo:
            writer = ShardWriter(
                out_dir / shard.file, specs, config.row_group_size, metadata, cameras=config.cameras
            )
            lidar, camera = (
                ChannelSums.zeros(len(continuous(config.channels))),
                ChannelSums.zeros(3),
            )
            skipped: list[Skip] = []
            try:
                for _ in shard.frames:
                    result = next(results)
                    if isinstance(result, Skip):
                        skipped.append(result)
                    else:
                        writer.add(result)
                        frame_lidar, frame_camera = frame_sums(result.tensors, config.channels)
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
            entries[shard.file] = {
                **(
                    info
                    or {"file": shard.file, "rows": 0, "row_groups": 0, "bytes": 0, "sha256": ""}
                ),
                "frames_digest": shard.frames_digest,
                "skipped": [s.to_json() for s in skipped],
                "lidar_sums": lidar.to_json(),
                "camera_sums": camera.to_json(),
            }
            write_manifest(out_dir, manifest(complete=False))
    finally:
        if executor is not None:
            _stop_executor(executor)
    final = manifest(complete=True)
    write_manifest(out_dir, final)
    check_skips(final, config.max_skip_fraction)
    return ConvertResult(
        final, len(todo), len(plan.shards) - len(todo), [Skip(**s) for s in final["skipped"]]
    )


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
