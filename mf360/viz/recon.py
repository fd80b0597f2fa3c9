"""Reconstructions of single frames for pictures, done exactly as `mf360 evaluate` scores them (torch).

Each frame gets the evaluation mask (`mf360.train.eval.passes.sample_noise` of (seed, split row)), the
model runs with the camera image and again with the camera input replaced by zeros and the same
mask, and the shown panorama is `mf360.model.reconstruct`: input in visible patches, prediction in
masked ones, mapped back to physical units with the checkpoint's statistics. MS-SSIM is
`mf360.train.metrics.ms_ssim_masked` on the normalised images (inputs `camera` / `camera_zeros`), so a frame's number here equals its term
in `mf360 evaluate` with the same `--seed`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mf360.viz.frames import ShardFrame

PASSES = ("with_camera", "without_camera")


@dataclass(frozen=True, eq=False)
class Reconstruction:
    """One frame reconstructed with and without camera features (the same mask).

    Attributes:
        masked: (H, W) bool, pixels of the masked (predicted) patches.
        valid: (H, W) bool, pixels with a LiDAR return (the others are never scored).
        panoramas: pass -> (C, H, W) float32, the model's input channels (`stats.lidar_channels`,
            by default range_m, intensity, height_m) in physical units, 0 where not `valid`.
        ms_ssim: pass -> the frame's `ms_ssim_masked` (normalised units, all channels).
        range_mae_m: pass -> mean |range error| in metres over masked valid pixels (NaN if none).
        raw: pass -> (C, H, W) float32 like `panoramas` but not multiplied by `valid`: in masked
            patches the model's prediction at every pixel, also where the target has no return
            (what the pictures show); in visible patches the input (meaningless where not valid).
    """

    masked: np.ndarray
    valid: np.ndarray
    panoramas: dict[str, np.ndarray]
    ms_ssim: dict[str, float]
    range_mae_m: dict[str, float]
    raw: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class CheckpointModel:
    """A checkpoint's network, checked against the dataset whose frames it will reconstruct.

    Attributes:
        path: the checkpoint file (a RUN_DIR's checkpoint.pt).
        model: the `MaskedFusion360`, in eval mode on `device`.
        stats: the `NormStats` it was trained with.
        device: its torch device.
        preset, step: the model preset and the training step of the checkpoint.
    """

    path: Path
    model: Any
    stats: Any
    device: Any
    preset: str
    step: int


def load_checkpoint_model(
    checkpoint: str | Path, manifest: Mapping[str, Any], device: str = "auto"
) -> CheckpointModel:
    """Load a checkpoint (a file or a RUN_DIR) to reconstruct frames of the dataset of `manifest`.

    Args:
        device: "auto" | "cpu" | "cuda" | "mps" (`mf360.train.distributed.resolve_device`).

    Raises:
        CheckpointError: missing or unreadable, trained on other data (schema, channels,
            shapes), weights that do not fit its config, or a device torch does not see.
    """
    from mf360.shards.normalize import NormStats
    from mf360.train.checkpoint import CheckpointError, check_data, resolve_checkpoint
    from mf360.train.distributed import DistContext, resolve_device
    from mf360.train.eval.evaluate import load_model

    path = resolve_checkpoint(checkpoint)
    try:
        dev = resolve_device(device, DistContext())
        model, state = load_model(path, dev)
        check_data(state, manifest, path)
    except CheckpointError:
        raise
    except (ValueError, RuntimeError) as err:  # torch's own, e.g. weights of another shape
        raise CheckpointError(str(err)) from None
    return CheckpointModel(
        path, model, NormStats.from_dict(state["stats"]), dev, state["preset"], state["step"]
    )


def reconstruct_frames(
    model: Any,
    stats: Any,
    frames: Sequence[ShardFrame],
    *,
    seed: int = 0,
    device: Any = None,
) -> list[Reconstruction]:
    """Reconstruct frames with the evaluation masks of (seed, `frame.index`).

    Args:
        model: a `mf360.model.MaskedFusion360` (e.g. from `mf360.train.eval.evaluate.load_model`).
        stats: the `NormStats` the model was trained with (the checkpoint's `stats`).
        frames: frames of one split (their `index` is the sample id of `mf360 evaluate`).
        seed: the mask seed (one of `mf360 evaluate --mask-seeds`).
        device: torch device (default CPU).
    """
    import torch

    from mf360.shards.normalize import denormalize_lidar, normalize_camera, normalize_lidar
    from mf360.train.eval.passes import reconstruct_passes, sample_noise
    from mf360.train.metrics import abs_error_sums, mask_to_pixels, ms_ssim_masked

    if not frames:
        return []
    device = torch.device("cpu") if device is None else device
    cfg = model.config
    lidar_phys = torch.from_numpy(np.stack([f.lidar for f in frames])).to(device)  # [N, C, H, W]
    lidar, valid = normalize_lidar(lidar_phys, stats)
    camera = None  # LiDAR-only shards: only a LiDAR-only model reconstructs them
    if all(getattr(f, "camera", None) is not None for f in frames):
        camera_u8 = torch.from_numpy(np.stack([f.camera for f in frames])).to(device)
        camera_ok = torch.from_numpy(np.stack([f.camera_valid for f in frames])).to(device)
        camera = normalize_camera(camera_u8, camera_ok, stats)
    ids = torch.tensor([f.index for f in frames], dtype=torch.int64)
    noise = sample_noise(ids, model.num_patches, seed).to(device)
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            passes = reconstruct_passes(model, lidar, valid, camera, noise)
            masked = mask_to_pixels(passes["with_camera"][0].mask, model.grid_size, cfg.patch_size)
            panoramas, scores, maes, raws = {}, {}, {}, {}
            for name, (_, recon) in passes.items():
                scores[name] = ms_ssim_masked(recon, lidar, valid, masked).double().cpu().numpy()
                recon_phys = denormalize_lidar(recon, stats, valid)
                err, count = abs_error_sums(recon_phys, lidar_phys, masked & valid)
                with np.errstate(invalid="ignore", divide="ignore"):
                    maes[name] = (err[:, 0] / count).cpu().numpy()
                panoramas[name] = recon_phys.float().cpu().numpy()
                raws[name] = denormalize_lidar(recon, stats).float().cpu().numpy()
    finally:
        model.train(was_training)
    masked_np = masked[:, 0].cpu().numpy()
    valid_np = valid[:, 0].cpu().numpy()
    return [
        Reconstruction(
            masked=masked_np[i],
            valid=valid_np[i],
            panoramas={p: panoramas[p][i] for p in PASSES},
            ms_ssim={p: float(scores[p][i]) for p in PASSES},
            range_mae_m={p: float(maes[p][i]) for p in PASSES},
            raw={p: raws[p][i] for p in PASSES},
        )
        for i in range(len(frames))
    ]
