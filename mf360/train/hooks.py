"""What a training run reports: its errors, progress logs, callbacks and result."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch


class TrainError(ValueError):
    """A run cannot start as asked (RUN_DIR in use, nothing to resume, empty split); names the path."""


class NonFiniteError(TrainError):
    """The loss or the weights became NaN / infinite; training stopped before writing anything."""


@dataclass(frozen=True)
class StepLog:
    """A progress report, every `log_every` steps.

    Attributes:
        step: optimiser steps done; total_steps: planned.
        epoch: 0-based epoch; batch, batches: position in it.
        loss: mean train loss of this rank since the last report.
        lr: learning rate of the next step (read after the scheduler stepped).
        samples_per_s: over all ranks, since the last report.
        data_wait_frac: share of the interval spent waiting for the loader.
    """

    step: int
    total_steps: int
    epoch: int
    batch: int
    batches: int
    loss: float
    lr: float
    samples_per_s: float
    data_wait_frac: float


class TrainHooks:
    """Callbacks of `train`; override what you need. Called on every rank (the CLI gives rank > 0 none)."""

    def on_start(self, info: dict[str, Any]) -> None:
        """Once: total_steps, start_step, steps per epoch, parameter count, device, world_size."""

    def on_batch(self, step: int, batch: dict[str, Any]) -> None:
        """Every step, with the batch about to be trained on (before the step)."""

    def on_step(self, log: StepLog) -> None:
        """Every `log_every` steps."""

    def on_epoch(self, row: dict[str, Any]) -> None:
        """After each epoch (or the partial one a `max_steps` stop ends), with its metrics row."""

    def on_checkpoint(self, path: Path, step: int) -> None:
        """After rank 0 wrote a checkpoint."""


@dataclass
class TrainResult:
    """What a run produced.

    Attributes:
        model: the trained network (unwrapped, on the training device).
        step: optimiser steps done.
        history: metrics rows (finished epochs, then a partial one if `max_steps` stopped mid-epoch).
        checkpoint: RUN_DIR/checkpoint.pt.
        samples_per_s: training throughput of this session over all ranks (loader waits included).
        data_wait_frac: share of this session's training time spent waiting for data.
    """

    model: torch.nn.Module
    step: int
    history: list[dict[str, Any]]
    checkpoint: Path
    samples_per_s: float = math.nan
    data_wait_frac: float = math.nan
    extra: dict[str, Any] = field(default_factory=dict)
