"""`TrainConfig`: every option of a training run, typed; the CLI builds it from click options."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from mf360.train.option_layers import ResumeRules

DeviceKind = Literal["auto", "cpu", "cuda", "mps"]

# Options that fix the data stream and the masks: a resumed run must use the same values, or it
# would not continue the interrupted run exactly.
STREAM_KEYS = ("seed", "batch_size", "shuffle_buffer", "num_workers", "train_split", "mask_ratio")
# The optimiser and scheduler states come back from the checkpoint, so a resumed run must not
# change what they were built from, nor how each step's update is computed.
SCHEDULE_KEYS = (
    "lr",
    "min_lr",
    "weight_decay",
    "warmup_steps",
    "grad_clip",
    "amp",
    "deterministic",
)
RESUME_KEYS = STREAM_KEYS + SCHEDULE_KEYS
# How long the run goes: a resumed run may change these (extend a finished run, stop earlier);
# the cosine is then re-planned over the new total from the step reached (docs/cli.md).
LENGTH_KEYS = ("epochs", "max_steps")
# TrainConfig fields that choose the network on top of the data's sizes; with `init_from` they
# default to the starting checkpoint's (mask_ratio and norm_pix_loss shape the loss, not the net).
ARCHITECTURE_KEYS = (
    "preset",
    "fusion",
    "fusion_locality_patches",
    "decoder_base",
    "pixel_head_depth",
    "pixel_head_width",
    "pixel_head_kernel",
)
# What a resumed `mf360 train` may change (mf360.train.option_layers).
TRAIN_RESUME_RULES = ResumeRules(
    fixed=tuple(
        dict.fromkeys((*ARCHITECTURE_KEYS, "norm_pix_loss", "loss", *RESUME_KEYS, "betas"))
    ),
    length=LENGTH_KEYS,
)


@dataclass(frozen=True)
class TrainConfig:
    """A training run.

    Attributes:
        shards_dir: converted dataset (manifest.json + shards).
        out_dir: RUN_DIR for checkpoint.pt, metrics.csv, config.json.
        preset: model size, a key of `mf360.model.PRESETS`.
        fusion: "token" | "cls" | "none"; None keeps the preset's.
        norm_pix_loss: regress per-patch normalised targets (MAE option).
        mask_ratio: fraction of LiDAR patches masked.
        fusion_locality_patches: `ModelConfig.fusion_locality_patches` (0: off).
        loss: `ModelConfig.loss` ("mse", the paper's; "l1"; "huber").
        decoder_base: `ModelConfig.decoder_base` ("none", the paper's; "interp": correct the
            row interpolation of the visible pixels).
        pixel_head_depth, pixel_head_width, pixel_head_kernel: `ModelConfig.pixel_head_*` (0: no
            pixel head, the paper's).
        epochs: passes over the train split (paper: 57).
        max_steps: stop after this many optimiser steps in total (smoke runs); the cosine schedule
            then anneals over min(epochs x steps per epoch, max_steps).
        batch_size: samples per step per rank.
        lr: peak learning rate (paper: 1e-4); min_lr: the cosine's floor.
        weight_decay, betas: AdamW.
        warmup_steps: linear warm-up from 0 before the cosine.
        grad_clip: max global gradient norm; None = no clipping.
        seed: model init, data order and masks all follow from it.
        device: "auto" (CUDA if available), "cpu", "cuda" or "mps".
        amp: bf16 autocast on CUDA (ignored on CPU).
        compile: wrap the model in `torch.compile`.
        num_workers: DataLoader worker processes per rank (0: load in the training process).
        shuffle_buffer: rows in each stream's shuffle buffer.
        train_split, val_split: split names; val_split None skips validation.
        val_max_batches: validate on at most this many batches per rank (None: the whole split).
        eval_batch_size: validation batch size (None: batch_size).
        checkpoint_every: also checkpoint every this many steps (None: only at epoch ends).
        resume: continue from out_dir/checkpoint.pt.
        overwrite: start afresh even if out_dir holds a checkpoint.
        allow_incomplete: train on the shards of an interrupted conversion.
        log_every: steps between progress reports (loss and samples/s).
        deterministic: `torch.use_deterministic_algorithms` on CPU.
        init_from: start a new run from this checkpoint's model weights (a file or a RUN_DIR;
            fresh optimiser and schedule; the architecture must match). Ignored on resume.
    """

    shards_dir: str
    out_dir: str
    preset: str = "tiny"
    fusion: str | None = None
    norm_pix_loss: bool = False
    mask_ratio: float = 0.5
    fusion_locality_patches: float = 0.0
    loss: str = "mse"
    decoder_base: str = "none"
    pixel_head_depth: int = 0
    pixel_head_width: int = 32
    pixel_head_kernel: int = 3
    epochs: int = 57
    max_steps: int | None = None
    batch_size: int = 8
    lr: float = 1e-4
    min_lr: float = 0.0
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.95)
    warmup_steps: int = 0
    grad_clip: float | None = 1.0
    seed: int = 0
    device: DeviceKind = "auto"
    amp: bool = True
    compile: bool = False
    num_workers: int = 1
    shuffle_buffer: int = 64
    train_split: str = "train"
    val_split: str | None = "val"
    val_max_batches: int | None = None
    eval_batch_size: int | None = None
    checkpoint_every: int | None = None
    resume: bool = False
    overwrite: bool = False
    allow_incomplete: bool = False
    log_every: int = 10
    deterministic: bool = True
    init_from: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        problems = []
        for name in ("epochs", "batch_size", "log_every"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1")
        for name in ("max_steps", "checkpoint_every", "val_max_batches", "eval_batch_size"):
            value = getattr(self, name)
            if value is not None and value < 1:
                problems.append(f"{name} must be >= 1 or None")
        if self.num_workers < 0 or self.shuffle_buffer < 0 or self.warmup_steps < 0:
            problems.append("num_workers, shuffle_buffer and warmup_steps must be >= 0")
        if not 0.0 <= self.mask_ratio < 1.0:
            problems.append(f"mask_ratio={self.mask_ratio} must be in [0, 1)")
        if self.lr <= 0 or self.min_lr < 0 or self.min_lr > self.lr:
            problems.append(
                f"need 0 <= min_lr <= lr and lr > 0, got lr={self.lr}, min_lr={self.min_lr}"
            )
        if self.fusion not in (None, "token", "cls", "none"):
            problems.append(f"fusion={self.fusion!r} is not one of token, cls, none")
        if self.device not in ("auto", "cpu", "cuda", "mps"):
            problems.append(f"device={self.device!r} is not one of auto, cpu, cuda, mps")
        if self.resume and self.overwrite:
            problems.append("resume and overwrite exclude each other")
        from mf360.model.presets import PRESETS  # torch: a TrainConfig is built to train

        if not isinstance(self.preset, str) or self.preset not in PRESETS:
            problems.append(f"preset={self.preset!r} is not one of {', '.join(PRESETS)}")
        if problems:
            raise ValueError("invalid TrainConfig: " + "; ".join(problems))

    def model_overrides(self) -> dict[str, Any]:
        """ModelConfig fields this run sets on top of the preset (sizes come from the manifest)."""
        out: dict[str, Any] = {"mask_ratio": self.mask_ratio, "norm_pix_loss": self.norm_pix_loss}
        if self.fusion is not None:
            out["fusion"] = self.fusion
        if self.fusion_locality_patches > 0:
            out["fusion_locality_patches"] = self.fusion_locality_patches
        # Set only when not the paper's, so a run's model config stays what it was before.
        for key, paper in (("loss", "mse"), ("decoder_base", "none"), ("pixel_head_depth", 0)):
            if getattr(self, key) != paper:
                out[key] = getattr(self, key)
        if self.pixel_head_depth:
            out["pixel_head_width"] = self.pixel_head_width
            if self.pixel_head_kernel != 3:
                out["pixel_head_kernel"] = self.pixel_head_kernel
        return out

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists)."""
        return {
            k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown TrainConfig keys: {sorted(unknown)}")
        return cls(**data)
