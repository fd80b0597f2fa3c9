"""Labelled test data: a small SemanticKITTI-layout root and its shards with `label` and `index` columns.

`make_root` writes scans `sequences/NN/velodyne/NNNNNN.bin` and raw label files
`sequences/NN/labels/NNNNNN.label` of a toy street: ground (road near the sensor's track,
sidewalk beyond), a wavy wall of buildings with vegetation on top, a few cars, and a few points
above the vertical FOV (dropped by the projection) and unlabelled points. Several points fall
into most pixels, so occluded points exist. `make_dataset` converts them the way `mf360 convert
--store-index` would: the projection, the registry's winning-point gather of the learning-mapped
labels (`mf360.channels.gather_channels`), the real ShardWriter with `label` uint8 and `index`
int32 channels, and a manifest with digests, statistics and the class table. Until `mf360
convert` reads labels itself, this is how the tests get labelled shards.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mf360.channels import CHANNELS, DEFAULT_STORED, continuous, gather_channels
from mf360.datasets.semantickitti.labels import load_class_map
from mf360.projection import SphericalProjection
from mf360.shards.manifest import ChannelSums, frame_sums, stats_from_sums, write_manifest
from mf360.shards.record import SCHEMA_VERSION, FrameRecord, tensor_specs
from mf360.shards.writer import ShardWriter

FOV_UP_DEG, FOV_DOWN_DEG = 3.0, -25.0
SENSOR_HEIGHT_M = 1.73
RAW = {"road": 40, "sidewalk": 48, "building": 50, "vegetation": 70, "car": 10, "unlabeled": 0}
SEQUENCES = {"train": "00", "val": "08", "test": "11"}


def make_scan(rng: np.random.Generator, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) float32 points and (N,) uint32 raw SemanticKITTI labels of one toy street scene."""
    beams = np.concatenate([np.linspace(2.7, -24.7, 64), [4.5]])  # the last beam is above the FOV
    az = (np.arange(2 * width) + rng.uniform(0, 1, 2 * width)) / (2 * width) * 2 * np.pi - np.pi
    el = np.deg2rad(beams)[:, None] * np.ones_like(az)[None, :]
    az = np.ones_like(el) * az[None, :]
    el = el + rng.normal(0, 1e-3, el.shape)
    cos_el, tan_el = np.cos(el), np.tan(el)
    inf = np.full(el.shape, np.inf)
    # Ground plane z = -h.
    ground = np.where(el < 0, SENSOR_HEIGHT_M / np.maximum(-np.sin(el), 1e-6), inf)
    # A wall of buildings at a horizontal distance that varies with azimuth.
    phase, freq = rng.uniform(0, 2 * np.pi), rng.integers(2, 5)
    radius = 14.0 + 4.0 * np.sin(freq * az + phase)
    wall = radius / cos_el
    # Cars: boxes 1.5 m high at 5-9 m in a few azimuth windows.
    car = inf.copy()
    for _ in range(int(rng.integers(2, 5))):
        start, size, dist = rng.uniform(-np.pi, np.pi), rng.uniform(0.2, 0.5), rng.uniform(5, 9)
        inside = ((az - start) % (2 * np.pi)) < size
        z = dist * tan_el
        hit = inside & (z > -SENSOR_HEIGHT_M) & (z < -SENSOR_HEIGHT_M + 1.5)
        car = np.where(hit, np.minimum(car, dist / cos_el), car)
    ranges = np.stack([ground, wall, car])
    which = ranges.argmin(axis=0)
    r = ranges.min(axis=0) * (1 + rng.normal(0, 0.002, el.shape))
    x, y, z = r * cos_el * np.cos(az), r * cos_el * np.sin(az), r * np.sin(el)
    raw = np.where(
        which == 0,
        np.where(np.abs(y) < 4.0, RAW["road"], RAW["sidewalk"]),
        np.where(which == 1, np.where(z < 0.3, RAW["building"], RAW["vegetation"]), RAW["car"]),
    )
    raw = np.where(rng.random(el.shape) < 0.02, RAW["unlabeled"], raw)
    base = {RAW["road"]: 0.15, RAW["sidewalk"]: 0.3, RAW["building"]: 0.45, RAW["vegetation"]: 0.6,
            RAW["car"]: 0.8, RAW["unlabeled"]: 0.4}  # fmt: skip
    intensity = np.vectorize(base.get)(raw) + rng.normal(0, 0.03, el.shape)
    points = np.stack([x, y, z, np.clip(intensity, 0, 1)], axis=-1).reshape(-1, 4)
    instance = (which == 2).astype(np.uint32) * 7
    labels = (raw.astype(np.uint32) | (instance << 16)).reshape(-1)
    return points.astype(np.float32), labels


