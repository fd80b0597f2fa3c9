"""The fine-tuning loop: cross-entropy ignoring class 0, AdamW, cosine, DDP, exact resume.

The data is a function `batches(epoch) -> iterable of {"lidar", "valid", "label"}` that gives the
same batches for the same epoch every time (a seeded order), so a resumed run skips the batches
of the epoch it already trained on. The network has no randomness in training (no masking, no
dropout); model, optimiser, scheduler, step and data position are in the checkpoint, written
atomically. A run interrupted after a checkpoint and resumed ends with the same weights as one
that was not (tests/finetune/test_finetune.py).

DDP: with a `DistContext` of several processes the network is wrapped in
DistributedDataParallel (gloo on CPU, NCCL on CUDA, `mf360.train.distributed`); `batches(epoch)`
must give each rank its own share with the same number of batches (`data.ShardBatches`). The
step loss is averaged over the ranks (so every rank stops alike on a non-finite loss) and only
rank 0 writes the checkpoint; every rank reads it on resume.

Checkpoint `RUN_DIR/finetune.pt` (weights-only loadable):

```
format, checkpoint_version   "mf360.finetune", 1
net_config                   SegNetConfig dict (encoder ModelConfig, classes, head)
finetune_config              FinetuneConfig dict
init                         "scratch" or the pre-training checkpoint it started from
model, optimizer, scheduler  state dicts
step, epoch, batches_in_epoch
history                      {"step", "loss", "lr"} rows every log_every steps
rng_torch                    torch CPU RNG state
extra                        caller's plain values (normalisation stats, class names, ...)
```
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from mf360._lock import exclusive_folder
from mf360.finetune.head import SegmentationNet, SegNetConfig, batch_camera
from mf360.finetune.optim import param_groups
from mf360.labels.gather import IGNORE
from mf360.train.checkpoint import CheckpointError, save_checkpoint
from mf360.train.distributed import (
    DistContext,
    all_reduce_sum,
    destroy_process_group,
    init_process_group,
)
from mf360.train.loop import lr_factor

FINETUNE_NAME = "finetune.pt"
FINETUNE_FORMAT = "mf360.finetune"
FINETUNE_VERSION = 1

Batches = Callable[[int], Iterable[Mapping[str, Tensor]]]


class FinetuneError(ValueError):
    """A fine-tuning run cannot start or continue as asked; names the path."""


@dataclass(frozen=True)
class FinetuneConfig:
    """A fine-tuning run.

    Attributes:
        out_dir: RUN_DIR for finetune.pt.
        total_steps: optimiser steps of the whole run (the cosine anneals over them).
        lr: peak lr of the head (the encoder's layers get `lr * layer_decay ** k`); min_lr: floor.
        weight_decay, betas: AdamW.
        warmup_steps: linear warm-up before the cosine.
        layer_decay: layer-wise lr decay in (0, 1]; 1 = off.
        freeze_encoder: train the head only (linear / head probe).
        head_steps: the first this many steps train the head only, the backbone frozen; the
            backbone's warm-up and cosine start after them (LP-FT, Kumar et al., ICLR 2022:
            gradients through a random head distort pre-trained features). 0 = off.
        grad_clip: max global gradient norm; None = no clipping.
        class_weights: (K,) cross-entropy weights; None = unweighted. Class 0 is ignored anyway.
        checkpoint_every: also checkpoint every this many steps (always at the end).
        log_every: steps between history rows.
        resume: continue RUN_DIR/finetune.pt; overwrite: start afresh over it.
    """

    out_dir: str
    total_steps: int
    lr: float = 5e-4
    min_lr: float = 1e-6
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 0
    layer_decay: float = 1.0
    freeze_encoder: bool = False
    head_steps: int = 0
    grad_clip: float | None = 1.0
    class_weights: tuple[float, ...] | None = None
    checkpoint_every: int | None = None
    log_every: int = 10
    resume: bool = False
    overwrite: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        if self.class_weights is not None:
            object.__setattr__(self, "class_weights", tuple(float(w) for w in self.class_weights))
        problems = []
        if self.total_steps < 1 or self.log_every < 1:
            problems.append("total_steps and log_every must be >= 1")
        if self.checkpoint_every is not None and self.checkpoint_every < 1:
            problems.append("checkpoint_every must be >= 1 or None")
        if self.lr <= 0 or not 0 <= self.min_lr <= self.lr or self.warmup_steps < 0:
            problems.append(f"need lr > 0, 0 <= min_lr <= lr, warmup_steps >= 0 (lr={self.lr})")
        if not 0.0 < self.layer_decay <= 1.0:
            problems.append(f"layer_decay={self.layer_decay} must be in (0, 1]")
        if not 0 <= self.head_steps < max(self.total_steps, 1):
            problems.append(f"head_steps={self.head_steps} must be in [0, total_steps)")
        if self.resume and self.overwrite:
            problems.append("resume and overwrite exclude each other")
        if problems:
            raise ValueError("invalid FinetuneConfig: " + "; ".join(problems))

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["betas"] = list(self.betas)
        if self.class_weights is not None:
            out["class_weights"] = list(self.class_weights)
        return out


# A stored config written before a field existed holds that field's default.
_CONFIG_DEFAULTS = {
    f.name: f.default for f in dataclasses.fields(FinetuneConfig) if f.name in ("head_steps",)
}
# What a resumed run must not change: the schedule, the optimiser, the loss, the frozen part.
RESUME_KEYS = tuple(
    f.name
    for f in dataclasses.fields(FinetuneConfig)
    if f.name not in ("out_dir", "checkpoint_every", "log_every", "resume", "overwrite")
)


def segmentation_loss(logits: Tensor, label: Tensor, class_weights: Tensor | None = None) -> Tensor:
    """Cross-entropy over the pixels whose label is not 0 (mean; 0 when none is labelled).

    Args:
        logits: (N, K, H, W); label: (N, H, W) integer class ids; class_weights: (K,) or None.
    """
    label = label.long()
    if not bool((label != IGNORE).any()):
        return logits.sum() * 0.0  # keeps the graph, gives zero gradients
    return F.cross_entropy(logits.float(), label, weight=class_weights, ignore_index=IGNORE)


@dataclass
class FinetuneResult:
    """What a run produced: the network (trained, on its device), steps done, loss history."""

    net: SegmentationNet
    step: int
    history: list[dict[str, float]]
    checkpoint: Path
    extra: dict[str, Any] = field(default_factory=dict)


class FinetuneHooks:
    """Callbacks; override what you need."""

    def on_step(self, step: int, loss: float) -> None:
        """After every optimiser step (and after the checkpoint that step may write)."""


def finetune(
    net: SegmentationNet,
    batches: Batches,
    config: FinetuneConfig,
    init: str = "scratch",
    extra: dict[str, Any] | None = None,
    hooks: FinetuneHooks | None = None,
    ctx: DistContext | None = None,
    init_method: str | None = None,
) -> FinetuneResult:
    """Fine-tune (or resume) `net` on `batches`.

    Args:
        net: the network as built (`mf360.finetune.init`); on resume it is rebuilt the same way
            and its weights come from the checkpoint. Batches go to the device of its parameters.
        batches: `batches(epoch)`, the same batches for the same epoch on every call; each batch
            holds "lidar" (N, C, H, W) float normalised, "valid" (N, H, W) bool, "label" (N, H, W)
            integer class ids (0 = ignore).
        config: the run.
        init: where `net` came from, recorded in the checkpoint.
        extra: plain values stored with the checkpoint (stats, class names, label fraction, ...).
        hooks: progress callbacks (called on every rank).
        ctx: this process's rank; None = a single process.
        init_method: process-group rendezvous (default torchrun's `env://`).
    Raises:
        FinetuneError: RUN_DIR already holds a run (without resume / overwrite), nothing to
            resume, a checkpoint of another network or schedule, or an epoch without batches.
    """
    ctx = DistContext() if ctx is None else ctx
    device = next(net.parameters()).device
    created = init_process_group(ctx, device, init_method)
    # One writer per RUN_DIR (mf360._lock); rank 0 is the one that writes.
    lock = exclusive_folder(config.out_dir, "finetune") if ctx.is_main else contextlib.nullcontext()
    try:
        with lock:
            return _Run(
                net, batches, config, init, extra or {}, hooks or FinetuneHooks(), ctx
            ).run()
    finally:
        if created:
            destroy_process_group()


class _Run:
    def __init__(
        self,
        net: SegmentationNet,
        batches: Batches,
        config: FinetuneConfig,
        init: str,
        extra: dict[str, Any],
        hooks: FinetuneHooks,
        ctx: DistContext,
    ) -> None:
        self.ctx = ctx
        self.net, self.batches, self.cfg = net, batches, config
        self.init, self.extra, self.hooks = init, extra, hooks
        self.ckpt_path = Path(config.out_dir) / FINETUNE_NAME
        self.device = next(net.parameters()).device
        self.step, self.epoch, self.batch_in_epoch = 0, 0, 0
        self.history: list[dict[str, float]] = []

    def _setup(self) -> None:
        cfg = self.cfg
        state = None
        if cfg.resume:
            if not self.ckpt_path.is_file():
                raise FinetuneError(f"{self.ckpt_path}: nothing to resume")
            state = load_finetune_checkpoint(self.ckpt_path)
        elif self.ckpt_path.exists() and not cfg.overwrite:
            raise FinetuneError(
                f"{cfg.out_dir}: already holds a fine-tuning run; resume it or overwrite it"
            )
        if cfg.freeze_encoder:
            self.net.freeze_encoder()
        self.optimizer = torch.optim.AdamW(
            param_groups(self.net, cfg.lr, cfg.weight_decay, cfg.layer_decay), betas=cfg.betas
        )
        total, warmup, min_ratio = cfg.total_steps, cfg.warmup_steps, cfg.min_lr / cfg.lr
        head, late = cfg.head_steps, total - cfg.head_steps

        def head_factor(s: int) -> float:
            return lr_factor(s, total, warmup, min_ratio)

        def backbone_factor(s: int) -> float:  # its own schedule after the head-only steps
            return 0.0 if s < head else lr_factor(s - head, late, warmup, min_ratio)

        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer,
            [
                backbone_factor if g["backbone"] else head_factor
                for g in self.optimizer.param_groups
            ],
        )
        self.weights = None
        if cfg.class_weights is not None:
            self.weights = torch.tensor(cfg.class_weights, dtype=torch.float32, device=self.device)
        if state is not None:
            self._restore(state)
        self.runner: torch.nn.Module = self.net
        if self.ctx.distributed:
            from torch.nn.parallel import DistributedDataParallel

            # Buffers are fixed sin-cos positions, the same on every rank: no sync per forward.
            self.runner = DistributedDataParallel(
                self.net,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                forward_sync_buffers=False,
                find_unused_parameters=cfg.head_steps > 0,  # the backbone idles at first
            )

    def _restore(self, state: dict[str, Any]) -> None:
        # Through from_dict, so a field added since (with its default) does not count as a change.
        if SegNetConfig.from_dict(state["net_config"]).to_dict() != self.net.config.to_dict():
            raise FinetuneError(f"{self.ckpt_path}: checkpoint of another network than this run's")
        stored = {**_CONFIG_DEFAULTS, **state["finetune_config"]}
        now = self.cfg.to_dict()
        diff = [
            f"{k}: {stored.get(k)!r} -> {now[k]!r}" for k in RESUME_KEYS if stored.get(k) != now[k]
        ]
        if diff:
            raise FinetuneError(
                f"{self.ckpt_path}: resuming exactly needs the same schedule; changed {'; '.join(diff)}"
            )
        self.net.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        self.epoch = int(state["epoch"])
        self.batch_in_epoch = int(state["batches_in_epoch"])
        self.history = list(state["history"])
        self.init = state["init"]
        torch.set_rng_state(state["rng_torch"])

    def _checkpoint(self) -> None:
        if not self.ctx.is_main:
            return
        save_checkpoint(
            self.ckpt_path,
            {
                "format": FINETUNE_FORMAT,
                "checkpoint_version": FINETUNE_VERSION,
                "net_config": self.net.config.to_dict(),
                "finetune_config": self.cfg.to_dict(),
                "init": self.init,
                "model": self.net.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "step": self.step,
                "epoch": self.epoch,
                "batches_in_epoch": self.batch_in_epoch,
                "history": self.history,
                "rng_torch": torch.get_rng_state(),
                "extra": self.extra,
            },
        )

    def _train_step(self, batch: Mapping[str, Tensor]) -> float:
        lidar = batch["lidar"].to(self.device, non_blocking=True)
        valid = batch["valid"].to(self.device, non_blocking=True)
        label = batch["label"].to(self.device, non_blocking=True)
        camera = batch_camera(batch, self.net, self.device)
        self.net.train()
        self.net.encoder_frozen = self.cfg.freeze_encoder or self.step < self.cfg.head_steps
        loss = segmentation_loss(self.runner(lidar, valid, camera), label, self.weights)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(
                [p for p in self.net.parameters() if p.requires_grad], self.cfg.grad_clip
            )
        self.optimizer.step()
        self.scheduler.step()
        if self.ctx.distributed:
            return (
                all_reduce_sum([float(loss.detach())], self.ctx, self.device)[0]
                / self.ctx.world_size
            )
        return float(loss.detach())

    def _after_step(self, loss: float) -> None:
        cfg = self.cfg
        if self.step % cfg.log_every == 0 or self.step == cfg.total_steps:
            lr = self.optimizer.param_groups[-1]["lr"]  # the head's group: lr_scale 1
            self.history.append({"step": self.step, "loss": loss, "lr": lr})
        if self.step == cfg.total_steps or (
            cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0
        ):
            self._checkpoint()
        self.hooks.on_step(self.step, loss)

    def run(self) -> FinetuneResult:
        self._setup()
        while self.step < self.cfg.total_steps:
            seen = 0
            for i, batch in enumerate(self.batches(self.epoch)):
                seen += 1
                if i < self.batch_in_epoch:
                    continue  # trained on before the interruption
                loss = self._train_step(batch)
                self.step, self.batch_in_epoch = self.step + 1, i + 1
                if not math.isfinite(loss):
                    raise FinetuneError(
                        f"{self.cfg.out_dir}: loss became {loss} at step {self.step}"
                    )
                self._after_step(loss)
                if self.step >= self.cfg.total_steps:
                    break
            else:
                if seen == 0:
                    raise FinetuneError(f"{self.cfg.out_dir}: epoch {self.epoch} has no batches")
                self.epoch, self.batch_in_epoch = self.epoch + 1, 0
        if not self.ckpt_path.is_file():
            self._checkpoint()  # resumed at the very end: keep a checkpoint in RUN_DIR
        return FinetuneResult(self.net, self.step, self.history, self.ckpt_path, self.extra)


def load_finetune_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a `finetune.pt` (weights-only unpickling).

    Raises:
        CheckpointError: missing, unreadable, or not a fine-tuning checkpoint of this version.
    """
    path = Path(path)
    if path.is_dir():
        path = path / FINETUNE_NAME
    if not path.is_file():
        raise CheckpointError(f"{path}: no fine-tuning checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # unpickling and I/O errors alike: the file is not usable
        raise CheckpointError(f"{path}: unreadable checkpoint: {err}") from None
    if not isinstance(state, dict) or state.get("format") != FINETUNE_FORMAT:
        raise CheckpointError(f"{path}: not an mf360 fine-tuning checkpoint")
    if state.get("checkpoint_version") != FINETUNE_VERSION:
        raise CheckpointError(
            f"{path}: fine-tuning checkpoint version {state.get('checkpoint_version')}, "
            f"this mf360 reads version {FINETUNE_VERSION}"
        )
    return state


def load_segmentation_net(path: str | Path) -> tuple[SegmentationNet, dict[str, Any]]:
    """The trained network of a `finetune.pt` (on CPU, eval mode) and the checkpoint's `extra`."""
    state = load_finetune_checkpoint(path)
    net = SegmentationNet(SegNetConfig.from_dict(state["net_config"]))
    net.load_state_dict(state["model"])
    return net.eval(), dict(state["extra"])
