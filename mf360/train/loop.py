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

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader

from mf360._io import write_text_atomic
from mf360.shards.dataset import ShardDataset
from mf360.shards.manifest import (
    MANIFEST_NAME,
    ManifestError,
    manifest_specs,
    read_manifest,
    split_rows,
)
from mf360.shards.normalize import NormStats, normalize_camera, normalize_lidar
from mf360.shards.record import SCHEMA_VERSION
from mf360.train.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_NAME,
    CHECKPOINT_VERSION,
    CheckpointError,
    check_resume,
    load_checkpoint,
    manifest_digest,
    remove_stale_temps,
    save_checkpoint,
)
from mf360.train.config import RESUME_KEYS, TrainConfig
from mf360.train.distributed import (
    DistContext,
    all_reduce_sum,
    destroy_process_group,
    init_process_group,
    resolve_device,
)
from mf360.train.evaluate import EvalSums, evaluate_batches
from mf360.train.metrics import check_ssim_size, write_metrics_csv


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


def lr_factor(step: int, total_steps: int, warmup_steps: int, min_ratio: float) -> float:
    """Multiplier of the peak lr for optimiser step `step` (0-based): linear warm-up, then cosine to `min_ratio`."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min((step - warmup_steps) / max(total_steps - warmup_steps, 1), 1.0)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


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
        return _Run(config, ctx, device, hooks or TrainHooks()).run()
    finally:
        if created:
            destroy_process_group()


class _Run:
    def __init__(
        self, config: TrainConfig, ctx: DistContext, device: torch.device, hooks: TrainHooks
    ) -> None:
        self.cfg = config
        self.ctx = ctx
        self.device = device
        self.hooks = hooks
        self.out_dir = Path(config.out_dir)
        self.ckpt_path = self.out_dir / CHECKPOINT_NAME
        self.amp = config.amp and device.type == "cuda"

    # -- set-up ------------------------------------------------------------------------------

    def _setup(self) -> None:
        from mf360.model import MaskedFusion360, get_config

        cfg, ctx = self.cfg, self.ctx
        self.manifest = read_manifest(cfg.shards_dir)
        try:
            self.stats = NormStats.from_manifest(self.manifest)
        except ManifestError as err:
            raise ManifestError(f"{Path(cfg.shards_dir) / MANIFEST_NAME}: {err}") from None
        specs = manifest_specs(self.manifest)
        state = None
        if cfg.resume:
            if not self.ckpt_path.is_file():
                raise TrainError(f"{self.ckpt_path}: nothing to resume (no checkpoint in RUN_DIR)")
            state = load_checkpoint(self.ckpt_path)
        elif self.ckpt_path.exists() and not cfg.overwrite:
            raise TrainError(
                f"{self.out_dir}: already holds a checkpoint; pass --resume to continue it or --overwrite to start again"
            )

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

        self.train_ds = ShardDataset(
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
            manifest=self.manifest,
            allow_incomplete=cfg.allow_incomplete,
        )
        self.val_ds = None
        val_split = cfg.val_split
        # An unknown name is an error (ManifestError); an empty split means no validation.
        if val_split and split_rows(cfg.shards_dir, self.manifest, val_split) > 0:
            self.val_ds = ShardDataset(
                cfg.shards_dir,
                val_split,
                cfg.eval_batch_size or cfg.batch_size,
                shuffle=False,
                drop_last=False,
                rank=ctx.rank,
                world_size=ctx.world_size,
                manifest=self.manifest,
                allow_incomplete=cfg.allow_incomplete,
            )
        if self.val_ds is not None:
            # Fail now, not after the first epoch, where MS-SSIM cannot score these panoramas.
            h, w = self.manifest["tensors"]["range_m"]["shape"]
            try:
                check_ssim_size(h, w)
            except ValueError as err:
                raise TrainError(
                    f"{cfg.shards_dir}: {err}; pass --val-split '' to train without validation"
                ) from None
        self.steps_per_epoch = [self.train_ds.batches_in_epoch(e) for e in range(cfg.epochs)]
        total = sum(self.steps_per_epoch)
        self.total_steps = total if cfg.max_steps is None else min(total, cfg.max_steps)

        self.optimizer = torch.optim.AdamW(
            self.model.param_groups(cfg.weight_decay), lr=cfg.lr, betas=cfg.betas
        )
        total_steps, warmup, min_ratio = self.total_steps, cfg.warmup_steps, cfg.min_lr / cfg.lr

        def schedule(step: int) -> float:
            return lr_factor(step, total_steps, warmup, min_ratio)

        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, schedule)

        self.step, self.epoch, self.batch_in_epoch = 0, 0, 0
        self.saved_step: int | None = None  # step of the checkpoint on disk (None: none yet)
        self.history: list[dict[str, Any]] = []
        self.loss_sum, self.loss_count = 0.0, 0.0
        if state is not None:
            self._restore(state)

        if ctx.distributed:
            from torch.nn.parallel import DistributedDataParallel

            # Buffers are fixed sin-cos positions: nothing to broadcast.
            self.wrapped: torch.nn.Module = DistributedDataParallel(
                self.model,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                broadcast_buffers=False,
            )
        else:
            self.wrapped = self.model
        self.runner = torch.compile(self.wrapped) if cfg.compile else self.wrapped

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

    # -- files -------------------------------------------------------------------------------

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
        local = torch.tensor([self.loss_sum, self.loss_count], dtype=torch.float64)
        if self.ctx.distributed:
            import torch.distributed as dist

            gathered = [torch.zeros_like(local) for _ in range(self.ctx.world_size)]
            if self.device.type == "cuda":
                gathered = [g.to(self.device) for g in gathered]
                dist.all_gather(gathered, local.to(self.device))
            else:
                dist.all_gather(gathered, local)
            epoch_loss = [g.cpu().tolist() for g in gathered]
        else:
            epoch_loss = [local.tolist()]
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
        unprojection = None  # Chamfer is for `mf360 evaluate`; per-epoch validation stays fast.
        loader = DataLoader(self.val_ds, batch_size=None, num_workers=0)
        # The paper's two columns, now the masked metric (docs/evaluation.md): the frame's own
        # camera and zeros after normalisation, on the same masks.
        inputs = ("camera",) if self.model.config.fusion == "none" else ("camera", "camera_zeros")
        sums = evaluate_batches(
            self.model,
            loader,
            self.stats,
            self.device,
            inputs=inputs,
            seed=self.cfg.seed,
            max_batches=self.cfg.val_max_batches,
            unprojection=unprojection,
            amp=self.amp,
            authors=False,  # the authors' patch-matrix MS-SSIM is for `mf360 evaluate`
        )
        summary = EvalSums.from_values(
            all_reduce_sum(sums.values(), self.ctx, self.device), inputs
        ).summary()
        full, none = summary["camera"], summary[inputs[-1]]
        return {
            "val_loss": full["loss"],
            "val_loss_no_cam": none["loss"],
            "ssim_full_input": full["ms_ssim_masked"],
            "ssim_no_cam": none["ms_ssim_masked"],
            "val_range_mae_m": full["range_mae_masked_m"],
        }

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
        cfg, ctx = self.cfg, self.ctx
        if ctx.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            remove_stale_temps(self.out_dir)  # left by a run killed while writing
            self._write_config()
        self.hooks.on_start(
            {
                "total_steps": self.total_steps,
                "start_step": self.step,
                "steps_per_epoch": self.steps_per_epoch,
                "parameters": sum(p.numel() for p in self.model.parameters()),
                "device": str(self.device),
                "world_size": ctx.world_size,
                "model_config": self.model_config.to_dict(),
            }
        )
        samples_per_step = cfg.batch_size * ctx.world_size
        session_time, session_wait, session_steps = 0.0, 0.0, 0
        partial = None
        while self.epoch < cfg.epochs and self.step < self.total_steps:
            epoch, batches = self.epoch, self.steps_per_epoch[self.epoch]
            self.train_ds.set_epoch(epoch, skip_batches=self.batch_in_epoch)
            loader = DataLoader(
                self.train_ds,
                batch_size=None,
                num_workers=cfg.num_workers,
                pin_memory=self.device.type == "cuda",
                prefetch_factor=4 if cfg.num_workers else None,
            )
            epoch_start, epoch_wait, epoch_steps = time.perf_counter(), 0.0, 0
            log_start, log_wait, log_steps = epoch_start, 0.0, 0
            log_loss = torch.zeros((), dtype=torch.float64, device=self.device)
            loss_acc = torch.tensor(self.loss_sum, dtype=torch.float64, device=self.device)
            self.model.train()
            it = iter(loader)
            while self.step < self.total_steps and self.batch_in_epoch < batches:
                t0 = time.perf_counter()
                try:
                    batch = next(it)
                except StopIteration:
                    raise RuntimeError(
                        f"loader ended after {self.batch_in_epoch} of {batches} batches of epoch {epoch}"
                    ) from None
                wait = time.perf_counter() - t0
                epoch_wait += wait
                log_wait += wait
                self.hooks.on_batch(self.step, batch)
                loss = self._train_step(batch)
                loss_acc += loss
                log_loss += loss
                self.loss_count += 1
                self.step += 1
                self.batch_in_epoch += 1
                epoch_steps += 1
                log_steps += 1
                if self.step % cfg.log_every == 0 or self.step == self.total_steps:
                    now = time.perf_counter()
                    logged = float(log_loss) / log_steps
                    self._check_finite(logged, weights=False)
                    self.hooks.on_step(
                        StepLog(
                            step=self.step,
                            total_steps=self.total_steps,
                            epoch=epoch,
                            batch=self.batch_in_epoch,
                            batches=batches,
                            loss=logged,
                            lr=self.optimizer.param_groups[0]["lr"],
                            samples_per_s=log_steps * samples_per_step / max(now - log_start, 1e-9),
                            data_wait_frac=log_wait / max(now - log_start, 1e-9),
                        )
                    )
                    log_start, log_wait, log_steps = now, 0.0, 0
                    log_loss.zero_()
                epoch_done = self.batch_in_epoch >= batches
                if (
                    cfg.checkpoint_every
                    and self.step % cfg.checkpoint_every == 0
                    and not epoch_done
                ):
                    self.loss_sum = float(loss_acc)
                    self._check_finite(self.loss_sum, weights=True)
                    self._checkpoint()
            del it
            self.loss_sum = float(loss_acc)
            self._check_finite(self.loss_sum, weights=True)  # before validation and any write
            elapsed = time.perf_counter() - epoch_start
            session_time += elapsed
            session_wait += epoch_wait
            session_steps += epoch_steps
            row = self._epoch_row(
                epoch,
                self.batch_in_epoch,
                batches,
                elapsed,
                epoch_steps * samples_per_step,
                epoch_wait,
            )
            if self.batch_in_epoch >= batches:
                self.history.append(row)
                self.epoch, self.batch_in_epoch = epoch + 1, 0
                self.loss_sum, self.loss_count = 0.0, 0.0
                partial = None
            else:
                partial = row  # stopped by max_steps mid-epoch: resumable from here
            self._write_metrics(partial)
            self._checkpoint()
            self.hooks.on_epoch(row)
        return TrainResult(
            model=self.model,
            step=self.step,
            history=self.history + ([partial] if partial else []),
            checkpoint=self.ckpt_path,
            samples_per_s=session_steps * samples_per_step / session_time
            if session_time > 0
            else math.nan,
            data_wait_frac=session_wait / session_time if session_time > 0 else math.nan,
        )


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
