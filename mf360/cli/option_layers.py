"""A command's options from layers: its defaults, a resumed run, `--config FILE`, the command line.

`mf360 train` keeps its layers in `TrainConfig` terms (mf360.cli.train_config). Commands without
one config dataclass (`mf360 finetune`) store their options under the command's own parameter
names: RUN_DIR/config.json gets an `"options"` object of every parameter's value, and
`--config FILE` reads either such a config.json or a flat JSON object of the same names. Each later
layer wins where it sets a value; values from files pass through the parameter's own click type and
callback, so a file's bad value gets the same check as a typed one, with the file named.
"""

from __future__ import annotations

import json
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

import click

from mf360.cli.conventions import was_given

OPTIONS_SECTION = "options"


def json_value(value: Any) -> Any:
    """A parameter's value as JSON holds it (paths as absolute strings, tuples as lists)."""
    if isinstance(value, Path):
        return str(value.absolute())
    if isinstance(value, tuple):
        return [json_value(v) for v in value]
    return value


def _label(param: click.Parameter) -> str:
    return param.opts[0] if isinstance(param, click.Option) else param.human_readable_name


def read_options(
    path: Path, command: click.Command, *, what: str = "config file", run_only: bool = False
) -> dict[str, Any] | None:
    """The options a JSON file sets: a run's config.json (its `"options"`) or a flat object.

    With `run_only`, the file must be a run's config.json: None when it has no `"options"` (a
    run written by an older version).

    Raises:
        click.BadParameter: unreadable or invalid JSON, not an object, or a key that is no
            parameter of `command` (with the closest one).
    """
    from mf360.cli import did_you_mean

    hint = "'--resume'" if run_only else "'--config'"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise click.BadParameter(f"{path}: no such {what}", param_hint=hint) from None
    except (OSError, UnicodeDecodeError) as err:
        raise click.BadParameter(f"{path}: unreadable {what}: {err}", param_hint=hint) from None
    except json.JSONDecodeError as err:
        raise click.BadParameter(
            f"{path}: not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})",
            param_hint=hint,
        ) from None
    if isinstance(data, dict) and isinstance(data.get(OPTIONS_SECTION), dict):
        data = data[OPTIONS_SECTION]
    elif run_only:
        return None
    if not isinstance(data, dict):
        raise click.BadParameter(
            f"{path}: a {what} holds a JSON object of options", param_hint=hint
        )
    names = [p.name for p in command.params if p.name]
    for key in data:
        if key not in names:
            raise click.BadParameter(
                f"{path}: unknown option {key!r}" + did_you_mean(key, names), param_hint=hint
            )
    return dict(data)


def resume_conflicts(
    stored: Mapping[str, Any], given: Mapping[str, Any], free: Collection[str]
) -> list[str]:
    """Names of the `given` options outside `free` whose value differs from the `stored` run's.

    A string equal to the stored one once made absolute is the same path (stored runs hold
    absolute paths).
    """

    def same(value: Any, before: Any) -> bool:
        now = json_value(value)
        return now == before or (isinstance(now, str) and str(Path(now).absolute()) == before)

    return [k for k, v in given.items() if k not in free and k in stored and not same(v, stored[k])]


def layer_params(
    ctx: click.Context,
    params: dict[str, Any],
    *,
    config_file: Path | None,
    stored: Mapping[str, Any] | None,
    stored_path: Path | None = None,
    free: Collection[str] = (),
) -> dict[str, Any]:
    """`params` with the values the command line left at their defaults taken from the layers.

    Args:
        ctx: the command's click context (which parameters were given, their types).
        params: the callback's parameters as click parsed them.
        config_file: `--config FILE`, or None.
        stored: the resumed run's stored options (`read_options` of RUN_DIR/config.json), or None.
        stored_path: that file, for messages.
        free: options a resumed run may change (how long or where it runs, how it logs); any
            other option given with another value than the stored run's is a usage error.

    Raises:
        click.BadParameter / click.UsageError (exit 2): a bad file or value, or a conflict.
    """
    by_name = {p.name: p for p in ctx.command.params if p.name}
    given = {k: v for k, v in params.items() if was_given(ctx, k)}
    from_file = (read_options(config_file, ctx.command) or {}) if config_file else {}
    out = dict(params)
    for source, layer in (("run", stored or {}), ("file", from_file)):
        for key, raw in layer.items():
            if key in given or key in ("resume", "overwrite", "config_file"):
                continue
            where = stored_path if source == "run" else config_file
            try:
                out[key] = by_name[key].process_value(ctx, raw)
            except click.BadParameter as err:
                raise click.BadParameter(
                    f"{err.message} (in {where})", param_hint=f"'{_label(by_name[key])}'"
                ) from None
    if stored is not None:
        asked = {**{k: out[k] for k in from_file if k in out}, **given}
        changed = resume_conflicts(stored, asked, {*free, "resume", "overwrite", "config_file"})
        if changed:
            parts = [
                f"{_label(by_name[k])} {json_value(asked[k])!r} (the run has {stored[k]!r})"
                for k in changed
            ]
            raise click.UsageError(
                f"{stored_path}: a resumed run keeps the options that fix what it computes; "
                f"changed: {'; '.join(parts)}. Start a new run with another --out to change them"
            )
    return out


def stored_options(ctx: click.Context, params: Mapping[str, Any]) -> dict[str, Any]:
    """Every parameter's value in JSON form, for RUN_DIR/config.json's `"options"`."""
    skip = {"resume", "overwrite", "config_file"}
    return {
        p.name: json_value(params[p.name])
        for p in ctx.command.params
        if p.name in params and p.name not in skip and not p.name.startswith("_old_")
    }
