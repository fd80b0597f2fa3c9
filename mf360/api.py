"""The public Python API, re-exported lazily by `mf360` (``mf360.open_dataset`` etc.).

Each function is a thin entry point over the library module that does the work; nothing here
is implemented twice. Normalisation statistics: a dataset's come from its manifest (the train
split's per-channel mean and std, ``view.stats``); a trained model's come from its checkpoint
(``load_model``'s ``stats``, the manifest statistics it was trained with). Feed a model with the
checkpoint's statistics.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np


def open_dataset(
    path: str | Path, split: str, *, allow_incomplete: bool = False, remote: str | None = None
) -> Any:
    """A converted split as a map-style dataset (`mf360.shards.view.FrameView`).

    Args:
        path: dataset folder (manifest.json + shards), the output of `mf360 convert`, or its URL
            (``s3://bucket/prefix``, any fsspec URL).
        split: "train", "val" or "test" (any split of the manifest).
        allow_incomplete: read the shards of an interrupted conversion.
        remote: for a URL, "stage" (copy the split into the local cache, then read it) or
            "stream" (read row groups by byte ranges, no local copy); None:
            ``$MF360_REMOTE_READ``, else "stage".

    Returns:
        A `FrameView`: ``len(view)``, ``view[i]`` -> dict of numpy arrays of one frame,
        ``view.iterable(batch_size, ...)`` -> the streaming `ShardDataset`, ``view.stats``.
    """
    from mf360.shards.view import FrameView

    return FrameView(path, split, allow_incomplete=allow_incomplete, remote=remote)


def load_model(checkpoint: str | Path, device: Any = "cpu") -> tuple[Any, Any, Any]:
    """Rebuild a trained MaskedFusion360 from a checkpoint (weights-only load, eval mode).

    Args:
        checkpoint: a `checkpoint.pt` written by `mf360 train` (or its run folder).
        device: torch device or its name.

    Returns:
        (model, stats, config): the `MaskedFusion360` in eval mode on ``device``, the
        `NormStats` it was trained with (stored in the checkpoint), its `ModelConfig`.
    """
    import torch

    from mf360.shards.normalize import NormStats
    from mf360.train.checkpoint import resolve_checkpoint
    from mf360.train.eval.evaluate import load_model as _load

    model, state = _load(resolve_checkpoint(checkpoint), torch.device(device))
    return model, NormStats.from_dict(state["stats"]), model.config


def project_scan(
    points: np.ndarray,
    *,
    height: int = 64,
    width: int = 1024,
    fov_up_deg: float = 3.0,
    fov_down_deg: float = -25.0,
    rows: str = "elevation",
) -> Any:
    """Project one LiDAR scan to a panorama (`mf360.projection.spherical.SphericalProjection`).

    Args:
        points: (N, 4) x, y, z (metres, Velodyne frame), intensity; scan order (``rows="ring"``
            needs it).
        height, width: panorama rows and columns; column W / 2 looks forward (+x).
        fov_up_deg, fov_down_deg: elevation of the top edge of row 0 and the bottom edge of row
            H - 1, degrees (the defaults are the KITTI-360 HDL-64E's).
        rows: "elevation" (row from pitch) or "ring" (row from the laser ring).

    Returns:
        A `Panorama`: ``range_m``, ``intensity``, ``height_m`` (H, W) float32, ``index`` (H, W)
        int32 (the winning point, -1 where empty), ``valid`` (H, W) bool, drop counts.
    """
    from mf360.projection.spherical import SphericalProjection

    projection = SphericalProjection(height, width, fov_up_deg, fov_down_deg, rows)  # type: ignore[arg-type]
    return projection.project(points)


def reconstruct(
    model: Any,
    stats: Any,
    frames: Sequence[Mapping[str, Any]],
    *,
    seed: int = 0,
    device: Any = None,
) -> list[Any]:
    """Reconstruct frames with and without camera features, as `mf360 evaluate` scores them.

    Args:
        model, stats: from :func:`load_model`.
        frames: frames of one split from :func:`open_dataset` (``view[i]``); their ``sample_id``
            picks the evaluation mask, as in `mf360 evaluate --mask-seeds seed`.
        seed: the mask seed.
        device: torch device (default CPU).

    Returns:
        One `mf360.viz.recon.Reconstruction` per frame: ``masked``, ``valid`` (H, W) bool,
        ``panoramas[pass]`` (3, H, W) float32 physical units (0 where not valid), ``ms_ssim`` and
        ``range_mae_m`` per pass (``"with_camera"``, ``"without_camera"``).
    """
    from mf360.viz.recon import reconstruct_frames

    shaped = [
        SimpleNamespace(
            lidar=f["lidar"],
            camera=f["camera"],
            camera_valid=f["camera_valid"],
            index=f["sample_id"],
        )
        for f in frames
    ]
    return reconstruct_frames(model, stats, shaped, seed=seed, device=device)
