"""MaskedFusion360: a masked autoencoder over LiDAR panoramas fused with camera tokens.

Steps, named as in facebookresearch/mae's ``models_mae.py``::

    lidar (N, C, H, W) ──patchify──► (N, L, p*p*C) targets
    lidar ──PatchEmbed + sin-cos──► (N, L, D_enc) ──random_masking──► (N, L_vis, D_enc)
          ──[cls] + encoder blocks──► latent (N, 1 + L_vis, D_enc)                forward_encoder
    camera (N, C_cam, H_cam, W_cam) ──ViT──► (N, L_cam, D_cam)                     forward_camera
    latent ──linear──► (N, 1 + L_vis, D_dec) ──re-insert mask tokens, + sin-cos──► (N, 1 + L, D_dec)
          ──fusion(camera)──► decoder blocks ──norm, linear──► pred (N, L, p*p*C)  forward_decoder
    loss = MSE (or L1 / Huber) over masked patches and valid pixels                forward_loss

Options beyond the paper (`mf360.model.refine`): the decoder may predict a correction of the row
interpolation of the visible pixels (``decoder_base="interp"``), and a pixel-level convolution head
may correct the reconstruction (``pixel_head_depth``).

L = (H / p) * (W / p) patches on a (H / p, W / p) grid, row-major.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from mf360.model.config import FusionKind, ModelConfig
from mf360.model.features import Features, encode_patch_order
from mf360.model.fusion import FUSIONS, grid_locality_bias
from mf360.model.patches import (
    MAEOutput,
    mask_to_noise,
    patch_stats,
    patchify,
    random_masking,
    reconstruct,
    unpatchify,
)
from mf360.model.refine import (
    GUIDANCE_CHANNELS,
    Neighbours,
    PixelHead,
    guidance_maps,
    masked_pixels,
    reconstruction_loss,
    row_neighbours,
)
from mf360.model.vit import (
    LAYER_NORM_EPS,
    Block,
    PatchEmbed,
    ViT,
    init_weights,
    sincos_pos_embed_2d,
)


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

        # Decoder options (mf360.model.refine), off in every published preset.
        self.decoder_prior_embed: nn.Linear | None = None
        if cfg.decoder_base == "interp":
            self.decoder_prior_embed = nn.Linear(p * p * c, cfg.decoder_dim)
        self.pixel_head: PixelHead | None = None
        if cfg.pixel_head_depth > 0:
            in_chans = 4 * c + 4 + (GUIDANCE_CHANNELS if cfg.pixel_head_sees_camera else 0)
            self.pixel_head = PixelHead(
                in_chans, c, cfg.pixel_head_width, cfg.pixel_head_depth, cfg.pixel_head_kernel
            )

        self.apply(init_weights)
        nn.init.normal_(self.cls_token, std=0.02)
        nn.init.normal_(self.mask_token, std=0.02)
        if cfg.decoder_base == "interp":
            # A correction of the prior: the untrained model reconstructs exactly the prior.
            nn.init.zeros_(self.decoder_pred.weight)
            nn.init.zeros_(self.decoder_pred.bias)
        if self.pixel_head is not None:
            self.pixel_head.reset_last()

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
        return random_masking(x, mask_ratio, noise, generator)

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
        self,
        latent: Tensor,
        ids_restore: Tensor,
        camera_tokens: Tensor | None,
        prior: Tensor | None = None,
    ) -> Tensor:
        """Re-insert mask tokens, fuse camera tokens, decode every patch.

        Args:
            latent: (N, 1 + L_vis, D_enc) encoder output.
            ids_restore: (N, L) from :meth:`random_masking`.
            camera_tokens: (N, L_cam, D_cam) from :meth:`forward_camera`; ignored (may be
                ``None``) with ``fusion="none"``.
            prior: (N, L, p*p*C) patchified prior (``decoder_base="interp"``: the row
                interpolation of the visible pixels); embedded into the tokens and added to the
                prediction. Needed exactly when the config has a decoder base.

        Returns:
            pred (N, L, p*p*C).
        """
        if (prior is None) != (self.decoder_prior_embed is None):
            raise ValueError(
                f"decoder_base={self.config.decoder_base!r} "
                + ("needs a prior" if prior is None else "takes no prior")
            )
        x = self.decode_tokens(latent, ids_restore, camera_tokens, prior)
        x = self.decoder_pred(x)[:, 1:]  # [N, L, p*p*C]
        return x if prior is None else x + prior.to(x.dtype)

    def decode_tokens(
        self,
        latent: Tensor,
        ids_restore: Tensor,
        camera_tokens: Tensor | None,
        prior: Tensor | None = None,
    ) -> Tensor:
        """The decoder up to its final norm: (N, 1 + L, D_dec) tokens, class token first, patch order.

        The steps of :meth:`forward_decoder` (which predicts the patches from these tokens); the
        arguments are its arguments.
        """
        x = self.decoder_embed(latent)  # [N, 1 + L_vis, D_dec]
        n, length = ids_restore.shape
        mask_tokens = self.mask_token.to(x.dtype).expand(n, length + 1 - x.shape[1], -1)
        x_ = torch.cat([x[:, 1:], mask_tokens], dim=1)  # [N, L, D_dec], shuffled order
        x_ = torch.gather(x_, 1, ids_restore[..., None].expand(-1, -1, x.shape[2]))
        if prior is not None:
            x_ = x_ + self.decoder_prior_embed(prior.to(x_.dtype))
        x = torch.cat([x[:, :1], x_], dim=1) + self.decoder_pos_embed  # [N, 1 + L, D_dec]

        if self.fusion is not None:
            if camera_tokens is None:
                raise ValueError(f"fusion={self.config.fusion!r} needs camera tokens")
            x = self.fusion(x, camera_tokens)
        for blk in self.decoder_blocks:
            x = blk(x)
        return self.decoder_norm(x)

    def forward_fused(
        self, lidar: Tensor, valid: Tensor | None = None, camera: Tensor | None = None
    ) -> Tensor:
        """(N, L, D_dec) fused tokens of every patch, nothing masked, in patch order.

        The whole network up to the decoder's final norm: the LiDAR encoder on every patch, the
        fusion with the camera tokens (when the model has a camera) and the decoder blocks. The
        LiDAR encoder alone never sees the camera (:meth:`forward_features`); these tokens are
        where a fusion pre-training puts what it learnt from the camera, so they are the
        features a downstream task reads (`mf360.finetune.encoder.FusedBackbone`).

        Args:
            lidar: (N, C, H, W) float normalised panorama.
            valid: (N, 1, H, W) or (N, H, W) bool, or ``None``; as in :meth:`forward_features`.
            camera: (N, C_cam, H_cam, W_cam) normalised camera image; needed exactly when the
                model has a camera encoder.
        """
        if valid is not None:
            lidar = lidar * (valid if valid.dim() == 4 else valid[:, None]).to(lidar.dtype)
        n, length = lidar.shape[0], self.num_patches
        # Increasing noise keeps every patch at its place (ids_restore is the identity).
        order = torch.arange(length, device=lidar.device, dtype=torch.float32).expand(n, length)
        latent, _, ids_restore, _ = self.forward_encoder(lidar, 0.0, order)
        camera_tokens = None
        if self.fusion is not None:
            if camera is None:
                raise ValueError(f"fusion={self.config.fusion!r} needs a camera image")
            if camera.shape[0] != n:
                raise ValueError(f"camera batch {camera.shape[0]} != lidar batch {n}")
            camera_tokens = self.forward_camera(camera)
        # With nothing masked, the row interpolation of the visible pixels is the input itself.
        prior = None if self.decoder_prior_embed is None else self.patchify(lidar)
        return self.decode_tokens(latent, ids_restore, camera_tokens, prior)[:, 1:]

    def forward_pixel_head(
        self,
        lidar: Tensor,
        pred: Tensor,
        masked: Tensor,
        valid: Tensor,
        nb: Neighbours,
        camera: Tensor | None,
    ) -> Tensor:
        """The pixel head's correction of the reconstruction (``pixel_head_depth > 0``).

        Its input maps: the reconstruction, the interpolation, the left and right source values
        (C channels each), the two source distances / patch size, the masked and the source
        pixels, and with a pixel-aligned camera its `guidance_maps`.

        Args:
            lidar: (N, C, H, W) normalised input; pred: (N, L, p*p*C) decoder output;
            masked: (N, 1, H, W) bool pixels of masked patches; valid: (N, 1, H, W) bool;
            nb: the row interpolation's sources (`mf360.model.refine.row_neighbours`);
            camera: (N, C_cam, H, W) normalised pixel-aligned camera image, used when
                ``config.pixel_head_sees_camera`` (None there: zeros, no camera information).

        Returns:
            pred (N, L, p*p*C): the corrected reconstruction, patchified.
        """
        recon = torch.where(masked, self.unpatchify(pred), lidar)  # [N, C, H, W]
        scale = float(self.config.patch_size)
        dtype = recon.dtype
        prior = nb.interpolation(lidar.detach(), masked)
        maps = [recon, prior.to(dtype), nb.value_left.to(dtype), nb.value_right.to(dtype)]
        maps += [(nb.dist_left / scale).to(dtype), (nb.dist_right / scale).to(dtype)]
        maps += [masked.to(dtype), (valid & ~masked).to(dtype)]  # the pixels the model saw
        if self.config.pixel_head_sees_camera:
            if camera is None:
                n, _, height, width = lidar.shape
                camera = recon.new_zeros(n, self.config.camera_channels, height, width)
            maps.append(guidance_maps(camera.to(dtype), nb))
        return self.patchify(self.pixel_head(recon, torch.cat(maps, dim=1), nb))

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
        return reconstruction_loss(pred, target, weight, self.config.loss)

    @staticmethod
    def _valid_map(lidar: Tensor, valid: Tensor | None) -> Tensor:
        """(N, 1, H, W) bool validity (all True for None)."""
        if valid is None:
            return torch.ones_like(lidar[:, :1], dtype=torch.bool)
        return (valid[:, None] if valid.ndim == 3 else valid).to(torch.bool)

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
        nb = masked = None
        prior = None  # [N, L, p*p*C]
        if self.decoder_prior_embed is not None or self.pixel_head is not None:
            valid = self._valid_map(lidar, valid)
            masked = masked_pixels(mask, self.grid_size, self.config.patch_size)
            nb = row_neighbours(lidar, masked, valid)
            if self.decoder_prior_embed is not None:
                prior = self.patchify(nb.interpolation(lidar.detach(), masked))
        pred = self.forward_decoder(latent, ids_restore, camera_tokens, prior)
        if self.pixel_head is not None:
            cam = None if zero_camera_tokens else camera
            pred = self.forward_pixel_head(lidar, pred, masked, valid, nb, cam)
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


__all__ = [
    "Features",
    "FusionKind",
    "MAEOutput",
    "MaskedFusion360",
    "ModelConfig",
    "encode_patch_order",
    "mask_to_noise",
    "patch_stats",
    "patchify",
    "reconstruct",
    "unpatchify",
]
