"""Segmentation heads over the encoder's patch tokens, and the network that joins them.

Two heads (docs/finetune.md):

- `"linear"`: one linear layer per patch token to p x p x K logits, unpatchified (the linear
  probe of MAE-style evaluations; every pixel of a patch is a linear function of its token).
  (D + 1) * p^2 * K parameters (83,200 for D = 64, p = 8, K = 20).
- `"conv"` (default): a light upsampling decoder. The token grid (D, H/p, W/p) goes through a 1x1
  conv to `width` channels, then log2(p) stages of [x2 bilinear upsampling, 3x3 conv, GELU],
  halving the channels each stage (not below 16); at full resolution a 3x3 conv stem over the
  input panorama and its validity mask (16 channels) is concatenated, so class borders can follow
  pixels, not 8 x 8 blocks; a 3x3 conv and a 1x1 conv give K logits. Convolutions and upsampling
  wrap around in azimuth (the panorama's columns are a circle); rows are padded with zeros.
  `parameter_count` gives its size: 35,124 for the tiny preset's encoder (D = 64, p = 8, C = 3,
  K = 20, width 64), 47,412 for the small one (D = 256).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mf360.finetune.encoder import BACKBONES, Backbone
from mf360.model.mae import ModelConfig, unpatchify

HeadKind = Literal["linear", "conv"]
BackboneKind = Literal["encoder", "fused"]
_STEM_CHANNELS = 16


@dataclass(frozen=True)
class SegNetConfig:
    """A segmentation network: the MAE's config, which part of it is the backbone, and the head.

    Attributes:
        encoder: the MaskedFusion360 config the backbone comes from (with the "encoder" backbone
            only its LiDAR-encoder fields matter).
        num_classes: K logits, class 0 = ignore included (20 for SemanticKITTI).
        head: "linear" or "conv".
        head_width: channels of the conv head's first stage.
        backbone: "encoder" (the LiDAR encoder, `LidarEncoder`) or "fused" (the whole MAE up to
            the decoder norm, camera included, `FusedBackbone`).
    """

    encoder: ModelConfig
    num_classes: int
    head: HeadKind = "conv"
    head_width: int = 64
    backbone: BackboneKind = "encoder"

    def __post_init__(self) -> None:
        if isinstance(self.encoder, dict):
            object.__setattr__(self, "encoder", ModelConfig.from_dict(self.encoder))
        if self.num_classes < 2:
            raise ValueError(f"num_classes={self.num_classes} must be >= 2 (ignore + one class)")
        if self.head not in ("linear", "conv"):
            raise ValueError(f"head={self.head!r} is not one of 'linear', 'conv'")
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone={self.backbone!r} is not one of {', '.join(BACKBONES)}")
        p = self.encoder.patch_size
        if self.head == "conv" and (p & (p - 1) or self.head_width < 1):
            raise ValueError(f"the conv head needs a power-of-two patch size, got {p}")

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["encoder"] = self.encoder.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SegNetConfig:
        return cls(**{**data, "encoder": ModelConfig.from_dict(data["encoder"])})


class _WrapConv(nn.Module):
    """3x3 convolution, circular padding across columns (azimuth), zeros across rows."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size=3, padding=0)

    def forward(self, x: Tensor) -> Tensor:
        x = F.pad(x, (1, 1, 0, 0), mode="circular")
        return self.conv(F.pad(x, (0, 0, 1, 1)))


def _upsample_wrapped(x: Tensor) -> Tensor:
    """x2 bilinear upsampling whose columns wrap around (a column of each side borrowed, then cut)."""
    x = F.interpolate(F.pad(x, (1, 1, 0, 0), mode="circular"), scale_factor=2.0, mode="bilinear")
    return x[..., 2:-2]


class LinearHead(nn.Module):
    """Per-token linear map to the logits of its p x p pixels."""

    def __init__(self, dim: int, patch_size: int, num_classes: int, grid_size: tuple[int, int]):
        super().__init__()
        self.patch_size, self.grid_size = patch_size, grid_size
        self.proj = nn.Linear(dim, patch_size * patch_size * num_classes)

    def forward(self, tokens: Tensor, lidar: Tensor, valid: Tensor) -> Tensor:
        """tokens (N, L, D) -> (N, K, H, W) logits (`lidar`, `valid` unused)."""
        return unpatchify(self.proj(tokens), self.patch_size, self.grid_size)


