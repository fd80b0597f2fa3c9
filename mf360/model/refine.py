"""Options of the decoder's output: a prior from the visible pixels, a pixel-level head, the loss.

None of these is part of the published model (the ``paper`` preset keeps them off); they are
levers measured by ``tools/ablate.py`` (docs/benchmarks.md).

- ``decoder_base="interp"``: the decoder predicts a *correction* of the row interpolation
  between the visible valid pixels (`mf360.train.baselines.interp_baseline`, the strongest
  no-model baseline). The interpolated patch is also embedded into every decoder token, so a
  mask token knows what the interpolation proposes at its place, and the prediction head starts
  at zero: an untrained model scores exactly as the baseline, and training only has to learn
  where the interpolation is wrong (depth edges inside a masked patch, which a pixel-aligned
  camera can show).
- :class:`PixelHead` (``pixel_head_depth > 0``): a few 3 x 3 convolutions at full resolution over
  the reconstruction, the interpolation, the masked / source pixel maps and, for a fusion model
  whose camera image has the panorama's size (``camera_mode="panorama"``), the camera pixels;
  it adds a per-pixel correction, so details finer than a patch token can be fixed. Columns wrap
  around (360 degrees), rows are zero-padded.
- :func:`reconstruction_loss`: MSE (the paper's), L1 or Huber over the valid pixels of masked
  patches, in normalised units. Normalisation is affine per channel, so L1 on the range channel is
  the range error in metres divided by the training split's range std.
"""

from __future__ import annotations

import itertools
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

DecoderBase = Literal["none", "interp"]
LossKind = Literal["mse", "l1", "huber"]
HUBER_DELTA = 0.1  # normalised units: about 1 m of range for a 10 m range std


def masked_pixels(mask: Tensor, grid: tuple[int, int], patch_size: int) -> Tensor:
    """(N, L) patch mask, 1 = masked -> (N, 1, H, W) bool pixel mask."""
    rows, cols = grid
    m = mask.reshape(mask.shape[0], 1, rows, cols).to(torch.bool)
    return m.repeat_interleave(patch_size, dim=2).repeat_interleave(patch_size, dim=3)


def interp_prior(lidar: Tensor, masked: Tensor, valid: Tensor | None) -> Tensor:
    """(N, C, H, W) the row interpolation between visible valid pixels (no gradient).

    Args:
        lidar: (N, C, H, W) normalised panorama (the model input).
        masked: (N, 1, H, W) bool, pixels of masked patches.
        valid: (N, 1, H, W) bool, pixels with a LiDAR return; None = all.
    """
    from mf360.train.baselines import interp_baseline

    if valid is None:
        valid = torch.ones_like(masked)
    with torch.no_grad():
        return interp_baseline(lidar.detach(), masked, valid).to(lidar.dtype)


def _pad_wrap(x: Tensor) -> Tensor:
    """Pad by one pixel: columns wrap around the panorama, rows with zeros."""
    return F.pad(F.pad(x, (1, 1, 0, 0), mode="circular"), (0, 0, 1, 1))


class PixelHead(nn.Module):
    """Per-pixel correction of a reconstruction by 3 x 3 convolutions (GELU between them).

    Args:
        in_chans: input channels (reconstruction + prior + 2 pixel maps [+ camera]).
        out_chans: panorama channels C.
        width: hidden channels.
        depth: number of convolutions (>= 1); the last is zero-initialised (`reset_last`), so
            the head starts by adding nothing to its input reconstruction.
    """

    def __init__(self, in_chans: int, out_chans: int, width: int, depth: int):
        super().__init__()
        dims = [in_chans] + [width] * (depth - 1) + [out_chans]
        self.convs = nn.ModuleList(nn.Conv2d(a, b, 3) for a, b in itertools.pairwise(dims))
        self.reset_last()

    def reset_last(self) -> None:
        """Zero the last convolution: the head adds nothing until it is trained."""
        nn.init.zeros_(self.convs[-1].weight)
        nn.init.zeros_(self.convs[-1].bias)

    def forward(self, x: Tensor) -> Tensor:
        """(N, in_chans, H, W) -> (N, out_chans, H, W) correction."""
        for k, conv in enumerate(self.convs):
            x = conv(_pad_wrap(x))
            if k < len(self.convs) - 1:
                x = F.gelu(x)
        return x


def reconstruction_loss(pred: Tensor, target: Tensor, weight: Tensor, kind: LossKind) -> Tensor:
    """Mean of the per-element loss over ``weight`` (1 = scored), as float32.

    Args:
        pred, target, weight: the same shape; weight 0/1.
        kind: "mse" (squared error), "l1" (absolute error) or "huber" (quadratic below
            :data:`HUBER_DELTA`, linear above, scaled to match L1 there).
    """
    diff = pred.float() - target
    if kind == "mse":
        err = diff**2
    elif kind == "l1":
        err = diff.abs()
    elif kind == "huber":
        err = F.huber_loss(pred.float(), target, reduction="none", delta=HUBER_DELTA) / HUBER_DELTA
    else:
        raise ValueError(f"unknown loss {kind!r}; known: mse, l1, huber")
    return (err * weight).sum() / weight.sum().clamp(min=1.0)
