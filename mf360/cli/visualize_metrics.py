"""`mf360 visualize --metrics`: training curves from a run's metrics.csv (and steps.csv)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import click
import numpy as np

from mf360._io import write_png


def read_metrics_csv(path: Path) -> dict[str, np.ndarray]:
    """A metrics CSV -> column -> float array (blank or non-numeric cells are NaN)."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as err:
        raise click.ClickException(f"{path}: cannot read the metrics: {err}") from None
    if not rows:
        raise click.ClickException(f"{path}: no rows (has a training epoch finished yet?)")
    if "epoch" not in rows[0]:
        raise click.ClickException(
            f"{path}: no 'epoch' column (header: {', '.join(rows[0])}); expected a metrics.csv of "
            "`mf360 train` or the paper's epoch, ssim_full_input, ssim_no_cam"
        )

    def number(text: str | None) -> float:
        try:
            return float(text) if text not in (None, "") else math.nan
        except ValueError:
            return math.nan

    return {k: np.array([number(r.get(k)) for r in rows]) for k in rows[0] if k is not None}


def draw_curves(metrics: Path, out_dir: Path, written: list[Path]) -> None:
    """OUT/training_curves.png from `metrics` (a metrics.csv or its RUN_DIR); appends it to `written`."""
    from mf360.cli.train_progress import STEP_LOG_NAME
    from mf360.viz.curves import training_curves

    path = metrics / "metrics.csv" if metrics.is_dir() else metrics
    columns = read_metrics_csv(path)
    step_log = path.parent / STEP_LOG_NAME
    logged = step_log.is_file() and len(step_log.read_text(encoding="utf-8").splitlines()) > 1
    steps = read_metrics_csv(step_log) if logged else None
    try:
        image = training_curves(columns, title=str(path), steps=steps)
    except ValueError as err:
        raise click.ClickException(f"{path}: {err}") from None
    png = out_dir / "training_curves.png"
    write_png(png, image)
    written.append(png)
