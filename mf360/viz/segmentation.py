"""Pictures of a segmentation: range | prediction | ground truth | errors, a class legend, a confusion matrix.

Class colours are the dataset's (SemanticKITTI's `color_map`, as RGB); empty pixels are
`EMPTY_RGB` as in every mf360 figure. The error panel shows correct pixels green, wrong ones red,
unlabelled (ignore) ones light grey. Everything returns RGB arrays / `Figure`s; nothing here writes
files.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from mf360.viz.colormap import colorize
from mf360.viz.figures import (
    EMPTY_RGB,
    MASKED_RGB,
    ColorBar,
    Elevation,
    Figure,
    Panel,
    compose,
    new_figure,
    robust_limits,
    upscale_rows,
)

CORRECT_RGB = (40, 170, 60)
WRONG_RGB = (220, 40, 40)
_LEGEND_ENTRY_PX = 120  # a class name of 8 pt fits; two columns at 256 px
_LEGEND_ROW_PX = 20


def class_image(classes: np.ndarray, valid: np.ndarray, colors_rgb: np.ndarray) -> np.ndarray:
    """(H, W) class ids -> (H, W, 3) uint8 class colours; pixels outside `valid` are EMPTY_RGB."""
    colors = np.asarray(colors_rgb, dtype=np.uint8)
    classes = np.asarray(classes)
    if classes.size and (classes.min() < 0 or classes.max() >= len(colors)):
        raise ValueError(f"class ids must be in 0..{len(colors) - 1}")
    out = colors[classes]
    out[~np.asarray(valid, bool)] = EMPTY_RGB
    return out


def error_image(pred: np.ndarray, label: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: green where pred == label, red where not, grey where label is 0, EMPTY_RGB off `valid`."""
    out = np.where((pred == label)[..., None], CORRECT_RGB, WRONG_RGB).astype(np.uint8)
    out[label == 0] = MASKED_RGB
    out[~np.asarray(valid, bool)] = EMPTY_RGB
    return out


def legend_image(names: Sequence[str], colors_rgb: np.ndarray, width: int) -> np.ndarray:
    """(h, width, 3) uint8 swatches with the name of every class, class 0 (unlabelled / ignore) first."""
    from matplotlib.patches import Rectangle

    entries = list(range(len(names)))
    per_row = max(1, width // _LEGEND_ENTRY_PX)
    height = math.ceil(len(entries) / per_row) * _LEGEND_ROW_PX + 4
    canvas, fig = new_figure(width, height)
    for n, c in enumerate(entries):
        x = (n % per_row) * _LEGEND_ENTRY_PX / width
        y = 1.0 - ((n // per_row) + 1) * _LEGEND_ROW_PX / height
        color = tuple(np.asarray(colors_rgb[c], float) / 255.0)
        fig.patches.append(
            Rectangle(
                (x, y + 3 / height), 14 / width, 12 / height, transform=fig.transFigure, color=color
            )
        )
        fig.text(x + 18 / width, y + 4 / height, names[c], fontsize=8)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def segmentation_figure(
    range_m: np.ndarray,
    valid: np.ndarray,
    pred: np.ndarray,
    label: np.ndarray,
    names: Sequence[str],
    colors_rgb: np.ndarray,
    row_scale: int = 4,
    elevation: Elevation | None = None,
    caption: str = "",
) -> Figure:
    """The four panels of one frame and a legend.

    Args:
        range_m: (H, W) float range in metres (viridis, robust limits).
        valid: (H, W) bool, a point landed.
        pred, label: (H, W) predicted and true class ids (0 = ignore in `label`).
        names, colors_rgb: class names and (K, 3) RGB colours.
        row_scale: every panorama row is repeated this often.
        elevation: vertical FOV for the elevation ticks.
        caption: text on top (frame key, scores).
    """
    vmin, vmax = robust_limits([range_m], [valid])
    labelled = label != 0
    accuracy = (
        float((pred == label)[labelled & valid].mean()) if (labelled & valid).any() else math.nan
    )
    panels = [
        Panel(
            upscale_rows(colorize(range_m, valid, vmin, vmax), row_scale),
            "range",
            ColorBar(vmin, vmax, "range [m]"),
            "azimuth",
            elevation,
        ),
        Panel(
            upscale_rows(class_image(pred, valid, colors_rgb), row_scale),
            "prediction",
            None,
            "azimuth",
            elevation,
        ),
        Panel(
            upscale_rows(class_image(label, valid, colors_rgb), row_scale),
            "ground truth",
            None,
            "azimuth",
            elevation,
        ),
        Panel(
            upscale_rows(error_image(pred, label, valid), row_scale),
            f"errors (green correct, red wrong, grey unlabelled): pixel accuracy {accuracy:.3f}",
            None,
            "azimuth",
            elevation,
        ),
        Panel(legend_image(names, colors_rgb, range_m.shape[1]), "classes"),
    ]
    return compose(panels, caption)


def confusion_image(confusion: np.ndarray, names: Sequence[str], title: str = "") -> np.ndarray:
    """(h, w, 3) uint8 picture of a confusion matrix, rows normalised to 1 (classes 1..K-1).

    Rows are the true classes, columns the predictions; a row without labelled elements is blank.
    """
    conf = np.asarray(confusion, dtype=np.float64)[1:, 1:]
    rows = conf.sum(axis=1, keepdims=True)
    share = np.divide(conf, rows, out=np.full_like(conf, np.nan), where=rows > 0)
    k = conf.shape[0]
    size = 160 + 22 * k
    canvas, fig = new_figure(size + 60, size)
    ax = fig.add_axes((120 / (size + 60), 110 / size, (22 * k) / (size + 60), (22 * k) / size))
    image = ax.imshow(share, cmap="viridis", vmin=0.0, vmax=1.0, interpolation="nearest")
    ax.set_xticks(range(k), names[1:], rotation=90, fontsize=7)
    ax.set_yticks(range(k), names[1:], fontsize=7)
    ax.set_xlabel("prediction", fontsize=8)
    ax.set_ylabel("truth", fontsize=8)
    if title:
        ax.set_title(title, fontsize=8)
    cax = fig.add_axes(
        ((130 + 22 * k) / (size + 60), 110 / size, 10 / (size + 60), (22 * k) / size)
    )
    fig.colorbar(image, cax=cax).ax.tick_params(labelsize=7)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