class ConvHead(nn.Module):
    """Light upsampling decoder with a full-resolution stem skip (see the module docstring)."""

    def __init__(
        self,
        dim: int,
        patch_size: int,
        in_channels: int,
        num_classes: int,
        grid_size: tuple[int, int],
        width: int = 64,
    ):
        super().__init__()
        self.grid_size = grid_size
        self.reduce = nn.Conv2d(dim, width, kernel_size=1)
        stages, channels = [], width
        for _ in range(int(math.log2(patch_size))):
            out = max(channels // 2, _STEM_CHANNELS)
            stages.append(_WrapConv(channels, out))
            channels = out
        self.stages = nn.ModuleList(stages)
        self.stem = _WrapConv(in_channels + 1, _STEM_CHANNELS)
        self.fuse = _WrapConv(channels + _STEM_CHANNELS, _STEM_CHANNELS)
        self.classify = nn.Conv2d(_STEM_CHANNELS, num_classes, kernel_size=1)

    def forward(self, tokens: Tensor, lidar: Tensor, valid: Tensor) -> Tensor:
        """tokens (N, L, D), lidar (N, C, H, W), valid (N, 1, H, W) -> (N, K, H, W) logits."""
        n, _, dim = tokens.shape
        x = tokens.transpose(1, 2).reshape(n, dim, *self.grid_size)  # [N, D, H/p, W/p]
        x = self.reduce(x)
        for stage in self.stages:
            x = F.gelu(stage(_upsample_wrapped(x)))
        skip = F.gelu(self.stem(torch.cat([lidar, valid.to(lidar.dtype)], dim=1)))
        x = F.gelu(self.fuse(torch.cat([x, skip], dim=1)))  # [N, 16, H, W]
        return self.classify(x)


class SegmentationNet(nn.Module):
    """A MaskedFusion360 backbone + a segmentation head: panorama [+ camera] -> per-pixel logits.

    Args:
        config: encoder and head sizes.
    """

    def __init__(self, config: SegNetConfig):
        super().__init__()
        self.config = config
        enc = config.encoder
        self.encoder: Backbone = BACKBONES[config.backbone](enc)
        grid = self.encoder.grid_size
        if config.head == "linear":
            self.head: nn.Module = LinearHead(
                self.encoder.dim, enc.patch_size, config.num_classes, grid
            )
        else:
            self.head = ConvHead(
                self.encoder.dim,
                enc.patch_size,
                enc.lidar_channels,
                config.num_classes,
                grid,
                config.head_width,
            )
        self.encoder_frozen = False

    def freeze_encoder(self) -> None:
        """Train the head only: encoder weights get no gradients and are never updated."""
        self.encoder.requires_grad_(False)
        self.encoder_frozen = True

    @property
    def needs_camera(self) -> bool:
        """Whether `forward` needs the camera image (a fused backbone of a fusion model)."""
        return self.encoder.needs_camera

    def forward(
        self, lidar: Tensor, valid: Tensor | None = None, camera: Tensor | None = None
    ) -> Tensor:
        """(N, C, H, W) normalised panorama, (N, H, W) or (N, 1, H, W) bool, and with a camera
        backbone the (N, 3, Hc, Wc) normalised camera image -> (N, K, H, W) logits."""
        if valid is None:
            valid = torch.ones_like(lidar[:, :1], dtype=torch.bool)
        elif valid.ndim == 3:
            valid = valid[:, None]
        if self.encoder_frozen:
            with torch.no_grad():
                tokens = self.encoder(lidar, camera)
        else:
            tokens = self.encoder(lidar, camera)
        return self.head(tokens, lidar, valid)


def batch_camera(
    batch: Mapping[str, Tensor], net: nn.Module, device: torch.device
) -> Tensor | None:
    """A batch's camera image on `device` when `net` (or the one DDP wraps) fuses one, else None."""
    net = getattr(net, "module", net)
    if not net.needs_camera:
        return None
    if "camera" not in batch:
        raise ValueError("this network fuses the camera: its batches need a 'camera' image")
    return batch["camera"].to(device, non_blocking=True)


def predict(logits: Tensor) -> Tensor:
    """(N, K, H, W) logits -> (N, H, W) int64 class ids in 1..K-1 (class 0, ignore, is never predicted)."""
    return logits[:, 1:].argmax(dim=1) + 1


def parameter_count(module: nn.Module) -> int:
    """Number of parameters of `module` (trainable or not)."""
    return sum(p.numel() for p in module.parameters())
