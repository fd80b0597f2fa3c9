"""The click side of a run's option layers (the layers and their rules: mf360.train.option_layers).

Both `mf360 train` (mf360/cli/train_layers.py) and `mf360 finetune` take from here which options
the user gave (click's ParameterSource: a default is no layer of its own, it yields to a stored
run and to `--config FILE`), the files read as usage errors (exit 2) that name the option, and
the option names for messages. `mf360 finetune`, which has no one config dataclass, stores its
options under the command's own parameter names (RUN_DIR/config.json's `"options"`); values from
its files pass through the parameter's own click type and callback, so a file's bad value gets
the same check as a typed one, with the file named.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from mf360.cli.conventions import was_given

if TYPE_CHECKING:  # the library imports torch's package (mf360.train): only when a run starts
    from mf360.train.option_layers import ResumeRules

OPTIONS_SECTION = "options"


def given_options(ctx: click.Context, params: Mapping[str, Any]) -> dict[str, Any]:
    """The parameters of `params` the user set (command line, old spelling too), not defaults."""
    return {name: value for name, value in params.items() if was_given(ctx, name)}


def option_label(param: click.Parameter) -> str:
    """How the user names `param`: `--workers`, `SHARDS_DIR`."""
    return param.opts[0] if isinstance(param, click.Option) else param.human_readable_name


def read_layer(
    path: Path,
    cls: type | None,
    section: str,
    *,
    hint: str,
    what: str = "config file",
    run_only: bool = False,
    drop_actions: Collection[str] = (),
) -> dict[str, Any] | None:
    """`mf360.train.option_layers.read_config_file`, its refusal a usage error on option `hint`."""
    from mf360.train.option_layers import RunConfigError, read_config_file

    try:
        return read_config_file(
            path, cls, section, drop_actions=tuple(drop_actions), what=what, run_only=run_only
        )
    except RunConfigError as err:
        raise click.BadParameter(str(err), param_hint=hint) from None


def read_options(
    path: Path, command: click.Command, *, what: str = "config file", run_only: bool = False
) -> dict[str, Any] | None:
    """The options a JSON file sets for `command`: a run's config.json (its `"options"`) or a
    flat object; with `run_only`, None for a run's config.json without `"options"` (an older run).

    Raises:
        click.BadParameter: unreadable or invalid JSON, not an object, or a key that is no
            parameter of `command` (with the closest one).
    """
    from mf360.cli import did_you_mean

    hint = "'--resume'" if run_only else "'--config'"
    data = read_layer(path, None, OPTIONS_SECTION, hint=hint, what=what, run_only=run_only)
    names = [p.name for p in command.params if p.name]
    for key in data or {}:
        if key not in names:
            raise click.BadParameter(
                f"{path}: unknown option {key!r}" + did_you_mean(key, names), param_hint=hint
            )
    return data


def _through_click(
    ctx: click.Context, layer: Mapping[str, Any], where: Path | None, keep: Collection[str]
) -> dict[str, Any]:
    """`layer`'s values through their parameter's click type and callback; those in `keep`
    (given on the command line, or actions) stay as the file has them: they never become values."""
    by_name = {p.name: p for p in ctx.command.params if p.name}
    out = {}
    for key, raw in layer.items():
        if key in keep:
            out[key] = raw
            continue
        try:
            out[key] = by_name[key].process_value(ctx, raw)
        except click.BadParameter as err:
            raise click.BadParameter(
                f"{err.message} (in {where})", param_hint=f"'{option_label(by_name[key])}'"
            ) from None
    return out


def layer_params(
    ctx: click.Context,
    params: dict[str, Any],
    *,
    config_file: Path | None,
    stored: Mapping[str, Any] | None,
    stored_path: Path | None,
    rules: ResumeRules,
) -> dict[str, Any]:
    """`params` with the values the command line left at their defaults taken from the layers.

    Args:
        ctx: the command's click context (which parameters were given, their types).
        params: the callback's parameters as click parsed them.
        config_file: `--config FILE`, or None.
        stored: the resumed run's stored options (`read_options` of RUN_DIR/config.json), or None.
        stored_path: that file, for messages.
        rules: what a resumed run may change, by parameter name.

    Raises:
        click.BadParameter / click.UsageError (exit 2): a bad file or value, or a conflict.
    """
    from mf360.train.option_layers import ResumeConflictError, merge_config

    given = given_options(ctx, params)
    from_file = (read_options(config_file, ctx.command) or {}) if config_file else {}
    keep = {*given, *rules.actions}
    run_layer = None if stored is None else _through_click(ctx, stored, stored_path, keep)
    file_layer = _through_click(ctx, from_file, config_file, keep)
    try:
        merged = merge_config(
            None, given, file_layer, run_layer, rules, run_config=stored_path or ""
        )
    except ResumeConflictError as err:
        labels = {p.name: option_label(p) for p in ctx.command.params if p.name}
        parts = [f"{labels[c.key]} {c.given!r} (the run has {c.stored!r})" for c in err.conflicts]
        raise click.UsageError(
            f"{stored_path}: a resumed run keeps the options that fix what it computes; "
            f"changed: {'; '.join(parts)}. Start a new run with another --out to change them"
        ) from None
    return {**params, **merged.values}


def stored_options(
    ctx: click.Context, params: Mapping[str, Any], actions: Collection[str]
) -> dict[str, Any]:
    """Every parameter's value in JSON form but the `actions`, for RUN_DIR/config.json's
    `"options"`."""
    from mf360.train.option_layers import json_form

    return {
        p.name: json_form(params[p.name])
        for p in ctx.command.params
        if p.name in params and p.name not in actions and not p.name.startswith("_old_")
    }
