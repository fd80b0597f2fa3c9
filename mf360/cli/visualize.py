"""`mf360 visualize`: PNG panoramas, reconstructions, calibration overlays and training curves."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click
import numpy as np

from mf360.cli.options import (
    ExistingPath,
    apply_threads,
    device_option,
    quiet_option,
    threads_option,
)
from mf360.cli.project import write_png

if TYPE_CHECKING:
    from mf360.viz.frames import ShardFrame
    from mf360.viz.panels import View


def parse_frame_key(value: str) -> tuple[str, int]:
    """`SEQ:FRAME` -> (sequence folder name, frame id); SEQ may be `3`, `0003` or the full name."""
    from mf360.kitti360.layout import SEQUENCE_PATTERN, sequence_name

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


def frame_not_found(
    shards_dir: Path, manifest: dict[str, Any], split: str, sequence: str, frame: int
) -> str:
    """Why `SEQ:FRAME` is not in `split`, naming the split that holds it if another does."""
    from mf360.viz.frames import find_frame

    for other in manifest["splits"]:
        if other != split and find_frame(shards_dir, manifest, other, sequence, frame) is not None:
            return f"{shards_dir}: {sequence}:{frame:010d} is in split {other!r}, not {split!r}: add --split {other}"
    return f"{shards_dir}: {sequence}:{frame:010d} is in no split (skipped by the conversion, or not converted)"


def read_metrics_csv(path: Path) -> dict[str, np.ndarray]:
    """A metrics CSV -> column -> float array (blank or non-numeric cells are NaN)."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as err:
        raise click.ClickException(f"{path}: cannot read the metrics: {err}") from None
    if not rows:
        raise click.ClickException(f"{path}: no rows (has a training epoch finished yet?)")
    if "epoch" not in rows[0]:
        raise click.ClickException(
            f"{path}: no 'epoch' column (header: {', '.join(rows[0])}); expected a metrics.csv of "
            "`mf360 train` or the paper's epoch, ssim_full_input, ssim_no_cam"
        )

    def number(text: str | None) -> float:
        try:
            return float(text) if text not in (None, "") else math.nan
        except ValueError:
            return math.nan

    return {k: np.array([number(r.get(k)) for r in rows]) for k in rows[0] if k is not None}


def _save(path: Path, rgb: np.ndarray, written: list[Path]) -> None:
    write_png(path, rgb)
    written.append(path)


def _metrics(metrics: Path, out_dir: Path, written: list[Path]) -> None:
    from mf360.cli.train import STEP_LOG_NAME
    from mf360.viz.curves import training_curves

    path = metrics / "metrics.csv" if metrics.is_dir() else metrics
    columns = read_metrics_csv(path)
    step_log = path.parent / STEP_LOG_NAME
    logged = step_log.is_file() and len(step_log.read_text(encoding="utf-8").splitlines()) > 1
    steps = read_metrics_csv(step_log) if logged else None
    try:
        image = training_curves(columns, title=str(path), steps=steps)
    except ValueError as err:
        raise click.ClickException(f"{path}: {err}") from None
    _save(out_dir / "training_curves.png", image, written)


def _overlay(
    root: Path, key: str | None, cameras: tuple[str, ...], out_dir: Path, written: list[Path]
) -> None:
    import cv2

    from mf360.cameras.registry import camera_spec, rig_cameras
    from mf360.kitti360.calibration import CalibrationError, load_calibration
    from mf360.kitti360.layout import DatasetError, open_root
    from mf360.kitti360.scan import ScanError, read_scan
    from mf360.viz.overlay import camera_points, overlay_figure

    if key is None:
        raise click.UsageError("--overlay needs --frame SEQ:FRAME (e.g. --frame 0:12)")
    sequence, frame = parse_frame_key(key)
    try:
        dataset = open_root(root)
        calib = load_calibration(dataset.calibration_dir)
        rig = rig_cameras(calib, cameras)
    except (DatasetError, CalibrationError) as err:
        raise click.ClickException(str(err)) from None
    pairing = dataset.pair_frames(sequence, {c: camera_spec(c).folder for c in cameras})
    ref = next((f for f in pairing.frames if f.frame == frame), None)
    if ref is None:
        why = next((u.reason for u in pairing.unpaired if u.frame == frame), None)
        detail = why or (
            f"the sequence has {len(pairing.frames)} paired frames"
            + (
                f" ({pairing.frames[0].frame}..{pairing.frames[-1].frame})"
                if pairing.frames
                else ""
            )
        )
        raise click.ClickException(f"{root}: no frame {sequence}:{frame:010d}: {detail}")
    try:
        points = read_scan(ref.scan_path)
    except ScanError as err:
        raise click.ClickException(str(err)) from None
    for cam in rig:
        path = ref.images[cam.name]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise click.ClickException(f"{path}: cannot decode the image")
        if bgr.shape[:2] != cam.image_size:
            h, w = cam.image_size
            raise click.ClickException(
                f"{path}: image is {bgr.shape[1]}x{bgr.shape[0]}, the calibration of {cam.name} "
                f"says {w}x{h}"
            )
        fp = camera_points(points, cam)
        caption = f"{sequence} : frame {frame:010d}   scan {ref.scan_path.name} into {path.name}"
        figure = overlay_figure(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), fp, caption=caption)
        _save(out_dir / f"{sequence}_{frame:010d}_overlay_{cam.name}.png", figure.image, written)


