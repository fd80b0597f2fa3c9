"""The MaskedFusion360 network: LiDAR MAE with camera tokens fused by cross-attention (torch)."""

from mf360.model.fusion import ClassTokenFusion, TokenFusion
from mf360.model.mae import (
    Features,
    MAEOutput,
    MaskedFusion360,
    ModelConfig,
    mask_to_noise,
    patchify,
    reconstruct,
    unpatchify,
)
from mf360.model.presets import PRESETS, build_model, count_parameters, get_config
from mf360.model.vit import (
    Attention,
    Block,
    CrossAttention,
    CrossBlock,
    Mlp,
    PatchEmbed,
    ViT,
    sincos_pos_embed_1d,
    sincos_pos_embed_2d,
)

__all__ = [
    "PRESETS",
    "Attention",
    "Block",
    "ClassTokenFusion",
    "CrossAttention",
    "CrossBlock",
    "Features",
    "MAEOutput",
    "MaskedFusion360",
    "Mlp",
    "ModelConfig",
    "PatchEmbed",
    "TokenFusion",
    "ViT",
    "build_model",
    "count_parameters",
    "get_config",
    "mask_to_noise",
    "patchify",
    "reconstruct",
    "sincos_pos_embed_1d",
    "sincos_pos_embed_2d",
    "unpatchify",
]
