"""Write a synthetic world: every frame rendered once, written in the KITTI-360 or SemanticKITTI layout.

`generate_world(root, SynthConfig(...))` writes the layout `SynthConfig.layout` names
(`mf360.synthetic.layout_kitti360`, `mf360.synthetic.layout_semantickitti`) plus
`synthetic.json` (what made this world: config, generator version, which sequences are train /
test). Each frame is rendered from (seed, sequence, frame) alone (`mf360.synthetic.frame`), so
the bytes do not depend on the number of worker processes or the order in which frames finish.
Every file is written atomically.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from mf360._io import write_text_atomic
from mf360.synthetic.config import (
    MIN_IMAGE_SIZE,
    TEST_NUMBERS,
    TRAIN_NUMBERS,
    SynthConfig,
    SynthError,
)
from mf360.synthetic.encode import encode_png
from mf360.synthetic.frame import render_frame, sequence_scene
from mf360.synthetic.layout_kitti360 import Kitti360Layout, frame_paths, poses_text
from mf360.synthetic.layout_semantickitti import SemanticKittiLayout
from mf360.synthetic.timing import (
    CAMERA_DELAY_NS,
    FRAME_PERIOD_NS,
    SequenceTiming,
    sequence_timing,
    timestamps_text,
)

# 3: LiDAR reflectivity apart from the camera albedo, a clear-day atmosphere (issue 20).
GENERATOR_VERSION = 3
MARKER = "synthetic.json"
LAYOUTS = {layout.name: layout for layout in (Kitti360Layout(), SemanticKittiLayout())}
OWNED = (*dict.fromkeys(n for layout in LAYOUTS.values() for n in layout.owned), "debug", MARKER)


def render_frame_files(root: Path, config: SynthConfig, sequence: int, frame: int) -> int:
    """Render and write one frame in the config's layout; returns the number of LiDAR points."""
    rendered = render_frame(config, sequence, frame)
    LAYOUTS[config.layout].write_frame(root, config, sequence, frame, rendered)
    return int(rendered.scan.points.shape[0])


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
    # Worlds made before an option existed keep resuming.
    if not config.perspective:
        del out["perspective"]
    if config.layout == "kitti360":
        del out["layout"]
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
    name = LAYOUTS[config.layout].sequence_name
    marker = {
        "generator": "mf360.synthetic",
        "version": GENERATOR_VERSION,
        "complete": complete,
        "config": _marker_config(config),
        "sequences": [name(n) for n in numbers],
        "splits": {
            "train": [name(n) for n in numbers if n in TRAIN_NUMBERS],
            "test": [name(n) for n in numbers if n in TEST_NUMBERS],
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
    """Write a synthetic world to `root` in the layout `config.layout` names.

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
    layout = LAYOUTS[config.layout]

    # The marker first: an interrupted run can be replaced with --overwrite.
    _write_marker(root, config, numbers, complete=False)
    layout.write_calibration(root, config)
    for number in numbers:
        timing = sequence_timing(config.seed, number, config.frames)
        scene = sequence_scene(config.seed, number, config.frames)
        layout.write_sequence(root, config, number, scene, timing)

    tasks = [(number, frame) for number in numbers for frame in range(config.frames)]
    counts: dict[tuple[int, int], int] = {}
    if resume:
        for task in tasks:
            n = layout.finished_points(root, config, *task)
            if n is not None:
                counts[task] = n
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
        sequences=tuple(layout.sequence_name(n) for n in numbers),
        frames=config.frames,
        points_per_scan=tuple(counts[t] for t in tasks),
        workers=workers,
        rendered=len(todo),
    )


__all__ = [
    "CAMERA_DELAY_NS",
    "FRAME_PERIOD_NS",
    "GENERATOR_VERSION",
    "LAYOUTS",
    "MARKER",
    "MIN_IMAGE_SIZE",
    "OWNED",
    "SequenceTiming",
    "SynthConfig",
    "SynthError",
    "WorldSummary",
    "encode_png",
    "frame_paths",
    "generate_world",
    "poses_text",
    "prepare_root",
    "render_frame_files",
    "sequence_scene",
    "sequence_timing",
    "timestamps_text",
]
