"""Model passes on fixed masks: seeded mask noise, the mask it gives, and the reconstruction.

Each sample's mask comes from its own seeded noise (`sample_noise` of (seed, sample id)), so
scores do not depend on batch size, worker or rank layout, and are the same for every input.
The reconstruction is the input's visible patches with the predicted masked patches pasted in
(`mf360.model.reconstruct`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor


def sample_noise(sample_ids: Tensor, length: int, seed: int) -> Tensor:
    """(N,) sample ids -> (N, L) float32 masking noise, a pure function of (seed, id)."""
    rows = []
    for sid in sample_ids.tolist():
        state = np.random.SeedSequence([seed, int(sid)]).generate_state(1)[0]
        gen = torch.Generator().manual_seed(int(state))
        rows.append(torch.rand(length, generator=gen))
    return torch.stack(rows)


def unnormalise_patches(pred: Tensor, lidar: Tensor, valid: Tensor, model: Any) -> Tensor:
    """norm_pix_loss predictions -> normalised-input units with the target patches' statistics.

    Args:
        pred: (N, L, p*p*C) predictions in per-patch normalised units.
        lidar: (N, C, H, W) normalised panorama (the target); valid: (N, 1, H, W) bool.
        model: the model (for `patchify`).

    Returns:
        (N, L, p*p*C) float32: pred * sqrt(var + 1e-6) + mean over each patch's valid pixels.
    """
    from mf360.model.mae import patch_stats

    c = lidar.shape[1]
    target = model.patchify(lidar)
    weight = model.patchify(valid.float().expand(-1, c, -1, -1))
    mean, std = patch_stats(target, weight, c)
    return (pred.float().reshape(*pred.shape[:2], -1, c) * std + mean).reshape(pred.shape)


def model_reconstruction(
    model: Any,
    lidar: Tensor,
    valid: Tensor,
    camera: Tensor | None,
    noise: Tensor,
    *,
    zero_camera_tokens: bool = False,
    amp: bool = False,
) -> tuple[Any, Tensor]:
    """One model pass on a fixed mask and its reconstruction.

    Args:
        model: a `MaskedFusion360`; lidar (N, C, H, W) and camera (N, 3, Hc, Wc) normalised;
            valid (N, 1, H, W) bool; noise (N, L) the masking noise.
        zero_camera_tokens: replace the camera tokens by zeros at the fusion input.
        amp: bf16 autocast (CUDA only).

    Returns:
        (MAEOutput with float32 `pred` in normalised-input units, (N, C, H, W) float32
        reconstruction: visible patches from the input, masked ones predicted).
    """
    from mf360.model import MAEOutput, reconstruct

    cfg = model.config
    with torch.autocast(
        lidar.device.type, dtype=torch.bfloat16, enabled=amp and lidar.device.type == "cuda"
    ):
        out = model(
            lidar,
            valid,
            camera,
            mask_ratio=cfg.mask_ratio,
            noise=noise,
            zero_camera_tokens=zero_camera_tokens,
        )
    pred = out.pred.float()
    if cfg.norm_pix_loss:
        pred = unnormalise_patches(pred, lidar, valid, model)
    out = MAEOutput(out.loss, pred, out.mask, out.noise)
    return out, reconstruct(out, lidar).float()


def reconstruct_passes(
    model: Any, lidar: Tensor, valid: Tensor, camera: Tensor, noise: Tensor, *, amp: bool = False
) -> dict[str, tuple[Any, Tensor]]:
    """The with-camera pass and the paper's no-camera pass (camera zeroed, the same mask).

    For pictures (`mf360.viz.recon`); `evaluate_batches` scores every input of `INPUTS`.

    Returns:
        {"with_camera" | "without_camera": (MAEOutput, (N, C, H, W) float32 reconstruction)}.
    """
    with_cam = model_reconstruction(model, lidar, valid, camera, noise, amp=amp)
    if model.config.fusion == "none":
        return {"with_camera": with_cam, "without_camera": with_cam}
    zeros = torch.zeros_like(camera)
    return {
        "with_camera": with_cam,
        "without_camera": model_reconstruction(model, lidar, valid, zeros, noise, amp=amp),
    }


def mask_from_noise(noise: Tensor, mask_ratio: float) -> Tensor:
    """(N, L) noise -> (N, L) float32 mask, 1 = masked: MAE's rule, as
    `MaskedFusion360.random_masking` (the round(L * (1 - ratio)) lowest-noise patches stay
    visible)."""
    keep = round(noise.shape[1] * (1.0 - mask_ratio))
    mask = torch.ones_like(noise, dtype=torch.float32)
    mask.scatter_(1, torch.argsort(noise, dim=1, stable=True)[:, :keep], 0.0)
    return mask


def masked_patch_matrix(patches: Tensor, noise: Tensor, mask: Tensor) -> Tensor:
    """(N, L, P) patches -> (N, L_masked, P), the masked ones in masking order (ascending noise),
    as the authors' `patches[batch_range, masked_indices]`."""
    keep = patches.shape[1] - int(mask[0].sum())
    order = torch.argsort(noise, dim=1, stable=True)[:, keep:]
    return patches.gather(1, order[..., None].expand(-1, -1, patches.shape[-1]))
