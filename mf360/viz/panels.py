"""The picture kinds of `mf360 visualize`, as RGB arrays: channels, camera, overview, reconstruction.

All take arrays (or a `ShardFrame`) and return a `Figure` (an (H, W, 3) uint8 RGB image and where
each panel's pixels lie in it); nothing here writes files. Panoramas are shown pixel for pixel with
every row repeated `View.row_scale` times (a 64-row panorama is unreadable at 1:1); the camera
image is shown at the same display size, so columns line up in the overview.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from mf360.channels import CHANNELS, channel, continuous
from mf360.viz.colormap import colorize
from mf360.viz.figures import (
    EMPTY_RGB,
    MASKED_RGB,
    ColorBar,
    Elevation,
    Figure,
    Panel,
    compose,
    fit_image,
    robust_limits,
    upscale_rows,
)
from mf360.viz.frames import ShardFrame


def _label(name: str) -> str:
    """Colour-bar label with unit of a registry channel (mf360/channels.py), else the name."""
    return CHANNELS[name].axis_label if name in CHANNELS else name


@dataclass(frozen=True)
class View:
    """How panoramas of one dataset are drawn.

    Attributes:
        row_scale: every panorama row is repeated this often.
        elevation: vertical FOV for the elevation ticks (None: no ticks, e.g. ring rows).
        camera_mode: "crop" (image_02 | image_03 side by side) or "panorama" (pixel-aligned).
        cmap: matplotlib colour map of the LiDAR channels.
    """

    row_scale: int = 4
    elevation: Elevation | None = None
    camera_mode: str = "crop"
    cmap: str = "viridis"

    @classmethod
    def from_manifest(cls, manifest: Mapping[str, Any], row_scale: int = 4) -> View:
        """The geometry recorded by `mf360 convert` (`options.fov_up_deg`, `rows`, `camera_mode`)."""
        options = manifest.get("options", {})
        elevation = None
        if options.get("rows", "elevation") == "elevation" and "fov_up_deg" in options:
            elevation = Elevation(float(options["fov_up_deg"]), float(options["fov_down_deg"]))
        return cls(row_scale, elevation, str(options.get("camera_mode", "crop")))


def frame_caption(frame: ShardFrame, extra: str = "") -> str:
    """`#0003 (val)  2013_05_28_drive_0000_sync : frame 0000000012` plus an optional second line."""
    line = f"#{frame.index:04d} ({frame.split})   {frame.sequence} : frame {frame.frame:010d}"
    return line + (f"\n{extra}" if extra else "")


def channel_panel(
    values: np.ndarray,
    valid: np.ndarray,
    name: str,
    limits: tuple[float, float],
    view: View,
    title: str = "",
    masked: np.ndarray | None = None,
    short_title: str = "",
) -> Panel:
    """A LiDAR channel pseudo-coloured, empty pixels in `EMPTY_RGB`, with its colour bar.

    Args:
        values: (H, W) float channel in physical units.
        valid: (H, W) bool, True where a point landed.
        name: a channel name (mf360/channels.py; sets the colour-bar label and unit).
        limits: (vmin, vmax) of the colour map.
        masked: optional (H, W) bool, pixels painted `MASKED_RGB` (hidden from the model).
        short_title: the title over a panorama too narrow for `title` (`Panel.short_title`).
    """
    rgb = colorize(values, valid, *limits, cmap=view.cmap, empty_rgb=EMPTY_RGB)
    if masked is not None:
        rgb[masked] = MASKED_RGB
    return Panel(
        upscale_rows(rgb, view.row_scale),
        title=title,
        colorbar=ColorBar(*limits, _label(name), view.cmap),
        xaxis="azimuth",
        elevation=view.elevation,
        short_title=short_title,
    )


def camera_panel(
    camera: np.ndarray, camera_valid: np.ndarray, size: tuple[int, int], view: View, title: str = ""
) -> Panel:
    """The FOV-matched camera image at display `size` (h, w); unseen pixels in `EMPTY_RGB`.

    Args:
        camera: (Hc, Wc, 3) uint8 RGB.
        camera_valid: (Hc, Wc) uint8 / bool, 0 where no camera saw the pixel.
        size: display (height, width), normally the panorama's (H * row_scale, W).
    """
    rgb = np.array(camera, dtype=np.uint8, copy=True)
    rgb[np.asarray(camera_valid) == 0] = EMPTY_RGB
    return Panel(
        fit_image(rgb, *size),
        title=title,
        xaxis="azimuth" if view.camera_mode == "panorama" else "cameras",
        elevation=view.elevation if view.camera_mode == "panorama" else None,
    )


def frame_limits(frame: ShardFrame) -> dict[str, tuple[float, float]]:
    """Robust colour limits per continuous channel of one frame (1st / 99th percentile of valid
    pixels)."""
    return {
        name: robust_limits([getattr(frame, name)], [frame.valid])
        for name in continuous(frame.channels)
    }


def _need_camera(frame: ShardFrame) -> None:
    if not frame.has_camera:
        raise ValueError(
            f"{frame.key}: the shards hold no camera images (converted with --cameras none)"
        )


def _display_size(frame: ShardFrame, view: View) -> tuple[int, int]:
    h, w = frame.range_m.shape
    return h * view.row_scale, w


def _camera_title(view: View) -> str:
    # Short enough for one line over a 256-column panorama (the demo's).
    if view.camera_mode == "panorama":
        return "camera resampled onto the panorama grid"
    return "camera: fish-eye crops of the LiDAR's FOV"


def channel_figure(frame: ShardFrame, name: str, view: View) -> Figure:
    """One LiDAR channel of a frame (robust per-frame limits)."""
    limits = frame_limits(frame)[name]
    panel = channel_panel(
        getattr(frame, name),
        frame.valid,
        name,
        limits,
        view,
        title=f"{channel(name).description}   (no return: dark grey)",
        short_title=f"{channel(name).axis_label}; no return: dark grey",
    )
    return compose([panel], caption=frame_caption(frame))


def camera_figure(frame: ShardFrame, view: View) -> Figure:
    """The frame's camera image at the panorama's display size."""
    _need_camera(frame)
    panel = camera_panel(
        frame.camera, frame.camera_valid, _display_size(frame, view), view, _camera_title(view)
    )
    return compose([panel], caption=frame_caption(frame))


def overview_figure(frame: ShardFrame, view: View) -> Figure:
    """Camera (when the shards hold one) above the continuous channels, columns aligned."""
    limits = frame_limits(frame)
    panels = []
    if frame.has_camera:
        size = _display_size(frame, view)
        panels.append(
            camera_panel(frame.camera, frame.camera_valid, size, view, _camera_title(view))
        )
    panels += [
        channel_panel(
            getattr(frame, n),
            frame.valid,
            n,
            limits[n],
            view,
            title=channel(n).description,
            short_title=channel(n).axis_label,
        )
        for n in limits
    ]
    valid = int(frame.valid.sum())
    extra = (
        f"{valid:,} of {frame.valid.size:,} pixels hold a point; no return / not seen: dark grey"
    )
    return compose(panels, caption=frame_caption(frame, extra))


# The outline of the masked (predicted) patches in reconstruction and error panels.
OUTLINE_RGB = (255, 255, 255)
# Low errors in dark blue, so they do not read as the dark grey of pixels that are not scored.
ERROR_CMAP = "plasma"


def patch_outline(masked: np.ndarray, row_scale: int) -> np.ndarray:
    """The inner border of the masked region at display size: (H * row_scale, W) bool.

    A display pixel is on it when it lies in a masked patch and one of its 4 neighbours does not
    (the image's own edges draw no line).
    """
    m = upscale_rows(np.asarray(masked, dtype=bool), row_scale)
    padded = np.pad(m, 1, mode="edge")
    inner = padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    return m & ~inner


def error_limits(errors: list[np.ndarray], scored: np.ndarray) -> tuple[float, float]:
    """Colour limits of error maps: 0 to the 99th percentile of the scored errors (at least > 0)."""
    values = np.concatenate([np.asarray(e, np.float64)[scored] for e in errors])
    values = values[np.isfinite(values)]
    high = float(np.percentile(values, 99)) if values.size else 1.0
    return 0.0, high if high > 0 else 1.0


def reconstruction_panels(
    frame: ShardFrame,
    name: str,
    masked: np.ndarray,
    with_camera: np.ndarray,
    without_camera: np.ndarray,
    ms_ssim: Mapping[str, float],
    view: View,
) -> list[Panel]:
    """The panels of `reconstruction_figure` (same arguments, no caption)."""
    target, valid = getattr(frame, name), frame.valid
    masked = np.asarray(masked, dtype=bool)
    limits = robust_limits([target], [valid])
    shown = valid | masked  # the model predicts every pixel of a masked patch
    scored = valid & masked
    outline = patch_outline(masked, view.row_scale)
    errors = [np.abs(with_camera - target), np.abs(without_camera - target)]
    err_limits = error_limits(errors, scored)
    unit = CHANNELS[name].unit if name in CHANNELS else ""
    err_label = f"|error| [{unit}]" if unit not in ("", "1") else "|error|"
    err_view = dataclasses.replace(view, cmap=ERROR_CMAP)

    def outlined(panel: Panel) -> Panel:
        image = panel.image.copy()
        image[outline] = OUTLINE_RGB
        return dataclasses.replace(panel, image=image)

    share = f"{100.0 * masked.mean():.0f} %"
    panels = []
    if frame.has_camera:
        size = _display_size(frame, view)
        panels.append(camera_panel(frame.camera, frame.camera_valid, size, view, "camera input"))
    panels.append(
        channel_panel(
            target, valid, name, limits, view,
            title=f"input, {share} of the patches masked (light grey)", masked=masked,
        )
    )  # fmt: skip
    passes = (
        ("with camera", with_camera, ms_ssim["with_camera"]),
        ("without camera", without_camera, ms_ssim["without_camera"]),  # zeros, the same mask
    )
    for label, recon, score in passes:
        title = f"{label}: MS-SSIM {score:.4f}"
        panels.append(outlined(channel_panel(recon, shown, name, limits, view, title=title)))
    for (label, _, _), error in zip(passes, errors, strict=True):
        title = f"|{label} - target|"
        panels.append(
            outlined(channel_panel(error, scored, err_label, err_limits, err_view, title=title))
        )
    panels.append(channel_panel(target, valid, name, limits, view, title="target"))
    return panels


def reconstruction_figure(
    frame: ShardFrame,
    name: str,
    masked: np.ndarray,
    with_camera: np.ndarray,
    without_camera: np.ndarray,
    ms_ssim: Mapping[str, float],
    view: View,
    note: str = "",
) -> Figure:
    """The paper's Figure 2/3 panel for one channel, with error maps and the predicted patches.

    Panels: camera, masked input, the raw reconstruction with and without camera features,
    |reconstruction - target| of both, target. One set of colour limits (robust, from the
    target) for the LiDAR panels, one for the two error maps. Reconstructions show the model's
    raw prediction at every pixel of a masked patch (also where the target has no return) and the
    input elsewhere; the masked patches are outlined in white. Error maps cover the pixels that
    are scored (masked patches with a return); every other pixel is dark grey.

    Args:
        frame: the target frame.
        name: the channel.
        masked: (H, W) bool, pixels of masked patches (the model saw the others).
        with_camera, without_camera: (H, W) float raw reconstructions of the channel in physical
            units (`Reconstruction.raw`: not multiplied by the target's valid mask).
        ms_ssim: "with_camera" / "without_camera" -> the frame's MS-SSIM (all channels).
        note: extra caption text (checkpoint, seed).
    """
    panels = reconstruction_panels(frame, name, masked, with_camera, without_camera, ms_ssim, view)
    extra = (
        f"{channel(name).description}\n"
        "Dark grey: no LiDAR return, or not scored (error maps). White outline: the masked "
        "patches; there the reconstructions show the raw prediction at every pixel, also where "
        "the target has no return.\n"
        f"MS-SSIM of the frame (all channels): with camera {ms_ssim['with_camera']:.4f}, "
        f"without {ms_ssim['without_camera']:.4f}"
    )
    if note:
        extra += f"\n{note}"
    return compose(panels, caption=frame_caption(frame, extra))
