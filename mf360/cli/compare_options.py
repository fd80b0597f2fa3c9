"""The option callbacks of `mf360 finetune-compare` (the command is mf360/cli/finetune_compare.py)."""

from __future__ import annotations

from pathlib import Path

import click


def compare_protocols(ctx: click.Context, param: click.Parameter, value: str) -> tuple[str, ...]:
    """`--protocols`: a comma-separated list of distinct protocol names."""
    from mf360.finetune.compare import PROTOCOLS

    out = tuple(v.strip() for v in value.split(",") if v.strip())
    if not out or any(p not in PROTOCOLS for p in out) or len(set(out)) != len(out):
        raise click.BadParameter(f"{value!r}: choose from {', '.join(PROTOCOLS)}", ctx, param)
    return out


def compare_inits(ctx: click.Context, param: click.Parameter, value: tuple[str, ...]) -> tuple:
    """`--init` (repeated): each a source, optionally NAME=SOURCE; returns the named inits."""
    from mf360.cli.finetune_options import init_source
    from mf360.finetune.compare import name_inits

    pairs = []
    for item in value:
        name, source = ("", item)
        if "=" in item and not Path(item).exists():  # NAME=PATH (a path may hold "=" itself)
            name, source = item.split("=", 1)
        try:
            pairs.append((name or None, init_source(source)))
        except ValueError as err:
            raise click.BadParameter(str(err), ctx, param) from None
    try:
        return name_inits(pairs)
    except ValueError as err:
        raise click.BadParameter(str(err), ctx, param) from None
