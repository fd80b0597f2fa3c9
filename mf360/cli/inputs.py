"""What a command reads, checked: a converted SHARDS_DIR and its splits."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click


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
