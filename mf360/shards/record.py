"""One shard row, declared once: the Arrow schema is derived from this dataclass.

A tensor column is an Arrow `fixed_size_binary` holding the C-order bytes of one array; its shape and
dtype are in the field metadata (`shape`, `dtype`), so plain pyarrow / pandas / DuckDB can read it and
`np.frombuffer(...).reshape(shape)` recovers it. Fixed-size binary makes a whole row group one
contiguous buffer, which the streaming loader turns into a tensor without per-row Python work.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

SCHEMA_VERSION = 1

# LiDAR channels of the panorama, in this order everywhere (the model's input channels too).
LIDAR_CHANNELS = ("range_m", "intensity", "height_m")


@dataclass(frozen=True)
class TensorSpec:
    """Shape and dtype of a tensor column."""

    shape: tuple[int, ...]
    dtype: str

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape)) * np.dtype(self.dtype).itemsize


def _scalar(arrow_type: pa.DataType, doc: str) -> Any:
    return field(metadata={"arrow": arrow_type, "doc": doc})


def _tensor(doc: str) -> Any:
    return field(metadata={"tensor": True, "doc": doc})


@dataclass(frozen=True)
class FrameRecord:
    """One converted frame: keys, the LiDAR panorama in physical units, the matched camera image.

    Tensor fields hold numpy arrays whose shapes come from the conversion options (`tensor_specs`).
    """

    sequence: str = _scalar(pa.string(), "KITTI-360 sequence, e.g. 2013_05_28_drive_0000_sync")
    frame: int = _scalar(pa.int32(), "frame id (the 10-digit file name)")
    timestamp_ns: int = _scalar(
        pa.int64(), "scan time, ns since the Unix epoch (UTC), from velodyne_points/timestamps.txt"
    )
    split: str = _scalar(pa.string(), "train, val or test")
    range_m: np.ndarray = _tensor(
        "(H, W) float32 3-D range of the nearest point in metres; 0 = empty pixel"
    )
    intensity: np.ndarray = _tensor(
        "(H, W) float32 reflectance as recorded by the sensor (0..1); 0 where empty"
    )
    height_m: np.ndarray = _tensor(
        "(H, W) float32 z of the point in the Velodyne frame, metres; 0 where empty"
    )
    num_valid: int = _scalar(pa.int32(), "pixels that received a point")
    num_points: int = _scalar(pa.int32(), "points in the scan")
    num_dropped: int = _scalar(
        pa.int32(), "points dropped: outside the vertical FOV, at the origin, or not finite"
    )
    camera: np.ndarray = _tensor(
        "(Hc, Wc, 3) uint8 RGB camera image matched to the panorama's field of view"
    )
    camera_valid: np.ndarray = _tensor(
        "(Hc, Wc) uint8, 1 where a camera saw the pixel (not the ego car, not outside both fish-eyes)"
    )
    scan_file: str = _scalar(pa.string(), "source scan, relative to the KITTI-360 root")
    image_02_file: str = _scalar(
        pa.string(), "source left fish-eye image, relative to the root; empty if not converted"
    )
    image_03_file: str = _scalar(
        pa.string(), "source right fish-eye image, relative to the root; empty if not converted"
    )
    image_files: str = field(
        default="{}",
        metadata={
            "arrow": pa.string(),
            "doc": 'JSON {camera: source image relative to the root} of every converted camera, e.g. {"image_00": "data_2d_raw/..."}',
        },
    )


TENSOR_FIELDS = tuple(f.name for f in dataclasses.fields(FrameRecord) if f.metadata.get("tensor"))


def tensor_specs(
    height: int, width: int, camera_height: int, camera_width: int
) -> dict[str, TensorSpec]:
    """Shapes and dtypes of the tensor columns for a panorama of `height` x `width`."""
    pano = TensorSpec((height, width), "float32")
    return {
        "range_m": pano,
        "intensity": pano,
        "height_m": pano,
        "camera": TensorSpec((camera_height, camera_width, 3), "uint8"),
        "camera_valid": TensorSpec((camera_height, camera_width), "uint8"),
    }


def schema(specs: dict[str, TensorSpec], metadata: dict[str, Any] | None = None) -> pa.Schema:
    """The Arrow schema of a shard, derived from `FrameRecord`; `metadata` goes into the schema as JSON."""
    fields = []
    for f in dataclasses.fields(FrameRecord):
        doc = f.metadata["doc"]
        if f.metadata.get("tensor"):
            spec = specs[f.name]
            meta = {"shape": json.dumps(list(spec.shape)), "dtype": spec.dtype, "doc": doc}
            fields.append(pa.field(f.name, pa.binary(spec.nbytes), nullable=False, metadata=meta))
        else:
            fields.append(
                pa.field(f.name, f.metadata["arrow"], nullable=False, metadata={"doc": doc})
            )
    meta = {"mf360.schema_version": str(SCHEMA_VERSION)}
    if metadata:
        meta["mf360.options"] = json.dumps(metadata, sort_keys=True)
    return pa.schema(fields, metadata=meta)


def to_table(
    records: list[FrameRecord], specs: dict[str, TensorSpec], table_schema: pa.Schema
) -> pa.Table:
    """Rows -> an Arrow table; tensor shapes and dtypes are checked against `specs`."""
    columns: dict[str, pa.Array] = {}
    for f in dataclasses.fields(FrameRecord):
        values = [getattr(r, f.name) for r in records]
        if f.name in specs:
            spec = specs[f.name]
            blobs = []
            for r, v in zip(records, values, strict=True):
                arr = np.asarray(v)
                if arr.shape != spec.shape or arr.dtype != np.dtype(spec.dtype):
                    raise ValueError(
                        f"{r.sequence}:{r.frame}: {f.name} is {arr.dtype}{arr.shape}, schema wants {spec.dtype}{spec.shape}"
                    )
                blobs.append(np.ascontiguousarray(arr).tobytes())
            columns[f.name] = pa.array(blobs, type=pa.binary(spec.nbytes))
        else:
            columns[f.name] = pa.array(values, type=f.metadata["arrow"])
    return pa.Table.from_pydict(columns, schema=table_schema)


def read_specs(table_schema: pa.Schema) -> dict[str, TensorSpec]:
    """Tensor specs back from a shard's schema (no mf360 state needed)."""
    out = {}
    for f in table_schema:
        meta = f.metadata or {}
        if b"shape" in meta:
            out[f.name] = TensorSpec(tuple(json.loads(meta[b"shape"])), meta[b"dtype"].decode())
    return out


def column_to_numpy(column: pa.ChunkedArray | pa.Array, spec: TensorSpec) -> np.ndarray:
    """A fixed-size-binary tensor column -> (rows, *shape) array, zero-copy where Arrow allows."""
    chunks = column.chunks if isinstance(column, pa.ChunkedArray) else [column]
    parts = []
    for chunk in chunks:
        if chunk.null_count:
            raise ValueError("tensor columns must not hold nulls")
        data = chunk.buffers()[1]
        start = chunk.offset * spec.nbytes
        arr = np.frombuffer(
            data,
            dtype=np.dtype(spec.dtype),
            count=len(chunk) * int(np.prod(spec.shape)),
            offset=start,
        )
        parts.append(arr.reshape((len(chunk), *spec.shape)))
    return parts[0] if len(parts) == 1 else np.concatenate(parts)
