"""`mf360 synth --out ROOT`: write a small synthetic world (KITTI-360 or SemanticKITTI layout)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import click

from mf360.cli.conventions import legacy_out_argument, out_option, renamed_option, resolve_out
from mf360.cli.options import quiet_option


@click.command(context_settings={"show_default": True})
@legacy_out_argument()
@out_option("ROOT the world is written to (the KITTI-360 layout).")
@renamed_option(
    "--num-sequences",
    "sequences",
    old="--sequences",
    default=2,
    help="Number of sequences (training ones first, then test ones).",
)
@click.option("--frames", default=40, help="Frames per sequence (10 Hz).")
@click.option(
    "--image-size",
    default=1400,
    help="Fish-eye image side in pixels (1400 = native; smaller scales the intrinsics).",
)
@click.option("--seed", default=0, help="Seed of the world; the same seed gives the same bytes.")
@click.option(
    "--test-sequences",
    type=int,
    default=None,
    show_default="1 if --num-sequences >= 2, else 0",
    help="How many sequences are KITTI-360 test sequences (0008, 0018).",
)
@click.option(
    "--debug",
    is_flag=True,
    help="Also write per-point and per-pixel surface ids and depth under ROOT/debug/.",
)
@click.option(
    "--workers",
    default=os.cpu_count() or 1,
    show_default="all cores",
    help="Parallel worker processes; the output does not depend on it.",
)
@click.option(
    "--perspective",
    is_flag=True,
    help="Also render the forward perspective cameras image_00 / image_01 (rectified pinholes).",
)
@click.option(
    "--layout",
    type=click.Choice(["kitti360", "semantickitti"]),
    default="kitti360",
    help="Folder tree: KITTI-360 (+ mf360's per-point label files) or SemanticKITTI "
    "(sequences/NN/velodyne, labels, calib.txt, poses.txt, times.txt; image_2 with --perspective).",
)
@click.option("--overwrite", is_flag=True, help="Replace a synthetic world already in ROOT.")
@click.option(
    "--resume",
    is_flag=True,
    help="Keep the finished frames of an interrupted run with the same options.",
)
@quiet_option()
def command(
    legacy_out: Path | None,
    out_dir: Path | None,
    sequences: int,
    frames: int,
    image_size: int,
    seed: int,
    test_sequences: int | None,
    debug: bool,
    workers: int,
    perspective: bool,
    layout: str,
    overwrite: bool,
    resume: bool,
    quiet: bool,
) -> None:
    """Write a synthetic KITTI-360 world to ROOT (the exact on-disk layout).

    One procedural street per sequence, seen by a ray-cast Velodyne HDL-64E and the two MEI
    fish-eye cameras with the real KITTI-360 calibration. The default two sequences are 0000
    (training) and 0008 (test), so the paper split of `mf360 convert` finds train, val and test.
    Every scan gets a per-point label file (the class and instance of the object each ray hit).
    With --layout semantickitti the same scans are written as SemanticKITTI sequences 00 and 08.

    \b
    Examples:
      mf360 synth --out world/
      mf360 synth --out world/ --num-sequences 3 --frames 60 --image-size 700
      mf360 synth --out /tmp/tiny --num-sequences 1 --frames 2 --image-size 350 --debug
      mf360 synth --out world/ --perspective   # + image_00 / image_01 for convert --cameras image_00
      mf360 synth --out skitti/ --layout semantickitti --perspective
    """
    from tqdm import tqdm

    from mf360.synthetic.world import SynthConfig, SynthError, generate_world

    root = resolve_out("synth", out_dir, legacy_out)
    if overwrite and resume:
        raise click.UsageError("--overwrite and --resume exclude each other")
    config = SynthConfig(
        sequences=sequences,
        frames=frames,
        image_size=image_size,
        seed=seed,
        test_sequences=test_sequences,
        debug=debug,
        workers=workers,
        perspective=perspective,
        layout=layout,
    )
    bar: tqdm | None = None

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=total, unit="frame", desc="synth", dynamic_ncols=True, disable=quiet)
        bar.n = done
        bar.refresh()

    start = time.perf_counter()
    try:
        summary = generate_world(
            root, config, progress=progress, overwrite=overwrite, resume=resume
        )
    except SynthError as err:
        raise click.ClickException(str(err)) from None
    finally:
        if bar is not None:
            bar.close()
    seconds = time.perf_counter() - start
    points = summary.points_per_scan
    click.echo(
        f"wrote {len(summary.sequences)} sequence(s) x {summary.frames} frames to {root} "
        f"in {seconds:.1f} s ({summary.workers} worker(s), {summary.rendered} frame(s) rendered)"
    )
    for name in summary.sequences:
        click.echo(f"  {name}")
    if points:
        click.echo(f"points per scan: {min(points)} .. {max(points)}")
