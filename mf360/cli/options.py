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


def positive_floats(ctx: click.Context, param: click.Parameter, value: str) -> tuple[float, ...]:
    """Callback: a comma-separated list of numbers > 0 (e.g. a learning-rate grid)."""
    try:
        out = tuple(float(v) for v in value.split(",") if v.strip())
    except ValueError:
        out = ()
    if not out or any(not v > 0 for v in out):
        raise click.BadParameter(f"{value!r}: give comma-separated numbers > 0", ctx, param)
    return out


def distinct_ints(ctx: click.Context, param: click.Parameter, value: str) -> tuple[int, ...]:
    """Callback: a comma-separated list of distinct integers (e.g. seeds)."""
    try:
        out = tuple(int(v) for v in value.split(",") if v.strip())
    except ValueError:
        out = ()
    if not out or len(set(out)) != len(out):
        raise click.BadParameter(f"{value!r}: give distinct comma-separated integers", ctx, param)
    return out


def unit_fractions(ctx: click.Context, param: click.Parameter, value: str) -> tuple[float, ...]:
    """Callback: a comma-separated list of fractions in (0, 1] (e.g. label fractions)."""
    out = positive_floats(ctx, param, value)
    if any(v > 1 for v in out):
        raise click.BadParameter(f"{value!r}: fractions must be in (0, 1]", ctx, param)
    return out
