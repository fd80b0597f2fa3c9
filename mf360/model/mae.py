"""MaskedFusion360: a masked autoencoder over LiDAR panoramas fused with camera tokens.

Steps, named as in facebookresearch/mae's ``models_mae.py``::

    lidar (N, C, H, W) ──patchify──► (N, L, p*p*C) targets
    lidar ──PatchEmbed + sin-cos──► (N, L, D_enc) ──random_masking──► (N, L_vis, D_enc)
          ──[cls] + encoder blocks──► latent (N, 1 + L_vis, D_enc)                forward_encoder
    camera (N, C_cam, H_cam, W_cam) ──ViT──► (N, L_cam, D_cam)                     forward_camera
    latent ──linear──► (N, 1 + L_vis, D_dec) ──re-insert mask tokens, + sin-cos──► (N, 1 + L, D_dec)
          ──fusion(camera)──► decoder blocks ──norm, linear──► pred (N, L, p*p*C)  forward_decoder
    loss = MSE over masked patches and valid pixels                                forward_loss

L = (H / p) * (W / p) patches on a (H / p, W / p) grid, row-major.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import torch
from torch import Tensor, nn

from mf360.model.fusion import FUSIONS, grid_locality_bias
from mf360.model.vit import (
    LAYER_NORM_EPS,
    Block,
    PatchEmbed,
    ViT,
    init_weights,
    sincos_pos_embed_2d,
)

FusionKind = Literal["token", "cls", "none"]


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
        are left out, so configs saved before those fields existed compare equal."""
        return {
            k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(self).items()
            if not (v is None and (k.endswith("_mlp_dim") or k.endswith("_head_dim")))
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown ModelConfig keys: {sorted(unknown)}")
        return cls(**data)


class MAEOutput(NamedTuple):
    """Result of :meth:`MaskedFusion360.forward`.

    Attributes:
        loss: () float32, MSE over valid pixels of masked patches.
        pred: (N, L, p*p*C) predicted patches (all of them; only masked ones are trained), in
            patchify order; in normalised-target units when ``norm_pix_loss``.
        mask: (N, L) float32, 1 = masked (predicted), 0 = visible to the encoder.
        noise: (N, L) float32, the noise that chose the mask; pass it again for the same mask.
    """

    loss: Tensor
    pred: Tensor
    mask: Tensor
    noise: Tensor


def patchify(imgs: Tensor, patch_size: int) -> Tensor:
    """(N, C, H, W) -> (N, L, p*p*C), L = (H/p) * (W/p) row-major, channel fastest in a patch."""
    n, c, height, width = imgs.shape
    p = patch_size
    if height % p or width % p:
        raise ValueError(f"image {height} x {width} is not a multiple of the patch size {p}")
    rows, cols = height // p, width // p
    x = imgs.reshape(n, c, rows, p, cols, p)
    x = torch.einsum("nchpwq->nhwpqc", x)
    return x.reshape(n, rows * cols, p * p * c)  # [N, L, p*p*C]


def unpatchify(x: Tensor, patch_size: int, grid_size: tuple[int, int]) -> Tensor:
    """(N, L, p*p*C) -> (N, C, rows*p, cols*p) for a (rows, cols) grid; inverse of :func:`patchify`."""
    n, length, width = x.shape
    p = patch_size
    rows, cols = grid_size
    if length != rows * cols or width % (p * p):
        raise ValueError(
            f"{tuple(x.shape)} does not fit a {rows} x {cols} grid of {p} x {p} patches"
        )
    c = width // (p * p)
    x = x.reshape(n, rows, cols, p, p, c)
    x = torch.einsum("nhwpqc->nchpwq", x)
    return x.reshape(n, c, rows * p, cols * p)  # [N, C, H, W]


def mask_to_noise(mask: Tensor) -> tuple[Tensor, float]:
    """Noise and mask ratio for which :meth:`MaskedFusion360.random_masking` gives ``mask``.

    Args:
        mask: (N, L) bool or 0/1, 1 = masked; every row must mask the same number of patches.

    Returns:
        noise (N, L) float32 (0 for visible, 1 for masked: a stable sort keeps visible ones first),
        mask_ratio = masked / L.
    """
    if mask.ndim != 2:
        raise ValueError(f"mask must be (N, L), got {tuple(mask.shape)}")
    mask = mask.to(torch.bool)
    counts = mask.sum(dim=1)
    if bool((counts != counts[0]).any()):
        raise ValueError(
            f"every sample must mask the same number of patches, got {counts.tolist()}"
        )
    return mask.to(torch.float32), float(counts[0]) / mask.shape[1]


def patch_stats(target: Tensor, weight: Tensor, channels: int) -> tuple[Tensor, Tensor]:
    """Mean and sqrt(var + 1e-6) of each patch and channel over its valid pixels (norm_pix_loss).

    Args:
        target: (N, L, p*p*C) patchified panorama; weight: the same shape, 1 where valid.

    Returns:
        (mean, std), each (N, L, 1, C) float; the unbiased variance, as MAE's norm_pix_loss.
    """
    t = target.float().reshape(*target.shape[:2], -1, channels)  # [N, L, p*p, C]
    w = weight.reshape(t.shape)
    count = w.sum(dim=2, keepdim=True)
    mean = (t * w).sum(dim=2, keepdim=True) / count.clamp(min=1.0)
    var = ((t - mean) ** 2 * w).sum(dim=2, keepdim=True) / (count - 1).clamp(min=1.0)
    return mean, (var + 1e-6).sqrt()


def reconstruct(output: MAEOutput, lidar: Tensor) -> Tensor:
    """The reconstructed panorama: predictions in masked patches, the input in visible ones.

    This is the image to score (MS-SSIM) against ``lidar``. Only meaningful when the model was
    trained without ``norm_pix_loss`` (otherwise ``pred`` is in per-patch normalised units).

    Args:
        output: a model output for ``lidar``.
        lidar: (N, C, H, W) the normalised panorama that was fed to the model.

    Returns:
        (N, C, H, W) in ``lidar``'s dtype.
    """
    _, c, height, width = lidar.shape
    patch_area, rem = divmod(output.pred.shape[-1], c)
    p = math.isqrt(patch_area)
    if rem or p * p != patch_area or height % p or width % p:
        raise ValueError(
            f"prediction {tuple(output.pred.shape)} does not fit a panorama {tuple(lidar.shape)}"
        )
    target = patchify(lidar, p)
    mask = output.mask.to(lidar.dtype)[..., None]  # [N, L, 1]
    pasted = output.pred.to(lidar.dtype) * mask + target * (1 - mask)
    return unpatchify(pasted, p, (height // p, width // p))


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


class MaskedFusion360(nn.Module):
    """MAE over LiDAR panoramas whose decoder tokens are fused with camera ViT tokens.

    Inputs are float and normalised by the caller (the data pipeline's statistics); the model
    sees invalid LiDAR pixels as whatever value they hold but never scores them.

    Args:
        config: sizes; see :class:`ModelConfig`.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = cfg = config
        p, c = cfg.patch_size, cfg.lidar_channels

        # LiDAR encoder.
        self.patch_embed = PatchEmbed(cfg.lidar_size, p, c, cfg.encoder_dim)
        self.grid_size = self.patch_embed.grid_size
        num_patches = self.patch_embed.num_patches
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.encoder_dim))
        # Fixed positions, recomputed from the config, so not part of the state dict.
        self.register_buffer("pos_embed", self._pos_embed(cfg.encoder_dim), persistent=False)
        self.blocks = nn.ModuleList(
            Block(cfg.encoder_dim, cfg.encoder_heads, cfg.mlp_dim("encoder"), cfg.encoder_head_dim)
            for _ in range(cfg.encoder_depth)
        )
        self.norm = nn.LayerNorm(cfg.encoder_dim, eps=LAYER_NORM_EPS)

        # Camera encoder and fusion.
        self.camera_encoder: ViT | None = None
        self.fusion: nn.Module | None = None
        if cfg.fusion != "none":
            self.camera_encoder = ViT(
                cfg.camera_size,
                cfg.camera_patch_size,
                cfg.camera_channels,
                cfg.camera_dim,
                cfg.camera_depth,
                cfg.camera_heads,
                cfg.mlp_dim("camera"),
                cfg.camera_head_dim,
            )
            extra = {}
            if cfg.fusion == "token" and cfg.fusion_locality_patches > 0:
                extra["attn_bias"] = grid_locality_bias(
                    cfg.lidar_grid, cfg.camera_grid, cfg.fusion_locality_patches
                )
            self.fusion = FUSIONS[cfg.fusion](
                cfg.decoder_dim,
                cfg.camera_dim,
                cfg.fusion_dim,
                cfg.fusion_depth,
                cfg.fusion_heads,
                cfg.mlp_dim("fusion"),
                cfg.attn_dim("fusion"),
                **extra,
            )

        # Decoder.
        self.decoder_embed = nn.Linear(cfg.encoder_dim, cfg.decoder_dim)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, cfg.decoder_dim))
        self.register_buffer(
            "decoder_pos_embed", self._pos_embed(cfg.decoder_dim), persistent=False
        )
        self.decoder_blocks = nn.ModuleList(
            Block(cfg.decoder_dim, cfg.decoder_heads, cfg.mlp_dim("decoder"), cfg.decoder_head_dim)
            for _ in range(cfg.decoder_depth)
        )
        self.decoder_norm = nn.LayerNorm(cfg.decoder_dim, eps=LAYER_NORM_EPS)
        self.decoder_pred = nn.Linear(cfg.decoder_dim, p * p * c)
        self.num_patches = num_patches

        self.apply(init_weights)
        nn.init.normal_(self.cls_token, std=0.02)
        nn.init.normal_(self.mask_token, std=0.02)

    def _pos_embed(self, dim: int) -> Tensor:
        """(1, 1 + L, dim): zeros for the class token, then the grid's sin-cos positions."""
        grid = sincos_pos_embed_2d(dim, self.grid_size)
        return torch.cat([torch.zeros_like(grid[:1]), grid], dim=0)[None]

    # -- patches -------------------------------------------------------------------------------

    def patchify(self, imgs: Tensor) -> Tensor:
        """(N, C, H, W) -> (N, L, p*p*C)."""
        return patchify(imgs, self.config.patch_size)

    def unpatchify(self, x: Tensor) -> Tensor:
        """(N, L, p*p*C) -> (N, C, H, W) on this model's (rows, cols) grid."""
        return unpatchify(x, self.config.patch_size, self.grid_size)

    # -- masking -------------------------------------------------------------------------------

    def random_masking(
        self,
        x: Tensor,
        mask_ratio: float,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Per-sample random masking by argsort of noise (MAE).

        Args:
            x: (N, L, D) tokens.
            mask_ratio: fraction masked; ``round(L * (1 - mask_ratio))`` tokens stay visible.
            noise: (N, L) optional; the lowest-noise tokens stay visible. Drawn uniformly
                (from ``generator`` if given, on the generator's device) when omitted.
            generator: optional source of the noise, for reproducible masks.

        Returns:
            x_visible (N, L_vis, D), mask (N, L) float 1 = masked, ids_restore (N, L) long
            (the unshuffle permutation), noise (N, L) float32.
        """
        n, length, dim = x.shape
        len_keep = round(length * (1.0 - mask_ratio))
        if noise is None:
            device = x.device if generator is None else generator.device
            noise = torch.rand(n, length, generator=generator, device=device)
            noise = noise.to(x.device)
        elif tuple(noise.shape) != (n, length):
            raise ValueError(f"noise must be ({n}, {length}), got {tuple(noise.shape)}")
        noise = noise.to(device=x.device, dtype=torch.float32)

        ids_shuffle = torch.argsort(noise, dim=1, stable=True)  # ascend: small is kept
        ids_restore = torch.argsort(ids_shuffle, dim=1)
        ids_keep = ids_shuffle[:, :len_keep]
        x_visible = torch.gather(x, 1, ids_keep[..., None].expand(-1, -1, dim))  # [N, L_vis, D]

        mask = torch.ones(n, length, device=x.device)
        mask[:, :len_keep] = 0
        mask = torch.gather(mask, 1, ids_restore)  # [N, L], in patch order
        return x_visible, mask, ids_restore, noise

    # -- encoders ------------------------------------------------------------------------------

    def forward_encoder(
        self,
        lidar: Tensor,
        mask_ratio: float,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Encode the visible LiDAR patches.

        Args:
            lidar: (N, C, H, W) normalised panorama.
            mask_ratio, noise, generator: see :meth:`random_masking`.

        Returns:
            latent (N, 1 + L_vis, D_enc) (class token first), mask (N, L), ids_restore (N, L),
            noise (N, L).
        """
        x = self.patch_embed(lidar) + self.pos_embed[:, 1:]  # [N, L, D_enc]
        x, mask, ids_restore, noise = self.random_masking(x, mask_ratio, noise, generator)
        cls = (self.cls_token + self.pos_embed[:, :1]).expand(x.shape[0], -1, -1)
        x = torch.cat([cls, x], dim=1)  # [N, 1 + L_vis, D_enc]
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x), mask, ids_restore, noise

    def forward_features(
        self, lidar: Tensor, valid: Tensor | None = None, camera: Tensor | None = None
    ) -> Features:
        """Features of every patch for downstream use (no masking, patch order).

        Unlike ``forward_encoder(lidar, 0.0)``, whose tokens come in the shuffled order of the
        mask noise, the tokens here sit at their patch's place: token ``i`` is patch
        ``(i // cols, i % cols)`` of ``grid``.

        Args:
            lidar: (N, C, H, W) float normalised panorama (`mf360.shards.normalize.normalize_lidar`).
            valid: (N, 1, H, W) or (N, H, W) bool, or ``None``; pixels where it is False are set
                to 0 (the normalised value of an empty pixel) before encoding, so a panorama
                normalised elsewhere gives the same tokens as one from ``normalize_lidar``.
            camera: (N, C_cam, H_cam, W_cam) normalised camera image, optional; encoded by the
                camera ViT when the model has one. The LiDAR tokens never depend on it (the
                camera enters only in the decoder's fusion stage).

        Returns:
            :class:`Features`.
        """
        if valid is not None:
            if valid.dim() == 3:
                valid = valid[:, None]
            if valid.shape[0] != lidar.shape[0] or valid.shape[-2:] != lidar.shape[-2:]:
                raise ValueError(
                    f"valid {tuple(valid.shape)} does not fit lidar {tuple(lidar.shape)}"
                )
            lidar = lidar * valid.to(lidar.dtype)
        tokens = encode_patch_order(self, lidar)
        camera_tokens = None
        if camera is not None and self.camera_encoder is not None:
            if camera.shape[0] != lidar.shape[0]:
                raise ValueError(f"camera batch {camera.shape[0]} != lidar batch {lidar.shape[0]}")
            camera_tokens = self.forward_camera(camera)
        return Features(tokens, tuple(self.grid_size), camera_tokens)

    def forward_camera(self, camera: Tensor) -> Tensor:
        """Encode the whole camera image (no masking).

        Args:
            camera: (N, C_cam, H_cam, W_cam) float, normalised by the caller.

        Returns:
            (N, L_cam, D_cam) tokens on the ``config.camera_grid`` grid, row-major.
        """
        if self.camera_encoder is None:
            raise ValueError("this model was built with fusion='none' and has no camera encoder")
        return self.camera_encoder(camera)

    # -- decoder -------------------------------------------------------------------------------

    def forward_decoder(
        self, latent: Tensor, ids_restore: Tensor, camera_tokens: Tensor | None
    ) -> Tensor:
        """Re-insert mask tokens, fuse camera tokens, decode every patch.

        Args:
            latent: (N, 1 + L_vis, D_enc) encoder output.
            ids_restore: (N, L) from :meth:`random_masking`.
            camera_tokens: (N, L_cam, D_cam) from :meth:`forward_camera`; ignored (may be
                ``None``) with ``fusion="none"``.

        Returns:
            pred (N, L, p*p*C).
        """
        x = self.decoder_embed(latent)  # [N, 1 + L_vis, D_dec]
        n, length = ids_restore.shape
        mask_tokens = self.mask_token.to(x.dtype).expand(n, length + 1 - x.shape[1], -1)
        x_ = torch.cat([x[:, 1:], mask_tokens], dim=1)  # [N, L, D_dec], shuffled order
        x_ = torch.gather(x_, 1, ids_restore[..., None].expand(-1, -1, x.shape[2]))
        x = torch.cat([x[:, :1], x_], dim=1) + self.decoder_pos_embed  # [N, 1 + L, D_dec]

        if self.fusion is not None:
            if camera_tokens is None:
                raise ValueError(f"fusion={self.config.fusion!r} needs camera tokens")
            x = self.fusion(x, camera_tokens)
        for blk in self.decoder_blocks:
            x = blk(x)
        x = self.decoder_pred(self.decoder_norm(x))  # [N, 1 + L, p*p*C]
        return x[:, 1:]

    # -- loss ----------------------------------------------------------------------------------

    def forward_loss(
        self, lidar: Tensor, pred: Tensor, mask: Tensor, valid: Tensor | None = None
    ) -> Tensor:
        """Mean squared error over the valid pixels of masked patches.

        Every valid pixel-channel of every masked patch in the batch weighs the same; a patch
        without valid pixels contributes nothing; no valid masked pixel at all gives 0.

        Args:
            lidar: (N, C, H, W) normalised panorama (the target).
            pred: (N, L, p*p*C).
            mask: (N, L), 1 = masked.
            valid: (N, 1, H, W) or (N, H, W) bool, False = empty pixel; ``None`` = all valid.

        Returns:
            () float32 loss.
        """
        target = self.patchify(lidar).float()  # [N, L, p*p*C]
        n, c, height, width = lidar.shape
        if valid is None:
            weight = torch.ones_like(target)
        else:
            if valid.ndim == 3:
                valid = valid[:, None]
            if tuple(valid.shape) != (n, 1, height, width):
                raise ValueError(
                    f"valid must be ({n}, 1, {height}, {width}) or ({n}, {height}, {width}), "
                    f"got {tuple(valid.shape)}"
                )
            weight = self.patchify(valid.to(torch.float32).expand(-1, c, -1, -1))
        if self.config.norm_pix_loss:
            target = self._normalise_patches(target, weight, c)
        weight = weight * mask.to(torch.float32)[..., None]  # only masked patches count
        err = (pred.float() - target) ** 2 * weight
        return err.sum() / weight.sum().clamp(min=1.0)

    @staticmethod
    def _normalise_patches(target: Tensor, weight: Tensor, channels: int) -> Tensor:
        """Per patch and channel: (t - mean) / sqrt(var + 1e-6) over the valid pixels."""
        mean, std = patch_stats(target, weight, channels)
        t = target.reshape(*target.shape[:2], -1, channels)  # [N, L, p*p, C]
        return ((t - mean) / std).reshape(target.shape)

    # -- whole model ---------------------------------------------------------------------------

    def forward(
        self,
        lidar: Tensor,
        valid: Tensor | None,
        camera: Tensor | None,
        mask_ratio: float | None = None,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        mask: Tensor | None = None,
        zero_camera_tokens: bool = False,
    ) -> MAEOutput:
        """Mask, encode, fuse, decode, score.

        For the paper's "without camera features" pass, replace the camera input by zeros and
        keep the mask: ``model(lidar, valid, torch.zeros_like(camera), noise=out.noise)``.

        Args:
            lidar: (N, C, H, W) float normalised panorama.
            valid: (N, 1, H, W) or (N, H, W) bool, or ``None`` (all valid).
            camera: (N, C_cam, H_cam, W_cam) float normalised camera image; ``None`` only with
                ``fusion="none"``.
            mask_ratio: defaults to ``config.mask_ratio``.
            noise: (N, L) to reuse a mask (``MAEOutput.noise``).
            generator: source of fresh noise, for reproducible masks.
            mask: (N, L) explicit mask, 1 = masked (same count per sample); overrides
                ``mask_ratio`` and ``noise``.
            zero_camera_tokens: the control ``camera_tokens_zero``: the fusion receives zero
                vectors as camera tokens (N, L_cam, D_cam) instead of the camera encoder's output,
                so no camera information reaches the decoder; ``camera`` is not used (may be
                ``None``). No effect with ``fusion="none"``.

        Returns:
            :class:`MAEOutput`.
        """
        if mask is not None:
            noise, mask_ratio = mask_to_noise(mask)
        if mask_ratio is None:
            mask_ratio = self.config.mask_ratio
        latent, mask, ids_restore, noise = self.forward_encoder(lidar, mask_ratio, noise, generator)
        camera_tokens = None
        if self.fusion is not None and zero_camera_tokens:
            rows, cols = self.config.camera_grid
            camera_tokens = latent.new_zeros(lidar.shape[0], rows * cols, self.config.camera_dim)
        elif self.fusion is not None:
            if camera is None:
                raise ValueError(f"fusion={self.config.fusion!r} needs a camera image")
            if camera.shape[0] != lidar.shape[0]:
                raise ValueError(f"camera batch {camera.shape[0]} != lidar batch {lidar.shape[0]}")
            camera_tokens = self.forward_camera(camera)
        pred = self.forward_decoder(latent, ids_restore, camera_tokens)
        loss = self.forward_loss(lidar, pred, mask, valid)
        return MAEOutput(loss=loss, pred=pred, mask=mask, noise=noise)

    def param_groups(self, weight_decay: float) -> list[dict[str, Any]]:
        """AdamW groups as in MAE: no decay for biases, norms and the class/mask tokens."""
        decay, no_decay = [], []
        for name, param in self.named_parameters():
            if not param.requires_grad:
                continue
            (no_decay if param.ndim <= 1 or name.endswith("_token") else decay).append(param)
        return [
            {"params": decay, "weight_decay": weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ]
