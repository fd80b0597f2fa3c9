"""`mf360 export-points`: one frame's panorama (original or reconstructed) as a coloured .ply.

The points and colours are `mf360.viz.points.panorama_points`; a reconstruction is
`mf360.viz.recon.reconstruct_frames` (the mask `mf360 evaluate` uses); open3d writes the file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mf360._io import atomic_path


class PointExportError(ValueError):
    """The frame, its channel or the checkpoint cannot be exported; the message names the file."""


@dataclass(frozen=True)
class PointExport:
    """What `export_points` wrote.

    Attributes:
        key, split, index: the frame (`SEQ:FRAME`), its split and its row there.
        what: "original panorama" or which reconstruction (with its MS-SSIM).
        points: the number of points written.
        color_by, limits: the colouring channel and its colour limits (1st / 99th percentile
            of the original frame's valid pixels).
        path: the .ply file.
    """

    key: str
    split: str
    index: int
    what: str
    points: int
    color_by: str
    limits: tuple[float, float]
    path: Path


def write_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Write (M, 3) float points and (M, 3) uint8 colours as a binary .ply with open3d, atomically.

    Raises:
        PointExportError: open3d could not write the file.
    """
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, dtype=np.float64)))
    cloud.colors = o3d.utility.Vector3dVector(np.asarray(rgb, dtype=np.float64) / 255.0)
    with atomic_path(path) as tmp:
        if not o3d.io.write_point_cloud(str(tmp), cloud, write_ascii=False, print_progress=False):
            raise PointExportError(f"{path}: open3d could not write the point cloud")


def export_points(
    shards_dir: Path,
    out_path: Path,
    split: str,
    *,
    index: int | None = None,
    frame_key: tuple[str, int] | None = None,
    color_by: str = "range_m",
    checkpoint: Path | None = None,
    seed: int = 0,
    device: str = "auto",
    no_camera: bool = False,
    masked_only: bool = False,
) -> PointExport:
    """Unproject one frame of `split` to a coloured point cloud and write it to `out_path`.

    Each valid pixel becomes one point on its pixel-centre ray at the stored range, in the
    Velodyne frame (x forward, y left, z up, metres).

    Args:
        shards_dir: a converted dataset; `split` one of its splits.
        index, frame_key: the frame, by row of the split or by (sequence, frame id); row 0 when
            neither is given.
        color_by: the continuous channel that colours the points.
        checkpoint: a checkpoint or RUN_DIR: export the frame reconstructed by it (visible
            patches from the input, masked patches predicted) with mask `seed`, on `device`;
            `no_camera` with zeros for the camera input, `masked_only` only the masked patches.

    Raises:
        PointExportError: the dataset, the frame or its `color_by` channel cannot be read, the
            model does not reconstruct `color_by`, or the file cannot be written.
        CheckpointError: the checkpoint cannot be loaded or was trained on other data.
    """
    from mf360.shards.manifest import load_manifest
    from mf360.viz.figures import robust_limits
    from mf360.viz.frames import frame_row, read_frames
    from mf360.viz.points import panorama_points, projection_from_manifest

    try:  # ManifestError, FrameError, DataError and the projection's own are ValueErrors
        manifest = load_manifest(shards_dir)
        projection = projection_from_manifest(manifest)
        if frame_key is not None:
            index = frame_row(shards_dir, manifest, split, *frame_key)
        (frame,) = read_frames(shards_dir, manifest, split, [0 if index is None else index])
    except (IndexError, ValueError) as err:
        raise PointExportError(str(err)) from None

    # Colours over the original frame's range of values, so original and reconstruction compare.
    if color_by not in frame.tensors:
        raise PointExportError(f"{shards_dir}: the shards hold no {color_by} channel")
    limits = robust_limits([getattr(frame, color_by)], [frame.valid])
    channels = {name: getattr(frame, name) for name in frame.channels}
    pixels = frame.valid
    what = "original panorama"
    if checkpoint is not None:
        from mf360.viz.recon import load_checkpoint_model, reconstruct_frames

        m = load_checkpoint_model(checkpoint, manifest, device)
        (r,) = reconstruct_frames(m.model, m.stats, [frame], seed=seed, device=m.device)
        name = "without_camera" if no_camera else "with_camera"
        channels = dict(zip(m.stats.lidar_channels, r.panoramas[name], strict=True))
        pixels = r.valid & r.masked if masked_only else r.valid
        what = (
            f"reconstruction {'without' if no_camera else 'with'} camera features (MS-SSIM "
            f"{r.ms_ssim[name]:.4f}{', masked patches only' if masked_only else ''})"
        )
    if color_by not in channels:
        raise PointExportError(f"{checkpoint}: the model does not reconstruct {color_by}")
    cloud = panorama_points(projection, channels, pixels, color_by, limits)
    write_ply(out_path, cloud.xyz, cloud.rgb)
    return PointExport(
        frame.key, split, frame.index, what, cloud.xyz.shape[0], color_by, limits, out_path
    )
