"""Options shared by several commands, checked when the command line is parsed (usage errors, exit 2)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import click

DEVICES = ("auto", "cpu", "cuda", "mps")


def missing_device(kind: str) -> str | None:
    """Why `kind` ("auto" | "cpu" | "cuda" | "mps") cannot run here, or None when it can.

    Imports torch only for "cuda" and "mps", so "auto" and "cpu" cost nothing at parse time.
    """
    if kind == "cuda":
        import torch

        if not torch.cuda.is_available():
            return "torch sees no CUDA device on this machine (use --device cpu or auto)"
    elif kind == "mps":
        import torch

        if not torch.backends.mps.is_available():
            return "torch sees no Apple MPS device on this machine (use --device cpu or auto)"
    return None


def _check_device(ctx: click.Context, param: click.Parameter, value: str) -> str:
    problem = missing_device(value)
    if problem:
        raise click.BadParameter(f"{value!r}: {problem}", ctx=ctx, param=param)
    return value


def device_option(help_text: str = "auto: CUDA when available, else CPU.") -> Callable[..., Any]:
    """`--device auto|cpu|cuda|mps`, refused at parse time when this machine lacks that device."""
    return click.option(
        "--device",
        type=click.Choice(DEVICES),
        default="auto",
        callback=_check_device,
        help=help_text,
    )


class LazyChoice(click.Choice):
    """A choice whose values come from a registry imported only when the option is used.

    (`mf360 --help` must not import torch, and the model registry does.) Help lists the values;
    a wrong value is refused with the list and the closest value.
    """

    def __init__(self, load: Callable[[], Iterable[str]], what: str) -> None:
        self._load = load
        self._what = what
        self.case_sensitive = True

    @property  # type: ignore[override]
    def choices(self) -> Sequence[str]:
        return tuple(self._load())

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if value in self.choices:
            return value
        from mf360.cli import did_you_mean

        self.fail(
            f"unknown {self._what} {value!r}; choose from {', '.join(self.choices)}."
            + did_you_mean(str(value), self.choices),
            param,
            ctx,
        )


def _preset_names() -> list[str]:
    from mf360.model.presets import PRESETS

    return list(PRESETS)


PRESET = LazyChoice(_preset_names, "model preset")


# -- one output convention and renamed options, the old forms kept one release ------------------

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
    # No explicit `default=None` with `required`: click >= 8.2 counts an explicit None default as
    # a value, so the required option would go unenforced (evaluate-seg ran with out_dir None).
    return click.option(
        "--out",
        "out_dir",
        type=OutPath(file_okay=file_okay, dir_okay=dir_okay),
        **({"required": True} if required else {"default": None}),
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


def quiet_option() -> Callable[..., Any]:
    """`--quiet/-q`: no progress bars or per-step lines; warnings, errors and the result still print."""
    return click.option(
        "--quiet",
        "-q",
        is_flag=True,
        help="No progress bars or per-step lines (warnings, errors and the final summary still print).",
    )


def threads_option() -> Callable[..., Any]:
    """`--threads N`: torch CPU threads (default: torch's choice); set with `apply_threads`."""
    return click.option(
        "--threads",
        type=click.IntRange(min=1),
        default=None,
        help="torch CPU threads (default: torch's choice).",
    )


def apply_threads(threads: int | None) -> None:
    """`torch.set_num_threads(threads)` when given."""
    if threads:
        import torch

        torch.set_num_threads(threads)


class ExistingPath(click.Path):
    """`click.Path(exists=True)` whose message names the path first, like mf360's other errors.

    A missing input is a usage error (exit 2) in every command: `Invalid value for 'ROOT':
    world/: not found`.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(exists=False, path_type=Path, **kwargs)

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        from mf360.shards.fs import RemoteError, is_url, localize
        from mf360.shards.manifest import ManifestError

        if is_url(value):
            # A dataset URL (s3://, gs://, any fsspec URL): staged into the local cache here, so
            # the command reads local shards (mf360/shards/fs.py).
            try:
                return localize(str(value))
            except ManifestError as err:  # bad data, not bad usage: exit 1
                raise click.ClickException(str(err)) from None
            except (RemoteError, ValueError) as err:  # ValueError: a bad MF360_REMOTE_READ
                self.fail(str(err), param, ctx)
        path = Path(value)
        if not path.exists():
            self.fail(f"{value}: not found", param, ctx)
        if not self.file_okay and not path.is_dir():
            self.fail(f"{value}: is a file, not a directory", param, ctx)
        if not self.dir_okay and path.is_dir():
            self.fail(f"{value}: is a directory, not a file", param, ctx)
        return super().convert(value, param, ctx)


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
