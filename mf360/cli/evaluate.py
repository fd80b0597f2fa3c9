"""`mf360 evaluate CHECKPOINT SHARDS_DIR`: the camera input beside its controls and baselines.

Parses the options and calls `mf360.train.eval.evaluate.evaluate_checkpoint`; the tables (one per
metric: rows = inputs, columns = splits, mean +- std over mask seeds, and the "camera benefit"
lines) and eval.csv / eval.json come from `mf360.train.eval.tables`. See docs/evaluation.md.
"""

from __future__ import annotations

from pathlib import Path

import click

from mf360.cli.options import (
    ExistingPath,
    apply_threads,
    device_option,
    quiet_option,
    threads_option,
)


@click.command(context_settings={"show_default": True})
@click.argument("checkpoint", type=ExistingPath())
@click.argument("shards_dir", type=ExistingPath(file_okay=False))
@click.option(
    "--split",
    "splits",
    multiple=True,
    help="Split to score (repeatable). Default: every split with frames.",
)
@click.option("--batch-size", default=8)
@click.option(
    "--max-frames",
    type=int,
    default=None,
    help="Score at most this many frames per split (whole row groups drawn at random, seeded).",
)
@click.option(
    "--mask-seeds",
    default="0,1,2",
    help="Comma-separated mask seeds (each frame's mask follows from (seed, frame index)); "
    "tables give mean ± std over them.",
)
@click.option(
    "--lidar-only",
    "lidar_only",
    type=ExistingPath(),
    default=None,
    help="A LiDAR-only checkpoint (fusion none, same data) to score as input lidar_only.",
)
@device_option()
@click.option(
    "--chamfer/--no-chamfer",
    default=True,
    help="Also compute the Chamfer distance (open3d, per frame).",
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path, file_okay=False),
    default=None,
    help="Where eval.csv / eval.json go. Default: the checkpoint's folder.",
)
@click.option(
    "--camera-columns-only",
    is_flag=True,
    help="Score only the panorama columns the cameras see (a forward camera's sector, from the "
    "manifest); the authors' patch-matrix MS-SSIM stays on whole patches.",
)
@threads_option()
@click.option(
    "--allow-incomplete", is_flag=True, help="Score the shards of an interrupted conversion."
)
@quiet_option()
def command(
    checkpoint: Path,
    shards_dir: Path,
    splits: tuple[str, ...],
    batch_size: int,
    max_frames: int | None,
    mask_seeds: str,
    lidar_only: Path | None,
    device: str,
    chamfer: bool,
    out_dir: Path | None,
    camera_columns_only: bool,
    threads: int | None,
    allow_incomplete: bool,
    quiet: bool,
) -> None:
    """Score a trained checkpoint (a file or a RUN_DIR) on SHARDS_DIR beside controls and baselines.

    For every mask seed each frame is masked once and reconstructed, on that same mask, with its
    own camera (camera), another frame's camera (camera_shuffled), zeros (camera_zeros), a black
    image (camera_black), zeroed camera tokens (camera_tokens_zero), by a LiDAR-only checkpoint
    (lidar_only, with --lidar-only) and by two no-model baselines (copy_baseline,
    interp_baseline). Metrics are computed on the valid pixels of masked patches (see
    docs/evaluation.md). Writes eval.csv (metric, input, split, value, std, seeds) and eval.json
    (results[split][input][metric], std, per_seed, camera_benefit).

    \b
    Examples:
      mf360 evaluate run/ shards/
      mf360 evaluate run/ shards/ --lidar-only run-lidar/ --mask-seeds 0,1,2,3,4
      mf360 evaluate run/checkpoint.pt shards/ --split test --max-frames 500
    """
    from tqdm import tqdm

    from mf360.shards.manifest import ManifestError
    from mf360.shards.reader import DataError
    from mf360.train.checkpoint import CheckpointError, resolve_checkpoint
    from mf360.train.distributed import DistContext, resolve_device
    from mf360.train.eval.evaluate import evaluate_checkpoint
    from mf360.train.eval.tables import report_text, write_eval_files

    try:
        seeds = tuple(int(v) for v in mask_seeds.split(",") if v.strip())
    except ValueError:
        raise click.BadParameter(
            f"{mask_seeds!r} is not a comma-separated list of integers", param_hint="--mask-seeds"
        ) from None
    if not seeds:
        raise click.BadParameter("give at least one seed", param_hint="--mask-seeds")
    apply_threads(threads)
    from mf360.cli.inputs import split_frames, warn_if_incomplete

    manifest = warn_if_incomplete(shards_dir, allow_incomplete)
    for split in splits:
        split_frames(shards_dir, manifest, split, "--split")
    path = resolve_checkpoint(checkpoint)
    out_dir = path.parent if out_dir is None else out_dir
    bar = tqdm(unit="frame", desc="evaluate", dynamic_ncols=True, disable=quiet)

    def on_batch(split: str, frames: int) -> None:
        bar.set_description(f"evaluate {split}")
        bar.update(frames)

    try:
        dev = resolve_device(device, DistContext())
        report = evaluate_checkpoint(
            path,
            shards_dir,
            splits or None,
            batch_size=batch_size,
            max_frames=max_frames,
            seeds=seeds,
            lidar_only=lidar_only,
            device=dev,
            chamfer=chamfer,
            on_batch=on_batch,
            allow_incomplete=allow_incomplete,
            camera_columns_only=camera_columns_only,
        )
    except (CheckpointError, ManifestError, DataError, ValueError) as err:
        bar.close()
        raise click.ClickException(str(err)) from None
    bar.close()

    click.echo("\n" + report_text(report))
    write_eval_files(report, out_dir)
    click.echo(f"\nwrote {out_dir / 'eval.csv'} and {out_dir / 'eval.json'}")
