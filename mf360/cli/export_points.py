"""`mf360 export-points`: a panorama (original or reconstructed) as a coloured .ply point cloud."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click
import numpy as np

from mf360._io import atomic_path
from mf360.cli.options import ExistingPath, apply_threads, device_option, threads_option
from mf360.viz.points import color_channels

if TYPE_CHECKING:
    from mf360.viz.frames import ShardFrame


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Write (M, 3) float points and (M, 3) uint8 colours as a binary .ply with open3d, atomically."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, dtype=np.float64)))
    cloud.colors = o3d.utility.Vector3dVector(np.asarray(rgb, dtype=np.float64) / 255.0)
    with atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), cloud, write_ascii=False, print_progress=False):
            raise click.ClickException(f"{path}: open3d could not write the point cloud")


@click.command(context_settings={"show_default": True})
@click.argument("sources", nargs=-1, required=True, type=ExistingPath())
@click.option(
    "--out",
    "out_path",
    required=True,
    type=click.Path(path_type=Path, dir_okay=False),
    help="The .ply file to write.",
)
@click.option("--split", default="val", help="Split of SHARDS_DIR.")
@click.option(
    "--index",
    type=click.IntRange(min=0),
    default=None,
    help="Row of the split (as in `mf360 visualize` / `mf360 evaluate`). [default: 0]",
)
@click.option("--frame", "frame_key", default=None, help="SEQ:FRAME instead of --index, e.g. 0:12.")
@click.option(
    "--color-by",
    type=click.Choice(color_channels()),
    default="range_m",
    help="Channel that colours the points (viridis, 1st / 99th percentile of the original frame).",
)
@click.option(
    "--no-camera",
    is_flag=True,
    help="With CKPT: export the reconstruction without camera features (camera input zeros, same mask).",
)
@click.option(
    "--masked-only",
    is_flag=True,
    help="With CKPT: only the points of masked patches (the ones the model predicted).",
)
@click.option(
    "--seed", default=0, help="With CKPT: mask seed (one of `mf360 evaluate --mask-seeds`)."
)
@device_option()
@click.option(
    "--allow-incomplete", is_flag=True, help="Read the shards of an interrupted conversion."
)
@threads_option()
def command(
    sources: tuple[Path, ...],
    out_path: Path,
    split: str,
    index: int | None,
    frame_key: str | None,
    color_by: str,
    no_camera: bool,
    masked_only: bool,
    seed: int,
    device: str,
    allow_incomplete: bool,
    threads: int | None,
) -> None:
    """Unproject a panorama to a coloured point cloud (.ply) that opens in any 3-D viewer.

    SOURCES is SHARDS_DIR (the converted panorama of one frame) or CKPT SHARDS_DIR (that frame
    reconstructed by a checkpoint or RUN_DIR: visible patches from the input, masked patches
    predicted, the mask `mf360 evaluate` uses). Each valid pixel becomes one point on its
    pixel-centre ray at the stored range, in the Velodyne frame (x forward, y left, z up, metres).

    \b
    Examples:
      mf360 export-points shards/ --split val --index 3 --out frame3.ply
      mf360 export-points run/ shards/ --split val --index 3 --out frame3_recon.ply
      mf360 export-points run/ shards/ --index 3 --no-camera --masked-only --out pred_nocam.ply
    """
    apply_threads(threads)
    from mf360.cli.inputs import frame_row, split_frames, warn_if_incomplete
    from mf360.shards.manifest import ManifestError, load_manifest
    from mf360.viz.frames import read_frames
    from mf360.viz.points import panorama_points, projection_from_manifest

    if len(sources) == 1:
        checkpoint, shards_dir = None, sources[0]
    elif len(sources) == 2:
        checkpoint, shards_dir = sources
    else:
        raise click.UsageError("give SHARDS_DIR or CKPT SHARDS_DIR")
    if checkpoint is None and (no_camera or masked_only):
        raise click.UsageError("--no-camera and --masked-only need a checkpoint: CKPT SHARDS_DIR")
    if index is not None and frame_key is not None:
        raise click.UsageError("--index and --frame exclude each other")
    if out_path.suffix.lower() != ".ply":
        raise click.UsageError(f"{out_path}: --out must end in .ply")
    split_frames(shards_dir, warn_if_incomplete(shards_dir, allow_incomplete), split, "--split")
    try:
        manifest = load_manifest(shards_dir)
        projection = projection_from_manifest(manifest)
        if frame_key is not None:
            index = frame_row(shards_dir, manifest, split, frame_key)
        (frame,) = read_frames(shards_dir, manifest, split, [0 if index is None else index])
    except (ManifestError, IndexError, ValueError) as err:
        raise click.ClickException(str(err)) from None

    # Colours over the original frame's range of values, so original and reconstruction compare.
    from mf360.viz.figures import robust_limits

    if color_by not in frame.tensors:
        raise click.ClickException(f"{shards_dir}: the shards hold no {color_by} channel")
    limits = robust_limits([getattr(frame, color_by)], [frame.valid])
    channels = {name: getattr(frame, name) for name in frame.channels}
    pixels = frame.valid
    what = "original panorama"
    if checkpoint is not None:
        channels, pixels, what = _reconstruction(
            checkpoint, shards_dir, manifest, frame, seed, device, no_camera, masked_only
        )
    if color_by not in channels:
        raise click.ClickException(f"{checkpoint}: the model does not reconstruct {color_by}")
    cloud = panorama_points(projection, channels, pixels, color_by, limits)
    write_ply(out_path, cloud.xyz, cloud.rgb)
    click.echo(
        f"{frame.key} ({split} #{frame.index}): {what}, {cloud.xyz.shape[0]:,} points coloured by "
        f"{color_by} [{limits[0]:.3g}, {limits[1]:.3g}] -> {out_path}"
    )


def _reconstruction(
    checkpoint: Path,
    shards_dir: Path,
    manifest: Mapping[str, Any],
    frame: ShardFrame,
    seed: int,
    device: str,
    no_camera: bool,
    masked_only: bool,
) -> tuple[dict[str, np.ndarray], np.ndarray, str]:
    from mf360.shards.normalize import NormStats
    from mf360.train.checkpoint import CheckpointError, check_data, resolve_checkpoint
    from mf360.train.distributed import DistContext, resolve_device
    from mf360.train.eval.evaluate import load_model
    from mf360.viz.recon import reconstruct_frames

    path = resolve_checkpoint(checkpoint)
    try:
        dev = resolve_device(device, DistContext())
        model, state = load_model(path, dev)
        check_data(state, manifest, path)
    except (CheckpointError, ValueError, RuntimeError) as err:
        raise click.ClickException(str(err)) from None
    stats = NormStats.from_dict(state["stats"])
    (r,) = reconstruct_frames(model, stats, [frame], seed=seed, device=dev)
    name = "without_camera" if no_camera else "with_camera"
    pano = r.panoramas[name]
    channels = dict(zip(stats.lidar_channels, pano, strict=True))
    pixels = r.valid & r.masked if masked_only else r.valid
    label = "without" if no_camera else "with"
    what = (
        f"reconstruction {label} camera features (MS-SSIM {r.ms_ssim[name]:.4f}"
        f"{', masked patches only' if masked_only else ''})"
    )
    return channels, pixels, what
