"""`mf360 train SHARDS_DIR`: train MaskedFusion360 on converted shards (one process or torchrun)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import click

from mf360.cli.inputs import split_frames, warn_if_incomplete
from mf360.cli.options import (
    apply_threads,
)
from mf360.cli.train_layers import run_values
from mf360.cli.train_options import train_options
from mf360.cli.train_progress import ProgressHooks


@click.command(context_settings={"show_default": True})
@train_options
def command(
    threads: int | None, tensorboard: bool, quiet: bool, config_file: Path | None, **params: Any
) -> None:
    """Train MaskedFusion360 on the shards in SHARDS_DIR.

    One process trains on one device; several GPUs or nodes run the same command under torchrun,
    which gives DistributedDataParallel (NCCL on GPU, gloo on CPU) with only rank 0 writing.

    Options come from, later ones winning: the defaults, the run being resumed (--resume reads
    RUN_DIR/config.json, SHARDS_DIR included), --config FILE, the command line. A resumed run
    refuses an option that would change what it computes; --epochs and --max-steps may change
    (the cosine is re-planned) and so may where and how it runs (docs/cli.md).

    \b
    Examples:
      mf360 train shards/ --out run/ --epochs 57
      mf360 train shards/ --out smoke/ --max-steps 20 --device cpu
      mf360 train --out run/ --resume
      mf360 train --out run/ --resume --epochs 80        # a finished run, trained on
      mf360 train shards/ --out run2/ --config run/config.json --lr 2e-4
      mf360 train shards/ --out ft/ --init-from run/ --epochs 5
      torchrun --nproc-per-node 4 -m mf360 train shards/ --out run/ --batch-size 32
    """
    from mf360.shards.manifest import ManifestError
    from mf360.shards.reader import DataError
    from mf360.train.checkpoint import CheckpointError
    from mf360.train.config import TrainConfig
    from mf360.train.distributed import DistContext
    from mf360.train.loop import TrainError, TrainHooks, train

    values, out_dir = run_values(params, config_file)
    shards_dir = Path(values["shards_dir"])
    apply_threads(threads)
    manifest = warn_if_incomplete(shards_dir, bool(values.get("allow_incomplete")))
    val_split = values.get("val_split", "val")
    if val_split and split_frames(shards_dir, manifest, val_split, "--val-split") == 0:
        click.echo(
            f"WARNING: {shards_dir}: split {val_split!r} has no frames, so this run is not "
            "validated (pass --val-split '' to skip validation on purpose)",
            err=True,
        )
    try:
        ctx = DistContext.from_env(os.environ)
        config = TrainConfig(**values)
    except (TypeError, ValueError) as err:
        # Name the files the options came from: a bad value in a resumed run's config.json or
        # in --config FILE is a usage error naming that file (docs/cli.md).
        from mf360.train.option_layers import run_config_path

        files = [
            *([str(run_config_path(out_dir))] if params.get("resume") else []),
            *([str(config_file)] if config_file else []),
        ]
        origin = f"{' and '.join(files)}: " if files else ""
        raise click.UsageError(f"{origin}{err}") from None
    hooks: Any = ProgressHooks(out_dir, tensorboard, quiet) if ctx.is_main else TrainHooks()
    try:
        result = train(config, ctx, hooks)
    except (TrainError, CheckpointError, ManifestError, DataError) as err:
        from mf360.cli import one_line

        raise click.ClickException(one_line(str(err))) from None
    finally:
        if isinstance(hooks, ProgressHooks):
            hooks.close()
    if not ctx.is_main:
        return
    if hooks.nothing_left is not None:
        total, start = hooks.nothing_left
        click.echo(
            f"nothing to do: {result.checkpoint} is at step {start} of the {total} this run plans "
            f"(--epochs {config.epochs}"
            + (f", --max-steps {config.max_steps}" if config.max_steps is not None else "")
            + "); pass a larger --epochs or --max-steps to train on"
        )
        return
    click.echo(
        f"step {result.step}: {result.samples_per_s:.1f} samples/s, {100 * result.data_wait_frac:.1f} % waiting for data"
    )
    click.echo(f"wrote {result.checkpoint} and {out_dir / 'metrics.csv'}")
