"""LiDAR-camera fusion: LiDAR decoder tokens take camera information by cross-attention.

Both forms take the decoder tokens after mask tokens were re-inserted and decoder positions
added, ``x: (N, 1 + L, D_dec)`` (token 0 is the LiDAR class token), and the camera encoder's
output ``camera: (N, L_cam, D_cam)``, and return new decoder tokens of the same shape.

- :class:`TokenFusion` (``fusion="token"``, the paper's main form): every LiDAR token is a query
  over the camera tokens, ``depth`` pre-norm cross-attention + MLP blocks with residuals.
- :class:`ClassTokenFusion` (``fusion="cls"``, the appendix's CrossViT form): only the LiDAR class
  token queries [itself + camera tokens]; the result is added back to the class token and
  reaches the patch tokens through the decoder's self-attention. O(L_cam) instead of
  O(L * L_cam).

The authors' code meant the first form but called vit-pytorch's ``CrossTransformer``, which
treats token 0 as a class token: only the first LiDAR *patch* token ever attended to the camera.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mf360.model.vit import CrossBlock


def grid_locality_bias(
    lidar_grid: tuple[int, int], camera_grid: tuple[int, int], sigma_patches: float
) -> Tensor:
    """(1 + L, L_cam) float32 logit bias -d^2 / (2 sigma^2) for pixel-aligned cameras.

    Both token grids are taken to cover the same panorama (``camera_mode="panorama"``); d is the
    distance in LiDAR patches between a LiDAR token's cell centre and a camera token's, the
    column difference wrapping around 360 degrees. Row 0 (the class token) is 0: unbiased.
    """
    (rl, cl), (rc, cc) = lidar_grid, camera_grid
    lr = (torch.arange(rl) + 0.5) / rl
    lc = (torch.arange(cl) + 0.5) / cl
    cr = (torch.arange(rc) + 0.5) / rc
    ccol = (torch.arange(cc) + 0.5) / cc
    dr = (lr[:, None] - cr[None, :]) * rl  # [rl, rc]
    dc = (lc[:, None] - ccol[None, :]).abs()
    dc = torch.minimum(dc, 1.0 - dc) * cl  # [cl, cc]
    d2 = dr[:, None, :, None] ** 2 + dc[None, :, None, :] ** 2  # [rl, cl, rc, cc]
    bias = -d2.reshape(rl * cl, rc * cc) / (2.0 * sigma_patches**2)
    return torch.cat([torch.zeros(1, rc * cc), bias], dim=0).float()


class TokenFusion(nn.Module):
    """Every LiDAR decoder token cross-attends to the camera tokens.

    Args:
        decoder_dim: LiDAR decoder token width (queries, residual stream).
        camera_dim: camera encoder token width.
        fusion_dim: width the camera tokens are projected to and the attention works in.
        depth: number of cross-attention blocks.
        num_heads: attention heads.
        mlp_dim: MLP hidden width (over ``decoder_dim`` tokens); 0 = no MLP.
        attn_dim: attention width (``num_heads`` x head width); ``None``: ``fusion_dim``.
        attn_bias: optional (1 + L, L_cam) logit bias of every cross-attention (e.g.
            :func:`grid_locality_bias`); fixed, not trained, not in the state dict.
    """

    def __init__(
        self,
        decoder_dim: int,
        camera_dim: int,
        fusion_dim: int,
        depth: int,
        num_heads: int,
        mlp_dim: int,
        attn_dim: int | None = None,
        attn_bias: Tensor | None = None,
    ):
        super().__init__()
        self.camera_proj = nn.Linear(camera_dim, fusion_dim)
        attn_dim = fusion_dim if attn_dim is None else attn_dim
        self.blocks = nn.ModuleList(
            CrossBlock(decoder_dim, fusion_dim, num_heads, mlp_dim, attn_dim=attn_dim)
            for _ in range(depth)
        )
        self.register_buffer("attn_bias", attn_bias, persistent=False)

    def forward(self, x: Tensor, camera: Tensor) -> Tensor:
        """x (N, 1 + L, D_dec), camera (N, L_cam, D_cam) -> (N, 1 + L, D_dec)."""
        context = self.camera_proj(camera)  # [N, L_cam, D_fus]
        for blk in self.blocks:
            x = blk(x, context, self.attn_bias)
        return x


class ClassTokenFusion(nn.Module):
    """The LiDAR class token queries [itself + camera tokens] (CrossViT cross-attention).

    The class token is projected to the fusion width, refined by ``depth`` cross-attention
    blocks whose keys/values are the current class token and the projected camera tokens,
    projected back and added to the original class token. Patch tokens pass unchanged.

    Args:
        decoder_dim: LiDAR decoder token width.
        camera_dim: camera encoder token width.
        fusion_dim: width of the fusion stage.
        depth: number of cross-attention blocks.
        num_heads: attention heads.
        mlp_dim: MLP hidden width (over ``fusion_dim``); 0 = no MLP, as in CrossViT.
        attn_dim: attention width (``num_heads`` x head width); ``None``: ``fusion_dim``.
    """

    def __init__(
        self,
        decoder_dim: int,
        camera_dim: int,
        fusion_dim: int,
        depth: int,
        num_heads: int,
        mlp_dim: int,
        attn_dim: int | None = None,
    ):
        super().__init__()
        self.camera_proj = nn.Linear(camera_dim, fusion_dim)
        self.cls_proj = nn.Linear(decoder_dim, fusion_dim)
        self.blocks = nn.ModuleList(
            CrossBlock(fusion_dim, fusion_dim, num_heads, mlp_dim, attn_dim) for _ in range(depth)
        )
        self.cls_revert = nn.Linear(fusion_dim, decoder_dim)

    def forward(self, x: Tensor, camera: Tensor) -> Tensor:
        """x (N, 1 + L, D_dec), camera (N, L_cam, D_cam) -> (N, 1 + L, D_dec)."""
        context = self.camera_proj(camera)  # [N, L_cam, D_fus]
        cls = self.cls_proj(x[:, :1])  # [N, 1, D_fus]
        for blk in self.blocks:
            cls = blk(cls, torch.cat([cls, context], dim=1))  # keys: [N, 1 + L_cam, D_fus]
        return torch.cat([x[:, :1] + self.cls_revert(cls), x[:, 1:]], dim=1)


FUSIONS: dict[str, type[nn.Module]] = {"token": TokenFusion, "cls": ClassTokenFusion}
