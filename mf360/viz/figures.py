"""Pixel-exact figures: matplotlib draws titles, axes and colour bars; the data pixels are pasted.

Every PNG kind of `mf360 visualize` is a vertical stack of `Panel`s of one width. matplotlib (the
Agg canvas, no pyplot and no global backend switch) renders only the decorations of a panel: its
title, the azimuth / elevation ticks, a colour bar with its unit. The panel's RGB image is then
copied into the rendered buffer at its exact pixel position, so what a figure shows is the data
itself, never resampled by matplotlib (tests find the panorama in the figure pixel for pixel).

Panorama axes (DESIGN.md): column 0 looks backwards, W/4 to the left, W/2 forwards, 3W/4 to the
right; row 0 is the top elevation `fov_up_deg`. The azimuth ticks print `atan2(y, x)` in degrees.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from mf360.viz.colormap import DEFAULT_PERCENTILES

DPI = 100
FONT_SIZE = 10  # points; about 14 px at DPI 100
LEFT_PX = 72  # elevation ticks and label
RIGHT_PX = 104  # colour bar, its ticks and its unit
CAPTION_LINE_PX = 21
TITLE_LINE_PX = 16
TITLE_PAD_PX = 8
XAXIS_PX = 24
GAP_PX = 6
BOTTOM_PX = 6
COLORBAR_GAP_PX = 10
COLORBAR_WIDTH_PX = 14
NARROW_PX = 480  # below this panel width the azimuth ticks are words without degrees

# Empty pixels (no LiDAR return, no camera view) and masked patches, in every figure.
EMPTY_RGB = (40, 40, 40)
MASKED_RGB = (215, 215, 215)

if TYPE_CHECKING:
    from matplotlib.backends.backend_agg import FigureCanvasAgg, RendererAgg
    from matplotlib.figure import Figure as MplFigure


@dataclass(frozen=True)
class ColorBar:
    """A colour bar beside a panel: `cmap` from `vmin` to `vmax`, labelled with its unit."""

    vmin: float
    vmax: float
    label: str
    cmap: str = "viridis"


@dataclass(frozen=True)
class Elevation:
    """The vertical extent of a panorama panel, for elevation ticks: top and bottom edge in degrees."""

    fov_up_deg: float
    fov_down_deg: float


@dataclass(frozen=True, eq=False)
class Panel:
    """One image in a figure.

    Attributes:
        image: (h, w, 3) uint8 RGB, shown pixel for pixel (upscale before, e.g. `upscale_rows`).
        title: text above the image.
        colorbar: optional colour bar to the right.
        xaxis: "azimuth" (panorama columns), "cameras" (crop mode: image_02 | image_03 halves),
            or "none".
        elevation: optional vertical extent for elevation ticks on the left.
        short_title: drawn instead of `title` when `title` would not fit on one line (a narrow
            panorama); "" wraps `title` instead.
    """

    image: np.ndarray
    title: str = ""
    colorbar: ColorBar | None = None
    xaxis: str = "none"
    elevation: Elevation | None = None
    short_title: str = ""


@dataclass(frozen=True)
class PanelBox:
    """Where a panel's image lies in the composed figure: rows [top, top + h), cols [left, left + w)."""

    top: int
    left: int
    height: int
    width: int


@dataclass(frozen=True, eq=False)
class Figure:
    """A composed figure: (H, W, 3) uint8 RGB and the position of every panel's image."""

    image: np.ndarray
    boxes: tuple[PanelBox, ...] = field(default=())


def robust_limits(
    arrays: Sequence[np.ndarray],
    valids: Sequence[np.ndarray],
    percentiles: tuple[float, float] = DEFAULT_PERCENTILES,
) -> tuple[float, float]:
    """Colour limits shared by several images: percentiles of all their valid, finite values.

    Args:
        arrays: images (any shape) of one channel.
        valids: bool masks of the same shapes.
        percentiles: low and high percentile.
    Returns:
        (vmin, vmax) with vmax > vmin (widened by 1 when all values are equal; (0, 1) when none).
    """
    parts = [
        np.asarray(a, dtype=np.float64)[np.asarray(v, bool) & np.isfinite(a)]
        for a, v in zip(arrays, valids, strict=True)
    ]
    values = np.concatenate(parts) if parts else np.zeros(0)
    if values.size == 0:
        return 0.0, 1.0
    low, high = (float(x) for x in np.percentile(values, percentiles))
    if not high > low:
        low, high = low - 0.5, high + 0.5
    return low, high


