"""The LiDAR encoder of a MaskedFusion360, without masking, tokens in patch order.

`MaskedFusion360.forward_encoder` returns the visible tokens in shuffled order (argsort of the
mask noise), even at mask ratio 0. Segmentation needs every patch at its place on the grid, so
`LidarEncoder` runs the same steps (patch embedding + sin-cos positions, class token, blocks,
norm) on all patches and returns them in `patchify` order, through `mf360.model.mae.encode_patch_order`,
the implementation `MaskedFusion360.forward_features` uses too. Its parameter names are the MAE's
(`patch_embed.*`, `cls_token`, `blocks.*`, `norm.*`), so the encoder part of any MaskedFusion360
state dict (fusion or LiDAR-only) loads into it unchanged; the camera encoder, the fusion stage and
the decoder are not built.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from mf360.model.mae import ModelConfig, encode_patch_order
from mf360.model.vit import LAYER_NORM_EPS, Block, PatchEmbed, init_weights, sincos_pos_embed_2d

# State-dict keys of a MaskedFusion360 that belong to its LiDAR encoder.
ENCODER_PREFIXES = ("patch_embed.", "cls_token", "blocks.", "norm.")


def encoder_state(model_state: dict[str, Tensor]) -> dict[str, Tensor]:
    """The LiDAR-encoder entries of a MaskedFusion360 state dict (names kept)."""
    return {k: v for k, v in model_state.items() if k.startswith(ENCODER_PREFIXES)}


class LidarEncoder(nn.Module):
    """ViT encoder over every LiDAR patch (no masking), MAE initialisation when not loaded.

    Args:
        config: the MaskedFusion360 config whose encoder this is (sizes, channels, patch, depth).
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = cfg = config
        dim = cfg.encoder_dim
        self.patch_embed = PatchEmbed(cfg.lidar_size, cfg.patch_size, cfg.lidar_channels, dim)
        self.grid_size = self.patch_embed.grid_size
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        grid = sincos_pos_embed_2d(dim, self.grid_size)
        pos = torch.cat([torch.zeros_like(grid[:1]), grid], dim=0)[None]  # [1, 1 + L, D]
        self.register_buffer("pos_embed", pos, persistent=False)
        self.blocks = nn.ModuleList(
            Block(dim, cfg.encoder_heads, cfg.mlp_dim("encoder"), cfg.encoder_head_dim)
            for _ in range(cfg.encoder_depth)
        )
        self.norm = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.apply(init_weights)
        nn.init.normal_(self.cls_token, std=0.02)

    @property
    def depth(self) -> int:
        return len(self.blocks)

    def load_mae_state(self, model_state: dict[str, Tensor]) -> None:
        """Load the encoder part of a MaskedFusion360 state dict (every encoder key must be there)."""
        missing, unexpected = self.load_state_dict(encoder_state(model_state), strict=False)
        if missing or unexpected:
            raise ValueError(
                f"not a MaskedFusion360 encoder of this size: missing {missing}, unexpected {unexpected}"
            )

    def forward(self, lidar: Tensor) -> Tensor:
        """(N, C, H, W) normalised panorama -> (N, L, D_enc) tokens, row-major patch order."""
        return encode_patch_order(self, lidar)
