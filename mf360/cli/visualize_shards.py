"""`mf360 visualize SHARDS_DIR`: checks the dataset, split and --frame, then calls
`mf360.viz.shard_pngs.draw_shards` (panoramas, camera and, with --checkpoint, reconstructions)."""

from __future__ import annotations

from pathlib import Path

import click

from mf360.cli.inputs import parse_frame_key, split_frames, warn_if_incomplete


def shards_mode(
    shards_dir: Path,
    out_dir: Path,
    split: str,
    indices: tuple[int, ...],
    count: int | None,
    key: str | None,
    checkpoint: Path | None,
    seed: int,
    device: str,
    row_scale: int,
    allow_incomplete: bool = False,
    quiet: bool = False,
) -> list[Path]:
    """The PNGs of the chosen frames of `split` (see `draw_shards`); returns their paths."""
    from tqdm import tqdm

    from mf360.shards.manifest import ManifestError, load_manifest
    from mf360.train.checkpoint import CheckpointError
    from mf360.viz.frames import FrameError
    from mf360.viz.shard_pngs import draw_shards

    try:
        manifest = load_manifest(shards_dir)
    except ManifestError as err:
        hint = ""
        if (shards_dir / "calibration").is_dir():
            hint = " (this looks like a KITTI-360 root: add --overlay --frame SEQ:FRAME)"
        raise click.ClickException(f"{err}{hint}") from None
    split_frames(shards_dir, warn_if_incomplete(shards_dir, allow_incomplete), split, "--split")
    try:
        return draw_shards(
            shards_dir,
            manifest,
            out_dir,
            split,
            indices=indices,
            frame_key=None if key is None else parse_frame_key(key),
            count=count,
            checkpoint=checkpoint,
            seed=seed,
            device=device,
            row_scale=row_scale,
            progress=lambda frames: tqdm(
                frames, desc="visualize", unit="frame", dynamic_ncols=True, disable=quiet
            ),
        )
    except (FrameError, CheckpointError) as err:
        raise click.ClickException(str(err)) from None