def make_root(root: str | Path, splits: dict[str, int], width: int, seed: int = 0) -> Path:
    """Write scans and label files of every split's sequence; returns the root."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    for split, count in splits.items():
        seq = root / "sequences" / SEQUENCES[split]
        (seq / "velodyne").mkdir(parents=True, exist_ok=True)
        (seq / "labels").mkdir(parents=True, exist_ok=True)
        for frame in range(count):
            points, labels = make_scan(rng, width)
            points.tofile(seq / "velodyne" / f"{frame:06d}.bin")
            labels.astype("<u4").tofile(seq / "labels" / f"{frame:06d}.label")
    return root


def convert(
    root: str | Path,
    out_dir: str | Path,
    splits: dict[str, int],
    *,
    height: int = 64,
    width: int = 128,
    camera_size: tuple[int, int] | None = (16, 64),
    rows_per_shard: int = 8,
    row_group_size: int = 4,
    store_index: bool = True,
) -> dict[str, Any]:
    """Shards of the frames `make_root` wrote (the first `splits[s]` of each split); the manifest.

    The channels are gathered by the registry's rules (`mf360.channels.gather_channels`, `label`
    from the learning-mapped point labels) and written by the real `ShardWriter`. With a
    `camera_size` the shards also hold a blank camera (so `mf360 train` can pre-train on them);
    None gives LiDAR-only shards as `--cameras none` does.
    """
    root, out_dir = Path(root), Path(out_dir)
    projection = SphericalProjection(height, width, FOV_UP_DEG, FOV_DOWN_DEG)
    class_map = load_class_map()
    channels = (*DEFAULT_STORED, "label", *(("index",) if store_index else ()))
    specs = tensor_specs(height, width, *(camera_size or (None, None)), channels=channels)
    cameras = ("image_02",) if camera_size else ()
    options = {
        "height": height,
        "width": width,
        "fov_up_deg": FOV_UP_DEG,
        "fov_down_deg": FOV_DOWN_DEG,
        "rows": "elevation",
        "camera_mode": "crop",
        "rows_per_shard": rows_per_shard,
        "row_group_size": row_group_size,
        "channels": list(channels),
    }
    lidar_sums, camera_sums = ChannelSums.zeros(len(continuous(channels))), None
    entries: dict[str, Any] = {}
    for split, count in splits.items():
        seq = SEQUENCES[split]
        shards = []
        for start in range(0, count, rows_per_shard):
            path = out_dir / split / f"shard-{start // rows_per_shard:05d}.parquet"
            writer = ShardWriter(path, specs, row_group_size, {"options": options}, cameras=cameras)
            for frame in range(start, min(start + rows_per_shard, count)):
                scan_file = f"sequences/{seq}/velodyne/{frame:06d}.bin"
                points = np.fromfile(root / scan_file, dtype=np.float32).reshape(-1, 4)
                raw = np.fromfile(root / f"sequences/{seq}/labels/{frame:06d}.label", dtype="<u4")
                pano = projection.project(points)
                attrs = {"points": points, "label": class_map.to_training(raw & 0xFFFF)}
                tensors = gather_channels(pano, attrs, channels)
                if camera_size:
                    tensors["camera"] = np.zeros((*camera_size, 3), np.uint8)
                    tensors["camera_valid"] = np.ones(camera_size, np.uint8)
                if split == "train":
                    frame_lidar, frame_camera = frame_sums(tensors, channels)
                    lidar_sums = lidar_sums.merge(frame_lidar)
                    if frame_camera is not None:
                        camera_sums = (
                            frame_camera if camera_sums is None else camera_sums.merge(frame_camera)
                        )
                writer.add(
                    FrameRecord(
                        sequence=seq,
                        frame=frame,
                        timestamp_ns=frame * 100_000_000,
                        split=split,
                        num_valid=int(pano.valid.sum()),
                        num_points=pano.num_points,
                        num_dropped=pano.num_dropped,
                        scan_file=scan_file,
                        tensors=tensors,
                    )
                )
            shards.append(writer.close(out_dir).to_json())
        entries[split] = {"frames": count, "shards": shards}
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "mf360_version": "test",
        "source_root": str(root),
        "options": options,
        "tensors": {n: {"shape": list(s.shape), "dtype": s.dtype} for n, s in specs.items()},
        "channels": [CHANNELS[name].describe() for name in channels],
        "cameras": {"names": list(cameras)},
        "splits": entries,
        "stats": stats_from_sums(lidar_sums, camera_sums, continuous(channels)),
        "classes": {"names": list(class_map.names), "colors_rgb": class_map.colors_rgb.tolist()},
        "skipped": [],
        "complete": True,
    }
    write_manifest(out_dir, manifest)
    return manifest


def make_dataset(
    tmp: str | Path,
    splits: dict[str, int] | None = None,
    width: int = 128,
    seed: int = 0,
    **kw: Any,
) -> tuple[Path, Path]:
    """(root, shards) under `tmp`: `make_root` then `convert`."""
    splits = splits or {"train": 8, "val": 4}
    tmp = Path(tmp)
    root = make_root(tmp / "root", splits, width, seed)
    convert(root, tmp / "shards", splits, width=width, **kw)
    return root, tmp / "shards"


__all__ = ["convert", "make_dataset", "make_root", "make_scan"]
