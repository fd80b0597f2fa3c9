"""`mf360 finetune SHARDS_DIR --out RUN --init CKPT|scratch --task segment`: LiDAR segmentation.

Builds a segmentation network on the LiDAR encoder of a `mf360 train` checkpoint (or from scratch),
trains it on the labelled frames of the train split (optionally a seeded fraction of them) and
writes RUN/finetune.pt, RUN/config.json, RUN/train_frames.txt and RUN/history.csv. See
docs/finetune.md.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import click

from mf360.cli.option_layers import layer_params, read_options, stored_options
from mf360.cli.options import (
    PRESET,
    ExistingPath,
    apply_threads,
    device_option,
    out_option,
    quiet_option,
    threads_option,
)

SCRATCH = "scratch"


def _check_init(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    if value is not None and value != SCRATCH and not Path(value).exists():
        raise click.BadParameter(
            f"{value!r}: no such checkpoint or run folder (or pass 'scratch')", ctx=ctx, param=param
        )
    return value


def _check_weights(ctx: click.Context, param: click.Parameter, value: str) -> str | tuple:
    from mf360.finetune.classweights import MODES

    if value in MODES:
        return value
    # A --config / stored run gives the weights as a JSON list, which click's string type renders
    # as "[w1, w2, ...]".
    value = value.strip("[]")
    try:
        weights = tuple(float(v) for v in value.split(","))
    except ValueError:
        weights = ()
    if not weights or any(w < 0 for w in weights):
        raise click.BadParameter(
            f"{value!r}: give {', '.join(MODES)} or comma-separated weights >= 0, one per class",
            ctx=ctx,
            param=param,
        )
    return weights


def _digest(keys: list[str]) -> str:
    return hashlib.sha256("\n".join(keys).encode()).hexdigest()


def _history_csv(history: list[dict[str, float]]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, ["step", "loss", "lr"], lineterminator="\n")
    writer.writeheader()
    writer.writerows(history)
    return buffer.getvalue()


@click.command(context_settings={"show_default": True})
@click.argument("shards_dir", type=ExistingPath(file_okay=False), required=False)
@out_option("RUN_DIR for finetune.pt, config.json, train_frames.txt, history.csv.", required=True)
@click.option(
    "--init",
    "init",
    callback=_check_init,
    help="A `mf360 train` checkpoint or RUN_DIR (fusion or LiDAR-only), or 'scratch' (required, "
    "unless --config or --resume gives it).",
)
@click.option("--task", type=click.Choice(["segment"]), default="segment", help="Downstream task.")
@click.option(
    "--preset",
    type=PRESET,
    default=None,
    help="Encoder size with --init scratch (default tiny); with a checkpoint, its own.",
)
@click.option(
    "--head",
    type=click.Choice(["conv", "linear"]),
    default="conv",
    help="conv: light upsampling decoder; linear: per-token linear probe.",
)
@click.option("--epochs", type=click.IntRange(min=1), default=10, help="Passes over the frames.")
@click.option(
    "--max-steps", type=click.IntRange(min=1), default=None, help="Stop after this many steps."
)
@click.option(
    "--batch-size", type=click.IntRange(min=1), default=8, help="Frames per step per process."
)
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=5e-4, help="Peak lr.")
@click.option("--min-lr", type=click.FloatRange(min=0), default=1e-6, help="Cosine floor.")
@click.option(
    "--weight-decay", type=click.FloatRange(min=0), default=0.05, help="AdamW weight decay."
)
@click.option("--warmup-steps", type=click.IntRange(min=0), default=0, help="Linear warm-up.")
@click.option(
    "--layer-decay",
    type=click.FloatRange(min=0, max=1, min_open=True),
    default=1.0,
    help="Layer-wise lr decay: block i trains at lr * d^(depth - i); 1 = off.",
)
@click.option("--freeze-encoder", is_flag=True, help="Train the head only (linear / head probe).")
@click.option(
    "--label-fraction",
    type=click.FloatRange(min=0, max=1, min_open=True),
    default=1.0,
    help="Train on this seeded fraction of the labelled training frames.",
)
@click.option(
    "--label-seed",
    type=int,
    default=None,
    help="Seed of the label-fraction subset (default: --seed).",
)
@click.option(
    "--class-weights",
    default="none",
    callback=_check_weights,
    help="none, inverse, inverse-sqrt (from the training pixels), or w1,w2,... (one per class).",
)
@click.option("--seed", default=0, help="Seeds the head (and scratch encoder) init and data order.")
@click.option("--train-split", default="train", help="Split to train on.")
@device_option()
@threads_option()
@click.option(
    "--checkpoint-every",
    type=click.IntRange(min=1),
    default=None,
    help="Also checkpoint every N steps (always at the end).",
)
@click.option("--log-every", type=click.IntRange(min=1), default=10, help="Steps per log line.")
@click.option(
    "--config",
    "config_file",
    type=click.Path(path_type=Path, dir_okay=False),
    default=None,
    help='JSON of options (a fine-tuning run\'s config.json, or {"lr": 1e-4, ...} in this '
    "command's option names, - as _); options given here win.",
)
@click.option(
    "--resume",
    is_flag=True,
    help="Continue RUN_DIR/finetune.pt exactly, with the options of RUN_DIR/config.json.",
)
@click.option("--overwrite", is_flag=True, help="Start afresh over RUN_DIR/finetune.pt.")
@click.option(
    "--allow-incomplete", is_flag=True, help="Use the shards of an interrupted conversion."
)
@quiet_option()
def command(**params: Any) -> None:
    """Fine-tune a LiDAR segmentation network on the labelled shards in SHARDS_DIR.

    The panoramas are normalised with the statistics of the pre-training run (stored in its
    checkpoint); from scratch, with those of SHARDS_DIR. One process trains on one device;
    torchrun gives DistributedDataParallel as for `mf360 train`. Options come from, each
    winning over the one before: the defaults, a resumed run (--resume reads RUN_DIR/config.json,
    SHARDS_DIR and --init included), --config FILE, the command line.

    \b
    Examples:
      mf360 finetune sk_shards/ --out ft/ --init pretrain/ --label-fraction 0.1
      mf360 finetune sk_shards/ --out ft0/ --init scratch --preset tiny --epochs 20
      mf360 finetune sk_shards/ --out probe/ --init pretrain/ --freeze-encoder --head linear
      mf360 finetune --out ft2/ --config ft/config.json --label-fraction 0.5
      mf360 finetune --out ft/ --resume
      torchrun --nproc-per-node 4 -m mf360 finetune sk_shards/ --out ft/ --init pretrain/
    """
    ctx = click.get_current_context()
    params = _layered(ctx, params)
    _finetune(**params, run_options=stored_options(ctx, params))


# Options a resumed run may change: where and how it runs and logs, not what it computes.
_RESUME_FREE = ("out_dir", "device", "threads", "checkpoint_every", "log_every", "quiet")


def _layered(ctx: click.Context, params: dict[str, Any]) -> dict[str, Any]:
    """The options after --resume's stored run and --config FILE (mf360.cli.option_layers)."""
    out_dir: Path = params["out_dir"]
    stored, stored_path = None, out_dir / "config.json"
    if params["resume"] and params["overwrite"]:
        raise click.UsageError("--resume and --overwrite exclude each other")
    if params["resume"] and stored_path.is_file():
        stored = read_options(stored_path, ctx.command, what="run config", run_only=True)
        if stored is None:  # a run of an older version
            click.echo(
                f"WARNING: {stored_path} holds no options, so they are not read back: give them "
                "again (the checkpoint still refuses a different run)",
                err=True,
            )
    params = layer_params(
        ctx,
        params,
        config_file=params["config_file"],
        stored=stored,
        stored_path=stored_path,
        free=_RESUME_FREE,
    )
    if params["shards_dir"] is None:
        raise click.UsageError(
            "Missing argument 'SHARDS_DIR' (or a --config FILE / --resume run that names it)."
        )
    if params["init"] is None:
        raise click.UsageError(
            "Missing option '--init' (or a --config FILE / --resume run that names it)."
        )
    if params["init"] != SCRATCH:
        params["init"] = str(Path(params["init"]).absolute())
    return params


