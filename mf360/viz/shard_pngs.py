"""The PNGs of `mf360 visualize SHARDS_DIR`: each chosen frame's camera, channels and overview,
and with a checkpoint its reconstruction panels (`mf360.viz.panels` draws them)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from mf360._io import write_png
from mf360.viz.figures import Figure
from mf360.viz.frames import FrameError, ShardFrame, frame_row, read_frames, spread_indices
from mf360.viz.panels import View
from mf360.viz.recon import CheckpointModel, load_checkpoint_model


def draw_shards(
    shards_dir: Path,
    manifest: Mapping[str, Any],
    out_dir: Path,
    split: str,
    *,
    indices: Sequence[int] = (),
    frame_key: tuple[str, int] | None = None,
    count: int | None = None,
    checkpoint: Path | None = None,
    seed: int = 0,
    device: str = "auto",
    row_scale: int = 4,
    progress: Callable[[list[ShardFrame]], Iterable[ShardFrame]] = iter,
) -> list[Path]:
    """Write the PNGs of the chosen frames of `split` into `out_dir`.

    Args:
        shards_dir, manifest: a converted dataset (`load_manifest`) and `split` one of its splits.
        indices, frame_key: the rows to draw, and the frame (sequence, frame id) to add to them;
            when neither is given, `count` (default 4) rows spread evenly over the split.
        checkpoint, seed, device: with a checkpoint (a file or a RUN_DIR), also each frame's
            reconstruction panels, on the mask `mf360 evaluate --mask-seeds SEED` gives the
            frame, computed on `device` ("auto" | "cpu" | "cuda" | "mps").
        row_scale: every panorama row is drawn this many pixels tall.
        progress: wraps the frames as they are drawn (a progress bar).

    Returns:
        The PNGs written, in order.

    Raises:
        FrameError: `frame_key` is not in the split, an index is outside it, or it has no frames.
        CheckpointError: the checkpoint cannot be loaded or was trained on other data.
    """
    from mf360.channels import continuous
    from mf360.shards.manifest import split_rows
    from mf360.viz.panels import camera_figure, channel_figure, overview_figure

    size = split_rows(shards_dir, manifest, split)
    chosen = list(indices)
    if frame_key is not None:
        chosen.append(frame_row(shards_dir, manifest, split, *frame_key))
    if not chosen:
        chosen = spread_indices(size, 4 if count is None else count)
    if not chosen:
        raise FrameError(
            f"{shards_dir}: split {split!r} has no frames; choose another with --split "
            f"({', '.join(f'{s}: {split_rows(shards_dir, manifest, s)}' for s in manifest['splits'])})"
        )
    try:
        frames = read_frames(shards_dir, manifest, split, chosen)
    except IndexError as err:
        raise FrameError(str(err)) from None
    view = View.from_manifest(manifest, row_scale)
    pngs = None
    if checkpoint is not None:
        pngs = ReconstructionPngs(load_checkpoint_model(checkpoint, manifest, device), seed)

    written: list[Path] = []
    for f in progress(frames):
        if f.has_camera:
            written.append(_png(out_dir / f"{f.stem}_camera.png", camera_figure(f, view)))
        for name in continuous(f.channels):
            written.append(_png(out_dir / f"{f.stem}_{name}.png", channel_figure(f, name, view)))
        written.append(_png(out_dir / f"{f.stem}_overview.png", overview_figure(f, view)))
        if pngs is not None:
            written += pngs.write(f, view, out_dir)
    return written


def _png(path: Path, figure: Figure) -> Path:
    write_png(path, figure.image)
    return path


class ReconstructionPngs:
    """Per frame, the reconstruction PNG of every channel the checkpoint's model reconstructs."""

    def __init__(self, recon: CheckpointModel, seed: int) -> None:
        self.recon = recon
        self.seed = seed
        self.note = (
            f"checkpoint {recon.path} (preset {recon.preset}, step {recon.step}); mask seed {seed}, "
            f"the mask that mf360 evaluate --mask-seeds {seed} uses for this frame"
        )

    def write(self, frame: ShardFrame, view: View, out_dir: Path) -> list[Path]:
        """OUT/<stem>_recon_<channel>.png for each channel; returns their paths."""
        from mf360.viz.panels import reconstruction_figure
        from mf360.viz.recon import reconstruct_frames

        m = self.recon
        (r,) = reconstruct_frames(m.model, m.stats, [frame], seed=self.seed, device=m.device)
        written = []
        for c, name in enumerate(m.stats.lidar_channels):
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
            written.append(_png(out_dir / f"{frame.stem}_recon_{name}.png", figure))
        return written
