"""Reconstruction metrics: MS-SSIM on panoramas, errors in physical units, Chamfer distance.

MS-SSIM (torchmetrics) is computed on whole images (N, 3, H, W), never on matrices of patches:

- Units: the normalised channels (per channel (x - mean) / std over the train split's valid
  pixels), clipped to +-`SSIM_SPAN_STD` and mapped to [0, 1] by (x + 3) / 6, `data_range` = 1. This
  is the same as each channel in physical units rescaled by the fixed span mean +- 3 std (e.g.
  range in metres over [mean - 3 std, mean + 3 std]): one fixed data range for every image, unlike
  the authors' per-sample min-max scaling.
- Window and scales: a 64-row panorama is too small for the defaults (5 scales need > 160 rows).
  We keep the standard Gaussian window (sigma 1.5, 11 x 11, Wang et al. 2003) and the three finest
  scales (64, 32, 16 rows), with the first three standard weights (0.0448, 0.2856, 0.3001)
  renormalised to sum to 1. Images need H and W > 40. `normalize="relu"` clips negative
  contrast terms so that a poor reconstruction scores low instead of NaN.
- Empty pixels (no LiDAR return) are never trained; they are set to the target's value before
  scoring, so they neither help nor hurt a prediction beyond being equal.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mf360._io import atomic_path

SSIM_SPAN_STD = 3.0
SSIM_SIGMA = 1.5
SSIM_KERNEL = 11  # the window torchmetrics builds for sigma 1.5: int(3.5 * 1.5 + 0.5) * 2 + 1
_BETAS = (0.0448, 0.2856, 0.3001)
SSIM_BETAS = tuple(b / sum(_BETAS) for b in _BETAS)

METRICS_COLUMNS = (
    "epoch",
    "step",
    "train_loss",
    "val_loss",
    "ssim_full_input",
    "ssim_no_cam",
    "lr",
    "val_loss_no_cam",
    "val_range_mae_m",
    "samples_per_s",
    "data_wait_frac",
    "time_s",
)


def check_ssim_size(height: int, width: int) -> None:
    """Raise a clear error where the MS-SSIM configuration cannot score an image this size."""
    scales = len(SSIM_BETAS)
    need = (SSIM_KERNEL - 1) * (scales - 1) ** 2
    if (
        height // (scales - 1) ** 2 <= SSIM_KERNEL - 1
        or width // (scales - 1) ** 2 <= SSIM_KERNEL - 1
    ):
        raise ValueError(
            f"MS-SSIM with {scales} scales and an {SSIM_KERNEL}-pixel window needs images larger than {need} x {need}, got {height} x {width}"
        )


def to_unit_range(x: Tensor) -> Tensor:
    """Normalised channels -> [0, 1] over the fixed span +-SSIM_SPAN_STD (clipped)."""
    return ((x.float() + SSIM_SPAN_STD) / (2 * SSIM_SPAN_STD)).clamp(0.0, 1.0)


def ms_ssim(recon: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Per-image MS-SSIM between normalised panoramas.

    Args:
        recon, target: (N, 3, H, W) normalised (model units).
        valid: optional (N, 1, H, W) bool; elsewhere `recon` is replaced by `target`.

    Returns:
        (N,) float32 in [0, 1].
    """
    from torchmetrics.functional.image import multiscale_structural_similarity_index_measure

    check_ssim_size(*target.shape[-2:])
    if valid is not None:
        recon = torch.where(valid, recon.float(), target.float())
    return multiscale_structural_similarity_index_measure(
        to_unit_range(recon),
        to_unit_range(target),
        gaussian_kernel=True,
        sigma=SSIM_SIGMA,
        kernel_size=SSIM_KERNEL,
        reduction="none",
        data_range=1.0,
        betas=SSIM_BETAS,
        normalize="relu",
    )


def mask_to_pixels(mask: Tensor, grid_size: tuple[int, int], patch_size: int) -> Tensor:
    """(N, L) patch mask (1 = masked) -> (N, 1, rows * p, cols * p) bool pixel mask."""
    n = mask.shape[0]
    rows, cols = grid_size
    m = mask.reshape(n, 1, rows, cols).bool()
    return m.repeat_interleave(patch_size, dim=2).repeat_interleave(patch_size, dim=3)


def abs_error_sums(
    recon_phys: Tensor, target_phys: Tensor, pixels: Tensor
) -> tuple[Tensor, Tensor]:
    """Sum of |recon - target| per image and channel over `pixels`, and the pixel count per image.

    Args:
        recon_phys, target_phys: (N, 3, H, W) physical units.
        pixels: (N, 1, H, W) bool, the pixels to score (masked and valid).

    Returns:
        (N, 3) float64 sums, (N,) float64 counts.
    """
    err = (recon_phys.double() - target_phys.double()).abs() * pixels
    return err.sum(dim=(2, 3)), pixels.double().sum(dim=(1, 2, 3))


def chamfer_m(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean Chamfer distance in metres: (mean_a min_b |a - b| + mean_b min_a |a - b|) / 2.

    Args:
        a, b: (Na, 3), (Nb, 3) points; NaN when either is empty. Nearest neighbours by open3d's KD-tree.
    """
    import open3d as o3d

    if len(a) == 0 or len(b) == 0:
        return float("nan")
    pa = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(a, dtype=np.float64)))
    pb = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(b, dtype=np.float64)))
    d_ab = np.asarray(pa.compute_point_cloud_distance(pb))
    d_ba = np.asarray(pb.compute_point_cloud_distance(pa))
    return 0.5 * (float(d_ab.mean()) + float(d_ba.mean()))


def write_metrics_csv(
    path: str | Path, rows: Sequence[dict[str, Any]], columns: Sequence[str] = METRICS_COLUMNS
) -> None:
    """Write `rows` (one per epoch) atomically; missing values are left blank."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _fmt(row.get(k)) for k in columns})


def _fmt(value: Any) -> Any:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return value
