"""Write a synthetic KITTI-360 world: calibration, scans, fish-eye images, timestamps, poses.

```
ROOT/
  calibration/   calib_cam_to_pose.txt calib_cam_to_velo.txt calib_sick_to_velo.txt perspective.txt
                 image_02.yaml image_03.yaml
  data_3d_raw/<seq>/velodyne_points/data/%010d.bin + velodyne_points/timestamps.txt
  data_2d_raw/<seq>/image_0{2,3}/data_rgb/%010d.png + image_0{2,3}/timestamps.txt
  data_poses/<seq>/poses.txt
  synthetic.json                       what made this world (config, generator version)
  debug/<seq>/...                      only with `debug=True`: per-point and per-pixel surface ids
```

Each frame is rendered from (seed, sequence, frame) alone, so the bytes do not depend on the number
of worker processes or the order in which frames finish. Every file is written atomically.
"""

from __future__ import annotations

import functools
import json
import multiprocessing
import os
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mf360._io import write_bytes_atomic, write_text_atomic
from mf360.kitti360.calibration import PERSPECTIVE_CAMERAS, format_matrix_line
from mf360.kitti360.layout import (
    TEST_SEQUENCES,
    TRAIN_SEQUENCES,
    format_timestamp_ns,
    parse_timestamp_ns,
    sequence_name,
)
from mf360.synthetic import perspective, rig
from mf360.synthetic.scene import Scene, build_scene

GENERATOR_VERSION = 2
MARKER = "synthetic.json"
FRAME_PERIOD_NS = 100_000_000  # 10 Hz
# Camera trigger delay after the Velodyne's timestamp (the real rig triggers the cameras from the
# scanner), plus a small jitter per frame.
CAMERA_DELAY_NS = {2: 3_100_000, 3: 3_350_000}
OWNED = ("calibration", "data_3d_raw", "data_2d_raw", "data_poses", "debug", MARKER)

_TRAIN_NUMBERS = tuple(int(s.split("_")[4]) for s in TRAIN_SEQUENCES)
_TEST_NUMBERS = tuple(int(s.split("_")[4]) for s in TEST_SEQUENCES)
MIN_IMAGE_SIZE = 32


class SynthError(ValueError):
    """A synthetic world cannot be written as asked (bad configuration, occupied root)."""


@dataclass(frozen=True)
class SynthConfig:
    """What to generate.

    Attributes:
        sequences: number of sequences (at most 9 training + 2 test ones, as in KITTI-360).
        frames: frames per sequence (ids 0 .. frames - 1).
        image_size: side of the square fish-eye images in pixels (1400 = native; smaller scales the
            intrinsics).
        seed: the world's seed.
        test_sequences: how many of the sequences are KITTI-360 test sequences (0008, 0018); None:
            one when `sequences >= 2`, else none.
        debug: also write per-point / per-pixel surface ids and depth under ROOT/debug/.
        perspective: also render the forward perspective cameras image_00 / image_01
            (rectified pinholes, `mf360.synthetic.perspective`).
        workers: processes rendering frames; 0 = one per CPU core.
    """

    sequences: int = 2
    frames: int = 40
    image_size: int = rig.NATIVE_IMAGE_SIZE
    seed: int = 0
    test_sequences: int | None = None
    debug: bool = False
    workers: int = 0
    perspective: bool = False

    def n_test(self) -> int:
        """The number of test sequences."""
        if self.test_sequences is None:
            return 1 if self.sequences >= 2 else 0
        return self.test_sequences

    def sequence_numbers(self) -> tuple[int, ...]:
        """KITTI-360 sequence numbers: training ones in order (0, 2, 3, ...), then test ones (8, 18)."""
        self.validate()
        n_test = self.n_test()
        return tuple(sorted(_TRAIN_NUMBERS[: self.sequences - n_test] + _TEST_NUMBERS[:n_test]))

    def validate(self) -> None:
        """Raise SynthError naming the bad option."""
        if self.sequences < 1:
            raise SynthError(f"--sequences must be >= 1, got {self.sequences}")
        n_test = self.n_test()
        if not 0 <= n_test <= len(_TEST_NUMBERS):
            raise SynthError(f"--test-sequences must be 0..{len(_TEST_NUMBERS)}, got {n_test}")
        if n_test > self.sequences:
            raise SynthError(
                f"--test-sequences ({n_test}) cannot exceed --sequences ({self.sequences})"
            )
        if self.sequences - n_test > len(_TRAIN_NUMBERS):
            raise SynthError(
                f"KITTI-360 has {len(_TRAIN_NUMBERS)} training sequences; {self.sequences} "
                f"sequences with {n_test} test ones need {self.sequences - n_test} "
                "(use more --frames for a larger world)"
            )
        if self.frames < 1:
            raise SynthError(f"--frames must be >= 1, got {self.frames}")
        if not MIN_IMAGE_SIZE <= self.image_size <= rig.NATIVE_IMAGE_SIZE:
            raise SynthError(
                f"--image-size must be {MIN_IMAGE_SIZE}..{rig.NATIVE_IMAGE_SIZE}, got {self.image_size}"
            )
        if self.workers < 0:
            raise SynthError(f"--workers must be >= 0, got {self.workers}")


