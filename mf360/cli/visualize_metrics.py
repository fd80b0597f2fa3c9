"""`mf360 visualize --metrics`: training curves from a run's metrics.csv (and steps.csv)."""

from __future__ import annotations

from pathlib import Path

import click


def draw_curves(metrics: Path, out_dir: Path, written: list[Path]) -> None:
    """OUT/training_curves.png from `metrics` (a metrics.csv or its RUN_DIR); appends it to `written`."""
    from mf360.viz.curves import draw_run_curves

    try:
        written.append(draw_run_curves(metrics, out_dir))
    except ValueError as err:  # MetricsCsvError too: one line naming the file
        raise click.ClickException(str(err)) from None
