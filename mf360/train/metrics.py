"""Reconstruction metrics: masked MS-SSIM on panoramas, errors in physical units, Chamfer distance.

Three MS-SSIM variants are computed; docs/evaluation.md explains them and why the first is the
one to trust:

- `ms_ssim_masked` (the headline): SSIM / contrast-structure maps of each scale averaged over the
  pixels that are in masked patches **and** have a LiDAR return in the target. Implemented here
  (`masked_ms_ssim`), not with torchmetrics:

  - Units: the normalised channels clipped to +-`SSIM_SPAN_STD` and mapped to [0, 1] by
    (x + 3) / 6, `data_range` = 1 (one fixed span for every image: mean +- 3 std of the train split).
  - Window: the standard Gaussian (sigma 1.5, 11 x 11, Wang et al. 2003), K1 = 0.01, K2 = 0.03.
    Window statistics (means, variances, covariance) are taken over the target's valid pixels
    only (normalised convolution: each tap weighs Gaussian x validity), so an empty pixel's value,
    in the target or the reconstruction, never enters a score and nothing is filled in.
  - Borders: rows are reflect-padded by 5 pixels, columns wrap around (a 360-degree panorama), at
    every scale, so every pixel is the centre of a window at every scale and the maps have the
    image's size. (torchmetrics instead crops its contrast maps to the interior but averages the
    last scale's SSIM map over the reflect-padded border too; that inconsistency is avoided.)
  - Scales: three (64, 32, 16 rows for a 64-row panorama) with the first three standard weights
    (0.0448, 0.2856, 0.3001) renormalised to sum to 1; contrast-structure at the first two, full
    SSIM at the last; each scale's mean clipped at 0 (`relu`) before the weighted product.
  - Downsampling (2 x 2 average, as MS-SSIM does), with the pixel weights pooled the same way:
    validity `v` and score weight `m` become their 2 x 2 averages (fractions in [0, 1]) and the
    image becomes the validity-weighted average of its valid source pixels. A coarse pixel thus
    counts with the fraction of its four source pixels that counted: the total score weight halves
    per axis at each scale, so every scored pixel carries the same weight at every scale.
  - Channels: range, intensity and height are averaged at each scale before the product
    (torchmetrics' order), with equal weight.
  With all pixels valid and scored this is plain MS-SSIM with the above padding (tested against
  pytorch-msssim's per-scale `_ssim`).
- `ms_ssim_full_image`: the same computation with every valid pixel of the panorama scored; the
  visible half is copied from the input, so it mixes copying with reconstruction (the number
  mf360 used to report, without the old filling of empty pixels with the target's values).
- `ms_ssim_authors`: KIT-MRT/masked-fusion-360's protocol: torchmetrics' default MS-SSIM (5
  scales, data range from the min-max of the data) on the matrix of masked patches, rows = masked
  patches in masking order, columns = the p*p*C values of a patch. Here per frame (the authors
  stacked the batch as channels, which makes the score depend on the batch size); NaN where the
  matrix is too small for 5 scales.
"""

from __future__ import annotations

import csv
import functools
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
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
    """Raise a clear error where the masked MS-SSIM cannot score an image this size.

    The coarsest scale (each side divided by 2 ** (scales - 1)) must be larger than the window's
    half-width, which is reflect-padded (rows) or wrapped (columns) at every scale.
    """
    scales = len(SSIM_BETAS)
    half = SSIM_KERNEL // 2
    factor = 2 ** (scales - 1)
    if height // factor <= half or width // factor <= half:
        need = factor * (half + 1)
        raise ValueError(
            f"MS-SSIM with {scales} scales and an {SSIM_KERNEL}-pixel window needs images of at least {need} x {need}, got {height} x {width}"
        )


def to_unit_range(x: Tensor) -> Tensor:
    """Normalised channels -> [0, 1] over the fixed span +-SSIM_SPAN_STD (clipped)."""
    return ((x.float() + SSIM_SPAN_STD) / (2 * SSIM_SPAN_STD)).clamp(0.0, 1.0)


def _gaussian_taps(dtype: torch.dtype, device: torch.device) -> Tensor:
    taps = torch.arange(SSIM_KERNEL, dtype=torch.float64) - SSIM_KERNEL // 2
    g = torch.exp(-(taps**2) / (2 * SSIM_SIGMA**2))
    return (g / g.sum()).to(dtype=dtype, device=device)


@functools.lru_cache(maxsize=16)
def _blur_matrix(size: int, wrap: bool) -> Tensor:
    """(size, size) float64 matrix of the 1-D Gaussian with the border rule folded in.

    Row i holds the taps of the window centred on i: indices beyond the border wrap around
    (`wrap`, the panorama's columns) or are reflected without repeating the edge (rows), so
    ``M @ x`` equals the valid convolution of the padded signal.
    """
    taps = _gaussian_taps(torch.float64, torch.device("cpu"))
    half = SSIM_KERNEL // 2
    m = torch.zeros(size, size, dtype=torch.float64)
    for i in range(size):
        for k in range(-half, half + 1):
            j = i + k
            if wrap:
                j %= size
            elif j < 0:
                j = -j
            elif j >= size:
                j = 2 * (size - 1) - j
            m[i, j] += taps[k + half]
    return m


def _blur(x: Tensor) -> Tensor:
    """Separable Gaussian of (N, C, H, W): rows reflected, columns wrapped, same size out.

    As matrix products (three times faster on CPU than a grouped convolution of the padded image).
    """
    height, width = x.shape[-2:]
    rows = _blur_matrix(height, False).to(dtype=x.dtype, device=x.device)
    cols = _blur_matrix(width, True).to(dtype=x.dtype, device=x.device)
    return rows @ x @ cols.T


