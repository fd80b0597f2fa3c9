"""One fine-tuning run from its merged options: data, class table, init, label subset, class
weights, the resume check, RUN_DIR/config.json and train_frames.txt, the loop, RUN_DIR/history.csv.

`mf360 finetune` (mf360/cli/finetune.py) only parses and layers the options, checks the usage
that needs no data, and calls `run_finetune`; docs/finetune.md describes the run.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mf360._lock import exclusive_folder
from mf360.finetune.init import SCRATCH  # noqa: F401  (`--init scratch`, named here for the CLI)
from mf360.finetune.loop import FinetuneError, FinetuneResult
from mf360.train.option_layers import ResumeRules, field_names


class FinetuneOptionError(ValueError):
    """Options that cannot make a run (a usage error: the CLI exits 2)."""


@dataclass(frozen=True)
class FinetuneRun:
    """Every option of a fine-tuning run, as `mf360 finetune` names them (docs/finetune.md).

    Attributes:
        init: a `mf360 train` checkpoint or run folder, `SCRATCH`, or "scratch:RUN" (random
            weights of RUN's architecture).
        preset: the encoder size of a scratch run (None: tiny).
        backbone: "encoder" (the LiDAR encoder) or "fused" (the whole MAE up to the decoder norm,
            camera and fusion included; `mf360.finetune.encoder`).
        class_weights: a mode of `mf360.finetune.classweights.MODES` or one weight per class.
        label_seed: the seed of the label subset (None: `seed`).
    """

    shards_dir: Path
    out_dir: Path
    init: str
    task: str = "segment"
    preset: str | None = None
    head: str = "conv"
    backbone: str = "encoder"
    epochs: int = 10
    max_steps: int | None = None
    batch_size: int = 8
    lr: float = 5e-4
    min_lr: float = 1e-6
    weight_decay: float = 0.05
    warmup_steps: int = 0
    layer_decay: float = 1.0
    head_steps: int = 0
    freeze_encoder: bool = False
    label_fraction: float = 1.0
    label_seed: int | None = None
    class_weights: str | tuple[float, ...] = "none"
    seed: int = 0
    train_split: str = "train"
    checkpoint_every: int | None = None
    log_every: int = 10
    resume: bool = False
    overwrite: bool = False
    allow_incomplete: bool = False


# Options a resumed run may change: where and how it runs and logs, not what it computes.
RESUME_FREE = ("out_dir", "device", "threads", "checkpoint_every", "log_every", "quiet")
# What a resumed `mf360 finetune` may change, by option name (RUN_DIR/config.json's "options"):
# every option of the run but the free ones is fixed; --config FILE is an action, like --resume.
FINETUNE_RESUME_RULES = ResumeRules(
    fixed=tuple(
        name
        for name in field_names(FinetuneRun)
        if name not in (*RESUME_FREE, "resume", "overwrite")
    ),
    actions=("resume", "overwrite", "config_file"),
    paths=("shards_dir", "init"),
)


def train_frames_digest(keys: list[str]) -> str:
    """sha256 of the chosen frames' keys, one a line: a resumed run must train on the same."""
    return hashlib.sha256("\n".join(keys).encode()).hexdigest()


def history_csv(history: list[dict[str, float]]) -> str:
    """RUN_DIR/history.csv: `step,loss,lr`, one line per logged step."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, ["step", "loss", "lr"], lineterminator="\n")
    writer.writeheader()
    writer.writerows(history)
    return buffer.getvalue()


def run_finetune(
    run: FinetuneRun,
    manifest: Any,
    ctx: Any,
    torch_device: Any,
    run_options: dict[str, Any],
    say: Callable[[str], None],
) -> FinetuneResult:
    """Fine-tune as `run` says and write RUN_DIR's files (rank 0); returns the loop's result.

    Args:
        run: the merged options.
        manifest: the shards' manifest (`mf360.cli.inputs.warn_if_incomplete` read it).
        ctx: the process's `mf360.train.distributed.DistContext`.
        torch_device: the resolved device.
        run_options: the options as given, stored in RUN_DIR/config.json for `--resume`.
        say: where progress lines go (a no-op when quiet or not rank 0).
    Raises:
        FinetuneError: the data, checkpoint or resumed run do not allow the run (exit 1).
        FinetuneOptionError: options that do not fit the data (exit 2).
    """
    from mf360.finetune.classweights import class_weights as weights_from_counts
    from mf360.finetune.data import LabelledSplit, ShardBatches
    from mf360.finetune.init import from_source, is_scratch
    from mf360.finetune.loop import (
        FinetuneConfig,
        FinetuneHooks,
        finetune,
        load_finetune_checkpoint,
    )
    from mf360.finetune.optim import trainable_parameters
    from mf360.finetune.subset import choose_frames
    from mf360.labels.classes import class_table
    from mf360.model import get_config
    from mf360.shards.normalize import NormStats

    (
        shards_dir,
        out_dir,
        init,
        task,
        preset,
        head,
        backbone,
        epochs,
        max_steps,
        batch_size,
        lr,
        min_lr,
        weight_decay,
        warmup_steps,
        layer_decay,
        head_steps,
        freeze_encoder,
        label_fraction,
        label_seed,
        class_weights,
        seed,
        train_split,
        checkpoint_every,
        log_every,
        resume,
        overwrite,
        allow_incomplete,
    ) = (
        run.shards_dir,
        run.out_dir,
        run.init,
        run.task,
        run.preset,
        run.head,
        run.backbone,
        run.epochs,
        run.max_steps,
        run.batch_size,
        run.lr,
        run.min_lr,
        run.weight_decay,
        run.warmup_steps,
        run.layer_decay,
        run.head_steps,
        run.freeze_encoder,
        run.label_fraction,
        run.label_seed,
        run.class_weights,
        run.seed,
        run.train_split,
        run.checkpoint_every,
        run.log_every,
        run.resume,
        run.overwrite,
        run.allow_incomplete,
    )

    data = LabelledSplit(shards_dir, train_split, manifest, allow_incomplete)
    classes = class_table(data.manifest, [r.scan_file for r in data.rows])
    k = classes.num_classes

    def preset_config() -> Any:
        config = get_config(
            preset or "tiny", lidar_size=data.shape, lidar_channels=len(data.lidar_channels)
        )
        if backbone == "fused":  # a scratch fused backbone of a preset has no camera to fuse
            config = get_config(config, fusion="none")
        return config

    built = from_source(init, k, preset_config, head=head, seed=seed, backbone=backbone)  # type: ignore[arg-type]
    if is_scratch(init):
        stats = NormStats.from_manifest(data.manifest)
        stats_from = f"{shards_dir} (scratch: the fine-tuning shards' own statistics)"
    else:
        if built.stats is None:
            raise FinetuneError(f"{init}: the checkpoint holds no normalisation statistics")
        stats = NormStats.from_dict(built.stats)
        stats_from = f"{init} (the pre-training run's statistics)"
        size = tuple(built.net.config.encoder.lidar_size)
        if size != data.shape or stats.lidar_channels != data.lidar_channels:
            raise FinetuneError(
                f"{init}: the encoder was pre-trained on {size[0]} x {size[1]} panoramas of "
                f"{', '.join(stats.lidar_channels)}; {shards_dir} holds {data.shape[0]} x "
                f"{data.shape[1]} of {', '.join(data.lidar_channels)}: convert with the same "
                "size and channels"
            )

    label_seed = seed if label_seed is None else label_seed
    subset = choose_frames(data, k, label_fraction, label_seed)
    if not subset.labelled:
        raise FinetuneError(f"{shards_dir}: split {train_split!r} has no labelled pixel")
    chosen, chosen_keys, labelled = subset.rows, subset.keys, subset.labelled
    if isinstance(class_weights, tuple):
        if len(class_weights) != k:
            raise FinetuneOptionError(
                f"--class-weights: {len(class_weights)} weights for {k} classes"
            )
        weights: tuple[float, ...] | None = class_weights
    else:
        weights = weights_from_counts(subset.pixel_counts, class_weights)

    if built.net.needs_camera:
        data.require_camera()  # the shards first: a scratch run's statistics are theirs
    if built.net.needs_camera and not stats.has_camera:
        raise FinetuneError(f"{init}: the checkpoint holds no camera statistics")
    batches = ShardBatches(
        data, chosen, batch_size, stats, seed=seed, rank=ctx.rank, world_size=ctx.world_size,
        camera=built.net.needs_camera,
    )  # fmt: skip
    per_epoch = batches.batches_in_epoch()
    total = per_epoch * epochs if max_steps is None else min(per_epoch * epochs, max_steps)
    try:
        config_ft = FinetuneConfig(
            str(out_dir),
            total_steps=total,
            lr=lr,
            min_lr=min(min_lr, lr),
            weight_decay=weight_decay,
            warmup_steps=warmup_steps,
            layer_decay=layer_decay,
            head_steps=head_steps,
            freeze_encoder=freeze_encoder,
            class_weights=weights,
            checkpoint_every=checkpoint_every,
            log_every=log_every,
            resume=resume,
            overwrite=overwrite,
        )
    except ValueError as err:
        raise FinetuneOptionError(str(err)) from None
    extra: dict[str, Any] = {
        "task": task,
        "stats": stats.to_dict(),
        "stats_from": stats_from,
        "classes": classes.to_dict(),
        "shards_dir": str(shards_dir),
        "train_split": train_split,
        "label_fraction": label_fraction,
        "label_seed": label_seed,
        "labelled_frames": len(labelled),
        "train_frames": len(chosen_keys),
        "train_frames_sha256": train_frames_digest(chosen_keys),
        "seed": seed,
        "world_size": ctx.world_size,
        "class_weights_mode": class_weights if isinstance(class_weights, str) else "given",
    }
    if resume and (out_dir / "finetune.pt").is_file():
        stored = load_finetune_checkpoint(out_dir)["extra"]
        changed = [
            key
            for key in ("stats", "train_frames_sha256", "world_size", "train_split")
            if stored.get(key) != extra[key]
        ]
        if changed:
            raise FinetuneError(
                f"{out_dir / 'finetune.pt'}: resuming exactly needs the same data, statistics and "
                f"processes; changed: {', '.join(changed)}"
            )

    net = built.net.to(torch_device)
    if freeze_encoder:
        net.freeze_encoder()
    say(
        f"fine-tuning {trainable_parameters(net):,} trainable parameters "
        f"({'encoder frozen' if freeze_encoder else 'encoder and head'}) from {built.source} on "
        f"{torch_device} x {ctx.world_size}: {len(chosen_keys)} of {len(labelled)} labelled frames "
        f"(fraction {label_fraction}, seed {label_seed}), {k - 1} classes, {total} steps "
        f"({per_epoch} per epoch)"
    )
    # One writer per RUN_DIR (mf360._lock): from the first file written to the last.
    held = exclusive_folder(out_dir, "finetune") if ctx.is_main else contextlib.nullcontext()
    with held:
        if ctx.is_main:
            from mf360._io import write_text_atomic

            out_dir.mkdir(parents=True, exist_ok=True)
            write_text_atomic(out_dir / "train_frames.txt", "\n".join(chosen_keys) + "\n")
            info = {
                "options": run_options,
                "init": built.source,
                "net": net.config.to_dict(),
                "finetune": config_ft.to_dict(),
                "extra": extra,
            }
            write_text_atomic(out_dir / "config.json", json.dumps(info, indent=2) + "\n")

        class Progress(FinetuneHooks):
            def on_step(self, step: int, loss: float) -> None:
                if step % log_every == 0 or step == total:
                    say(f"step {step}/{total}  loss {loss:.4f}")

        result = finetune(net, batches, config_ft, built.source, extra, Progress(), ctx)
        if ctx.is_main:
            from mf360._io import write_text_atomic

            write_text_atomic(out_dir / "history.csv", history_csv(result.history))
    return result
