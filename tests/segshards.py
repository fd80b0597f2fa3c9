"""Labelled test data: a small SemanticKITTI-layout root and its shards with `label` and `index` columns.

`make_root` writes scans `sequences/NN/velodyne/NNNNNN.bin` and raw label files
`sequences/NN/labels/NNNNNN.label` of a toy street: ground (road near the sensor's track,
sidewalk beyond), a wavy wall of buildings with vegetation on top, a few cars, and a few points
above the vertical FOV (dropped by the projection) and unlabelled points. Several points fall
into most pixels, so occluded points exist. `make_dataset` converts them the way `mf360 convert
--store-index` does (projection, winning-point gather of the learning-mapped labels) and writes
the Parquet shards (the ShardWriter's schema plus `label` uint8 and `index` int32 tensor
columns, with the tensor-column field metadata) and a manifest with digests, statistics and
the class table. Until the converter writes these columns itself, this is how the tests get them.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mf360.labels import gather_labels
from mf360.projection import SphericalProjection
from mf360.semantickitti import load_class_map
from mf360.shards.integrity import describe_shard
from mf360.shards.manifest import ChannelSums, stats_from_sums, write_manifest
from mf360.shards.record import (
    SCHEMA_VERSION,
    FrameRecord,
    TensorSpec,
    schema,
    tensor_specs,
    to_table,
)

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
    camera_size: tuple[int, int] = (16, 64),
    rows_per_shard: int = 8,
    row_group_size: int = 4,
    store_index: bool = True,
) -> dict[str, Any]:
    """Shards of the frames `make_root` wrote (the first `splits[s]` of each split); the manifest."""
    root, out_dir = Path(root), Path(out_dir)
    projection = SphericalProjection(height, width, FOV_UP_DEG, FOV_DOWN_DEG)
    class_map = load_class_map()
    specs = tensor_specs(height, width, *camera_size)
    extra = {"label": TensorSpec((height, width), "uint8")}
    if store_index:
        extra["index"] = TensorSpec((height, width), "int32")
    options = {
        "height": height,
        "width": width,
        "fov_up_deg": FOV_UP_DEG,
        "fov_down_deg": FOV_DOWN_DEG,
        "rows": "elevation",
        "camera_mode": "crop",
        "rows_per_shard": rows_per_shard,
        "row_group_size": row_group_size,
        "store_index": store_index,
    }
    base_schema = schema(specs, {"options": options})
    fields = [
        pa.field(n, pa.binary(s.nbytes), nullable=False,
                 metadata={"shape": json.dumps(list(s.shape)), "dtype": s.dtype, "doc": n})
        for n, s in extra.items()
    ]  # fmt: skip
    full_schema = pa.schema(list(base_schema) + fields, metadata=base_schema.metadata)
    lidar_sums, camera_sums = ChannelSums.zeros(3), ChannelSums.zeros(3)
    hc, wc = camera_size
    entries: dict[str, Any] = {}
    for split, count in splits.items():
        seq = SEQUENCES[split]
        shards = []
        for start in range(0, count, rows_per_shard):
            records, label_blobs, index_blobs = [], [], []
            for frame in range(start, min(start + rows_per_shard, count)):
                scan_file = f"sequences/{seq}/velodyne/{frame:06d}.bin"
                points = np.fromfile(root / scan_file, dtype=np.float32).reshape(-1, 4)
                raw = np.fromfile(root / f"sequences/{seq}/labels/{frame:06d}.label", dtype="<u4")
                pano = projection.project(points)
                gathered = gather_labels(pano, class_map.to_training(raw & 0xFFFF))
                camera = np.zeros((hc, wc, 3), np.uint8)
                camera_valid = np.zeros((hc, wc), np.uint8)
                if split == "train":
                    lidar = np.stack([pano.range_m, pano.intensity, pano.height_m])
                    lidar_sums.add(lidar, pano.valid)
                    camera_sums.add(np.moveaxis(camera, -1, 0) + 128, camera_valid == 0)
                records.append(
                    FrameRecord(
                        sequence=seq,
                        frame=frame,
                        timestamp_ns=frame * 100_000_000,
                        split=split,
                        range_m=pano.range_m,
                        intensity=pano.intensity,
                        height_m=pano.height_m,
                        num_valid=int(pano.valid.sum()),
                        num_points=pano.num_points,
                        num_dropped=pano.num_dropped,
                        camera=camera,
                        camera_valid=camera_valid,
                        scan_file=scan_file,
                        image_02_file="",
                        image_03_file="",
                    )
                )
                label_blobs.append(gathered.label.astype(np.uint8).tobytes())
                index_blobs.append(gathered.index.astype(np.int32).tobytes())
            table = to_table(records, specs, base_schema)
            columns = {"label": label_blobs, "index": index_blobs}
            for f in fields:
                table = table.append_column(f, pa.array(columns[f.name], type=f.type))
            table = table.replace_schema_metadata(full_schema.metadata)
            path = out_dir / split / f"shard-{start // rows_per_shard:05d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(table, path, row_group_size=row_group_size, compression="zstd")
            described = describe_shard(path)
            shards.append(
                {
                    "file": path.relative_to(out_dir).as_posix(),
                    "rows": len(records),
                    "row_groups": pq.ParquetFile(path).num_row_groups,
                    **described,
                }
            )
        entries[split] = {"frames": count, "shards": shards}
    all_specs = {**specs, **extra}
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "mf360_version": "test",
        "source_root": str(root),
        "options": options,
        "tensors": {n: {"shape": list(s.shape), "dtype": s.dtype} for n, s in all_specs.items()},
        "splits": entries,
        "stats": stats_from_sums(lidar_sums, camera_sums),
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
