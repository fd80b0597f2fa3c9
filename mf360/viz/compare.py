"""The experiment's pictures: fusion vs LiDAR-only vs interpolation on one frame, and both curves.

`compare_frames` reconstructs frames exactly as `mf360 evaluate` scores them (the evaluation mask
of (seed, split row), the frame's own camera, `mf360.model.reconstruct`, the same interpolation
baseline); `comparison_figure` draws each panorama as a wide strip at its pixel aspect (every
pixel an s x s square: a 64 x 256 panorama stays four times wider than tall), each reconstruction
beside its error map. `comparison_curves` plots the fusion and the LiDAR-only model's validation
range error per epoch next to the paper's curve (validation MS-SSIM with the camera and with the
camera input zeroed).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mf360.viz.figures import FONT_SIZE, Figure, Panel, compose, new_figure, robust_limits
from mf360.viz.frames import ShardFrame
from mf360.viz.panels import (
    ERROR_CMAP,
    OUTLINE_RGB,
    View,
    camera_panel,
    channel_panel,
    error_limits,
    frame_caption,
    patch_outline,
)

INTERP = "interpolation"


@dataclass(frozen=True, eq=False)
class Comparison:
    """One frame reconstructed by several models and the interpolation baseline, one mask.

    Attributes:
        masked: (H, W) bool, pixels of masked patches; valid: (H, W) bool, pixels with a return.
        range_m: label -> (H, W) float32 reconstructed range in metres (raw prediction in masked
            patches, also where the target has no return; the input elsewhere).
        range_mae_m: label -> the frame's mean |range error| over masked valid pixels.
    """

    masked: np.ndarray
    valid: np.ndarray
    range_m: dict[str, np.ndarray]
    range_mae_m: dict[str, float]


def compare_frames(
    models: Mapping[str, Any], stats: Any, frames: Sequence[ShardFrame], *, seed: int = 0
) -> list[Comparison]:
    """Reconstruct `frames` with every model of `models` (label -> `MaskedFusion360`, fusion
    models get the frame's camera) and with the interpolation baseline (label `INTERP`), on the
    evaluation masks of mask seed `seed`."""
    import torch

    from mf360.shards.normalize import denormalize_lidar, normalize_camera, normalize_lidar
    from mf360.train.baselines import interp_baseline
    from mf360.train.eval.passes import model_reconstruction, sample_noise
    from mf360.train.metrics import mask_to_pixels

    if not frames:
        return []
    first = next(iter(models.values()))
    lidar_phys = torch.from_numpy(np.stack([f.lidar for f in frames]))
    lidar, valid = normalize_lidar(lidar_phys, stats)
    camera = None
    if all(f.has_camera for f in frames):
        camera = normalize_camera(
            torch.from_numpy(np.stack([f.camera for f in frames])),
            torch.from_numpy(np.stack([f.camera_valid for f in frames])),
            stats,
        )
    ids = torch.tensor([f.index for f in frames], dtype=torch.int64)
    noise = sample_noise(ids, first.num_patches, seed)
    recons: dict[str, torch.Tensor] = {}
    with torch.no_grad():
        masked = None
        for label, model in models.items():
            model.eval()
            cam = camera if model.config.fusion != "none" else None
            out, recon = model_reconstruction(model, lidar, valid, cam, noise)
            masked = mask_to_pixels(out.mask, model.grid_size, model.config.patch_size)
            recons[label] = recon
        assert masked is not None
        recons[INTERP] = interp_baseline(lidar, masked, valid)
        phys = {k: denormalize_lidar(v, stats)[:, 0].numpy() for k, v in recons.items()}
    target = lidar_phys[:, 0].numpy()
    m, v = masked[:, 0].numpy(), valid[:, 0].numpy()
    out_list = []
    for i in range(len(frames)):
        scored = m[i] & v[i]
        maes = {
            k: float(np.abs(r[i] - target[i])[scored].mean()) if scored.any() else float("nan")
            for k, r in phys.items()
        }
        out_list.append(Comparison(m[i], v[i], {k: r[i] for k, r in phys.items()}, maes))
    return out_list


def _square_pixels(panel: Panel, scale: int) -> Panel:
    """Repeat columns `scale` times (rows are repeated by the View's `row_scale = scale`)."""
    return dataclasses.replace(panel, image=np.repeat(panel.image, scale, axis=1))


def comparison_figure(
    frame: ShardFrame, comp: Comparison, scale: int = 3, note: str = ""
) -> Figure:
    """Camera, masked input, then per reconstruction (models, then interpolation) the range and
    its |error| map, and the target; one colour scale for the ranges, one for the errors.

    Args:
        frame: the target frame (its camera is drawn when the shards hold one).
        comp: from `compare_frames`.
        scale: every panorama pixel is drawn as a scale x scale square.
        note: extra caption text.
    """
    view = View(row_scale=scale, camera_mode="panorama")
    target, valid, masked = frame.range_m, comp.valid, comp.masked
    limits = robust_limits([target], [valid])
    shown, scored = valid | masked, valid & masked
    outline = np.repeat(patch_outline(masked, scale), scale, axis=1)
    errors = {k: np.abs(r - target) for k, r in comp.range_m.items()}
    err_limits = error_limits(list(errors.values()), scored)
    err_view = dataclasses.replace(view, cmap=ERROR_CMAP)

    def outlined(panel: Panel) -> Panel:
        panel = _square_pixels(panel, scale)
        image = panel.image.copy()
        image[outline] = OUTLINE_RGB
        return dataclasses.replace(panel, image=image)

    panels = []
    if frame.has_camera:
        h, w = target.shape
        cam = camera_panel(frame.camera, frame.camera_valid, (h * scale, w), view, "camera input")
        panels.append(_square_pixels(cam, scale))
    share = f"{100.0 * masked.mean():.0f} %"
    title = f"range input: {share} of the patches masked (light grey)"
    panels.append(
        _square_pixels(
            channel_panel(target, valid, "range_m", limits, view, title=title, masked=masked),
            scale,
        )
    )
    for label, recon in comp.range_m.items():
        mae = comp.range_mae_m[label]
        panels.append(
            outlined(
                channel_panel(
                    recon, shown, "range_m", limits, view, title=f"{label}: range, MAE {mae:.2f} m"
                )
            )
        )
        panels.append(
            outlined(
                channel_panel(
                    errors[label],
                    scored,
                    "|error| [m]",
                    err_limits,
                    err_view,
                    title=f"{label}: |range error| on masked pixels with a return",
                )
            )
        )
    panels.append(
        _square_pixels(channel_panel(target, valid, "range_m", limits, view, title="target"), scale)
    )
    extra = (
        "Masked range MAE of this frame: "
        + ", ".join(f"{k} {v:.2f} m" for k, v in comp.range_mae_m.items())
        + ". White outline: the masked patches. Dark grey: no return, or not scored."
    )
    if note:
        extra += f"\n{note}"
    return compose(panels, caption=frame_caption(frame, extra))


def comparison_curves(
    runs: Mapping[str, Mapping[str, np.ndarray]],
    with_camera: Sequence[str],
    interp_val_mae_m: float | None = None,
    title: str = "",
) -> np.ndarray:
    """Left: validation masked range MAE per epoch of each run (label -> metrics.csv columns,
    `val_range_mae_m`), with the interpolation baseline's as a line. Right: the paper's curve,
    validation MS-SSIM with the camera and with zeros (`ssim_full_input`, `ssim_no_cam`) of the
    runs in `with_camera`, and the MS-SSIM of the others (LiDAR-only: no camera input).

    Returns:
        (H, W, 3) uint8 RGB.
    """
    canvas, fig = new_figure(1160, 440)
    left, right = fig.subplots(1, 2)
    colors = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd")
    for (label, cols), color in zip(runs.items(), colors, strict=False):
        ep, mae = np.asarray(cols["epoch"], float), np.asarray(cols["val_range_mae_m"], float)
        ok = np.isfinite(ep) & np.isfinite(mae)
        left.plot(ep[ok], mae[ok], color=color, linewidth=1.5, label=label)
        ssim = np.asarray(cols.get("ssim_full_input", np.full_like(ep, np.nan)), float)
        if label in with_camera:
            no_cam = np.asarray(cols["ssim_no_cam"], float)
            right.plot(ep, ssim, color=color, linewidth=1.5, label=f"{label}: with camera")
            right.plot(ep, no_cam, color=color, linewidth=1.5, linestyle="--",
                       label=f"{label}: camera input zeros (the paper's 'without')")  # fmt: skip
        else:
            right.plot(ep, ssim, color=color, linewidth=1.5, linestyle=":",
                       label=f"{label} (no camera input)")  # fmt: skip
    if interp_val_mae_m is not None:
        left.axhline(interp_val_mae_m, color="#7f7f7f", linestyle="--", linewidth=1.2,
                     label=f"interpolation baseline, all val frames ({interp_val_mae_m:.2f} m)")  # fmt: skip
    left.set_title("validation range MAE, masked pixels (lower is better)", fontsize=FONT_SIZE + 1)
    left.set_ylabel("range MAE [m]")
    right.set_title("the paper's curve: validation MS-SSIM, masked pixels", fontsize=FONT_SIZE + 1)
    right.set_ylabel("MS-SSIM (higher is better)")
    for ax in (left, right):
        ax.set_xlabel("epoch")
        ax.grid(True, linewidth=0.4, alpha=0.6)
        ax.legend(fontsize=FONT_SIZE - 2, loc="best")
        ax.tick_params(labelsize=FONT_SIZE - 1)
    if title:
        fig.suptitle(title, fontsize=FONT_SIZE + 1, x=0.01, ha="left")
    fig.tight_layout(rect=(0, 0, 1, 0.95) if title else None)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
