"""Patches of a panorama: patchify / unpatchify, random masking and the mask as noise,
per-patch statistics, the model output and the reconstruction pasted from it."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor


class MAEOutput(NamedTuple):
    """Result of :meth:`MaskedFusion360.forward`.

    Attributes:
        loss: () float32, MSE over valid pixels of masked patches.
        pred: (N, L, p*p*C) predicted patches (all of them; only masked ones are trained), in
            patchify order; in normalised-target units when ``norm_pix_loss``.
        mask: (N, L) float32, 1 = masked (predicted), 0 = visible to the encoder.
        noise: (N, L) float32, the noise that chose the mask; pass it again for the same mask.
    """

    loss: Tensor
    pred: Tensor
    mask: Tensor
    noise: Tensor


def patchify(imgs: Tensor, patch_size: int) -> Tensor:
    """(N, C, H, W) -> (N, L, p*p*C), L = (H/p) * (W/p) row-major, channel fastest in a patch."""
    n, c, height, width = imgs.shape
    p = patch_size
    if height % p or width % p:
        raise ValueError(f"image {height} x {width} is not a multiple of the patch size {p}")
    rows, cols = height // p, width // p
    x = imgs.reshape(n, c, rows, p, cols, p)
    x = torch.einsum("nchpwq->nhwpqc", x)
    return x.reshape(n, rows * cols, p * p * c)  # [N, L, p*p*C]


def unpatchify(x: Tensor, patch_size: int, grid_size: tuple[int, int]) -> Tensor:
    """(N, L, p*p*C) -> (N, C, rows*p, cols*p) for a (rows, cols) grid; inverse of :func:`patchify`."""
    n, length, width = x.shape
    p = patch_size
    rows, cols = grid_size
    if length != rows * cols or width % (p * p):
        raise ValueError(
            f"{tuple(x.shape)} does not fit a {rows} x {cols} grid of {p} x {p} patches"
        )
    c = width // (p * p)
    x = x.reshape(n, rows, cols, p, p, c)
    x = torch.einsum("nhwpqc->nchpwq", x)
    return x.reshape(n, c, rows * p, cols * p)  # [N, C, H, W]


def mask_to_noise(mask: Tensor) -> tuple[Tensor, float]:
    """Noise and mask ratio for which :meth:`MaskedFusion360.random_masking` gives ``mask``.

    Args:
        mask: (N, L) bool or 0/1, 1 = masked; every row must mask the same number of patches.

    Returns:
        noise (N, L) float32 (0 for visible, 1 for masked: a stable sort keeps visible ones first),
        mask_ratio = masked / L.
    """
    if mask.ndim != 2:
        raise ValueError(f"mask must be (N, L), got {tuple(mask.shape)}")
    mask = mask.to(torch.bool)
    counts = mask.sum(dim=1)
    if bool((counts != counts[0]).any()):
        raise ValueError(
            f"every sample must mask the same number of patches, got {counts.tolist()}"
        )
    return mask.to(torch.float32), float(counts[0]) / mask.shape[1]


def patch_stats(target: Tensor, weight: Tensor, channels: int) -> tuple[Tensor, Tensor]:
    """Mean and sqrt(var + 1e-6) of each patch and channel over its valid pixels (norm_pix_loss).

    Args:
        target: (N, L, p*p*C) patchified panorama; weight: the same shape, 1 where valid.

    Returns:
        (mean, std), each (N, L, 1, C) float; the unbiased variance, as MAE's norm_pix_loss.
    """
    t = target.float().reshape(*target.shape[:2], -1, channels)  # [N, L, p*p, C]
    w = weight.reshape(t.shape)
    count = w.sum(dim=2, keepdim=True)
    mean = (t * w).sum(dim=2, keepdim=True) / count.clamp(min=1.0)
    var = ((t - mean) ** 2 * w).sum(dim=2, keepdim=True) / (count - 1).clamp(min=1.0)
    return mean, (var + 1e-6).sqrt()


def reconstruct(output: MAEOutput, lidar: Tensor) -> Tensor:
    """The reconstructed panorama: predictions in masked patches, the input in visible ones.

    This is the image to score (MS-SSIM) against ``lidar``. Only meaningful when the model was
    trained without ``norm_pix_loss`` (otherwise ``pred`` is in per-patch normalised units).

    Args:
        output: a model output for ``lidar``.
        lidar: (N, C, H, W) the normalised panorama that was fed to the model.

    Returns:
        (N, C, H, W) in ``lidar``'s dtype.
    """
    _, c, height, width = lidar.shape
    patch_area, rem = divmod(output.pred.shape[-1], c)
    p = math.isqrt(patch_area)
    if rem or p * p != patch_area or height % p or width % p:
        raise ValueError(
            f"prediction {tuple(output.pred.shape)} does not fit a panorama {tuple(lidar.shape)}"
        )
    target = patchify(lidar, p)
    mask = output.mask.to(lidar.dtype)[..., None]  # [N, L, 1]
    pasted = output.pred.to(lidar.dtype) * mask + target * (1 - mask)
    return unpatchify(pasted, p, (height // p, width // p))


def random_masking(
    x: Tensor,
    mask_ratio: float,
    noise: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-sample random masking by argsort of noise (MAE); see
    :meth:`mf360.model.MaskedFusion360.random_masking` for the arguments and results."""
    n, length, dim = x.shape
    len_keep = round(length * (1.0 - mask_ratio))
    if noise is None:
        device = x.device if generator is None else generator.device
        noise = torch.rand(n, length, generator=generator, device=device)
        noise = noise.to(x.device)
    elif tuple(noise.shape) != (n, length):
        raise ValueError(f"noise must be ({n}, {length}), got {tuple(noise.shape)}")
    noise = noise.to(device=x.device, dtype=torch.float32)

    ids_shuffle = torch.argsort(noise, dim=1, stable=True)  # ascend: small is kept
    ids_restore = torch.argsort(ids_shuffle, dim=1)
    ids_keep = ids_shuffle[:, :len_keep]
    x_visible = torch.gather(x, 1, ids_keep[..., None].expand(-1, -1, dim))  # [N, L_vis, D]

    mask = torch.ones(n, length, device=x.device)
    mask[:, :len_keep] = 0
    mask = torch.gather(mask, 1, ids_restore)  # [N, L], in patch order
    return x_visible, mask, ids_restore, noise