@dataclass(frozen=True)
class SequenceTiming:
    """Sensor timestamps of one sequence (ns since the Unix epoch) and the scene's time origin."""

    velodyne_ns: np.ndarray  # (F,) int64
    camera_ns: dict[int, np.ndarray]  # camera 2 / 3 -> (F,) int64
    start_ns: int

    def scene_time_s(self, ns: int) -> float:
        """Seconds since the sequence's first scan."""
        return (int(ns) - self.start_ns) * 1e-9


def sequence_timing(seed: int, sequence: int, frames: int) -> SequenceTiming:
    """Timestamps of a sequence: 10 Hz scans with jitter, cameras a few ms after each scan."""
    rng = np.random.default_rng([seed, sequence, 2])
    day = parse_timestamp_ns("2013-05-28 08:30:00")
    start = (
        day + int(rng.integers(0, 4 * 3600)) * 1_000_000_000 + int(rng.integers(0, 1_000_000_000))
    )
    jitter = np.rint(rng.normal(0.0, 150_000.0, frames)).astype(np.int64)
    velodyne = start + np.arange(frames, dtype=np.int64) * FRAME_PERIOD_NS + jitter
    velodyne[0] = start
    cameras = {
        k: velodyne + delay + np.rint(rng.normal(0.0, 40_000.0, frames)).astype(np.int64)
        for k, delay in CAMERA_DELAY_NS.items()
    }
    return SequenceTiming(velodyne_ns=velodyne, camera_ns=cameras, start_ns=int(start))


@functools.lru_cache(maxsize=4)
def sequence_scene(seed: int, sequence: int, frames: int) -> Scene:
    """The (cached) scene of one sequence."""
    timing = sequence_timing(seed, sequence, frames)
    duration = timing.scene_time_s(int(max(timing.camera_ns[k][-1] for k in timing.camera_ns)))
    return build_scene(seed, sequence, duration)


def poses_text(scene: Scene, timing: SequenceTiming) -> str:
    """`data_poses/<seq>/poses.txt`: `frame` + 12 floats (GPS/IMU -> world, 3x4) per frame."""
    lines = []
    for frame, ns in enumerate(timing.velodyne_ns):
        pose = scene.world_from_street @ scene.ego.street_from_imu(timing.scene_time_s(ns))
        lines.append(f"{frame} {format_matrix_line(pose + 0.0)}\n")  # + 0.0: no "-0.0000000000"
    return "".join(lines)


def timestamps_text(ns: np.ndarray) -> str:
    """A `timestamps.txt`: one `YYYY-MM-DD HH:MM:SS.fffffffff` line per frame."""
    return "".join(f"{format_timestamp_ns(int(t))}\n" for t in ns)


def frame_paths(root: Path, sequence: str, frame: int) -> dict[str, Path]:
    """Where the files of one frame go."""
    name = f"{frame:010d}"
    return {
        "scan": root / "data_3d_raw" / sequence / "velodyne_points" / "data" / f"{name}.bin",
        "image_02": root / "data_2d_raw" / sequence / "image_02" / "data_rgb" / f"{name}.png",
        "image_03": root / "data_2d_raw" / sequence / "image_03" / "data_rgb" / f"{name}.png",
        "debug_scan": root / "debug" / sequence / "velodyne_points" / f"{name}.surface.npy",
        "debug_02": root / "debug" / sequence / "image_02" / f"{name}.surface.npy",
        "debug_03": root / "debug" / sequence / "image_03" / f"{name}.surface.npy",
        "depth_02": root / "debug" / sequence / "image_02" / f"{name}.depth.npy",
        "depth_03": root / "debug" / sequence / "image_03" / f"{name}.depth.npy",
    }


