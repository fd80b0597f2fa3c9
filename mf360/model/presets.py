"""Named model sizes in one registry, and :func:`build_model`.

Every preset defaults to 64 x 1024 LiDAR panoramas and 64 x 1024 camera images with 8 x 8
patches (an 8 x 128 grid for both); override the sizes with ``build_model(name, lidar_size=...)``.
"""

from __future__ import annotations

import dataclasses

from mf360.model.mae import MaskedFusion360, ModelConfig

PRESETS: dict[str, ModelConfig] = {
    # Trains in minutes on 2 CPU cores at the full 64 x 1024 input. Attention over ~1024 tokens
    # dominates at this width, and CPU kernels are far faster per FLOP with 32-channel heads than
    # with 16, hence 2 heads.
    "tiny": ModelConfig(
        encoder_dim=64,
        encoder_depth=2,
        encoder_heads=2,
        camera_dim=64,
        camera_depth=2,
        camera_heads=2,
        fusion_dim=64,
        fusion_depth=1,
        fusion_heads=2,
        decoder_dim=64,
        decoder_depth=2,
        decoder_heads=2,
    ),
    "small": ModelConfig(
        encoder_dim=256,
        encoder_depth=4,
        encoder_heads=4,
        camera_dim=256,
        camera_depth=4,
        camera_heads=4,
        fusion_dim=256,
        fusion_depth=1,
        fusion_heads=4,
        decoder_dim=256,
        decoder_depth=4,
        decoder_heads=4,
    ),
    "base": ModelConfig(
        encoder_dim=768,
        encoder_depth=8,
        encoder_heads=12,
        camera_dim=768,
        camera_depth=8,
        camera_heads=12,
        fusion_dim=512,
        fusion_depth=2,
        fusion_heads=8,
        decoder_dim=512,
        decoder_depth=8,
        decoder_heads=16,
    ),
    # MaskedFusion360 as in the paper (ICLR 2023 Tiny Papers) and KIT-MRT/masked-fusion-360's
    # code (vit-pytorch 1.5.3): 2048-wide encoders with MLP width 2048 and attention 8 heads x 64,
    # a 1024-wide decoder with MLP 4096 and 8 heads x 64, and the appendix's class-token fusion
    # with 8 cross-attention heads x 128 and no MLP (CrossViT). Depths 8 / 8 / 2 / 8, mask ratio
    # 0.5 (the authors' training script). Parameter count derived in docs/model.md.
    "paper": ModelConfig(
        encoder_dim=2048,
        encoder_depth=8,
        encoder_heads=8,
        encoder_head_dim=64,
        encoder_mlp_dim=2048,
        camera_dim=2048,
        camera_depth=8,
        camera_heads=8,
        camera_head_dim=64,
        camera_mlp_dim=2048,
        fusion="cls",
        fusion_dim=1024,
        fusion_depth=2,
        fusion_heads=8,
        fusion_head_dim=128,
        fusion_mlp_dim=0,
        decoder_dim=1024,
        decoder_depth=8,
        decoder_heads=8,
        decoder_head_dim=64,
        decoder_mlp_dim=4096,
    ),
    # The paper's widths and depths with full-width attention, MLP ratio 4 everywhere and token
    # fusion (what mf360 called "paper" before; about 3x the authors' parameter count).
    "large": ModelConfig(
        encoder_dim=2048,
        encoder_depth=8,
        encoder_heads=8,
        camera_dim=2048,
        camera_depth=8,
        camera_heads=8,
        fusion_dim=1024,
        fusion_depth=2,
        fusion_heads=8,
        decoder_dim=1024,
        decoder_depth=8,
        decoder_heads=8,
    ),
}


def get_config(preset_or_config: str | ModelConfig, **overrides: object) -> ModelConfig:
    """A preset's (or the given) config with ``overrides`` applied (validated)."""
    if isinstance(preset_or_config, ModelConfig):
        config = preset_or_config
    elif preset_or_config in PRESETS:
        config = PRESETS[preset_or_config]
    else:
        raise ValueError(f"unknown model preset {preset_or_config!r}; known: {sorted(PRESETS)}")
    fields = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = set(overrides) - fields
    if unknown:
        raise ValueError(f"unknown ModelConfig fields {sorted(unknown)}")
    return dataclasses.replace(config, **overrides)


def build_model(preset_or_config: str | ModelConfig, **overrides: object) -> MaskedFusion360:
    """Build a freshly initialised model.

    Args:
        preset_or_config: a key of :data:`PRESETS` or a :class:`ModelConfig`.
        **overrides: :class:`ModelConfig` fields to change, e.g. ``fusion="cls"``,
            ``lidar_size=(32, 512)``.
    """
    return MaskedFusion360(get_config(preset_or_config, **overrides))


def count_parameters(preset_or_config: str | ModelConfig, **overrides: object) -> int:
    """Number of trainable parameters, counted on the meta device (no memory allocated)."""
    import torch

    with torch.device("meta"):
        model = build_model(preset_or_config, **overrides)
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
