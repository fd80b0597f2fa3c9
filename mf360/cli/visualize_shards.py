"""`mf360 visualize SHARDS_DIR`: panoramas, camera and (with --checkpoint) reconstructions of frames."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from mf360._io import write_png
from mf360.cli.inputs import frame_row, split_frames, warn_if_incomplete

if TYPE_CHECKING:
    from mf360.viz.frames import ShardFrame
    from mf360.viz.panels import View


def draw_shards(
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
    written: list[Path],
    allow_incomplete: bool = False,
    quiet: bool = False,
) -> None:
    """Write the PNGs of the chosen frames of `split` and append their paths to `written`.

    The frames: the `indices` rows and the `key` frame, else `count` (default 4) spread evenly
    over the split. With `checkpoint`, also each frame's reconstruction panels.
    """
    from tqdm import tqdm

    from mf360.channels import continuous
    from mf360.shards.manifest import ManifestError, load_manifest, split_rows
    from mf360.viz.frames import read_frames, spread_indices
    from mf360.viz.panels import View, camera_figure, channel_figure, overview_figure

    try:
        manifest = load_manifest(shards_dir)
    except ManifestError as err:
        hint = ""
        if (shards_dir / "calibration").is_dir():
            hint = " (this looks like a KITTI-360 root: add --overlay --frame SEQ:FRAME)"
        raise click.ClickException(f"{err}{hint}") from None
    split_frames(shards_dir, warn_if_incomplete(shards_dir, allow_incomplete), split, "--split")
    size = split_rows(shards_dir, manifest, split)
    chosen = list(indices)
    if key is not None:
        chosen.append(frame_row(shards_dir, manifest, split, key))
    if not chosen:
        chosen = spread_indices(size, 4 if count is None else count)
    if not chosen:
        raise click.ClickException(
            f"{shards_dir}: split {split!r} has no frames; choose another with --split "
            f"({', '.join(f'{s}: {split_rows(shards_dir, manifest, s)}' for s in manifest['splits'])})"
        )
    try:
        frames = read_frames(shards_dir, manifest, split, chosen)
    except IndexError as err:
        raise click.ClickException(str(err)) from None
    view = View.from_manifest(manifest, row_scale)

    recon: Any = None
    if checkpoint is not None:
        recon = Reconstructor(checkpoint, shards_dir, manifest, seed, device)

    for f in tqdm(frames, desc="visualize", unit="frame", dynamic_ncols=True, disable=quiet):
        if f.has_camera:
            png = out_dir / f"{f.stem}_camera.png"
            write_png(png, camera_figure(f, view).image)
            written.append(png)
        for name in continuous(f.channels):
            png = out_dir / f"{f.stem}_{name}.png"
            write_png(png, channel_figure(f, name, view).image)
            written.append(png)
        png = out_dir / f"{f.stem}_overview.png"
        write_png(png, overview_figure(f, view).image)
        written.append(png)
        if recon is not None:
            recon.write(f, view, out_dir, written)


class Reconstructor:
    """Checkpoint loaded once; per frame the reconstruction PNGs of every channel."""

    def __init__(
        self,
        checkpoint: Path,
        shards_dir: Path,
        manifest: Mapping[str, Any],
        seed: int,
        device: str,
    ) -> None:
        from mf360.shards.normalize import NormStats
        from mf360.train.checkpoint import CheckpointError, check_data, resolve_checkpoint
        from mf360.train.distributed import DistContext, resolve_device
        from mf360.train.eval.evaluate import load_model

        path = resolve_checkpoint(checkpoint)
        try:
            self.device = resolve_device(device, DistContext())
            self.model, state = load_model(path, self.device)
            check_data(state, manifest, path)
        except (CheckpointError, ValueError, RuntimeError) as err:
            raise click.ClickException(str(err)) from None
        self.stats = NormStats.from_dict(state["stats"])
        self.seed = seed
        self.note = (
            f"checkpoint {path} (preset {state['preset']}, step {state['step']}); mask seed {seed}, "
            f"the mask that mf360 evaluate --mask-seeds {seed} uses for this frame"
        )

    def write(self, frame: ShardFrame, view: View, out_dir: Path, written: list[Path]) -> None:
        from mf360.viz.panels import reconstruction_figure
        from mf360.viz.recon import reconstruct_frames

        (r,) = reconstruct_frames(
            self.model, self.stats, [frame], seed=self.seed, device=self.device
        )
        for c, name in enumerate(self.stats.lidar_channels):
            figure = reconstruction_figure(
                frame,
                name,
                r.masked,
                r.raw["with_camera"][c],
                r.raw["without_camera"][c],
                r.ms_ssim,
                view,
                note=self.note,
            )
            png = out_dir / f"{frame.stem}_recon_{name}.png"
            write_png(png, figure.image)
            written.append(png)
