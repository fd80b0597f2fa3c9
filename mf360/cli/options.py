"""Options shared by several commands, checked when the command line is parsed (usage errors, exit 2)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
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
