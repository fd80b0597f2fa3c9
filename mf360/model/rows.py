"""The nearest visible valid pixel left and right of every panorama pixel in its row.

What the no-model baselines (`mf360.train.baselines`) fill from, and what the model's decoder
options (`mf360.model.refine`) start from. Columns wrap around (a 360-degree panorama).
"""

from __future__ import annotations

import torch
from torch import Tensor


def nearest_sources(source: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Nearest source columns to the left and right of every pixel, with wrap-around.

    Args:
        source: (N, 1, H, W) bool.

    Returns:
        left, right: (N, 1, H, W) long source columns (mod W); dist_left, dist_right: (N, 1, H, W)
        long circular distances (0 at a source); has: (N, 1, H, 1) bool, the row has a source.
    """
    width = source.shape[-1]
    tiled = source.repeat(1, 1, 1, 3)  # [N, 1, H, 3W]: any row with a source has one within W
    idx = torch.arange(3 * width, device=source.device).expand_as(tiled)
    last = torch.where(tiled, idx, torch.full_like(idx, -1)).cummax(dim=-1).values
    big = 4 * width
    first = (
        torch.where(tiled, idx, torch.full_like(idx, big)).flip(-1).cummin(dim=-1).values.flip(-1)
    )
    cols = torch.arange(width, device=source.device) + width  # the middle copy
    left, right = last[..., cols], first[..., cols]
    has = source.any(dim=-1, keepdim=True)
    return left % width, right % width, cols - left, right - cols, has


def row_neighbours(
    lidar: Tensor, masked: Tensor, valid: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The nearest visible valid pixel left and right of every pixel in its row (wrap-around).

    What `interp_baseline` blends; `mf360.model.refine` gives them to a pixel head.

    Args:
        lidar: (N, C, H, W); masked, valid: (N, 1, H, W) bool.

    Returns:
        left, right: (N, 1, H, W) long source columns; value_left, value_right: (N, C, H, W)
        float32 values there; dist_left, dist_right: (N, 1, H, W) long circular distances
        (meaningless in rows without a source); has: (N, 1, H, 1) bool, the row has a source.
    """
    x = lidar.float()
    left, right, dl, dr, has = nearest_sources(valid & ~masked)
    vl = torch.gather(x, -1, left.expand_as(x))
    vr = torch.gather(x, -1, right.expand_as(x))
    return left, right, vl, vr, dl, dr, has