def encode_png(rgb: np.ndarray) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG bytes (deterministic for a given libpng / zlib)."""
    import cv2

    ok, buf = cv2.imencode(
        ".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1]
    )
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _npy_bytes(array: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def render_frame_files(root: Path, config: SynthConfig, sequence: int, frame: int) -> int:
    """Render and write one frame; returns the number of LiDAR points."""
    from mf360.synthetic.render import render_fisheye, render_scan

    scene = sequence_scene(config.seed, sequence, config.frames)
    timing = sequence_timing(config.seed, sequence, config.frames)
    rng = np.random.default_rng([config.seed, sequence, frame, 1])
    name = sequence_name(sequence)
    paths = frame_paths(root, name, frame)
    scan = render_scan(scene, timing.scene_time_s(timing.velodyne_ns[frame]), rng)
    write_bytes_atomic(paths["scan"], scan.points.astype("<f4").tobytes())
    if config.debug:
        write_bytes_atomic(paths["debug_scan"], _npy_bytes(scan.surface))
    for k in (2, 3):
        image = render_fisheye(
            scene, k, config.image_size, timing.scene_time_s(timing.camera_ns[k][frame]), rng
        )
        write_bytes_atomic(paths[f"image_0{k}"], encode_png(image.rgb))
        if config.debug:
            write_bytes_atomic(paths[f"debug_0{k}"], _npy_bytes(image.surface))
            write_bytes_atomic(paths[f"depth_0{k}"], _npy_bytes(image.depth_m))
    if config.perspective:
        for k in PERSPECTIVE_CAMERAS:
            t_s = timing.scene_time_s(perspective.camera_ns(timing.velodyne_ns, k)[frame])
            image = perspective.render_perspective(scene, k, config.image_size, t_s, rng)
            path = perspective.image_path(root, name, frame=frame, k=k)
            write_bytes_atomic(path, encode_png(image.rgb))
    return int(scan.points.shape[0])


def _finished_frame_points(
    root: Path, config: SynthConfig, sequence: int, frame: int
) -> int | None:
    """Points in a frame's scan if all its files exist (atomic writes: existing = complete)."""
    paths = frame_paths(root, sequence_name(sequence), frame)
    names = ["scan", "image_02", "image_03"]
    if config.debug:
        names += ["debug_scan", "debug_02", "debug_03", "depth_02", "depth_03"]
    if not all(paths[name].is_file() for name in names):
        return None
    name = sequence_name(sequence)
    if config.perspective and not all(
        perspective.image_path(root, name, k, frame).is_file() for k in PERSPECTIVE_CAMERAS
    ):
        return None
    return paths["scan"].stat().st_size // 16


# Worker processes: the root and config are set once per process.
_WORKER: dict[str, object] = {}


def _init_worker(root: str, config: SynthConfig) -> None:
    _WORKER["root"] = Path(root)
    _WORKER["config"] = config


def _work(task: tuple[int, int]) -> tuple[int, int, int]:
    sequence, frame = task
    n = render_frame_files(_WORKER["root"], _WORKER["config"], sequence, frame)  # type: ignore[arg-type]
    return sequence, frame, n


@dataclass(frozen=True)
class WorldSummary:
    """What `generate_world` wrote."""

    root: Path
    sequences: tuple[str, ...]
    frames: int
    points_per_scan: tuple[int, ...]  # in (sequence, frame) order
    workers: int
    rendered: int  # frames rendered by this call (the others were kept by `resume`)


def _marker_config(config: SynthConfig) -> dict[str, object]:
    """The options that decide the bytes (not `workers`)."""
    out = {k: v for k, v in asdict(config).items() if k != "workers"}
    if not config.perspective:
        del out["perspective"]  # worlds made before the option existed keep resuming
    out["test_sequences"] = config.n_test()
    return out