def _shards(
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
    from tqdm import tqdm

    from mf360.channels import continuous
    from mf360.cli.train import split_frames, warn_if_incomplete
    from mf360.shards.manifest import ManifestError, read_manifest, split_rows
    from mf360.viz.frames import find_frame, read_frames, spread_indices
    from mf360.viz.panels import View, camera_figure, channel_figure, overview_figure

    try:
        manifest = read_manifest(shards_dir)
    except ManifestError as err:
        hint = ""
        if (shards_dir / "calibration").is_dir():
            hint = " (this looks like a KITTI-360 root: add --overlay --frame SEQ:FRAME)"
        raise click.ClickException(f"{err}{hint}") from None
    split_frames(shards_dir, warn_if_incomplete(shards_dir, allow_incomplete), split, "--split")
    size = split_rows(shards_dir, manifest, split)
    chosen = list(indices)
    if key is not None:
        sequence, frame = parse_frame_key(key)
        found = find_frame(shards_dir, manifest, split, sequence, frame)
        if found is None:
            raise click.ClickException(
                frame_not_found(shards_dir, manifest, split, sequence, frame)
            )
        chosen.append(found)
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
        recon = _Reconstructor(checkpoint, shards_dir, manifest, seed, device)

    for f in tqdm(frames, desc="visualize", unit="frame", dynamic_ncols=True, disable=quiet):
        if f.has_camera:
            _save(out_dir / f"{f.stem}_camera.png", camera_figure(f, view).image, written)
        for name in continuous(f.channels):
            _save(out_dir / f"{f.stem}_{name}.png", channel_figure(f, name, view).image, written)
        _save(out_dir / f"{f.stem}_overview.png", overview_figure(f, view).image, written)
        if recon is not None:
            recon.write(f, view, out_dir, written)


class _Reconstructor:
    """Checkpoint loaded once; per frame the reconstruction PNGs of every channel."""

    def __init__(
        self, checkpoint: Path, shards_dir: Path, manifest: dict[str, Any], seed: int, device: str
    ) -> None:
        from mf360.shards.normalize import NormStats
        from mf360.train.checkpoint import CheckpointError, check_data, resolve_checkpoint
        from mf360.train.distributed import DistContext, resolve_device
        from mf360.train.evaluate import load_model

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
            _save(out_dir / f"{frame.stem}_recon_{name}.png", figure.image, written)


@click.command(context_settings={"show_default": True})
@click.argument("source", required=False, type=ExistingPath())  # a shards URL is staged locally
@click.option(
    "--out",
    "out_dir",
    required=True,
    type=click.Path(path_type=Path, file_okay=False),
    help="Folder for the PNGs (created).",
)
@click.option("--split", default="val", help="Split of SHARDS_DIR to draw frames from.")
@click.option(
    "--index",
    "indices",
    type=click.IntRange(min=0),
    multiple=True,
    help="Row of the split to draw (repeatable); the same numbering as `mf360 evaluate`.",
)
@click.option(
    "--count",
    type=click.IntRange(min=1),
    default=None,
    help="Draw this many frames spread evenly over the split (first and last included). [default: 4]",
)
@click.option(
    "--frame",
    "frame_key",
    default=None,
    help="SEQ:FRAME, e.g. 0:12 or 2013_05_28_drive_0000_sync:12 (a shards frame, or the --overlay frame).",
)
@click.option(
    "--checkpoint",
    type=click.Path(path_type=Path, exists=True),
    default=None,
    help="A checkpoint or RUN_DIR: also write reconstruction panels with / without camera features.",
)
@click.option(
    "--seed",
    default=0,
    help="Mask seed of the reconstructions (one of `mf360 evaluate --mask-seeds`).",
)
@device_option()
@click.option(
    "--overlay",
    is_flag=True,
    help="SOURCE is a KITTI-360 root: draw the --frame scan into the camera images (--camera).",
)
@click.option(
    "--camera",
    "overlay_cameras",
    default=None,
    help="With --overlay: comma-separated cameras to draw into (e.g. image_00). [default: image_02,image_03]",
)
@click.option(
    "--metrics",
    type=click.Path(path_type=Path, exists=True),
    default=None,
    help="A metrics.csv (or RUN_DIR): plot the training curves.",
)
@click.option(
    "--row-scale",
    default=4,
    type=click.IntRange(min=1),
    help="Every panorama row is drawn this many pixels tall (nearest neighbour).",
)
@click.option(
    "--allow-incomplete", is_flag=True, help="Draw from the shards of an interrupted conversion."
)
@threads_option()
@quiet_option()
def command(
    source: Path | None,
    out_dir: Path,
    split: str,
    indices: tuple[int, ...],
    count: int | None,
    frame_key: str | None,
    checkpoint: Path | None,
    seed: int,
    device: str,
    overlay: bool,
    overlay_cameras: str | None,
    metrics: Path | None,
    row_scale: int,
    allow_incomplete: bool,
    threads: int | None,
    quiet: bool,
) -> None:
    """Write PNGs that show every stage: panoramas, camera, reconstructions, overlays, curves.

    SOURCE is a converted SHARDS_DIR, or with --overlay a KITTI360_ROOT. Files are written
    atomically and named so that `ls OUT` reads like a report:

    \b
      IIII_SEQUENCE_FFFFFFFFFF_camera.png       camera image of the frame (FOV-matched)
      IIII_SEQUENCE_FFFFFFFFFF_range_m.png      range [m]          \\
      IIII_SEQUENCE_FFFFFFFFFF_intensity.png    intensity           > viridis, colour bar,
      IIII_SEQUENCE_FFFFFFFFFF_height_m.png     height [m]         /  no return: dark grey
      IIII_SEQUENCE_FFFFFFFFFF_overview.png     camera above the three channels
      IIII_SEQUENCE_FFFFFFFFFF_recon_<ch>.png   with --checkpoint: camera, masked input,
                                                reconstruction with / without camera, target
      SEQUENCE_FFFFFFFFFF_overlay_image_02.png  with --overlay: scan points in each --camera
      training_curves.png                       with --metrics
    IIII is the row of the split (the sample id `mf360 evaluate` uses), FFFFFFFFFF the frame id.

    Panoramas: column 0 looks backwards, W/4 left, W/2 forwards, 3W/4 right; colour limits are the
    1st / 99th percentile of the frame's valid pixels (shared by the panels of a reconstruction).
    In crop mode the camera's left half is image_02 (left camera), its right half image_03.

    \b
    Examples:
      mf360 visualize shards/ --out png/ --split val --count 8
      mf360 visualize shards/ --out png/ --split test --index 3 --checkpoint run/
      mf360 visualize kitti360/ --overlay --frame 0:12 --out png/
      mf360 visualize kitti360/ --overlay --frame 0:12 --camera image_00 --out png/
      mf360 visualize --metrics run/metrics.csv --out png/
    """
    written: list[Path] = []
    if source is None and metrics is None:
        raise click.UsageError("give SHARDS_DIR, KITTI360_ROOT with --overlay, or --metrics CSV")
    if overlay and source is None:
        raise click.UsageError("--overlay needs a KITTI360_ROOT")
    apply_threads(threads)
    if overlay and (checkpoint is not None or indices or count is not None):
        raise click.UsageError(
            "--overlay draws one --frame of a KITTI-360 root; --checkpoint, "
            "--index and --count apply to SHARDS_DIR"
        )
    if indices and count is not None:
        raise click.UsageError("--index and --count exclude each other")
    if overlay_cameras is not None and not overlay:
        raise click.UsageError("--camera chooses the cameras of --overlay")
    from mf360.cameras.registry import DEFAULT_CAMERAS, parse_camera_list

    try:
        cameras = parse_camera_list(overlay_cameras) if overlay_cameras else DEFAULT_CAMERAS
    except ValueError as err:
        raise click.BadParameter(str(err), param_hint="--camera") from None
    if metrics is not None:
        _metrics(metrics, out_dir, written)
    if source is not None and overlay:
        _overlay(source, frame_key, cameras, out_dir, written)
    elif source is not None:
        if not source.is_dir():
            raise click.UsageError(
                f"{source}: SOURCE must be a folder (SHARDS_DIR or KITTI360_ROOT)"
            )
        _shards(
            source,
            out_dir,
            split,
            indices,
            count,
            frame_key,
            checkpoint,
            seed,
            device,
            row_scale,
            written,
            allow_incomplete,
            quiet,
        )
    click.echo(f"wrote {len(written)} PNG(s) to {out_dir}")
    for path in [] if quiet else written:
        click.echo(f"  {path.name}")
