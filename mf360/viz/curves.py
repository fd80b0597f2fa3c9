"""The training curve of the paper's figure: validation MS-SSIM with / without camera features per epoch.

Reads the columns of `RUN_DIR/metrics.csv` (`mf360.train.metrics.METRICS_COLUMNS`); the paper's own
CSV (`epoch, ssim_full_input, ssim_no_cam`) works too, then without the loss panel. When a run has
few epochs, the train loss of `RUN_DIR/steps.csv` (every `--log-every` steps) is drawn too, so a
one-epoch run shows a curve, not a lone dot.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mf360.viz.figures import FONT_SIZE, new_figure

if TYPE_CHECKING:
    from matplotlib.axes import Axes

SSIM_SERIES = (
    ("ssim_full_input", "with camera features", "#1f77b4", "o"),
    ("ssim_no_cam", "without camera features (camera input zeros)", "#d62728", "s"),
)
LOSS_SERIES = (
    ("train_loss", "train loss", "#2ca02c", "o"),
    ("val_loss", "validation loss with camera", "#1f77b4", "^"),
    ("val_loss_no_cam", "validation loss without camera", "#d62728", "v"),
)


# Up to this many epoch rows, the per-step train loss is drawn beside the per-epoch points.
FEW_EPOCHS = 5


class MetricsCsvError(ValueError):
    """A metrics CSV that cannot be drawn; the message names the file."""


def read_metrics_csv(path: Path) -> dict[str, np.ndarray]:
    """A metrics CSV -> column -> float array (blank or non-numeric cells are NaN).

    Raises:
        MetricsCsvError: unreadable, no rows, or no `epoch` column (the file named).
    """
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as err:
        raise MetricsCsvError(f"{path}: cannot read the metrics: {err}") from None
    if not rows:
        raise MetricsCsvError(f"{path}: no rows (has a training epoch finished yet?)")
    if "epoch" not in rows[0]:
        raise MetricsCsvError(
            f"{path}: no 'epoch' column (header: {', '.join(rows[0])}); expected a metrics.csv of "
            "`mf360 train` or the paper's epoch, ssim_full_input, ssim_no_cam"
        )

    def number(text: str | None) -> float:
        try:
            return float(text) if text not in (None, "") else math.nan
        except ValueError:
            return math.nan

    return {k: np.array([number(r.get(k)) for r in rows]) for k in rows[0] if k is not None}


def training_curves(
    columns: Mapping[str, np.ndarray],
    title: str = "",
    steps: Mapping[str, np.ndarray] | None = None,
) -> np.ndarray:
    """Validation MS-SSIM against epoch (left) and the losses (right, if any loss column is present).

    Args:
        columns: column name -> (E,) float array (NaN for blank cells); needs "epoch" and at least
            one of "ssim_full_input", "ssim_no_cam".
        title: figure title (e.g. the run folder).
        steps: optional columns of RUN_DIR/steps.csv ("epoch" fractional, "train_loss"); drawn in
            the loss panel when there are at most `FEW_EPOCHS` epoch rows.
    Returns:
        (H, W, 3) uint8 RGB image.
    """
    if "epoch" not in columns:
        raise ValueError("metrics need an 'epoch' column")
    epoch = np.asarray(columns["epoch"], dtype=np.float64)
    has_ssim = [k for k, *_ in SSIM_SERIES if _has_values(columns, k)]
    has_loss = [k for k, *_ in LOSS_SERIES if _has_values(columns, k)]
    few = int(np.isfinite(epoch).sum()) <= FEW_EPOCHS
    per_step = steps is not None and few and "epoch" in steps and _has_values(steps, "train_loss")
    if per_step and "train_loss" not in has_loss:
        has_loss.append("train_loss")
    if not has_ssim and not has_loss:
        raise ValueError(
            "metrics hold no values in ssim_full_input / ssim_no_cam / train_loss / val_loss "
            "(was validation switched off?)"
        )
    panels = int(bool(has_ssim)) + int(bool(has_loss))
    width_px, height_px = 560 * panels + 40, 440
    canvas, fig = new_figure(width_px, height_px)
    axes = fig.subplots(1, panels, squeeze=False)[0]
    i = 0
    if has_ssim:
        ax = axes[i]
        i += 1
        for (key, label, color, marker), dy in zip(SSIM_SERIES, (6, -14), strict=True):
            if key in has_ssim:
                _plot(ax, epoch, np.asarray(columns[key], float), label, color, marker)
                last = _last(epoch, np.asarray(columns[key], float))
                if last is not None:
                    ax.annotate(
                        f"{last[1]:.4f}",
                        last,
                        textcoords="offset points",
                        xytext=(4, dy),
                        fontsize=FONT_SIZE - 2,
                        color=color,
                    )
        ax.set_ylabel("validation MS-SSIM")
        ax.set_title("validation MS-SSIM (higher is better)", fontsize=FONT_SIZE + 1)
        low = np.nanmin([np.nanmin(np.asarray(columns[k], float)) for k in has_ssim])
        ax.set_ylim(max(0.0, min(low - 0.05, 0.5)), 1.0)
    if has_loss:
        ax = axes[i]
        if per_step:
            assert steps is not None
            x, y = np.asarray(steps["epoch"], float), np.asarray(steps["train_loss"], float)
            ok = np.isfinite(x) & np.isfinite(y)
            ax.plot(x[ok], y[ok], color="#98df8a", linewidth=1.0, marker=".", markersize=3,
                    label=f"train loss per logged step ({int(ok.sum())} points)")  # fmt: skip
        for key, label, color, marker in LOSS_SERIES:
            if key in has_loss and _has_values(columns, key):
                _plot(ax, epoch, np.asarray(columns[key], float), label, color, marker)
        ax.set_ylabel("MSE loss (normalised units)")
        ax.set_title("loss on masked patches (lower is better)", fontsize=FONT_SIZE + 1)
    from matplotlib.ticker import MaxNLocator

    for ax in axes:
        ax.set_xlabel("epoch")
        # Fractional epochs when per-step points are drawn; whole ones otherwise.
        ax.xaxis.set_major_locator(MaxNLocator(integer=not per_step, steps=[1, 2, 2.5, 5, 10]))
        ax.grid(True, linewidth=0.4, alpha=0.6)
        ax.legend(fontsize=FONT_SIZE - 1, loc="best")
        ax.tick_params(labelsize=FONT_SIZE - 1)
    if title:
        fig.suptitle(title, fontsize=FONT_SIZE + 1, x=0.01, ha="left")
    fig.tight_layout(rect=(0, 0, 1, 0.96) if title else None)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _has_values(columns: Mapping[str, np.ndarray], key: str) -> bool:
    return key in columns and bool(np.isfinite(np.asarray(columns[key], float)).any())


def _plot(
    ax: Axes, epoch: np.ndarray, values: np.ndarray, label: str, color: str, marker: str
) -> None:
    ok = np.isfinite(epoch) & np.isfinite(values)
    # Markers show single epochs in short runs; over many epochs they would hide the line.
    ax.plot(
        epoch[ok],
        values[ok],
        label=label,
        color=color,
        marker=marker if ok.sum() <= 30 else None,
        markersize=4,
        linewidth=1.5,
    )


def _last(epoch: np.ndarray, values: np.ndarray) -> tuple[float, float] | None:
    ok = np.flatnonzero(np.isfinite(epoch) & np.isfinite(values))
    return (float(epoch[ok[-1]]), float(values[ok[-1]])) if ok.size else None


# RUN_DIR/steps.csv: one row per progress report of `mf360 train` (every --log-every steps), for
# per-step curves beside the per-epoch metrics.csv.
STEP_LOG_NAME = "steps.csv"


def draw_run_curves(metrics: Path, out_dir: Path) -> Path:
    """OUT/training_curves.png from `metrics` (a metrics.csv or its RUN_DIR, with its steps.csv
    when that holds rows); returns the PNG's path.

    Raises:
        MetricsCsvError: a CSV that cannot be read (names the file).
        ValueError: columns the curves cannot be drawn from (message starts with the file).
    """
    from mf360._io import write_png

    path = metrics / "metrics.csv" if metrics.is_dir() else metrics
    step_log = path.parent / STEP_LOG_NAME
    columns = read_metrics_csv(path)
    logged = step_log.is_file() and len(step_log.read_text(encoding="utf-8").splitlines()) > 1
    steps = read_metrics_csv(step_log) if logged else None
    try:
        image = training_curves(columns, title=str(path), steps=steps)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    png = out_dir / "training_curves.png"
    write_png(png, image)
    return png
