"""`mf360 finetune SHARDS_DIR --out RUN --init CKPT|scratch --task segment`: LiDAR segmentation.

Builds a segmentation network on the LiDAR encoder of a `mf360 train` checkpoint (or from scratch),
trains it on the labelled frames of the train split (optionally a seeded fraction of them) and
writes RUN/finetune.pt, RUN/config.json, RUN/train_frames.txt and RUN/history.csv. See
docs/finetune.md.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import click

from mf360.cli.finetune_options import finetune_options, init_source
from mf360.cli.option_layers import layer_params, read_options, stored_options
from mf360.cli.options import apply_threads


@click.command(context_settings={"show_default": True})
@finetune_options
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
    from mf360.finetune.run import FINETUNE_RESUME_RULES

    ctx = click.get_current_context()
    params = _layered(ctx, params)
    _finetune(**params, run_options=stored_options(ctx, params, FINETUNE_RESUME_RULES.actions))


def _layered(ctx: click.Context, params: dict[str, Any]) -> dict[str, Any]:
    """The options after --resume's stored run and --config FILE (mf360.cli.option_layers)."""
    from mf360.finetune.run import FINETUNE_RESUME_RULES
    from mf360.train.option_layers import run_config_path

    out_dir: Path = params["out_dir"]
    stored, stored_path = None, run_config_path(out_dir)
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
        rules=FINETUNE_RESUME_RULES,
    )
    if params["shards_dir"] is None:
        raise click.UsageError(
            "Missing argument 'SHARDS_DIR' (or a --config FILE / --resume run that names it)."
        )
    if params["init"] is None:
        raise click.UsageError(
            "Missing option '--init' (or a --config FILE / --resume run that names it)."
        )
    try:
        params["init"] = init_source(params["init"])
    except ValueError as err:  # a stored or --config init that no longer exists
        raise click.UsageError(f"--init: {err}") from None
    return params


def _finetune(
    device: str,
    threads: int | None,
    quiet: bool,
    config_file: Path | None,
    run_options: dict[str, Any],
    **options: Any,
) -> None:
    """The fine-tuning run of `command`, its options merged: the checks that need no data here,
    the run in `mf360.finetune.run.run_finetune`."""
    from mf360.cli.inputs import split_frames, warn_if_incomplete
    from mf360.finetune.loop import FinetuneError
    from mf360.finetune.run import SCRATCH, FinetuneOptionError, FinetuneRun, run_finetune
    from mf360.train.distributed import DistContext, resolve_device

    run = FinetuneRun(**options)
    if run.init != SCRATCH and run.preset is not None:
        raise click.UsageError(
            "--preset is for --init scratch; a checkpoint (or scratch:RUN) brings its own size"
        )
    apply_threads(threads)
    try:
        ctx = DistContext.from_env(os.environ)
        torch_device = resolve_device(device, ctx)
    except ValueError as err:
        raise click.UsageError(str(err)) from None
    say = click.echo if ctx.is_main and not quiet else (lambda *a, **k: None)
    manifest = warn_if_incomplete(run.shards_dir, run.allow_incomplete)
    split_frames(run.shards_dir, manifest, run.train_split, "--train-split")
    try:
        result = run_finetune(run, manifest, ctx, torch_device, run_options, say)
    except FinetuneOptionError as err:
        raise click.UsageError(str(err)) from None
    except FinetuneError as err:
        raise click.ClickException(str(err)) from None
    if ctx.is_main:
        last = result.history[-1]["loss"] if result.history else float("nan")
        click.echo(f"step {result.step}: loss {last:.4f}; wrote {result.checkpoint}")
