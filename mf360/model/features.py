"""Encoder features for downstream use: every LiDAR patch's token, in patch order."""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn


class Features(NamedTuple):
    """Encoder outputs of :meth:`MaskedFusion360.forward_features`.

    Attributes:
        lidar_tokens: (N, L, D_enc) float, one token per LiDAR patch in patch order (row-major
            over ``grid``, the order of :func:`patchify`), after the encoder's final norm; the
            class token is dropped.
        grid: (rows, cols) of the LiDAR patch grid, ``rows * cols == L``.
        camera_tokens: (N, L_cam, D_cam) camera ViT tokens (patch order), or ``None`` when no
            camera image was given or the model has no camera encoder.
    """

    lidar_tokens: Tensor
    grid: tuple[int, int]
    camera_tokens: Tensor | None


def encode_patch_order(encoder: nn.Module, lidar: Tensor) -> Tensor:
    """Run a LiDAR ViT encoder on every patch (no masking), tokens in patch order.

    The one implementation behind :meth:`MaskedFusion360.forward_features` and
    `mf360.finetune.encoder.LidarEncoder`: the same steps as :meth:`MaskedFusion360.forward_encoder`
    (patch embedding + sin-cos positions, class token, blocks, norm) without the shuffle.

    Args:
        encoder: a module with ``patch_embed``, ``pos_embed`` (1, 1 + L, D), ``cls_token``,
            ``blocks`` and ``norm`` (a MaskedFusion360 or a LidarEncoder).
        lidar: (N, C, H, W) normalised panorama.

    Returns:
        (N, L, D_enc) tokens, row-major patch order, class token dropped.
    """
    x = encoder.patch_embed(lidar) + encoder.pos_embed[:, 1:]  # [N, L, D]
    cls = (encoder.cls_token + encoder.pos_embed[:, :1]).expand(x.shape[0], -1, -1)
    x = torch.cat([cls, x], dim=1)  # [N, 1 + L, D]
    for blk in encoder.blocks:
        x = blk(x)
    return encoder.norm(x)[:, 1:]
