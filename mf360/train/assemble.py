"""What a training run is built from: its datasets, optimiser and schedule, and DDP wrapper."""

from __future__ import annotations

import math

import torch

from mf360.shards.dataset import ShardDataset
from mf360.shards.manifest import split_rows
from mf360.train.config import TrainConfig
from mf360.train.distributed import DistContext
from mf360.train.hooks import TrainError
from mf360.train.metrics import check_ssim_size


def lr_factor(step: int, total_steps: int, warmup_steps: int, min_ratio: float) -> float:
    """Multiplier of the peak lr for optimiser step `step` (0-based): linear warm-up, then cosine to `min_ratio`."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min((step - warmup_steps) / max(total_steps - warmup_steps, 1), 1.0)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def make_datasets(
    cfg: TrainConfig, manifest: dict, ctx: DistContext
) -> tuple[ShardDataset, ShardDataset | None]:
    """The training split's dataset (this rank's share) and the validation split's, if it has frames.

    Raises:
        ManifestError: an unknown split name.
        TrainError: validation asked for on panoramas MS-SSIM cannot score.
    """
    train_ds = ShardDataset(
        cfg.shards_dir,
        cfg.train_split,
        cfg.batch_size,
        seed=cfg.seed,
        shuffle=True,
        shuffle_buffer=cfg.shuffle_buffer,
        drop_last=True,
        rank=ctx.rank,
        world_size=ctx.world_size,
        num_workers=cfg.num_workers,
        manifest=manifest,
        allow_incomplete=cfg.allow_incomplete,
    )
    val_ds = None
    val_split = cfg.val_split
    # An unknown name is an error (ManifestError); an empty split means no validation.
    if val_split and split_rows(cfg.shards_dir, manifest, val_split) > 0:
        val_ds = ShardDataset(
            cfg.shards_dir,
            val_split,
            cfg.eval_batch_size or cfg.batch_size,
            shuffle=False,
            drop_last=False,
            rank=ctx.rank,
            world_size=ctx.world_size,
            manifest=manifest,
            allow_incomplete=cfg.allow_incomplete,
        )
    if val_ds is not None:
        # Fail now, not after the first epoch, where MS-SSIM cannot score these panoramas.
        h, w = manifest["tensors"]["range_m"]["shape"]
        try:
            check_ssim_size(h, w)
        except ValueError as err:
            raise TrainError(
                f"{cfg.shards_dir}: {err}; pass --val-split '' to train without validation"
            ) from None
    return train_ds, val_ds


def make_optimizer(
    model: torch.nn.Module, cfg: TrainConfig, total_steps: int
) -> tuple[torch.optim.AdamW, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW over the model's parameter groups and its per-step schedule (`lr_factor`)."""
    optimizer = torch.optim.AdamW(model.param_groups(cfg.weight_decay), lr=cfg.lr, betas=cfg.betas)
    warmup, min_ratio = cfg.warmup_steps, cfg.min_lr / cfg.lr

    def schedule(step: int) -> float:
        return lr_factor(step, total_steps, warmup, min_ratio)

    return optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)


def wrap_model(model: torch.nn.Module, ctx: DistContext, device: torch.device) -> torch.nn.Module:
    """The model under DDP when the run is distributed, else the model itself."""
    if not ctx.distributed:
        return model
    from torch.nn.parallel import DistributedDataParallel

    # Buffers are fixed sin-cos positions: nothing to broadcast.
    return DistributedDataParallel(
        model,
        device_ids=[device.index] if device.type == "cuda" else None,
        broadcast_buffers=False,
    )
