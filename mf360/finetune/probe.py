"""Linear probe on frozen encoder features: tokens computed once, a per-token linear head trained on them.

The probe of the MAE literature: the encoder is frozen, its patch tokens are standardised per
channel (MAE's BatchNorm without affine parameters, here with the mean and standard deviation of
the training frames' tokens) and one linear layer maps each token to the logits of its p x p
pixels (`head.LinearHead`). As the encoder never changes, its tokens are computed once per encoder
(`encode_frames`) and every probe run (learning rate, label fraction, seed) trains only the linear
layer on them, which costs a small fraction of a fine-tuning step.

`ProbeHead.to_segmentation_net` folds the standardisation into the linear layer, giving an
ordinary `SegmentationNet` (linear head) that `mf360 evaluate-seg` can score; `predict_tokens`
predicts from the stored tokens directly, as the comparison does.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from mf360.finetune.encoder import Backbone
from mf360.finetune.head import LinearHead, SegmentationNet, SegNetConfig, predict
from mf360.finetune.loop import segmentation_loss
from mf360.model.mae import unpatchify
from mf360.train.loop import lr_factor

# Standard deviations below this are treated as this (a channel constant over the training tokens).
_MIN_STD = 1e-6


@torch.no_grad()
def encode_frames(
    encoder: Backbone,
    load: Callable[[Sequence[int]], Mapping[str, Tensor]],
    rows: Sequence[int],
    batch_size: int = 16,
) -> Tensor:
    """(len(rows), L, D) float32 tokens of the frozen backbone, in the order of `rows`, on CPU.

    Args:
        encoder: the backbone (its device is used; eval mode, no gradients).
        load: rows -> {"lidar": (B, C, H, W) normalised panoramas, and for a backbone that fuses
            the camera "camera": (B, 3, Hc, Wc) normalised images}.
        rows: the frames to encode.
        batch_size: frames per forward pass.
    """
    device = next(encoder.parameters()).device
    was_training = encoder.training
    encoder.eval()
    out = []
    try:
        for s in range(0, len(rows), batch_size):
            inputs = load(rows[s : s + batch_size])
            camera = inputs.get("camera") if encoder.needs_camera else None
            tokens = encoder(
                inputs["lidar"].to(device), None if camera is None else camera.to(device)
            )
            out.append(tokens.float().cpu())
    finally:
        encoder.train(was_training)
    rows, cols = encoder.grid_size
    return torch.cat(out) if out else torch.zeros(0, rows * cols, encoder.dim)


@dataclass(frozen=True)
class ProbeConfig:
    """One probe run.

    Attributes:
        steps: optimiser steps (the cosine anneals over them).
        batch_size: frames per step (capped at the number of training frames).
        lr, min_lr, warmup_steps, weight_decay: AdamW with linear warm-up and cosine.
        seed: the head's initialisation and the frame order.
    """

    steps: int
    batch_size: int
    lr: float
    min_lr: float = 1e-6
    warmup_steps: int = 0
    weight_decay: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.lr <= 0 or self.warmup_steps < 0:
            raise ValueError(f"invalid ProbeConfig: {self}")


class ProbeHead(torch.nn.Module):
    """Standardisation of the tokens (fixed) followed by the trainable `LinearHead`."""

    def __init__(self, head: LinearHead, mean: Tensor, std: Tensor):
        super().__init__()
        self.head = head
        self.register_buffer("mean", mean)  # [D]
        self.register_buffer("std", std)  # [D]

    def forward(self, tokens: Tensor) -> Tensor:
        """(N, L, D) tokens -> (N, K, H, W) logits."""
        return unpatchify(
            self.head.proj((tokens - self.mean) / self.std),
            self.head.patch_size,
            self.head.grid_size,
        )

    def to_segmentation_net(self, encoder: Backbone, num_classes: int) -> SegmentationNet:
        """The backbone and this head as one `SegmentationNet` (head "linear"), standardisation folded in.

        `W x' + b` with `x' = (x - m) / s` equals `(W / s) x + (b - (W / s) m)`.
        """
        config = SegNetConfig(encoder.config, num_classes, "linear", backbone=encoder.kind)
        net = SegmentationNet(config)
        net.encoder.load_state_dict(encoder.state_dict())
        with torch.no_grad():
            weight = self.head.proj.weight / self.std[None, :]
            net.head.proj.weight.copy_(weight)
            net.head.proj.bias.copy_(self.head.proj.bias - weight @ self.mean)
        return net.eval()


def train_probe(
    tokens: Tensor,
    labels: Tensor,
    config: ProbeConfig,
    num_classes: int,
    patch_size: int,
    grid_size: tuple[int, int],
) -> ProbeHead:
    """Train a linear head on stored tokens.

    Args:
        tokens: (N, L, D) float32 tokens of the training frames.
        labels: (N, H, W) int64 class ids (0 = ignore).
        config: the run.
        num_classes: K.
        patch_size, grid_size: the encoder's patch size and (rows, columns) of its token grid.
    Returns:
        The trained head (eval mode).
    """
    if tokens.shape[0] != labels.shape[0] or tokens.shape[0] == 0:
        raise ValueError(f"{tokens.shape[0]} token frames for {labels.shape[0]} label frames")
    flat = tokens.reshape(-1, tokens.shape[-1]).double()
    mean = flat.mean(dim=0).float()
    std = flat.std(dim=0, correction=0).clamp_min(_MIN_STD).float()
    torch.manual_seed(config.seed)
    head = ProbeHead(LinearHead(tokens.shape[-1], patch_size, num_classes, grid_size), mean, std)
    no_decay = [head.head.proj.bias]
    optimizer = torch.optim.AdamW(
        [
            {"params": [head.head.proj.weight], "weight_decay": config.weight_decay},
            {"params": no_decay, "weight_decay": 0.0},
        ],
        lr=config.lr,
    )
    total, min_ratio = config.steps, config.min_lr / config.lr
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, total, config.warmup_steps, min(min_ratio, 1.0))
    )
    batch = min(config.batch_size, tokens.shape[0])
    per_epoch = tokens.shape[0] // batch
    order = np.array([], dtype=np.int64)
    head.train()
    for step in range(config.steps):
        if step % per_epoch == 0:
            # A new seeded permutation per epoch, a function of (seed, epoch) only.
            state = np.random.SeedSequence([config.seed, step // per_epoch]).generate_state(1)[0]
            order = np.random.default_rng(int(state)).permutation(tokens.shape[0])
        pick = torch.from_numpy(order[(step % per_epoch) * batch : (step % per_epoch + 1) * batch])
        loss = segmentation_loss(head(tokens[pick]), labels[pick])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        scheduler.step()
    return head.eval()


@torch.no_grad()
def predict_tokens(head: ProbeHead, tokens: Tensor, batch_size: int = 16) -> Tensor:
    """(N, H, W) int64 predicted classes (1..K-1) of stored tokens."""
    return torch.cat(
        [predict(head(tokens[s : s + batch_size])) for s in range(0, tokens.shape[0], batch_size)]
    )
