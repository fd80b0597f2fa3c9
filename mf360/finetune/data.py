"""Batches for the fine-tuning loop from frames held in memory, in a seeded order per epoch."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

BATCH_KEYS = ("lidar", "valid", "label")


class EpochBatches:
    """`batches(epoch)` for `finetune`: the frames in a shuffled order that depends on (seed, epoch) only.

    Args:
        frames: one dict per frame with "lidar" (C, H, W) float normalised, "valid" (H, W) bool,
            "label" (H, W) integer class ids.
        batch_size: frames per batch.
        seed: the order's seed.
        drop_last: leave out the last, smaller batch of an epoch.
    """

    def __init__(
        self,
        frames: Sequence[Mapping[str, Tensor]],
        batch_size: int,
        seed: int = 0,
        drop_last: bool = True,
    ):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        missing = [k for k in BATCH_KEYS if frames and k not in frames[0]]
        if missing:
            raise ValueError(f"frames lack {missing}")
        self.frames, self.batch_size, self.seed, self.drop_last = (
            frames,
            batch_size,
            seed,
            drop_last,
        )

    def order(self, epoch: int) -> list[int]:
        """Frame indices of `epoch`, in training order."""
        state = np.random.SeedSequence([self.seed, epoch]).generate_state(1)[0]
        return torch.randperm(
            len(self.frames), generator=torch.Generator().manual_seed(int(state))
        ).tolist()

    def __call__(self, epoch: int) -> list[dict[str, Tensor]]:
        order = self.order(epoch)
        stop = len(order) - len(order) % self.batch_size if self.drop_last else len(order)
        return [
            {
                k: torch.stack([self.frames[i][k] for i in order[s : s + self.batch_size]])
                for k in BATCH_KEYS
            }
            for s in range(0, stop, self.batch_size)
        ]
