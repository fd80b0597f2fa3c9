"""What a command reads, checked: a converted SHARDS_DIR, its splits, SEQ:FRAME keys."""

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


def parse_frame_key(value: str) -> tuple[str, int]:
    """`SEQ:FRAME` -> (sequence folder name, frame id); SEQ may be `3`, `0003` or the full name."""
    from mf360.datasets.kitti360.layout import SEQUENCE_PATTERN, sequence_name

    seq, sep, frame = value.rpartition(":")
    if not sep or not seq or not frame.strip().isdigit():
        raise click.BadParameter(
            f"{value!r}: expected SEQ:FRAME, e.g. 2013_05_28_drive_0000_sync:12 or 0:12"
        )
    seq = seq.strip()
    name = sequence_name(int(seq)) if seq.isdigit() else seq
    if not SEQUENCE_PATTERN.match(name):
        raise click.BadParameter(
            f"{seq!r} is not a KITTI-360 sequence (2013_05_28_drive_XXXX_sync)"
        )
    return name, int(frame)