def _finetune(
    shards_dir: Path,
    out_dir: Path,
    init: str,
    task: str,
    preset: str | None,
    head: str,
    epochs: int,
    max_steps: int | None,
    batch_size: int,
    lr: float,
    min_lr: float,
    weight_decay: float,
    warmup_steps: int,
    layer_decay: float,
    freeze_encoder: bool,
    label_fraction: float,
    label_seed: int | None,
    class_weights: str | tuple[float, ...],
    seed: int,
    train_split: str,
    device: str,
    threads: int | None,
    checkpoint_every: int | None,
    log_every: int,
    resume: bool,
    overwrite: bool,
    allow_incomplete: bool,
    quiet: bool,
    config_file: Path | None,
    run_options: dict[str, Any],
) -> None:
    """The fine-tuning run of `command`, its options merged."""

    from mf360.finetune import FinetuneConfig, FinetuneError, FinetuneHooks, finetune
    from mf360.finetune.classweights import class_weights as weights_from_counts
    from mf360.finetune.data import LabelledSplit, ShardBatches
    from mf360.finetune.init import from_checkpoint, from_scratch
    from mf360.finetune.loop import load_finetune_checkpoint
    from mf360.finetune.optim import trainable_parameters
    from mf360.finetune.subset import choose_frames
    from mf360.labels.classes import class_table
    from mf360.model import get_config
    from mf360.shards.normalize import NormStats
    from mf360.train.distributed import DistContext, resolve_device

    if init != SCRATCH and preset is not None:
        raise click.UsageError("--preset is for --init scratch; a checkpoint brings its own size")
    apply_threads(threads)
    try:
        ctx = DistContext.from_env(os.environ)
        torch_device = resolve_device(device, ctx)
    except ValueError as err:
        raise click.UsageError(str(err)) from None
    say = click.echo if ctx.is_main and not quiet else (lambda *a, **k: None)

    from mf360.cli.inputs import split_frames, warn_if_incomplete

    manifest = warn_if_incomplete(shards_dir, allow_incomplete)
    split_frames(shards_dir, manifest, train_split, "--train-split")
    data = LabelledSplit(shards_dir, train_split, manifest, allow_incomplete)
    classes = class_table(data.manifest, [r.scan_file for r in data.rows])
    k = classes.num_classes
    if init == SCRATCH:
        config = get_config(
            preset or "tiny", lidar_size=data.shape, lidar_channels=len(data.lidar_channels)
        )
        built = from_scratch(config, k, head=head, seed=seed)
        stats = NormStats.from_manifest(data.manifest)
        stats_from = f"{shards_dir} (scratch: the fine-tuning shards' own statistics)"
    else:
        built = from_checkpoint(init, k, head=head, seed=seed)
        if built.stats is None:
            raise click.ClickException(f"{init}: the checkpoint holds no normalisation statistics")
        stats = NormStats.from_dict(built.stats)
        stats_from = f"{init} (the pre-training run's statistics)"
        size = tuple(built.net.config.encoder.lidar_size)
        if size != data.shape or stats.lidar_channels != data.lidar_channels:
            raise click.ClickException(
                f"{init}: the encoder was pre-trained on {size[0]} x {size[1]} panoramas of "
                f"{', '.join(stats.lidar_channels)}; {shards_dir} holds {data.shape[0]} x "
                f"{data.shape[1]} of {', '.join(data.lidar_channels)}: convert with the same "
                "size and channels"
            )

    label_seed = seed if label_seed is None else label_seed
    subset = choose_frames(data, k, label_fraction, label_seed)
    if not subset.labelled:
        raise click.ClickException(f"{shards_dir}: split {train_split!r} has no labelled pixel")
    chosen, chosen_keys, labelled = subset.rows, subset.keys, subset.labelled
    if isinstance(class_weights, tuple):
        if len(class_weights) != k:
            raise click.UsageError(f"--class-weights: {len(class_weights)} weights for {k} classes")
        weights: tuple[float, ...] | None = class_weights
    else:
        weights = weights_from_counts(subset.pixel_counts, class_weights)

    batches = ShardBatches(
        data, chosen, batch_size, stats, seed=seed, rank=ctx.rank, world_size=ctx.world_size
    )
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
            freeze_encoder=freeze_encoder,
            class_weights=weights,
            checkpoint_every=checkpoint_every,
            log_every=log_every,
            resume=resume,
            overwrite=overwrite,
        )
    except ValueError as err:
        raise click.UsageError(str(err)) from None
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
        "train_frames_sha256": _digest(chosen_keys),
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
            raise click.ClickException(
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

    try:
        result = finetune(net, batches, config_ft, built.source, extra, Progress(), ctx)
    except FinetuneError as err:
        raise click.ClickException(str(err)) from None
    if ctx.is_main:
        from mf360._io import write_text_atomic

        write_text_atomic(out_dir / "history.csv", _history_csv(result.history))
        last = result.history[-1]["loss"] if result.history else float("nan")
        click.echo(f"step {result.step}: loss {last:.4f}; wrote {result.checkpoint}")
