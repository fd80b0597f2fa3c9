"""The training loop: AdamW, per-step cosine schedule with warm-up, DDP, exact resume.

Exact resume rests on three facts: the data stream is a pure function of (seed, epoch) and the
process layout (`ShardDataset`), so a resumed run skips the batches of the epoch it already
consumed; the mask noise of step s on rank r is drawn from a generator seeded by (seed, s, r),
so no generator state needs saving; model, optimiser, scheduler, the torch RNG and the epoch's
loss sums are in the checkpoint. On CPU, with `deterministic`, a run killed part-way and resumed
ends with the same weights as one that was not.

Only rank 0 writes files (checkpoint.pt, metrics.csv, config.json); every rank reads the
checkpoint on resume. Callers observe progress through `TrainHooks`.

metrics.csv has one row per epoch (columns `mf360.train.metrics.METRICS_COLUMNS`): `epoch` counts
finished epochs (1 after the first); a fractional value marks the partial epoch a `max_steps`
stop ended. `train_loss` is the mean step loss over all ranks; `val_loss`, `ssim_full_input`,
`ssim_no_cam` score the validation split with camera features and without (camera zeroed, same
masks), as `mf360 evaluate` does for inputs `camera` and `camera_zeros` (without the Chamfer
distance). The two SSIM columns keep the paper's names but hold `ms_ssim_masked` (MS-SSIM over the
valid pixels of masked patches only) and `val_range_mae_m` is `range_mae_masked_m`. The rows live in the
checkpoint too, so a resumed run rewrites the same file.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from mf360._lock import exclusive_folder
from mf360.shards.manifest import MANIFEST_NAME, ManifestError, manifest_specs, read_manifest
from mf360.shards.normalize import NormStats, normalize_camera, normalize_lidar
from mf360.train.assemble import lr_factor, make_datasets, make_optimizer, wrap_model
from mf360.train.checkpoint import (
    CHECKPOINT_NAME,
    CheckpointError,
    remove_stale_temps,
)
from mf360.train.config import TrainConfig
from mf360.train.distributed import (
    DistContext,
    all_reduce_sum,
    destroy_process_group,
    init_process_group,
    resolve_device,
)
from mf360.train.hooks import NonFiniteError, StepLog, TrainError, TrainHooks, TrainResult
from mf360.train.resume import RunState
from mf360.train.validation import validate


def step_seed(seed: int, step: int, rank: int) -> int:
    """Seed of the mask noise of (step, rank)."""
    return int(np.random.SeedSequence([seed, step, rank]).generate_state(1)[0])


def train(
    config: TrainConfig,
    ctx: DistContext | None = None,
    hooks: TrainHooks | None = None,
    init_method: str | None = None,
) -> TrainResult:
    """Train (or resume) a run as `config` says.

    Args:
        config: the run.
        ctx: this process's rank; None = a single process.
        hooks: progress callbacks.
        init_method: process-group rendezvous (default torchrun's `env://`).
    """
    ctx = DistContext() if ctx is None else ctx
    device = resolve_device(config.device, ctx)
    created = init_process_group(ctx, device, init_method)
    try:
        run = _Run(config, ctx, device, hooks or TrainHooks())
        with run.held:  # RUN_DIR's lock, from the run's first write (`_start`) to its end
            return run.run()
    finally:
        if created:
            destroy_process_group()


@dataclass
class _Interval:
    """Loader wait and optimiser steps since `start_s` (a `time.perf_counter` reading)."""

    start_s: float
    wait_s: float = 0.0
    steps: int = 0


class _Run(RunState):
    def __init__(
        self, config: TrainConfig, ctx: DistContext, device: torch.device, hooks: TrainHooks
    ) -> None:
        self.cfg = config
        self.ctx = ctx
        self.device = device
        self.held = contextlib.ExitStack()  # what `train` releases at the end (RUN_DIR's lock)
        self.hooks = hooks
        self.out_dir = Path(config.out_dir)
        self.ckpt_path = self.out_dir / CHECKPOINT_NAME
        self.amp = config.amp and device.type == "cuda"
        self.samples_per_step = config.batch_size * ctx.world_size

    # -- set-up ------------------------------------------------------------------------------

    def _setup(self) -> None:
        from mf360.model import MaskedFusion360, get_config

        cfg = self.cfg
        self.manifest = read_manifest(cfg.shards_dir)
        try:
            self.stats = NormStats.from_manifest(self.manifest)
        except ManifestError as err:
            raise ManifestError(f"{Path(cfg.shards_dir) / MANIFEST_NAME}: {err}") from None
        specs = manifest_specs(self.manifest)
        state = self._resume_state()

        if self.device.type == "cpu" and cfg.deterministic:
            torch.use_deterministic_algorithms(True)
        torch.manual_seed(cfg.seed)
        # Sizes and the input channel count come from the data (mf360/channels.py).
        sizes: dict[str, Any] = {
            "lidar_size": tuple(specs["range_m"].shape),
            "lidar_channels": len(self.stats.lidar_channels),
        }
        if "camera" in specs:
            sizes["camera_size"] = tuple(specs["camera"].shape[:2])
        self.model_config = get_config(cfg.preset, **sizes, **cfg.model_overrides())
        if "camera" not in specs and self.model_config.fusion != "none":
            raise TrainError(
                f"{cfg.shards_dir}: the shards hold no camera images (converted with --cameras none); "
                "only a LiDAR-only model trains on them (--fusion none)"
            )
        self.model = MaskedFusion360(self.model_config).to(self.device)
        if cfg.init_from and state is None:
            from mf360.train.init_weights import load_init_weights

            load_init_weights(self.model, cfg.init_from, self.model_config.to_dict())
        self.train_ds, self.val_ds = make_datasets(cfg, self.manifest, self.ctx)
        self.steps_per_epoch = [self.train_ds.batches_in_epoch(e) for e in range(cfg.epochs)]
        total = sum(self.steps_per_epoch)
        self.total_steps = total if cfg.max_steps is None else min(total, cfg.max_steps)
        self.optimizer, self.scheduler = make_optimizer(self.model, cfg, self.total_steps)

        self.step, self.epoch, self.batch_in_epoch = 0, 0, 0
        self.saved_step: int | None = None  # step of the checkpoint on disk (None: none yet)
        self.history: list[dict[str, Any]] = []
        self.loss_sum, self.loss_count = 0.0, 0.0
        if state is not None:
            self._restore(state)

        self.wrapped = wrap_model(self.model, self.ctx, self.device)
        self.runner = torch.compile(self.wrapped) if cfg.compile else self.wrapped

    # -- steps -------------------------------------------------------------------------------

    def _train_step(self, batch: dict[str, Any]) -> torch.Tensor:
        lidar, valid = normalize_lidar(
            batch["lidar"].to(self.device, non_blocking=True), self.stats
        )
        camera = None  # LiDAR-only shards: a LiDAR-only model (checked in _setup)
        if "camera" in batch:
            camera = normalize_camera(
                batch["camera"].to(self.device, non_blocking=True),
                batch["camera_valid"].to(self.device, non_blocking=True),
                self.stats,
            )
        gen = torch.Generator(device=self.device).manual_seed(
            step_seed(self.cfg.seed, self.step, self.ctx.rank)
        )
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            out = self.runner(lidar, valid, camera, mask_ratio=self.cfg.mask_ratio, generator=gen)
        self.optimizer.zero_grad(set_to_none=True)
        out.loss.backward()
        if self.cfg.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        return out.loss.detach()

    def _validate(self) -> dict[str, float]:
        if self.val_ds is None:
            return {}
        return validate(
            self.model,
            self.val_ds,
            self.stats,
            self.device,
            self.ctx,
            seed=self.cfg.seed,
            max_batches=self.cfg.val_max_batches,
            amp=self.amp,
        )

    def _epoch_row(
        self,
        epoch: int,
        batches_done: int,
        batches: int,
        elapsed_s: float,
        samples: int,
        wait_s: float,
    ) -> dict[str, Any]:
        loss_sum, count = all_reduce_sum([self.loss_sum, self.loss_count], self.ctx, self.device)
        row: dict[str, Any] = {
            "epoch": epoch + 1
            if batches_done >= batches
            else round(epoch + batches_done / batches, 4),
            "step": self.step,
            "train_loss": loss_sum / count if count else math.nan,
            "lr": self.optimizer.param_groups[0]["lr"],
            "samples_per_s": samples / elapsed_s if elapsed_s > 0 else math.nan,
            "data_wait_frac": wait_s / elapsed_s if elapsed_s > 0 else math.nan,
            "time_s": elapsed_s,
        }
        row.update(self._validate())
        return row

    # -- the loop ----------------------------------------------------------------------------

    def run(self) -> TrainResult:
        self._setup()
        self._start()
        session_s, session_wait_s, session_steps = 0.0, 0.0, 0
        partial = None
        while self.epoch < self.cfg.epochs and self.step < self.total_steps:
            epoch, batches = self.epoch, self.steps_per_epoch[self.epoch]
            meter = self._train_epoch(epoch, batches)
            elapsed_s = time.perf_counter() - meter.start_s
            session_s += elapsed_s
            session_wait_s += meter.wait_s
            session_steps += meter.steps
            partial = self._end_epoch(epoch, batches, meter, elapsed_s)
        return TrainResult(
            model=self.model,
            step=self.step,
            history=self.history + ([partial] if partial else []),
            checkpoint=self.ckpt_path,
            samples_per_s=session_steps * self.samples_per_step / session_s
            if session_s > 0
            else math.nan,
            data_wait_frac=session_wait_s / session_s if session_s > 0 else math.nan,
        )

    def _start(self) -> None:
        """Rank 0 prepares RUN_DIR and writes config.json; every rank tells its hooks the plan."""
        if self.ctx.is_main:
            # One writer per RUN_DIR (mf360._lock), taken once the data and checkpoint are
            # known good and before the first write; held until `train` returns.
            self.held.enter_context(exclusive_folder(self.out_dir, "train"))
            remove_stale_temps(self.out_dir)  # left by a run killed while writing
            self._write_config()
        self.hooks.on_start(
            {
                "total_steps": self.total_steps,
                "start_step": self.step,
                "steps_per_epoch": self.steps_per_epoch,
                "parameters": sum(p.numel() for p in self.model.parameters()),
                "device": str(self.device),
                "world_size": self.ctx.world_size,
                "model_config": self.model_config.to_dict(),
            }
        )

    def _epoch_loader(self, epoch: int) -> DataLoader:
        """The loader of `epoch`, skipping the batches a resumed run already trained on."""
        cfg = self.cfg
        self.train_ds.set_epoch(epoch, skip_batches=self.batch_in_epoch)
        return DataLoader(
            self.train_ds,
            batch_size=None,
            num_workers=cfg.num_workers,
            pin_memory=self.device.type == "cuda",
            prefetch_factor=4 if cfg.num_workers else None,
        )

    def _train_epoch(self, epoch: int, batches: int) -> _Interval:
        """Train the rest of `epoch` (`batches` steps in all), or up to `total_steps`.

        Logs every `log_every` steps, checkpoints every `checkpoint_every` steps inside the
        epoch, and checks the epoch's loss sum and weights are finite at its end.

        Returns:
            the epoch's loader wait and steps since its start.
        """
        cfg = self.cfg
        loader = self._epoch_loader(epoch)
        meter = _Interval(time.perf_counter())
        log = _Interval(meter.start_s)
        log_loss = torch.zeros((), dtype=torch.float64, device=self.device)
        loss_acc = torch.tensor(self.loss_sum, dtype=torch.float64, device=self.device)
        self.model.train()
        it = iter(loader)
        while self.step < self.total_steps and self.batch_in_epoch < batches:
            batch, wait = self._next_batch(it, epoch, batches)
            meter.wait_s += wait
            log.wait_s += wait
            self.hooks.on_batch(self.step, batch)
            loss = self._train_step(batch)
            loss_acc += loss
            log_loss += loss
            self.loss_count += 1
            self.step += 1
            self.batch_in_epoch += 1
            meter.steps += 1
            log.steps += 1
            if self.step % cfg.log_every == 0 or self.step == self.total_steps:
                log = self._log_step(epoch, batches, log, log_loss)
            epoch_done = self.batch_in_epoch >= batches
            if cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0 and not epoch_done:
                self.loss_sum = float(loss_acc)
                self._check_finite(self.loss_sum, weights=True)
                self._checkpoint()
        del it
        self.loss_sum = float(loss_acc)
        self._check_finite(self.loss_sum, weights=True)  # before validation and any write
        return meter

    def _next_batch(self, it: Any, epoch: int, batches: int) -> tuple[dict[str, Any], float]:
        """The next batch and the seconds spent waiting for it."""
        t0 = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            raise RuntimeError(
                f"loader ended after {self.batch_in_epoch} of {batches} batches of epoch {epoch}"
            ) from None
        return batch, time.perf_counter() - t0

    def _log_step(
        self, epoch: int, batches: int, log: _Interval, log_loss: torch.Tensor
    ) -> _Interval:
        """Report the steps since the last report to the hooks; returns the next interval."""
        now = time.perf_counter()
        logged = float(log_loss) / log.steps
        self._check_finite(logged, weights=False)
        span_s = max(now - log.start_s, 1e-9)
        self.hooks.on_step(
            StepLog(
                step=self.step,
                total_steps=self.total_steps,
                epoch=epoch,
                batch=self.batch_in_epoch,
                batches=batches,
                loss=logged,
                lr=self.optimizer.param_groups[0]["lr"],
                samples_per_s=log.steps * self.samples_per_step / span_s,
                data_wait_frac=log.wait_s / span_s,
            )
        )
        log_loss.zero_()
        return _Interval(now)

    def _end_epoch(
        self, epoch: int, batches: int, meter: _Interval, elapsed_s: float
    ) -> dict[str, Any] | None:
        """Metrics row, metrics.csv and checkpoint after an epoch or a `max_steps` stop.

        Returns:
            the row of a partial epoch (stopped by `max_steps`, resumable from here), else None.
        """
        row = self._epoch_row(
            epoch,
            self.batch_in_epoch,
            batches,
            elapsed_s,
            meter.steps * self.samples_per_step,
            meter.wait_s,
        )
        partial = None
        if self.batch_in_epoch >= batches:
            self.history.append(row)
            self.epoch, self.batch_in_epoch = epoch + 1, 0
            self.loss_sum, self.loss_count = 0.0, 0.0
        else:
            partial = row
        self._write_metrics(partial)
        self._checkpoint()
        self.hooks.on_epoch(row)
        return partial


__all__ = [
    "CheckpointError",
    "NonFiniteError",
    "StepLog",
    "TrainError",
    "TrainHooks",
    "TrainResult",
    "lr_factor",
    "train",
]
