"""`mf360 train`'s run options: the command line, --config FILE and a resumed run, merged.

The layers and their rules live in mf360.train.option_layers, their click side (which options
were given, files read as usage errors) in mf360.cli.option_layers; here they meet `mf360 train`:
its option names in messages, the default RUN_DIR, `--init-from`, the notes on stderr.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from mf360.cli.option_layers import given_options, option_label, read_layer

# Command-line parameter -> TrainConfig field, where the names differ.
_FIELD_OF = {"compile_": "compile"}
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
        names[_FIELD_OF.get(param.name, param.name)] = option_label(param)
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


def run_values(params: dict[str, Any], config_file: Path | None) -> tuple[dict[str, Any], Path]:
    """The run's TrainConfig fields from its layers (mf360.train.option_layers), and RUN_DIR.

    Usage errors (exit 2) for a bad --config file, a resumed run asked to change what it
    computes, a SHARDS_DIR that is missing or gone; notes on stderr for length changes.
    """
    from mf360.train.checkpoint import CheckpointError
    from mf360.train.config import TRAIN_RESUME_RULES, TrainConfig
    from mf360.train.init_weights import init_options
    from mf360.train.option_layers import (
        ResumeConflictError,
        RunConfigError,
        merge_config,
        run_config_path,
    )

    click_ctx = click.get_current_context()
    options = _option_names(click_ctx.command)
    given = {
        _FIELD_OF.get(name, name): _field_value(name, value)
        for name, value in given_options(click_ctx, params).items()
    }
    for key in ("shards_dir", "init_from"):
        if key in given:  # stored absolute, so the run's config.json works from anywhere
            given[key] = str(Path(given[key]).absolute())
    file_values = (
        read_layer(
            config_file,
            TrainConfig,
            "train",
            hint="'--config'",
            drop_actions=TRAIN_RESUME_RULES.actions,
        )
        if config_file
        else None
    )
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
        if stored_path.is_file():  # a bad config file: a usage error, as for --config
            stored = read_layer(stored_path, TrainConfig, "train", hint="'--resume'")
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
