"""`mf360 visualize --metrics`: training curves from a run's metrics.csv (and steps.csv)."""

from __future__ import annotations

from pathlib import Path

import click

from mf360._io import write_png


def draw_curves(metrics: Path, out_dir: Path, written: list[Path]) -> None:
    """OUT/training_curves.png from `metrics` (a metrics.csv or its RUN_DIR); appends it to `written`."""
    from mf360.cli.train_progress import STEP_LOG_NAME
    from mf360.viz.curves import MetricsCsvError, read_metrics_csv, training_curves

    path = metrics / "metrics.csv" if metrics.is_dir() else metrics
    step_log = path.parent / STEP_LOG_NAME
    try:
        columns = read_metrics_csv(path)
        logged = step_log.is_file() and len(step_log.read_text(encoding="utf-8").splitlines()) > 1
        steps = read_metrics_csv(step_log) if logged else None
    except MetricsCsvError as err:
        raise click.ClickException(str(err)) from None
    try:
        image = training_curves(columns, title=str(path), steps=steps)
    except ValueError as err:
        raise click.ClickException(f"{path}: {err}") from None
    png = out_dir / "training_curves.png"
    write_png(png, image)
    written.append(png)
