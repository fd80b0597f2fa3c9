"""No-model baselines for masked LiDAR panoramas: fill masked pixels from the same row.

Both see exactly what the model sees: the pixels of visible patches that have a LiDAR return
(the "sources"). Columns wrap around (a 360-degree panorama). Visible patches keep the input, as
`mf360.model.reconstruct` does, so a baseline is scored exactly like a model.

- `copy_baseline`: each masked pixel takes the values (all channels) of the nearest source pixel
  of its row by circular column distance; a tie takes the one on the left (lower column,
  wrapping).
- `interp_baseline`: linear interpolation, per channel, between the nearest source pixel on the
  left and the nearest on the right of the same row, weighted by circular column distance; a row
  with a single source copies it.

A row without any source is set to 0, the training mean in normalised units.
"""

from __future__ import annotations

import torch
from torch import Tensor

from mf360.model.rows import nearest_sources


def copy_baseline(lidar: Tensor, masked: Tensor, valid: Tensor) -> Tensor:
    """Masked pixels copy the nearest visible valid pixel of their row.

    Args:
        lidar: (N, C, H, W) normalised panorama (the input).
        masked: (N, 1, H, W) bool, pixels of masked patches.
        valid: (N, 1, H, W) bool, pixels with a LiDAR return.

    Returns:
        (N, C, H, W) float32: the input in visible patches, the copies in masked ones.
    """
    x = lidar.float()
    left, right, dl, dr, has = nearest_sources(valid & ~masked)
    col = torch.where(dl <= dr, left, right).expand_as(x)
    filled = torch.gather(x, -1, col) * has
    return torch.where(masked, filled, x)


def interp_baseline(lidar: Tensor, masked: Tensor, valid: Tensor) -> Tensor:
    """Masked pixels interpolate linearly between the nearest visible valid pixels of their row.

    Args and returns as :func:`copy_baseline`.
    """
    x = lidar.float()
    left, right, dl, dr, has = nearest_sources(valid & ~masked)
    vl = torch.gather(x, -1, left.expand_as(x))
    vr = torch.gather(x, -1, right.expand_as(x))
    total = (dl + dr).clamp(min=1).to(x.dtype)
    filled = (vl * dr.to(x.dtype) + vr * dl.to(x.dtype)) / total
    filled = torch.where(left == right, vl, filled) * has  # one source in the row: copy it
    return torch.where(masked, filled, x)


BASELINES = {"copy_baseline": copy_baseline, "interp_baseline": interp_baseline}
