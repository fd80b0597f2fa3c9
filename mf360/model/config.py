"""The sizes of a MaskedFusion360 network: `ModelConfig`, validated, JSON round-trip."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

FusionKind = Literal["token", "cls", "none"]
DecoderBase = Literal["none", "interp"]
LossKind = Literal["mse", "l1", "huber"]


# Options added after checkpoints were first written; at these values they change nothing.
OPTION_DEFAULTS: dict[str, Any] = {
    "loss": "mse",
    "decoder_base": "none",
    "pixel_head_depth": 0,
    "pixel_head_width": 32,
    "pixel_head_kernel": 3,
}


@dataclass(frozen=True)
class ModelConfig:
    """Every size of a MaskedFusion360 network (defaults: the ``tiny`` preset).

    Attributes:
        lidar_size: (H, W) of the LiDAR panorama in pixels, multiples of ``patch_size``.
        lidar_channels: panorama channels C (range_m, intensity, height_m).
        patch_size: LiDAR patch side in pixels.
        camera_size: (H, W) of the camera image in pixels, multiples of ``camera_patch_size``.
        camera_channels: camera channels.
        camera_patch_size: camera patch side in pixels.
        encoder_dim, encoder_depth, encoder_heads: LiDAR encoder ViT.
        camera_dim, camera_depth, camera_heads: camera encoder ViT.
        fusion: ``"token"`` (every LiDAR token queries the camera tokens), ``"cls"`` (the LiDAR
            class token does, CrossViT style) or ``"none"`` (LiDAR-only baseline, no camera
            encoder).
        fusion_dim, fusion_depth, fusion_heads: fusion stage.
        decoder_dim, decoder_depth, decoder_heads: MAE decoder.
        fusion_locality_patches: ``token`` fusion only: sigma, in LiDAR patches, of a fixed
            Gaussian bias of the cross-attention towards the camera tokens at the query's place
            (:func:`mf360.model.fusion.grid_locality_bias`), for pixel-aligned cameras
            (``camera_mode="panorama"``); 0 = off; other fusions ignore it.
        mlp_ratio: MLP hidden width over token width, for every stage without its own
            ``*_mlp_dim`` (the fusion's MLP works on decoder tokens with ``"token"``, on
            ``fusion_dim`` tokens with ``"cls"``).
        encoder_mlp_dim, camera_mlp_dim, fusion_mlp_dim, decoder_mlp_dim: MLP hidden width of
            that stage (vit-pytorch's ``mlp_dim``); ``None``: from ``mlp_ratio``. ``fusion_mlp_dim
            = 0``: cross-attention blocks without MLP (CrossViT).
        encoder_head_dim, camera_head_dim, fusion_head_dim, decoder_head_dim: width of one
            attention head of that stage (vit-pytorch's ``dim_head``); the attention works in
            heads x head_dim channels, projected back to the token width. ``None``: token width
            / heads (the fusion's: ``fusion_dim`` / heads).
        mask_ratio: default fraction of LiDAR patches masked.
        norm_pix_loss: regress per-patch, per-channel normalised targets (MAE option).
        loss: "mse" (the paper's), "l1" or "huber" over the valid pixels of masked patches, in
            normalised units (`mf360.model.refine.reconstruction_loss`).
        decoder_base: "none" (the paper's: the decoder predicts the patches) or "interp" (it
            predicts a correction of the row interpolation between visible valid pixels, which
            is also embedded into the decoder tokens; `mf360.model.refine`).
        pixel_head_depth: 3 x 3 convolutions of a per-pixel correction head after the decoder
            (`mf360.model.refine.PixelHead`); 0 = none (the paper's). A fusion model whose camera
            image has the panorama's size feeds it the camera pixels too.
        pixel_head_width: hidden channels of that head.
        pixel_head_kernel: width in pixels of its first convolution (3 rows high, odd), wider to
            tolerate a camera that is off by a few columns (parallax of a resampled fish-eye).
    """

    lidar_size: tuple[int, int] = (64, 1024)
    lidar_channels: int = 3
    patch_size: int = 8
    camera_size: tuple[int, int] = (64, 1024)
    camera_channels: int = 3
    camera_patch_size: int = 8
    encoder_dim: int = 64
    encoder_depth: int = 2
    encoder_heads: int = 2
    camera_dim: int = 64
    camera_depth: int = 2
    camera_heads: int = 2
    fusion: FusionKind = "token"
    fusion_dim: int = 64
    fusion_depth: int = 1
    fusion_heads: int = 2
    decoder_dim: int = 64
    decoder_depth: int = 2
    decoder_heads: int = 2
    fusion_locality_patches: float = 0.0
    mlp_ratio: float = 4.0
    mask_ratio: float = 0.5
    norm_pix_loss: bool = False
    loss: LossKind = "mse"
    decoder_base: DecoderBase = "none"
    pixel_head_depth: int = 0
    pixel_head_width: int = 32
    pixel_head_kernel: int = 3
    encoder_mlp_dim: int | None = None
    camera_mlp_dim: int | None = None
    fusion_mlp_dim: int | None = None
    decoder_mlp_dim: int | None = None
    encoder_head_dim: int | None = None
    camera_head_dim: int | None = None
    fusion_head_dim: int | None = None
    decoder_head_dim: int | None = None

    def __post_init__(self) -> None:
        # Tuples even when built from JSON lists, so configs compare and hash.
        object.__setattr__(self, "lidar_size", tuple(int(v) for v in self.lidar_size))
        object.__setattr__(self, "camera_size", tuple(int(v) for v in self.camera_size))
        problems = []
        for name, size, patch in (
            ("lidar_size", self.lidar_size, self.patch_size),
            ("camera_size", self.camera_size, self.camera_patch_size),
        ):
            if patch <= 0 or len(size) != 2 or any(v <= 0 or v % patch for v in size):
                problems.append(f"{name}={size} must be two positive multiples of {patch}")
        stages = [("encoder", self.encoder_dim, self.encoder_heads, self.encoder_depth)]
        stages.append(("decoder", self.decoder_dim, self.decoder_heads, self.decoder_depth))
        if self.fusion != "none":
            stages.append(("camera", self.camera_dim, self.camera_heads, self.camera_depth))
            stages.append(("fusion", self.fusion_dim, self.fusion_heads, self.fusion_depth))
        for name, dim, heads, depth in stages:
            head_dim = getattr(self, f"{name}_head_dim")
            if head_dim is not None:
                if head_dim <= 0 or heads <= 0 or dim <= 0:
                    problems.append(
                        f"{name}_dim={dim}, {name}_heads={heads}, {name}_head_dim={head_dim} must be positive"
                    )
            elif dim <= 0 or heads <= 0 or dim % heads:
                problems.append(
                    f"{name}_dim={dim} must be a positive multiple of {name}_heads={heads}"
                )
            mlp_dim = getattr(self, f"{name}_mlp_dim")
            if mlp_dim is not None and (mlp_dim < 0 or (mlp_dim == 0 and name != "fusion")):
                problems.append(
                    f"{name}_mlp_dim={mlp_dim} must be positive"
                    + (" (or 0: no MLP)" if name == "fusion" else "")
                )
            if name != "fusion" and dim % 4:
                problems.append(f"{name}_dim={dim} must be a multiple of 4 (2-D sin-cos positions)")
            if depth < 0 or (name == "fusion" and depth < 1):
                problems.append(f"{name}_depth={depth} is out of range")
        if self.fusion not in ("token", "cls", "none"):
            problems.append(f"fusion={self.fusion!r} is not one of 'token', 'cls', 'none'")
        if self.fusion == "cls" and self.decoder_depth < 1:
            # The class token is dropped before the head: without decoder self-attention the
            # camera would reach no patch.
            problems.append("fusion='cls' needs decoder_depth >= 1")
        if self.mlp_ratio <= 0:
            problems.append(f"mlp_ratio={self.mlp_ratio} must be positive")
        if not 0.0 <= self.mask_ratio < 1.0:
            problems.append(f"mask_ratio={self.mask_ratio} must be in [0, 1)")
        if self.loss not in ("mse", "l1", "huber"):
            problems.append(f"loss={self.loss!r} is not one of 'mse', 'l1', 'huber'")
        if self.decoder_base not in ("none", "interp"):
            problems.append(f"decoder_base={self.decoder_base!r} is not one of 'none', 'interp'")
        if self.norm_pix_loss and (self.decoder_base != "none" or self.pixel_head_depth):
            # Both work on panorama values; per-patch normalised targets have none.
            problems.append("norm_pix_loss needs decoder_base='none' and pixel_head_depth=0")
        if self.pixel_head_kernel < 1 or self.pixel_head_kernel % 2 == 0:
            problems.append(f"pixel_head_kernel={self.pixel_head_kernel} must be odd and >= 1")
        if self.pixel_head_depth < 0 or self.pixel_head_width < 1:
            problems.append(
                f"pixel_head_depth={self.pixel_head_depth} must be >= 0 and "
                f"pixel_head_width={self.pixel_head_width} >= 1"
            )
        if self.fusion_locality_patches < 0:
            problems.append(f"fusion_locality_patches={self.fusion_locality_patches} must be >= 0")
        if problems:
            raise ValueError("invalid ModelConfig: " + "; ".join(problems))

    def mlp_dim(self, stage: str) -> int:
        """MLP hidden width of ``stage`` ("encoder", "camera", "fusion", "decoder")."""
        explicit = getattr(self, f"{stage}_mlp_dim")
        if explicit is not None:
            return explicit
        width = self.decoder_dim if stage == "fusion" and self.fusion == "token" else None
        width = width or getattr(self, f"{stage}_dim")
        return int(width * self.mlp_ratio)

    def attn_dim(self, stage: str) -> int:
        """Attention width (heads x head width) of ``stage``."""
        head_dim = getattr(self, f"{stage}_head_dim")
        dim, heads = getattr(self, f"{stage}_dim"), getattr(self, f"{stage}_heads")
        return dim if head_dim is None else heads * head_dim

    @property
    def pixel_head_sees_camera(self) -> bool:
        """The pixel head takes the camera pixels: a fusion model with a pixel-aligned camera."""
        return (
            self.pixel_head_depth > 0
            and self.fusion != "none"
            and self.camera_size == self.lidar_size
        )

    @property
    def lidar_grid(self) -> tuple[int, int]:
        """(rows, cols) of the LiDAR patch grid, e.g. (8, 128) for 64 x 1024 and 8 x 8 patches."""
        return (self.lidar_size[0] // self.patch_size, self.lidar_size[1] // self.patch_size)

    @property
    def camera_grid(self) -> tuple[int, int]:
        """(rows, cols) of the camera token grid."""
        return (
            self.camera_size[0] // self.camera_patch_size,
            self.camera_size[1] // self.camera_patch_size,
        )

    @property
    def num_patches(self) -> int:
        """L, LiDAR patches per panorama."""
        return self.lidar_grid[0] * self.lidar_grid[1]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists); unset (None) ``*_mlp_dim`` / ``*_head_dim``
        and the decoder options at their defaults (`OPTION_DEFAULTS`) are left out, so configs
        saved before those fields existed compare equal."""
        return {
            k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(self).items()
            if not (v is None and (k.endswith("_mlp_dim") or k.endswith("_head_dim")))
            and not (k in OPTION_DEFAULTS and v == OPTION_DEFAULTS[k])
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown ModelConfig keys: {sorted(unknown)}")
        return cls(**data)
