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
- :class:`PixelHead` (``pixel_head_depth > 0``): small convolutions at full resolution over the
  reconstruction, the interpolation, its left / right source values and distances, the masked /
  source pixel maps and, for a fusion model whose camera image has the panorama's size
  (``camera_mode="panorama"``), the camera's guidance (`guidance_maps`: does the pixel look like
  its left or its right source?). Per pixel it adds a residual and re-weights the blend of the
  two sources, so a depth edge inside a masked gap can become a step instead of a ramp.
- :func:`reconstruction_loss`: MSE (the paper's), L1 or Huber over the valid pixels of masked
  patches, in normalised units. Normalisation is affine per channel, so L1 on the range channel is
  the range error in metres divided by the training split's range std.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mf360.model.rows import row_neighbours as sources

DecoderBase = Literal["none", "interp"]
LossKind = Literal["mse", "l1", "huber"]
HUBER_DELTA = 0.1  # normalised units: about 1 m of range for a 10 m range std


def masked_pixels(mask: Tensor, grid: tuple[int, int], patch_size: int) -> Tensor:
    """(N, L) patch mask, 1 = masked -> (N, 1, H, W) bool pixel mask."""
    rows, cols = grid
    m = mask.reshape(mask.shape[0], 1, rows, cols).to(torch.bool)
    return m.repeat_interleave(patch_size, dim=2).repeat_interleave(patch_size, dim=3)


def _pad_wrap(x: Tensor, cols: int = 1) -> Tensor:
    """Pad by one row (zeros) and `cols` columns (wrapping around the panorama)."""
    return F.pad(F.pad(x, (cols, cols, 0, 0), mode="circular"), (0, 0, 1, 1))


@dataclass(frozen=True)
class Neighbours:
    """What the row interpolation blends, per pixel (`mf360.model.rows.row_neighbours`).

    Attributes:
        left, right: (N, 1, H, W) long columns of the nearest visible valid pixel of the row.
        value_left, value_right: (N, C, H, W) the panorama there.
        weight_left: (N, 1, H, W) the interpolation's weight of the left value, in (0, 1).
        dist_left, dist_right: (N, 1, H, W) float circular distances in pixels.
        has: (N, 1, H, 1) bool, the row has a visible valid pixel.
    """

    left: Tensor
    right: Tensor
    value_left: Tensor
    value_right: Tensor
    weight_left: Tensor
    dist_left: Tensor
    dist_right: Tensor
    has: Tensor

    def interpolation(self, lidar: Tensor, masked: Tensor) -> Tensor:
        """(N, C, H, W) `mf360.train.baselines.interp_baseline` from these sources: the blend in
        masked pixels (the left value where both sources are one pixel, 0 in rows without a
        source), the input elsewhere."""
        w = self.weight_exact
        filled = self.value_left * w + self.value_right * (1.0 - w)
        filled = torch.where(self.left == self.right, self.value_left, filled) * self.has
        return torch.where(masked, filled.to(lidar.dtype), lidar)

    @property
    def weight_exact(self) -> Tensor:
        return self.dist_right / (self.dist_left + self.dist_right).clamp(min=1.0)


def row_neighbours(lidar: Tensor, masked: Tensor, valid: Tensor) -> Neighbours:
    """The left / right sources of every pixel and the interpolation's weights (no gradient)."""
    with torch.no_grad():
        left, right, vl, vr, dl, dr, has = sources(lidar.detach(), masked, valid)
        dl, dr = dl.to(vl.dtype), dr.to(vl.dtype)
        weight = (dr / (dl + dr).clamp(min=1.0)).clamp(1e-3, 1.0 - 1e-3)
        return Neighbours(left, right, vl, vr, weight, dl, dr, has)


def guidance_maps(camera: Tensor, nb: Neighbours) -> Tensor:
    """(N, 11, H, W) camera guidance of a pixel-aligned camera image (N, 3, H, W): the pixel's
    colour, the colour differences to the left and right source pixels, and their L1 norms
    (which side of a colour edge the pixel is on)."""
    cols = camera.shape[1]
    at_left = torch.gather(camera, -1, nb.left.expand(-1, cols, -1, -1)) - camera
    at_right = torch.gather(camera, -1, nb.right.expand(-1, cols, -1, -1)) - camera
    norms = [at_left.abs().sum(1, keepdim=True), at_right.abs().sum(1, keepdim=True)]
    return torch.cat([camera, at_left, at_right, *norms], dim=1)


GUIDANCE_CHANNELS = 11


class PixelHead(nn.Module):
    """Per-pixel correction of a reconstruction, guided by the row interpolation's sources.

    One 3 x `kernel` convolution (columns wrap around), then 1 x 1 convolutions (GELU between them),
    giving per pixel a residual (C channels) and a logit that moves the blend between the left
    and the right source value away from the interpolation's weight: with a camera, a pixel that
    looks like its left source can take the left value (a depth edge), where interpolation draws
    a ramp.

    Args:
        in_chans: input channels (see `MaskedFusion360.forward_pixel_head`).
        out_chans: panorama channels C.
        width: hidden channels.
        kernel: width of the first convolution (odd).
        depth: number of convolutions (>= 1); the last is zero-initialised (`reset_last`), so
            the head starts by adding nothing to its input reconstruction.
    """

    def __init__(self, in_chans: int, out_chans: int, width: int, depth: int, kernel: int = 3):
        super().__init__()
        dims = [in_chans] + [width] * (depth - 1) + [out_chans + 1]
        self.pad_cols = kernel // 2
        self.convs = nn.ModuleList(
            nn.Conv2d(a, b, (3, kernel) if k == 0 else 1)
            for k, (a, b) in enumerate(itertools.pairwise(dims))
        )
        self.reset_last()

    def reset_last(self) -> None:
        """Zero the last convolution: the head adds nothing until it is trained."""
        nn.init.zeros_(self.convs[-1].weight)
        nn.init.zeros_(self.convs[-1].bias)

    def forward(self, recon: Tensor, maps: Tensor, nb: Neighbours) -> Tensor:
        """recon (N, C, H, W), maps (N, in_chans, H, W) -> the corrected (N, C, H, W)."""
        x = maps
        for k, conv in enumerate(self.convs):
            x = conv(_pad_wrap(x, self.pad_cols) if k == 0 else x)
            if k < len(self.convs) - 1:
                x = F.gelu(x)
        residual, logit = x[:, :-1], x[:, -1:]
        w = nb.weight_left
        blend = torch.sigmoid(torch.logit(w) + logit) - w  # 0 at init: the decoder's output
        return recon + residual + blend * (nb.value_left - nb.value_right)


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
