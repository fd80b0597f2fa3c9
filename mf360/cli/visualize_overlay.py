"""`mf360 visualize ROOT --overlay`: checks --frame, then calls `mf360.viz.overlay.draw_overlays`
(a KITTI-360 scan drawn into the images of its cameras)."""

from __future__ import annotations

from pathlib import Path

import click

from mf360.cli.inputs import parse_frame_key


def overlay_mode(
    root: Path, key: str | None, cameras: tuple[str, ...], out_dir: Path
) -> list[Path]:
    """OUT/SEQ_FRAME_overlay_<camera>.png per camera of `cameras`; returns their paths.

    `key` is the --frame SEQ:FRAME (a usage error when missing), `root` a KITTI-360 root.
    """
    from mf360.datasets.base import SourceError
    from mf360.viz.overlay import draw_overlays

    if key is None:
        raise click.UsageError("--overlay needs --frame SEQ:FRAME (e.g. --frame 0:12)")
    sequence, frame = parse_frame_key(key)
    try:
        return draw_overlays(root, sequence, frame, cameras, out_dir)
    except SourceError as err:
        raise click.ClickException(str(err)) from None
