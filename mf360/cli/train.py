"""`mf360 train SHARDS_DIR`: train MaskedFusion360 on converted shards (one process or torchrun)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import click

from mf360.cli.options import (
    PRESET,
    ExistingPath,
    apply_threads,
    device_option,
    quiet_option,
    renamed_option,
    threads_option,
    was_given,
)

# RUN_DIR/steps.csv: one row per progress report (every --log-every steps), for per-step curves
# (`mf360 visualize --metrics RUN_DIR`). epoch is fractional: epochs done + batches / batches per epoch.
STEP_LOG_NAME = "steps.csv"
STEP_COLUMNS = ("step", "epoch", "train_loss", "lr", "samples_per_s")

TENSORBOARD_ABSENT = (
    "note: tensorboard is not installed, so no RUN_DIR/tensorboard logs are written "
    "(pip install tensorboard, or pass --no-tensorboard to silence this note)"
)


class _ProgressHooks:
    """tqdm progress bar, per-epoch lines and, when tensorboard is installed, TensorBoard scalars.

    Rank 0 only. `quiet` drops the banner, the bar and the epoch lines. A resumed run with no step
    left sets `nothing_left` (total_steps, start_step) and shows no bar.
    """

    def __init__(self, out_dir: Path, tensorboard: bool, quiet: bool = False) -> None:
        self.out_dir = out_dir
        self.quiet = quiet
        self.bar: Any = None
        self.writer: Any = None
        self.nothing_left: tuple[int, int] | None = None
        self.step_log: Any = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                click.echo(TENSORBOARD_ABSENT, err=True)
            else:
                self.writer = SummaryWriter(str(out_dir / "tensorboard"))

    def on_start(self, info: dict[str, Any]) -> None:
        from tqdm import tqdm

        if info["start_step"] >= info["total_steps"]:
            self.nothing_left = (info["total_steps"], info["start_step"])
            return
        self.step_log = _open_step_log(self.out_dir / STEP_LOG_NAME, info["start_step"])
        if not self.quiet:
            click.echo(
                f"training {info['parameters'] / 1e6:.2f} M parameters on {info['device']} x {info['world_size']}, "
                f"{info['total_steps']} steps ({', '.join(map(str, sorted(set(info['steps_per_epoch']))))} per epoch)"
                + (f", resuming at step {info['start_step']}" if info["start_step"] else "")
            )
        self.bar = tqdm(
            total=info["total_steps"],
            initial=info["start_step"],
            unit="step",
            desc="train",
            dynamic_ncols=True,
            disable=self.quiet,
        )

    def on_batch(self, step: int, batch: dict[str, Any]) -> None:
        pass

    def on_step(self, log: Any) -> None:
        self.bar.update(log.step - self.bar.n)
        self.bar.set_postfix(
            epoch=log.epoch + 1,  # 1-based, like the epoch rows of metrics.csv
            loss=f"{log.loss:.4f}",
            lr=f"{log.lr:.2e}",
            samples_s=f"{log.samples_per_s:.1f}",
            refresh=False,
        )
        if self.step_log is not None:
            epoch = log.epoch + log.batch / log.batches
            self.step_log.write(
                f"{log.step},{epoch:.6g},{log.loss:.6g},{log.lr:.6g},{log.samples_per_s:.4g}\n"
            )
            self.step_log.flush()
        if self.writer is not None:
            self.writer.add_scalar("train/loss", log.loss, log.step)
            self.writer.add_scalar("train/lr", log.lr, log.step)
            self.writer.add_scalar("train/samples_per_s", log.samples_per_s, log.step)
            self.writer.add_scalar("train/data_wait_frac", log.data_wait_frac, log.step)

    def on_epoch(self, row: dict[str, Any]) -> None:
        parts = [
            f"{k}={row[k]:.4g}" if isinstance(row.get(k), float) else f"{k}={row.get(k)}"
            for k in ("epoch", "step", "train_loss", "val_loss", "ssim_full_input", "ssim_no_cam")
            if k in row
        ]
        if not self.quiet:
            self.bar.write("  ".join(parts))
        if self.writer is not None:
            for key, value in row.items():
                if key not in ("epoch", "step") and isinstance(value, (int, float)):
                    self.writer.add_scalar(f"epoch/{key}", value, row["step"])
            self.writer.flush()

    def on_checkpoint(self, path: Path, step: int) -> None:
        pass

    def close(self) -> None:
        if self.step_log is not None:
            self.step_log.close()
        if self.bar is not None:
            self.bar.close()
        if self.writer is not None:
            self.writer.close()


def _open_step_log(path: Path, start_step: int) -> Any:
    """RUN_DIR/steps.csv for appending: a new file, or on resume the rows up to `start_step`.

    Rows past the checkpoint (a killed run logged them, the resumed one trains those steps again)
    are dropped, so the file matches the run as resumed.
    """
    from mf360._io import write_text_atomic

    header = ",".join(STEP_COLUMNS) + "\n"
    kept = [header]
    if start_step > 0 and path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines(keepends=True)[1:]:
            step = line.split(",", 1)[0]
            if step.isdigit() and int(step) <= start_step and line.endswith("\n"):
                kept.append(line)
    write_text_atomic(path, "".join(kept))
    return open(path, "a", encoding="utf-8")


def warn_if_incomplete(shards_dir: Path, allow_incomplete: bool) -> dict[str, Any]:
    """Refuse an interrupted conversion (a one-line error) or, when allowed, warn with its counts.

    Returns:
        The manifest.
    """
    from mf360.shards.manifest import check_complete, read_manifest

    try:
        manifest = read_manifest(shards_dir)
        warning = check_complete(manifest, shards_dir, allow_incomplete)
    except ValueError as err:
        raise click.ClickException(str(err)) from None
    if warning:
        click.echo(warning, err=True)
    return manifest


def split_frames(shards_dir: Path, manifest: dict[str, Any], split: str, option: str) -> int:
    """Frames in `split`; a name the manifest lacks is a usage error naming the ones it has."""
    from mf360.shards.manifest import ManifestError, split_rows

    try:
        return split_rows(shards_dir, manifest, split)
    except ManifestError as err:
        raise click.BadParameter(str(err), param_hint=f"'{option}'") from None


# Command-line parameter -> TrainConfig field, where the names differ.
_FIELD_OF = {"compile_": "compile"}
# Parameters that are no TrainConfig field: how this process runs, not what the run is.
_CLI_ONLY = ("threads", "tensorboard", "quiet", "config_file")
DEFAULT_RUN_DIR = Path("run")


def _field_value(name: str, value: Any) -> Any:
    """A command-line value in TrainConfig terms (0 clips nothing, '' validates nothing)."""
    if name == "grad_clip":
        return value if value > 0 else None
    if name == "val_split":
        return value or None
    if name == "max_steps":
        return value or None
    if isinstance(value, Path):
        return str(value)
    return value


def _shown(value: Any) -> str:
    return "none (no limit)" if value is None else str(value)


def _option_names(command: click.Command) -> dict[str, str]:
    """TrainConfig field -> the option that sets it (`--workers`, `SHARDS_DIR`, ...)."""
    names = {}
    for param in command.params:
        if param.name is None or param.name.startswith("_old_"):
            continue
        label = param.opts[0] if isinstance(param, click.Option) else param.human_readable_name
        names[_FIELD_OF.get(param.name, param.name)] = label
    return names


def _conflict_message(err: Any, options: dict[str, str], config_file: Path | None) -> str:
    parts = []
    for c in err.conflicts:
        where = (
            options.get(c.key, c.key)
            if err.sources.get(c.key) == "option"
            else f"{c.key} in {config_file}"
        )
        parts.append(
            f"{where} {c.given!r} conflicts with the run ({c.key}={c.stored!r} in {err.run_config})"
        )
    return (
        "; ".join(parts)
        + ". A resumed run keeps what fixes what it computes (model, data stream, optimiser, schedule); "
        "start a new run with another --out to change it"
    )


def _run_values(params: dict[str, Any], config_file: Path | None) -> tuple[dict[str, Any], Path]:
    """The run's TrainConfig fields from its layers (mf360.train.runconfig), and RUN_DIR.

    Usage errors (exit 2) for a bad --config file, a resumed run asked to change what it
    computes, a SHARDS_DIR that is missing or gone; notes on stderr for length changes.
    """
    from mf360.train.checkpoint import CheckpointError
    from mf360.train.config import TrainConfig
    from mf360.train.runconfig import (
        TRAIN_RESUME_RULES,
        ResumeConflictError,
        RunConfigError,
        init_options,
        merge_config,
        read_config_file,
        run_config_path,
    )

    click_ctx = click.get_current_context()
    options = _option_names(click_ctx.command)
    given = {
        _FIELD_OF.get(name, name): _field_value(name, value)
        for name, value in params.items()
        if was_given(click_ctx, name)
    }
    for key in ("shards_dir", "init_from"):
        if key in given:  # stored absolute, so the run's config.json works from anywhere
            given[key] = str(Path(given[key]).absolute())
    try:
        file_values = (
            read_config_file(config_file, TrainConfig, drop_actions=TRAIN_RESUME_RULES.actions)
            if config_file
            else None
        )
    except RunConfigError as err:
        raise click.BadParameter(str(err), param_hint="'--config'") from None
    out_text = given.get("out_dir") or (file_values or {}).get("out_dir")
    if out_text is None:
        click.echo(
            f"WARNING: no --out given, so the run is written to ./{DEFAULT_RUN_DIR}; this default is "
            "deprecated and goes in the next release: pass --out RUN_DIR",
            err=True,
        )
        out_text = str(DEFAULT_RUN_DIR)
    out_dir = Path(out_text)
    given["out_dir"] = out_text

    stored = None
    resume = bool(params["resume"])
    if resume:
        if given.get("init_from"):
            raise click.UsageError(
                "--init-from starts a new run and --resume continues one; give one of them"
            )
        stored_path = run_config_path(out_dir)
        if stored_path.is_file():
            try:
                stored = read_config_file(stored_path, TrainConfig)
            except RunConfigError as err:
                raise click.ClickException(str(err)) from None
        elif (out_dir / "checkpoint.pt").is_file():
            click.echo(
                f"WARNING: {stored_path} is missing, so the run's options are not read back: "
                "give them again (the checkpoint still refuses a different run)",
                err=True,
            )
    try:
        merged = merge_config(
            TrainConfig,
            given,
            file_values,
            stored,
            TRAIN_RESUME_RULES,
            run_config=run_config_path(out_dir),
        )
    except ResumeConflictError as err:
        raise click.UsageError(_conflict_message(err, options, config_file)) from None
    except RunConfigError as err:
        raise click.UsageError(str(err)) from None
    values = merged.values
    for change in merged.length_changes:
        click.echo(
            f"note: resuming with {options.get(change.key, change.key)} {_shown(change.given)} "
            f"instead of {_shown(change.stored)}: the cosine learning-rate schedule is re-planned over the new length "
            "from the step the checkpoint reached",
            err=True,
        )

    shards_text = values.get("shards_dir")
    if shards_text is None:
        raise click.UsageError(
            "Missing argument 'SHARDS_DIR' (or a --config FILE / --resume run that names it)."
        )
    shards_dir = Path(shards_text)
    if not shards_dir.is_dir():
        origin = run_config_path(out_dir) if merged.sources["shards_dir"] == "run" else config_file
        raise click.BadParameter(
            f"Directory {str(shards_dir)!r} (named by {origin}) does not exist; give SHARDS_DIR",
            param_hint="'SHARDS_DIR'",
        )
    if values.get("init_from") and not resume:
        try:
            inherited = init_options(values["init_from"])
        except CheckpointError as err:
            raise click.ClickException(str(err)) from None
        for key, value in inherited.items():
            values.setdefault(key, value)

    return values, out_dir


@click.command(context_settings={"show_default": True})
@click.argument(
    "shards_dir",
    required=False,
    type=ExistingPath(file_okay=False),
)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=Path, file_okay=False),
    default=None,
    show_default=False,
    help="RUN_DIR for checkpoint.pt, metrics.csv, config.json. Leaving it out writes ./run with a warning (deprecated).",
)
@click.option(
    "--config",
    "config_file",
    type=ExistingPath(dir_okay=False),
    default=None,
    help='JSON of options (a run\'s config.json, or {"lr": 2e-4, ...} in TrainConfig names); options given here win.',
)
@click.option(
    "--resume",
    is_flag=True,
    help="Continue RUN_DIR/checkpoint.pt exactly, with the options of RUN_DIR/config.json (SHARDS_DIR too).",
)
@click.option(
    "--init-from",
    type=ExistingPath(),
    default=None,
    help="Start a new run from this checkpoint's (or RUN_DIR's) model weights; fresh optimiser and schedule; --preset/--fusion default to its.",
)
@click.option("--overwrite", is_flag=True, help="Start afresh even if RUN_DIR holds a checkpoint.")
@click.option("--preset", type=PRESET, default="tiny", help="Model size (mf360.model.PRESETS).")
@click.option(
    "--fusion",
    type=click.Choice(["token", "cls", "none"]),
    default=None,
    help="Camera fusion (token: every LiDAR token attends; cls: CrossViT class token; none: LiDAR only). Default: the preset's.",
)
@click.option(
    "--norm-pix-loss", is_flag=True, help="Regress per-patch normalised targets (MAE option)."
)
@click.option("--mask-ratio", default=0.5, help="Fraction of LiDAR patches masked.")
@click.option(
    "--fusion-locality",
    "fusion_locality_patches",
    default=0.0,
    help="token fusion: bias the cross-attention to the camera tokens at the query's place (Gaussian sigma in patches; for --camera-mode panorama shards; 0: off).",
)
@click.option("--epochs", default=57, help="Passes over the train split (paper: 57).")
@click.option(
    "--max-steps",
    type=int,
    default=None,
    help="Stop after this many steps in total (smoke runs); the cosine then anneals over them. 0: no limit (lifts a resumed run's).",
)
@click.option("--batch-size", default=8, help="Samples per step per process.")
@click.option("--lr", default=1e-4, help="Peak learning rate (AdamW).")
@click.option("--min-lr", default=0.0, help="Floor of the cosine schedule.")
@click.option(
    "--weight-decay", default=0.05, help="AdamW weight decay (not on biases, norms, tokens)."
)
@click.option("--warmup-steps", default=0, help="Linear warm-up steps before the cosine.")
@click.option("--grad-clip", default=1.0, help="Max gradient norm; 0 disables clipping.")
@click.option("--seed", default=0, help="Seeds model init, data order and masks.")
@device_option()
@click.option("--amp/--no-amp", default=True, help="bf16 autocast on CUDA.")
@click.option("--compile", "compile_", is_flag=True, help="torch.compile the model.")
@renamed_option(
    "--workers",
    "num_workers",
    old="--num-workers",
    type=click.IntRange(min=0),
    default=1,
    help="DataLoader worker processes per GPU/process (0: load in the training process).",
)
@click.option(
    "--shuffle-buffer",
    default=64,
    help="Rows in each loader stream's shuffle buffer (about 1 MB each at 64 x 1024).",
)
@click.option("--val-split", default="val", help="Split validated every epoch ('' for none).")
@click.option(
    "--val-max-batches",
    type=int,
    default=None,
    help="Validate on at most this many batches per process.",
)
@click.option(
    "--eval-batch-size",
    type=int,
    default=None,
    help="Validation batch size (default: --batch-size).",
)
@click.option(
    "--checkpoint-every",
    type=int,
    default=None,
    help="Also checkpoint every N steps (always at epoch ends).",
)
@click.option(
    "--allow-incomplete", is_flag=True, help="Train on the shards of an interrupted conversion."
)
@click.option("--log-every", default=10, help="Steps between progress updates.")
@threads_option()
@click.option(
    "--tensorboard/--no-tensorboard",
    default=True,
    help="Write RUN_DIR/tensorboard (a note on stderr when tensorboard is not installed).",
)
@quiet_option()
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
    from mf360.shards.dataset import DataError
    from mf360.shards.manifest import ManifestError
    from mf360.train.checkpoint import CheckpointError
    from mf360.train.config import TrainConfig
    from mf360.train.distributed import DistContext
    from mf360.train.loop import TrainError, TrainHooks, train

    values, out_dir = _run_values(params, config_file)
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
        origin = f" (options from {config_file} and the command line)" if config_file else ""
        raise click.UsageError(f"{err}{origin}") from None
    hooks: Any = _ProgressHooks(out_dir, tensorboard, quiet) if ctx.is_main else TrainHooks()
    try:
        result = train(config, ctx, hooks)
    except (TrainError, CheckpointError, ManifestError, DataError) as err:
        from mf360.cli import one_line

        raise click.ClickException(one_line(str(err))) from None
    finally:
        if isinstance(hooks, _ProgressHooks):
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
