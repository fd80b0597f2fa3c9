"""The conventions every command shares: `--out` (a folder, a file or an object-storage URL),
renamed options and the positional output kept one release, where a value came from."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

EXPLICIT_SOURCES = (
    click.core.ParameterSource.COMMANDLINE,
    click.core.ParameterSource.ENVIRONMENT,
    click.core.ParameterSource.PROMPT,
)
_RENAMED_KEY = "mf360.renamed"


def deprecation_note(old: str, new: str) -> None:
    """One `DEPRECATED:` line on stderr: `old` still works in this release; use `new`."""
    click.echo(
        f"DEPRECATED: {old} still works in this release but goes in the next; use {new}", err=True
    )


def was_given(ctx: click.Context, name: str) -> bool:
    """Whether parameter `name` was set by the user (command line, old spelling too), not by its default."""
    return _explicit(ctx, name) or name in ctx.meta.get(_RENAMED_KEY, {})


def _explicit(ctx: click.Context, name: str) -> bool:
    return ctx.get_parameter_source(name) in EXPLICIT_SOURCES


def out_option(
    help_text: str, *, file_okay: bool = False, dir_okay: bool = True, required: bool = False
) -> Callable[..., Any]:
    """`--out PATH`, the one way every command names what it writes (`out_dir` in the callback).

    Defaults to None so a command can tell it was left out (see `resolve_out`); `required`: a
    command with no positional output form of old makes click refuse its absence.
    """
    return click.option(
        "--out",
        "out_dir",
        type=OutPath(file_okay=file_okay, dir_okay=dir_okay),
        default=None,
        required=required,
        help=help_text,
    )


def legacy_out_argument(name: str = "legacy_out") -> Callable[..., Any]:
    """An optional positional output kept for one release (`resolve_out` reports its use)."""
    return click.argument(
        name, required=False, type=click.Path(path_type=Path, file_okay=False), metavar=""
    )


def resolve_out(command: str, out: Path | None, positional: Path | None) -> Path:
    """The output of `command`: `--out`, or the deprecated positional form with a note on stderr.

    Raises:
        click.UsageError: both given, or neither.
    """
    if positional is not None:
        if out is not None:
            raise click.UsageError(
                f"the output is given twice: --out {out} and the argument {positional}; give --out only"
            )
        deprecation_note(f"`mf360 {command}` with the output as an argument", f"--out {positional}")
        return positional
    if out is None:
        raise click.UsageError("Missing option '--out'.")
    return out


def renamed_option(*decls: str, old: str, **kwargs: Any) -> Callable[..., Any]:
    """`click.option(*decls, **kwargs)` plus a hidden old spelling `old` kept for one release.

    The old spelling sets the same parameter (and counts as given, for `was_given`) and prints a `DEPRECATED:` note; giving both spellings is a usage error.
    """
    new = next(d for d in decls if d.startswith("--"))
    dest = next((d for d in decls if not d.startswith("-")), new[2:].replace("-", "_"))
    user_callback = kwargs.pop("callback", None)

    def take_old(ctx: click.Context, param: click.Parameter, value: Any) -> Any:
        renamed = ctx.meta.get(_RENAMED_KEY, {})
        if dest in renamed:
            if _explicit(ctx, dest):
                raise click.UsageError(f"{old} is the old spelling of {new}; give {new} only")
            value = renamed[dest]
        return user_callback(ctx, param, value) if user_callback else value

    def note_old(ctx: click.Context, param: click.Parameter, value: Any) -> None:
        if value is None:
            return
        if dest in ctx.params and _explicit(ctx, dest):
            raise click.UsageError(f"{old} is the old spelling of {new}; give {new} only")
        deprecation_note(old, new)
        ctx.meta.setdefault(_RENAMED_KEY, {})[dest] = value

    value_type = kwargs.get("type")
    if value_type is None and kwargs.get("default") is not None:
        value_type = type(kwargs["default"])

    def decorate(func: Callable[..., Any]) -> Callable[..., Any]:
        func = click.option(
            old,
            f"_old_{dest}",
            type=value_type,
            default=None,
            hidden=True,
            expose_value=False,
            callback=note_old,
        )(func)
        return click.option(*decls, callback=take_old, **kwargs)(func)

    return decorate


class OutPath(click.Path):
    """An output folder or file: a `Path`, or the URL itself (str) for a dataset on object storage."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(path_type=Path, **kwargs)

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        from mf360.shards.fs import is_url

        if is_url(value):
            return str(value)
        return super().convert(value, param, ctx)


def staged_out(out: Path | str) -> tuple[Path, str | None]:
    """Where a command writes `out` locally, and the URL to upload it to after (None: local)."""
    from mf360.shards.fs import is_url, writing_dir

    if isinstance(out, str) and is_url(out):
        return writing_dir(out), out
    return Path(out), None


def upload_out(local: Path, url: str | None) -> None:
    """Upload a finished dataset to its URL (`staged_out`); errors become a ClickException."""
    if url is None:
        return
    from mf360.shards.fs import RemoteError, upload

    try:
        upload(local, url)
    except RemoteError as err:
        raise click.ClickException(str(err)) from None