def ssim_maps(x: Tensor, y: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
    """SSIM and contrast-structure maps with window statistics over valid pixels only.

    Args:
        x, y: (N, C, H, W) float in [0, 1] (data range 1).
        valid: (N, 1, H, W) float weights in [0, 1] (1 = valid pixel; fractions at coarse scales).

    Returns:
        ssim, cs: (N, C, H, W) maps; a window's statistics weigh each pixel by Gaussian x `valid`,
        so where `valid` is 1 everywhere they are Wang et al.'s. Positions whose window holds no
        valid pixel get cs = ssim = 1 (and must carry no score weight).
    """
    c1, c2 = 0.01**2, 0.03**2
    v = valid.to(x.dtype).expand_as(x)
    stack = torch.cat([v, v * x, v * y, v * x * x, v * y * y, v * x * y], dim=1)
    w, sx, sy, sxx, syy, sxy = _blur(stack).chunk(6, dim=1)
    w = w.clamp(min=1e-12)
    mx, my = sx / w, sy / w
    vx = (sxx / w - mx * mx).clamp(min=0)
    vy = (syy / w - my * my).clamp(min=0)
    cov = sxy / w - mx * my
    cs = (2 * cov + c2) / (vx + vy + c2)
    lum = (2 * mx * my + c1) / (mx * mx + my * my + c1)
    return lum * cs, cs


def _pool(x: Tensor, weight: Tensor) -> tuple[Tensor, Tensor]:
    """2 x 2 downsampling: the weight-averaged image and the averaged weight."""
    w = F.avg_pool2d(weight, 2)
    return F.avg_pool2d(x * weight, 2) / w.clamp(min=1e-12), w


def masked_ms_ssim(recon: Tensor, target: Tensor, valid: Tensor, *scores: Tensor) -> list[Tensor]:
    """Per-image MS-SSIM averaged over each set of `scores` pixels (see the module docstring).

    The maps are computed once; each score set only changes the averaging weights.

    Args:
        recon, target: (N, C, H, W) normalised (model units).
        valid: (N, 1, H, W) bool, the target's pixels with a LiDAR return.
        *scores: (N, 1, H, W) bool each, the pixels whose windows are averaged (and-ed with
            `valid`).

    Returns:
        one (N,) float32 tensor in [0, 1] per score set; NaN for an image without a scored pixel.
    """
    check_ssim_size(*target.shape[-2:])
    x, y = to_unit_range(recon), to_unit_range(target)
    v = valid.to(x.dtype)
    ms = [(score & valid).to(x.dtype) for score in scores]
    scored = [m.sum(dim=(1, 2, 3)) > 0 for m in ms]
    terms: list[list[Tensor]] = [[] for _ in ms]
    last = len(SSIM_BETAS) - 1
    for scale in range(len(SSIM_BETAS)):
        ssim, cs = ssim_maps(x, y, v)
        chosen = ssim if scale == last else cs
        for m, t in zip(ms, terms, strict=True):
            weight = (m.sum(dim=(1, 2, 3)) * x.shape[1]).clamp(min=1e-12)
            t.append(((chosen * m).sum(dim=(1, 2, 3)) / weight).clamp(min=0))
        if scale < last:
            x, _ = _pool(x, v)
            y, v_next = _pool(y, v)
            ms = [F.avg_pool2d(m, 2) for m in ms]
            v = v_next
    betas = torch.tensor(SSIM_BETAS, dtype=x.dtype, device=x.device)[:, None]
    out = []
    for t, ok in zip(terms, scored, strict=True):
        value = torch.prod(torch.stack(t) ** betas, dim=0)
        out.append(torch.where(ok, value, torch.full_like(value, math.nan)).float())
    return out


def ms_ssim_masked(recon: Tensor, target: Tensor, valid: Tensor, masked: Tensor) -> Tensor:
    """`ms_ssim_masked`: MS-SSIM over the valid pixels of masked patches, (N,) float32 (NaN if none).

    Args:
        recon: (N, C, H, W) reconstruction (normalised units), e.g. `mf360.model.reconstruct`.
        target: (N, C, H, W) the normalised panorama; valid (N, 1, H, W) bool its returns.
        masked: (N, 1, H, W) bool pixels of masked patches (`mask_to_pixels`).
    """
    return masked_ms_ssim(recon, target, valid, masked)[0]


def ms_ssim_full_image(recon: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """`ms_ssim_full_image`: the same over every valid pixel (visible ones are the input's copy)."""
    return masked_ms_ssim(recon, target, valid, valid)[0]


def ms_ssim_authors(pred_masked: Tensor, target_masked: Tensor) -> Tensor:
    """`ms_ssim_authors`: torchmetrics' default MS-SSIM of masked-patch matrices, per frame.

    Args:
        pred_masked, target_masked: (N, L_masked, p*p*C) predicted and true masked patches in
            masking order (normalised units, empty pixels as they are).

    Returns:
        (N,) float32; NaN where L_masked or p*p*C is too small for 5 scales (<= 160).
    """
    from torchmetrics.functional.image import multiscale_structural_similarity_index_measure

    n, rows, cols = target_masked.shape
    if min(rows, cols) // 16 <= SSIM_KERNEL - 1:
        return torch.full((n,), math.nan)
    scores = [
        multiscale_structural_similarity_index_measure(
            target_masked[i][None, None].float(), pred_masked[i][None, None].float()
        )
        for i in range(n)
    ]
    return torch.stack(scores).float()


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
