"""What makes a training run resumable: the checkpoint it writes and restores, its files.

`RunState` is the part of the training loop (`mf360.train.loop`) that reads and writes RUN_DIR:
checkpoint.pt (every rank takes part, rank 0 writes), config.json, metrics.csv, and the finite
check that runs before each of those writes, so a NaN never overwrites a good checkpoint.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch

from mf360._io import write_text_atomic
from mf360.shards.normalize import NormStats
from mf360.shards.record import SCHEMA_VERSION
from mf360.train.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    check_resume,
    load_checkpoint,
    manifest_digest,
    save_checkpoint,
)
from mf360.train.config import RESUME_KEYS, TrainConfig
from mf360.train.distributed import DistContext, all_gather_floats, all_reduce_sum
from mf360.train.hooks import NonFiniteError, TrainError, TrainHooks
from mf360.train.metrics import write_metrics_csv


class RunState:
    """The state of a run that a checkpoint carries, and the RUN_DIR files; `_Run` sets it up."""

    cfg: TrainConfig
    ctx: DistContext
    device: torch.device
    hooks: TrainHooks
    out_dir: Path
    ckpt_path: Path
    manifest: dict[str, Any]
    stats: NormStats
    model: torch.nn.Module
    model_config: Any
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    total_steps: int
    steps_per_epoch: list[int]
    step: int
    epoch: int
    batch_in_epoch: int
    saved_step: int | None  # step of the checkpoint on disk (None: none yet)
    history: list[dict[str, Any]]
    loss_sum: float
    loss_count: float

    def _resume_state(self) -> dict[str, Any] | None:
        """The checkpoint to resume, None for a fresh run; refuses to overwrite one unasked."""
        if self.cfg.resume:
            if not self.ckpt_path.is_file():
                raise TrainError(f"{self.ckpt_path}: nothing to resume (no checkpoint in RUN_DIR)")
            return load_checkpoint(self.ckpt_path)
        if self.ckpt_path.exists() and not self.cfg.overwrite:
            raise TrainError(
                f"{self.out_dir}: already holds a checkpoint; pass --resume to continue it or --overwrite to start again"
            )
        return None

    def _restore(self, state: dict[str, Any]) -> None:
        check_resume(
            state,
            self.cfg.preset,
            self.model_config.to_dict(),
            {k: getattr(self.cfg, k) for k in RESUME_KEYS},
            self.ctx.world_size,
            self.manifest,
            self.ckpt_path,
        )
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        self.saved_step = self.step
        self.epoch = int(state["epoch"])
        self.batch_in_epoch = int(state["batches_in_epoch"])
        self.history = list(state["history"])
        self.loss_sum, self.loss_count = (float(v) for v in state["epoch_loss"][self.ctx.rank])
        torch.set_rng_state(state["rng_torch"])
        if self.device.type == "cuda" and state["rng_cuda"]:
            torch.cuda.set_rng_state_all(state["rng_cuda"])

    def _write_config(self) -> None:
        info = {
            "train": self.cfg.to_dict(),
            "model": self.model_config.to_dict(),
            "preset": self.cfg.preset,
            "world_size": self.ctx.world_size,
            "device": str(self.device),
            "schema_version": SCHEMA_VERSION,
            "manifest_sha256": manifest_digest(self.manifest),
            "total_steps": self.total_steps,
            "steps_per_epoch": self.steps_per_epoch,
        }
        write_text_atomic(self.out_dir / "config.json", json.dumps(info, indent=2) + "\n")

    def _checkpoint(self) -> None:
        # Every rank takes part (all-gather of the loss sums); only rank 0 writes.
        epoch_loss = all_gather_floats([self.loss_sum, self.loss_count], self.ctx, self.device)
        if not self.ctx.is_main:
            return
        state = {
            "format": CHECKPOINT_FORMAT,
            "checkpoint_version": CHECKPOINT_VERSION,
            "schema_version": SCHEMA_VERSION,
            "preset": self.cfg.preset,
            "model_config": self.model_config.to_dict(),
            "train_config": self.cfg.to_dict(),
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step,
            "epoch": self.epoch,
            "batches_in_epoch": self.batch_in_epoch,
            "epoch_loss": epoch_loss,
            "rng_torch": torch.get_rng_state(),
            "rng_cuda": torch.cuda.get_rng_state_all() if self.device.type == "cuda" else [],
            "data_seed": self.cfg.seed,
            "world_size": self.ctx.world_size,
            "stats": self.stats.to_dict(),
            "tensors": self.manifest["tensors"],
            "manifest_sha256": manifest_digest(self.manifest),
            "history": self.history,
        }
        save_checkpoint(self.ckpt_path, state)
        self.saved_step = self.step
        self.hooks.on_checkpoint(self.ckpt_path, self.step)

    def _check_finite(self, loss: float, weights: bool) -> None:
        """Stop (on every rank alike) if the loss or, with `weights`, any weight is not finite."""
        bad_loss = not math.isfinite(loss)
        bad_weights = weights and not bool(
            torch.stack([torch.isfinite(p).all() for p in self.model.parameters()]).all()
        )
        flags = all_reduce_sum([float(bad_loss), float(bad_weights)], self.ctx, self.device)
        if not any(flags):
            return
        what = "the training loss" if flags[0] else "the weights"
        kept = (
            f"{self.ckpt_path} still holds step {self.saved_step} (the one before it: "
            f"{self.ckpt_path.with_name('checkpoint.prev.pt').name})"
            if self.saved_step is not None
            else "no checkpoint was written"
        )
        raise NonFiniteError(
            f"step {self.step}: {what} became NaN or infinite; training stopped and nothing was "
            f"overwritten: {kept}. Try a lower --lr, --grad-clip, or --warmup-steps"
        )

    def _write_metrics(self, partial: dict[str, Any] | None = None) -> None:
        if self.ctx.is_main:
            write_metrics_csv(
                self.out_dir / "metrics.csv", self.history + ([partial] if partial else [])
            )
