"""`mf360 evaluate CHECKPOINT SHARDS_DIR`: the paper's table, MS-SSIM with / without camera features."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import click

ERROR_METRICS = ("range_mae_m", "intensity_mae", "height_mae_m", "chamfer_m")


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return "n/a" if math.isnan(value) else f"{value:.4f}"
    return str(value)


def markdown_table(rows: list[dict[str, Any]], columns: list[str]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    lines += ["| " + " | ".join(_cell(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


@click.command(context_settings={"show_default": True})
@click.argument("checkpoint", type=click.Path(path_type=Path, exists=True))
@click.argument("shards_dir", type=click.Path(path_type=Path, file_okay=False, exists=True))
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
    "--seed",
    default=0,
    help="Seeds the masks (each frame's mask follows from (seed, frame index)).",
)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto")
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
@click.option("--threads", type=int, default=None, help="torch CPU threads.")
@click.option(
    "--allow-incomplete", is_flag=True, help="Score the shards of an interrupted conversion."
)
def command(
    checkpoint: Path,
    shards_dir: Path,
    splits: tuple[str, ...],
    batch_size: int,
    max_frames: int | None,
    seed: int,
    device: str,
    chamfer: bool,
    out_dir: Path | None,
    threads: int | None,
    allow_incomplete: bool,
) -> None:
    """Score a trained checkpoint (a file or a RUN_DIR) on SHARDS_DIR.

    Each frame is masked once; the model reconstructs it with its camera image and again with the
    camera input replaced by zeros and the same mask (the paper's "without camera features").
    MS-SSIM is computed on the reconstructed panorama (visible input patches + predicted masked
    patches) against the input; range / intensity / height errors and the Chamfer distance on the
    masked valid pixels, in physical units. Writes eval.csv (metric, input, one column per split)
    and eval.json.

    \b
    Examples:
      mf360 evaluate run/ shards/
      mf360 evaluate run/checkpoint.pt shards/ --split test --max-frames 500
    """
    import torch
    from tqdm import tqdm

    from mf360._io import atomic_path, write_text_atomic
    from mf360.shards.dataset import DataError
    from mf360.shards.manifest import ManifestError
    from mf360.train.checkpoint import CheckpointError, resolve_checkpoint
    from mf360.train.distributed import DistContext, resolve_device
    from mf360.train.evaluate import evaluate_checkpoint

    if threads:
        torch.set_num_threads(threads)
    from mf360.cli.train import warn_if_incomplete

    warn_if_incomplete(shards_dir, allow_incomplete)
    path = resolve_checkpoint(checkpoint)
    out_dir = path.parent if out_dir is None else out_dir
    bar = tqdm(unit="frame", desc="evaluate", dynamic_ncols=True)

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
            seed=seed,
            device=dev,
            chamfer=chamfer,
            on_batch=on_batch,
            allow_incomplete=allow_incomplete,
        )
    except (CheckpointError, ManifestError, DataError, ValueError) as err:
        bar.close()
        raise click.ClickException(str(err)) from None
    bar.close()

    split_names = list(report.results)
    click.echo(f"\n{path} (preset {report.preset}, step {report.step}) on {shards_dir}\n")
    click.echo("MS-SSIM\n")
    click.echo(markdown_table(report.table_rows("ms_ssim"), ["input", *split_names]))
    for metric in ERROR_METRICS:
        click.echo(f"\n{metric} (masked valid pixels)\n")
        click.echo(markdown_table(report.table_rows(metric), ["input", *split_names]))
    rows = [
        r
        for metric in ("ms_ssim", "loss", *ERROR_METRICS, "frames")
        for r in report.table_rows(metric)
    ]
    with (
        atomic_path(out_dir / "eval.csv") as tmp,
        open(tmp, "w", newline="", encoding="utf-8") as fh,
    ):
        writer = csv.DictWriter(fh, fieldnames=["metric", "input", *split_names])
        writer.writeheader()
        for r in rows:
            writer.writerow(
                {k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()}
            )
    write_text_atomic(out_dir / "eval.json", json.dumps(report.to_json(), indent=2) + "\n")
    click.echo(f"\nwrote {out_dir / 'eval.csv'} and {out_dir / 'eval.json'}")