def upscale_rows(image: np.ndarray, row_scale: int) -> np.ndarray:
    """Repeat every row `row_scale` times (nearest neighbour): (h, w, ...) -> (h * row_scale, w, ...)."""
    if row_scale < 1:
        raise ValueError(f"row_scale must be >= 1, got {row_scale}")
    return np.repeat(image, row_scale, axis=0) if row_scale > 1 else image


def fit_image(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize an (h, w, 3) uint8 image to (height, width, 3): area averaging down, nearest up."""
    import cv2

    if image.shape[:2] == (height, width):
        return image
    shrink = image.shape[0] > height or image.shape[1] > width
    mode = cv2.INTER_AREA if shrink else cv2.INTER_NEAREST
    return cv2.resize(image, (width, height), interpolation=mode)


def compose(panels: Sequence[Panel], caption: str = "") -> Figure:
    """Stack panels of one width vertically, with an optional caption (may hold newlines) on top.

    Captions and titles are wrapped at word boundaries to the figure's width (measured with the
    renderer, so nothing is cut off however narrow the panorama).

    Returns:
        The figure and each panel's image box (images are copied in exactly, unresampled).
    """
    if not panels:
        raise ValueError("compose needs at least one panel")
    width = panels[0].image.shape[1]
    for p in panels:
        if p.image.ndim != 3 or p.image.shape[2] != 3 or p.image.dtype != np.uint8:
            raise ValueError(
                f"panel images must be (h, w, 3) uint8, got {p.image.dtype}{p.image.shape}"
            )
        if p.image.shape[1] != width:
            raise ValueError(f"panels must share one width, got {p.image.shape[1]} and {width}")
    fig_w = LEFT_PX + width + RIGHT_PX
    canvas, fig = new_figure(fig_w, 100)
    renderer = canvas.get_renderer()
    caption_text = wrap_text(renderer, caption, FONT_SIZE + 1, fig_w - LEFT_PX - 8)
    titles = []
    for p in panels:
        title = wrap_text(renderer, p.title, FONT_SIZE, width + RIGHT_PX - 8)
        if "\n" in title and p.short_title:
            title = wrap_text(renderer, p.short_title, FONT_SIZE, width + RIGHT_PX - 8)
        titles.append(title)

    caption_px = (caption_text.count("\n") + 1) * CAPTION_LINE_PX + GAP_PX if caption else GAP_PX
    boxes = []
    top = caption_px
    for p, title in zip(panels, titles, strict=True):
        top += (title.count("\n") + 1) * TITLE_LINE_PX + TITLE_PAD_PX if title else 0
        boxes.append(PanelBox(top, LEFT_PX, p.image.shape[0], width))
        top += p.image.shape[0] + (XAXIS_PX if p.xaxis != "none" else 0) + GAP_PX
    fig_h = top + BOTTOM_PX
    fig.set_size_inches(fig_w / DPI, fig_h / DPI)

    if caption:
        fig.text(
            LEFT_PX / fig_w,
            1.0 - (GAP_PX // 2) / fig_h,
            caption_text,
            ha="left",
            va="top",
            fontsize=FONT_SIZE + 1,
            linespacing=1.35,
        )
    for p, title, box in zip(panels, titles, boxes, strict=True):
        _decorate(fig, p, title, box, fig_w, fig_h)
    canvas.draw()
    out = np.asarray(canvas.buffer_rgba())[..., :3].copy()  # (fig_h, fig_w, 3)
    if out.shape[:2] != (fig_h, fig_w):
        raise RuntimeError(f"matplotlib rendered {out.shape[:2]}, expected {(fig_h, fig_w)}")
    for p, box in zip(panels, boxes, strict=True):
        out[box.top : box.top + box.height, box.left : box.left + box.width] = p.image
    return Figure(out, tuple(boxes))


def wrap_text(renderer: RendererAgg, text: str, font_size: float, max_px: float) -> str:
    """Greedy word wrap of `text` (existing newlines kept) so that no line is wider than `max_px`."""
    from matplotlib.font_manager import FontProperties

    font = FontProperties(size=font_size)

    def width(s: str) -> float:
        return renderer.get_text_width_height_descent(s, font, ismath=False)[0]

    out = []
    for paragraph in text.split("\n"):
        line = ""
        for word in paragraph.split(" "):
            candidate = f"{line} {word}" if line else word
            if line and width(candidate) > max_px:
                out.append(line)
                line = word
            else:
                line = candidate
        out.append(line)
    return "\n".join(out)


def new_figure(width_px: int, height_px: int) -> tuple[FigureCanvasAgg, MplFigure]:
    """An empty white figure of `width_px` x `height_px` pixels on its own Agg canvas."""
    # The Agg canvas directly: headless, and no global matplotlib state (pyplot, backend) changes.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure as MplFigure

    fig = MplFigure(figsize=(width_px / DPI, height_px / DPI), dpi=DPI, facecolor="white")
    return FigureCanvasAgg(fig), fig


def _decorate(
    fig: MplFigure, panel: Panel, title: str, box: PanelBox, fig_w: int, fig_h: int
) -> None:
    """Draw a panel's title, ticks and colour bar around its (still empty) image box."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    h, w = box.height, box.width
    rect = [box.left / fig_w, 1.0 - (box.top + h) / fig_h, w / fig_w, h / fig_h]
    ax = fig.add_axes(rect)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_facecolor("none")
    for spine in ax.spines.values():
        spine.set_linewidth(0.6)
    ax.tick_params(labelsize=FONT_SIZE - 1, length=3, pad=2)
    if title:
        ax.set_title(title, fontsize=FONT_SIZE, loc="left", pad=4, linespacing=1.1)
    if panel.xaxis == "azimuth":
        ax.set_xticks([0, w / 4, w / 2, 3 * w / 4, w])
        # Narrow panoramas (the demo's 256 columns) get labels that do not run into each other.
        if w >= NARROW_PX:
            labels = ["back 180°", "left 90°", "front 0°", "right −90°", "back −180°"]
        else:
            labels = ["back", "left", "front", "right", "back"]
        ax.set_xticklabels(labels)
        ax.get_xticklabels()[0].set_ha("left")
        ax.get_xticklabels()[-1].set_ha("right")
    elif panel.xaxis == "cameras":
        ax.set_xticks([w / 4, 3 * w / 4])
        if w >= NARROW_PX:
            ax.set_xticklabels(["image_02 (left camera)", "image_03 (right camera)"])
        else:
            ax.set_xticklabels(["image_02 (left)", "image_03 (right)"])
        ax.tick_params(axis="x", length=0)
    else:
        ax.set_xticks([])
    if panel.elevation is not None:
        up, down = panel.elevation.fov_up_deg, panel.elevation.fov_down_deg
        step = 5.0 if up - down > 12 else 2.0
        ticks = np.arange(np.ceil(down / step) * step, up + 1e-9, step)
        ax.set_yticks((up - ticks) / (up - down) * h)
        ax.set_yticklabels([f"{t:+.0f}°" if round(t) else "0°" for t in ticks])
        ax.set_ylabel("elevation", fontsize=FONT_SIZE - 1, labelpad=2)
    else:
        ax.set_yticks([])
    if panel.colorbar is not None:
        bar = panel.colorbar
        cax = fig.add_axes(
            [
                (box.left + w + COLORBAR_GAP_PX) / fig_w,
                rect[1],
                COLORBAR_WIDTH_PX / fig_w,
                rect[3],
            ]
        )
        mappable = ScalarMappable(Normalize(bar.vmin, bar.vmax), colormaps[bar.cmap])
        cb = fig.colorbar(mappable, cax=cax, extend="both", extendfrac=0.04)
        cb.ax.tick_params(labelsize=FONT_SIZE - 2, length=2, pad=2)
        cb.outline.set_linewidth(0.5)
        cb.set_label(bar.label, fontsize=FONT_SIZE - 1, labelpad=3)
