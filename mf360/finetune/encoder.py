"""The backbones a segmentation network starts from: a MaskedFusion360's LiDAR encoder, or all of it.

Two kinds (`SegNetConfig.backbone`):

- `"encoder"`, `LidarEncoder`: the LiDAR encoder alone. It never sees the camera: in
  MaskedFusion360 the camera enters only in the decoder's fusion stage, so a fusion pre-training
  cannot put anything from the camera into these tokens.
- `"fused"`, `FusedBackbone`: the whole pre-trained network without its reconstruction outputs
  (LiDAR encoder, camera encoder, fusion, decoder blocks; `MaskedFusion360.forward_fused`), whose
  tokens carry what the fusion learnt from the camera. It needs the camera image as input (a
  LiDAR-only checkpoint gives its encoder + decoder).

About `LidarEncoder`:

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

from mf360.model.mae import MaskedFusion360, ModelConfig, encode_patch_order
from mf360.model.vit import LAYER_NORM_EPS, Block, PatchEmbed, init_weights, sincos_pos_embed_2d

# State-dict keys of a MaskedFusion360 that belong to its LiDAR encoder.
ENCODER_PREFIXES = ("patch_embed.", "cls_token", "blocks.", "norm.")
# ... and those of its reconstruction outputs, which are not features (`FusedBackbone` drops them).
OUTPUT_PREFIXES = ("decoder_pred.", "pixel_head.")


def encoder_state(model_state: dict[str, Tensor]) -> dict[str, Tensor]:
    """The LiDAR-encoder entries of a MaskedFusion360 state dict (names kept)."""
    return {k: v for k, v in model_state.items() if k.startswith(ENCODER_PREFIXES)}


class LidarEncoder(nn.Module):
    """ViT encoder over every LiDAR patch (no masking), MAE initialisation when not loaded.

    Args:
        config: the MaskedFusion360 config whose encoder this is (sizes, channels, patch, depth).
    """

    kind = "encoder"
    needs_camera = False

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = cfg = config
        self.dim = dim = cfg.encoder_dim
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

    def layer_id(self, name: str) -> int:
        """Layer of a parameter for layer-wise lr decay: patch embedding 0, block i is i + 1, the
        final norm `depth + 1` (`mf360.finetune.optim`)."""
        if name.startswith(("patch_embed.", "cls_token")):
            return 0
        if name.startswith("blocks."):
            return int(name.split(".")[1]) + 1
        return self.depth + 1

    def load_mae_state(self, model_state: dict[str, Tensor]) -> None:
        """Load the encoder part of a MaskedFusion360 state dict (every encoder key must be there)."""
        missing, unexpected = self.load_state_dict(encoder_state(model_state), strict=False)
        if missing or unexpected:
            raise ValueError(
                f"not a MaskedFusion360 encoder of this size: missing {missing}, unexpected {unexpected}"
            )

    def forward(self, lidar: Tensor, camera: Tensor | None = None) -> Tensor:
        """(N, C, H, W) normalised panorama -> (N, L, D_enc) tokens, row-major patch order.

        `camera` is accepted and not used (the LiDAR encoder never sees it)."""
        return encode_patch_order(self, lidar)


class FusedBackbone(nn.Module):
    """A MaskedFusion360 without its reconstruction outputs: every patch's fused decoder token.

    Runs `MaskedFusion360.forward_fused`: LiDAR encoder on every patch, the camera encoder and the
    fusion (when the config has a camera), the decoder blocks and norm. The reconstruction layers
    (`decoder_pred`, the pixel head) are not built, so every parameter gets a gradient (DDP needs
    that). Layers for lr decay, from the input: patch embeddings 0 (LiDAR and camera), encoder
    block i and camera block i at i + 1, the decoder embedding and the fusion after the deeper of
    the two encoders, then the decoder blocks, then the decoder norm.

    Args:
        config: the MaskedFusion360 config (a fusion or a LiDAR-only one).
    """

    kind = "fused"

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.mae = MaskedFusion360(config)
        self.mae.decoder_pred = None  # type: ignore[assignment]
        self.mae.pixel_head = None
        self.dim = config.decoder_dim
        self.grid_size = self.mae.grid_size
        self.needs_camera = self.mae.camera_encoder is not None
        self._enc_depth = max(config.encoder_depth, config.camera_depth if self.needs_camera else 0)

    @property
    def depth(self) -> int:
        """Layers between the patch embeddings and the decoder norm (lr decay)."""
        return self._enc_depth + 1 + self.config.decoder_depth

    def layer_id(self, name: str) -> int:
        """Layer of a parameter name relative to this module (see the class docstring)."""
        name = name.removeprefix("mae.")
        if name.startswith(("patch_embed.", "cls_token", "camera_encoder.patch_embed.")):
            return 0
        if name.startswith("blocks."):
            return int(name.split(".")[1]) + 1
        if name.startswith("camera_encoder.blocks."):
            return int(name.split(".")[2]) + 1
        if name.startswith("camera_encoder."):  # the camera encoder's final norm
            return self._enc_depth
        if name.startswith("norm."):  # the LiDAR encoder's final norm
            return self._enc_depth
        if name.startswith("decoder_blocks."):
            return self._enc_depth + 2 + int(name.split(".")[1])
        if name.startswith("decoder_norm."):
            return self.depth + 1
        return self._enc_depth + 1  # decoder_embed, decoder_prior_embed, mask_token, fusion

    def load_mae_state(self, model_state: dict[str, Tensor]) -> None:
        """Load a MaskedFusion360 state dict of this config (reconstruction outputs left out)."""
        state = {k: v for k, v in model_state.items() if not k.startswith(OUTPUT_PREFIXES)}
        missing, unexpected = self.mae.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"not a MaskedFusion360 of this config: missing {missing}, unexpected {unexpected}"
            )

    def forward(self, lidar: Tensor, camera: Tensor | None = None) -> Tensor:
        """(N, C, H, W) normalised panorama [+ (N, 3, Hc, Wc) camera] -> (N, L, D_dec) tokens."""
        if self.needs_camera and camera is None:
            raise ValueError("this backbone fuses a camera: give the camera image")
        return self.mae.forward_fused(lidar, camera=camera if self.needs_camera else None)


Backbone = LidarEncoder | FusedBackbone
BACKBONES = {"encoder": LidarEncoder, "fused": FusedBackbone}
