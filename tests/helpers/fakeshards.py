"""A small converted dataset for tests, written with the real ShardWriter and manifest code.

Same layout as `mf360 convert`: OUT/<split>/shard-NNNNN.parquet and OUT/manifest.json whose
"splits" entries list "file", "rows", "row_groups" (and bytes, sha256). Panoramas are structured:
a smooth range field seen from pixel-centre angles, intensity and height derived from it, about
10 % empty pixels, and a camera image whose brightness follows the range (so the camera carries
information about the LiDAR).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mf360.shards.manifest import ChannelSums, stats_from_sums, write_manifest
from mf360.shards.record import SCHEMA_VERSION, FrameRecord, tensor_specs
from mf360.shards.writer import ShardWriter

FOV_UP_DEG = 3.0
FOV_DOWN_DEG = -25.0
SEQUENCES = {
    "train": "2013_05_28_drive_0000_sync",
    "val": "2013_05_28_drive_0002_sync",
    "test": "2013_05_28_drive_0008_sync",
}


def pixel_pitch(height: int) -> np.ndarray:
    """(H,) elevation of each row's centre in radians (DESIGN.md convention)."""
    fov = np.deg2rad(FOV_UP_DEG - FOV_DOWN_DEG)
    return np.deg2rad(FOV_DOWN_DEG) + (1.0 - (np.arange(height) + 0.5) / height) * fov


def make_frame(
    rng: np.random.Generator, height: int, width: int, camera_size: tuple[int, int]
) -> dict[str, np.ndarray]:
    """One structured frame: range_m, intensity, height_m (H, W) float32, camera (Hc, Wc, 3) uint8, camera_valid."""
    cols = np.arange(width) / width * 2 * np.pi
    rows = np.arange(height) / height
    phase, freq = rng.uniform(0, 2 * np.pi), rng.integers(1, 4)
    range_m = 8.0 + 6.0 * np.sin(freq * cols[None, :] + phase) + 10.0 * rows[:, None] ** 2
    range_m = range_m + rng.normal(0, 0.05, (height, width))
    empty = rng.random((height, width)) < 0.1
    range_m = np.where(empty, 0.0, range_m).astype(np.float32)
    pitch = pixel_pitch(height)[:, None]
    height_m = np.where(empty, 0.0, range_m * np.sin(pitch)).astype(np.float32)
    intensity = np.where(
        empty, 0.0, np.clip(0.3 + 0.2 * np.cos(3 * cols[None, :] + phase) + 0.01 * range_m, 0, 1)
    )
    hc, wc = camera_size
    # Camera brightness follows the range of the nearest panorama pixel.
    r_idx = (np.arange(hc) * height // hc)[:, None]
    c_idx = (np.arange(wc) * width // wc)[None, :]
    level = np.clip(range_m[r_idx, c_idx] * 10, 0, 255)
    camera = np.stack([level, 255 - level, np.full_like(level, 128.0)], axis=-1)
    camera = (camera + rng.normal(0, 3, camera.shape)).clip(0, 255).astype(np.uint8)
    camera_valid = np.ones((hc, wc), dtype=np.uint8)
    camera_valid[-max(hc // 8, 1) :, : wc // 4] = 0  # an "ego car" corner
    return {
        "range_m": range_m,
        "intensity": intensity.astype(np.float32),
        "height_m": height_m,
        "camera": camera,
        "camera_valid": camera_valid,
    }


def make_dataset(
    out_dir: str | Path,
    splits: dict[str, int] | None = None,
    *,
    height: int = 64,
    width: int = 256,
    camera_size: tuple[int, int] = (64, 256),
    rows_per_shard: int = 16,
    row_group_size: int = 4,
    seed: int = 0,
    cameras: bool = True,
) -> dict[str, Any]:
    """Write a dataset folder and return its manifest.

    Args:
        splits: rows per split, default {"train": 32, "val": 8, "test": 8}.
        cameras: False: LiDAR-only shards (no camera / camera_valid columns, as `--cameras none`).
    """
    out_dir = Path(out_dir)
    splits = {"train": 32, "val": 8, "test": 8} if splits is None else splits
    specs = tensor_specs(height, width, *(camera_size if cameras else (None, None)))
    rng = np.random.default_rng(seed)
    lidar_sums = ChannelSums.zeros(3)
    camera_sums = ChannelSums.zeros(3) if cameras else None
    options = {
        "height": height,
        "width": width,
        "fov_up_deg": FOV_UP_DEG,
        "fov_down_deg": FOV_DOWN_DEG,
        "rows": "elevation",
        "camera_mode": "crop",
        "rows_per_shard": rows_per_shard,
        "row_group_size": row_group_size,
        "seed": seed,
    }
    entries: dict[str, Any] = {}
    for split, count in splits.items():
        shards = []
        for start in range(0, count, rows_per_shard):
            path = out_dir / split / f"shard-{start // rows_per_shard:05d}.parquet"
            names = ("image_02", "image_03") if cameras else ()
            writer = ShardWriter(
                path, specs, row_group_size, metadata={"options": options}, cameras=names
            )
            for frame in range(start, min(start + rows_per_shard, count)):
                arrays = make_frame(rng, height, width, camera_size)
                if not cameras:
                    del arrays["camera"], arrays["camera_valid"]
                if split == "train":
                    lidar = np.stack([arrays["range_m"], arrays["intensity"], arrays["height_m"]])
                    lidar_sums.add(lidar, arrays["range_m"] > 0)
                    if camera_sums is not None:
                        camera_sums.add(
                            np.moveaxis(arrays["camera"], -1, 0), arrays["camera_valid"] > 0
                        )
                writer.add(
                    FrameRecord(
                        sequence=SEQUENCES.get(split, split),
                        frame=frame,
                        timestamp_ns=1_369_723_051_000_000_000 + frame * 100_000_000,
                        split=split,
                        num_valid=int((arrays["range_m"] > 0).sum()),
                        num_points=int((arrays["range_m"] > 0).sum()),
                        num_dropped=0,
                        scan_file=f"data_3d_raw/{split}/{frame:010d}.bin",
                        image_02_file=f"data_2d_raw/{split}/image_02/{frame:010d}.png",
                        image_03_file=f"data_2d_raw/{split}/image_03/{frame:010d}.png",
                        **arrays,
                    )
                )
            shards.append(writer.close(out_dir).to_json())
        entries[split] = {"frames": count, "shards": shards}
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "mf360_version": "test",
        "source_root": "fake",
        "options": options,
        "tensors": {
            name: {"shape": list(spec.shape), "dtype": spec.dtype} for name, spec in specs.items()
        },
        "cameras": {"names": list(names)},
        "splits": entries,
        "stats": stats_from_sums(lidar_sums, camera_sums),
        "skipped": [],
        "complete": True,
    }
    write_manifest(out_dir, manifest)
    return manifest