def prepare_root(root: Path, config: SynthConfig, overwrite: bool, resume: bool) -> None:
    """Make sure `root` may receive a world.

    `root` must be empty, or hold a synthetic world (recognised by its `synthetic.json`) that
    `overwrite` replaces or `resume` continues (same options only). Nothing else is ever deleted.
    """
    if not root.exists():
        return
    if not root.is_dir():
        raise SynthError(f"{root}: exists and is not a directory")
    entries = [p for p in root.iterdir() if not p.name.startswith(".")]
    if not entries:
        return
    marker = root / MARKER
    if not marker.is_file():
        raise SynthError(
            f"{root}: directory is not empty and holds no {MARKER} (not a synthetic world); "
            "choose an empty or new directory"
        )
    if resume:
        try:
            previous = json.loads(marker.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise SynthError(f"{marker}: unreadable ({err}); use --overwrite") from None
        same = previous.get("version") == GENERATOR_VERSION and previous.get(
            "config"
        ) == _marker_config(config)
        if not same:
            raise SynthError(
                f"{marker}: the world there was made with other options "
                f"({previous.get('config')}); use --overwrite to replace it"
            )
        return
    if not overwrite:
        raise SynthError(
            f"{root}: a synthetic world is already there; pass --overwrite to replace it "
            "or --resume to finish it"
        )
    for name in OWNED:
        path = root / name
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()


def _write_marker(
    root: Path, config: SynthConfig, numbers: tuple[int, ...], complete: bool
) -> None:
    marker = {
        "generator": "mf360.synthetic",
        "version": GENERATOR_VERSION,
        "complete": complete,
        "config": _marker_config(config),
        "sequences": [sequence_name(n) for n in numbers],
        "splits": {
            "train": [sequence_name(n) for n in numbers if n in _TRAIN_NUMBERS],
            "test": [sequence_name(n) for n in numbers if n in _TEST_NUMBERS],
        },
    }
    write_text_atomic(root / MARKER, json.dumps(marker, indent=2) + "\n")


def generate_world(
    root: str | os.PathLike[str],
    config: SynthConfig,
    progress: Callable[[int, int], None] | None = None,
    overwrite: bool = False,
    resume: bool = False,
) -> WorldSummary:
    """Write a synthetic KITTI-360 world to `root`.

    Args:
        root: target directory (created; must be empty or hold a synthetic world, see below).
        config: what to generate.
        progress: called as `progress(frames_done, frames_total)` once at the start and after
            every frame.
        overwrite: replace a synthetic world already at `root`.
        resume: continue a world made with the same options, keeping its finished frames.

    With more than one worker the frames are rendered in `spawn`ed processes: a script calling this
    needs the usual `if __name__ == "__main__":` guard.

    Raises:
        SynthError: bad options, or a root that is not empty and not a synthetic world.
    """
    config.validate()
    root = Path(root)
    prepare_root(root, config, overwrite, resume)
    root.mkdir(parents=True, exist_ok=True)
    numbers = config.sequence_numbers()

    # The marker first: an interrupted run can be replaced with --overwrite.
    _write_marker(root, config, numbers, complete=False)
    for name, text in rig.calibration_texts(config.image_size).items():
        write_text_atomic(root / "calibration" / name, text)
    if config.perspective:
        text = perspective.perspective_text(config.image_size)
        write_text_atomic(root / "calibration" / "perspective.txt", text)
    for number in numbers:
        name = sequence_name(number)
        timing = sequence_timing(config.seed, number, config.frames)
        scene = sequence_scene(config.seed, number, config.frames)
        write_text_atomic(root / "data_poses" / name / "poses.txt", poses_text(scene, timing))
        write_text_atomic(
            root / "data_3d_raw" / name / "velodyne_points" / "timestamps.txt",
            timestamps_text(timing.velodyne_ns),
        )
        for k in (2, 3):
            write_text_atomic(
                root / "data_2d_raw" / name / f"image_0{k}" / "timestamps.txt",
                timestamps_text(timing.camera_ns[k]),
            )
        for k in PERSPECTIVE_CAMERAS if config.perspective else ():
            write_text_atomic(
                root / "data_2d_raw" / name / f"image_{k:02d}" / "timestamps.txt",
                timestamps_text(perspective.camera_ns(timing.velodyne_ns, k)),
            )
        if config.debug:
            kinds = {str(i): kind for i, kind in enumerate(scene.surface_kinds)}
            write_text_atomic(
                root / "debug" / name / "surfaces.json", json.dumps(kinds, indent=1) + "\n"
            )

    tasks = [(number, frame) for number in numbers for frame in range(config.frames)]
    counts: dict[tuple[int, int], int] = {}
    if resume:
        for task in tasks:
            n = _finished_frame_points(root, config, *task)
            if n is not None:
                counts[task] = n
    todo = [task for task in tasks if task not in counts]
    workers = config.workers or os.cpu_count() or 1
    workers = max(1, min(workers, len(todo)))
    if progress:
        progress(len(counts), len(tasks))
    if workers == 1:
        for task in todo:
            counts[task] = render_frame_files(root, config, *task)
            if progress:
                progress(len(counts), len(tasks))
    elif todo:
        # spawn, not fork: Embree's thread pool does not survive a fork.
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(workers, initializer=_init_worker, initargs=(str(root), config)) as pool:
            for number, frame, n in pool.imap_unordered(_work, todo):
                counts[(number, frame)] = n
                if progress:
                    progress(len(counts), len(tasks))

    _write_marker(root, config, numbers, complete=True)
    return WorldSummary(
        root=root,
        sequences=tuple(sequence_name(n) for n in numbers),
        frames=config.frames,
        points_per_scan=tuple(counts[t] for t in tasks),
        workers=workers,
        rendered=len(todo),
    )
