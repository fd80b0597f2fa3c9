"""One shard row: the Arrow schema is derived from this dataclass and the channel registry.

A tensor column is an Arrow `fixed_size_binary` holding the C-order bytes of one array; its shape and
dtype are in the field metadata (`shape`, `dtype`), so plain pyarrow / pandas / DuckDB can read it and
`np.frombuffer(...).reshape(shape)` recovers it (bytes little-endian). Fixed-size binary makes a whole row group one
contiguous buffer, which the streaming loader turns into a tensor without per-row Python work.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from mf360 import __version__
from mf360.channels import CHANNELS, DEFAULT_STORED, LIDAR_INPUT, ChannelError, ordered

# 2: tensor columns are the registry channels a conversion stored (+ camera, camera_valid unless
# converted without cameras); the schema metadata carries the channel declarations and camera names.
SCHEMA_VERSION = 2

# The MAE's LiDAR input channels, in this order everywhere (mf360.channels.LIDAR_INPUT).
LIDAR_CHANNELS = LIDAR_INPUT
CAMERA_COLUMNS = ("camera", "camera_valid")


class SchemaVersionError(ValueError):
    """A shard, manifest or checkpoint of another schema version; the message names the file."""


def schema_version_message(path: object, found: object) -> str:
    """The one-line "re-convert" message for data of schema version `found`."""
    name = getattr(path, "name", None) or str(path)
    return (
        f"{path}: re-convert with this version "
        f"(mf360 {__version__} reads schema {SCHEMA_VERSION}, {name} has {found})"
    )


@dataclass(frozen=True)
class TensorSpec:
    """Shape and dtype of a tensor column."""

    shape: tuple[int, ...]
    dtype: str

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape)) * np.dtype(self.dtype).itemsize


def _scalar(arrow_type: pa.DataType, doc: str, default: Any = dataclasses.MISSING) -> Any:
    return field(default=default, metadata={"arrow": arrow_type, "doc": doc})


CAMERA_DOCS = {
    "camera": "(Hc, Wc, 3) uint8 RGB camera image matched to the panorama's field of view",
    "camera_valid": "(Hc, Wc) uint8, 1 where a camera saw the pixel (not the ego car, not outside the cameras)",
}


@dataclass(frozen=True, init=False)
class FrameRecord:
    """One converted frame: keys, counts, source files, and its tensors.

    `tensors` holds one array per tensor column of the shard (`tensor_specs`): the stored
    registry channels in physical units (mf360/channels.py) and, unless converted without
    cameras, `camera` / `camera_valid`. Tensors may also be given as keywords
    (``FrameRecord(sequence=..., range_m=..., camera=...)``) and read as attributes
    (``record.range_m``).
    """

    sequence: str = _scalar(pa.string(), "KITTI-360 sequence, e.g. 2013_05_28_drive_0000_sync")
    frame: int = _scalar(pa.int32(), "frame id (the 10-digit file name)")
    timestamp_ns: int = _scalar(
        pa.int64(), "scan time, ns since the Unix epoch (UTC), from velodyne_points/timestamps.txt"
    )
    split: str = _scalar(pa.string(), "train, val or test")
    num_valid: int = _scalar(pa.int32(), "pixels that received a point")
    num_points: int = _scalar(pa.int32(), "points in the scan")
    num_dropped: int = _scalar(
        pa.int32(), "points dropped: outside the vertical FOV, at the origin, or not finite"
    )
    scan_file: str = _scalar(pa.string(), "source scan, relative to the KITTI-360 root")
    image_02_file: str = _scalar(
        pa.string(), "source left fish-eye image, relative to the root; empty if not converted", ""
    )
    image_03_file: str = _scalar(
        pa.string(), "source right fish-eye image, relative to the root; empty if not converted", ""
    )
    image_files: str = _scalar(
        pa.string(),
        'JSON {camera: source image relative to the root} of every converted camera, e.g. {"image_00": "data_2d_raw/..."}',
        "{}",
    )
    tensors: dict[str, np.ndarray] = field(default_factory=dict)

    def __init__(self, *, tensors: dict[str, np.ndarray] | None = None, **values: Any) -> None:
        arrays = dict(tensors or {})
        for f in dataclasses.fields(self):
            if f.name == "tensors":
                continue
            if f.name in values:
                object.__setattr__(self, f.name, values.pop(f.name))
            elif f.default is not dataclasses.MISSING:
                object.__setattr__(self, f.name, f.default)
            else:
                raise TypeError(f"FrameRecord needs {f.name}")
        for name, value in values.items():  # tensors given as keywords
            if name not in CHANNELS and name not in CAMERA_COLUMNS:
                raise TypeError(f"FrameRecord: unknown field or channel {name!r}")
            arrays[name] = value
        object.__setattr__(self, "tensors", arrays)

    def __getattr__(self, name: str) -> Any:
        # Only called when normal lookup fails: a tensor by name (never during unpickling).
        tensors = self.__dict__.get("tensors")
        if tensors is not None and name in tensors:
            return tensors[name]
        raise AttributeError(f"FrameRecord has no field or tensor {name!r}")


SCALAR_FIELDS = tuple(f for f in dataclasses.fields(FrameRecord) if "arrow" in f.metadata)
KEY_FIELDS = ("sequence", "frame", "timestamp_ns", "split")


def check_stored_channels(names: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The channels a conversion stores, in registry order; `range_m` must be one of them (its
    0 marks an empty pixel for the statistics and the loader). Raises ChannelError otherwise."""
    stored = ordered(names)
    clash = [n for n in stored if n in {f.name for f in SCALAR_FIELDS}]
    if clash:
        raise ChannelError(f"channel(s) {clash} would shadow scalar columns of the shard")
    if "range_m" not in stored:
        raise ChannelError(f"the stored channels {list(stored)} must include range_m")
    return stored


def tensor_specs(
    height: int,
    width: int,
    camera_height: int | None = None,
    camera_width: int | None = None,
    channels: tuple[str, ...] = DEFAULT_STORED,
) -> dict[str, TensorSpec]:
    """Shapes and dtypes of the tensor columns: the `channels` (registry order) of an H x W
    panorama, then `camera` / `camera_valid` of Hc x Wc unless `camera_height` is None."""
    out = {
        name: TensorSpec((height, width), CHANNELS[name].dtype)
        for name in check_stored_channels(channels)
    }
    if camera_height is not None and camera_width is not None:
        out["camera"] = TensorSpec((camera_height, camera_width, 3), "uint8")
        out["camera_valid"] = TensorSpec((camera_height, camera_width), "uint8")
    return out


def _tensor_doc(name: str) -> tuple[str, dict[str, str]]:
    if name in CAMERA_DOCS:
        return CAMERA_DOCS[name], {}
    decl = CHANNELS[name]
    return f"(H, W) {decl.dtype} {decl.doc}", {"unit": decl.unit, "kind": decl.kind}


def schema(
    specs: dict[str, TensorSpec],
    metadata: dict[str, Any] | None = None,
    cameras: tuple[str, ...] | list[str] = (),
) -> pa.Schema:
    """The Arrow schema of a shard: keys, the tensor columns of `specs`, the other scalars.

    The schema metadata holds the version, the declarations of the stored channels
    (`mf360.channels`) and the camera names; `metadata` goes in as JSON (`mf360.options`).
    """
    scalars = {f.name: f for f in SCALAR_FIELDS}

    def scalar(name: str) -> pa.Field:
        f = scalars[name]
        return pa.field(
            name, f.metadata["arrow"], nullable=False, metadata={"doc": f.metadata["doc"]}
        )

    fields = [scalar(name) for name in KEY_FIELDS]
    for name, spec in specs.items():
        doc, extra = _tensor_doc(name)
        meta = {"shape": json.dumps(list(spec.shape)), "dtype": spec.dtype, "doc": doc, **extra}
        fields.append(pa.field(name, pa.binary(spec.nbytes), nullable=False, metadata=meta))
    fields.extend(scalar(f.name) for f in SCALAR_FIELDS if f.name not in KEY_FIELDS)
    channels = [CHANNELS[name].describe() for name in specs if name in CHANNELS]
    meta = {
        "mf360.schema_version": str(SCHEMA_VERSION),
        "mf360.channels": json.dumps(channels),
        "mf360.cameras": json.dumps(list(cameras) if "camera" in specs else []),
    }
    if metadata:
        meta["mf360.options"] = json.dumps(metadata, sort_keys=True)
    return pa.schema(fields, metadata=meta)


def schema_version(table_schema: pa.Schema) -> int | None:
    """The `mf360.schema_version` of a shard's schema; None when it has none (not an mf360 shard)."""
    raw = (table_schema.metadata or {}).get(b"mf360.schema_version")
    try:
        return int(raw) if raw is not None else None
    except ValueError:
        return None


def check_schema_version(table_schema: pa.Schema, path: object) -> None:
    """SchemaVersionError unless the shard at `path` has this mf360's schema version."""
    found = schema_version(table_schema)
    if found != SCHEMA_VERSION:
        raise SchemaVersionError(schema_version_message(path, found))


def schema_channels(table_schema: pa.Schema) -> list[dict[str, Any]]:
    """The channel declarations a shard's schema carries (name, unit, dtype, kind, doc, ...)."""
    return json.loads((table_schema.metadata or {}).get(b"mf360.channels", b"[]"))


def schema_cameras(table_schema: pa.Schema) -> list[str]:
    """The camera names a shard's schema carries ([] for a shard without camera columns)."""
    return json.loads((table_schema.metadata or {}).get(b"mf360.cameras", b"[]"))


def to_table(
    records: list[FrameRecord], specs: dict[str, TensorSpec], table_schema: pa.Schema
) -> pa.Table:
    """Rows -> an Arrow table; tensor shapes and dtypes are checked against `specs`."""
    columns: dict[str, pa.Array] = {}
    for f in SCALAR_FIELDS:
        columns[f.name] = pa.array([getattr(r, f.name) for r in records], type=f.metadata["arrow"])
    for name, spec in specs.items():
        blobs = []
        for r in records:
            if name not in r.tensors:
                raise ValueError(f"{r.sequence}:{r.frame}: no {name} tensor; the schema has one")
            arr = np.asarray(r.tensors[name])
            # Bytes are little-endian: a big-endian array has another dtype and is refused.
            if arr.shape != spec.shape or arr.dtype != np.dtype(spec.dtype).newbyteorder("<"):
                raise ValueError(
                    f"{r.sequence}:{r.frame}: {name} is {arr.dtype}{arr.shape}, schema wants {spec.dtype}{spec.shape}"
                )
            blobs.append(np.ascontiguousarray(arr).tobytes())
        columns[name] = pa.array(blobs, type=pa.binary(spec.nbytes))
    extra = {n for r in records for n in r.tensors} - set(specs)
    if extra:
        raise ValueError(f"tensors {sorted(extra)} are not columns of this schema")
    return pa.Table.from_pydict(
        {f.name: columns[f.name] for f in table_schema}, schema=table_schema
    )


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
            dtype=np.dtype(spec.dtype).newbyteorder("<"),
            count=len(chunk) * int(np.prod(spec.shape)),
            offset=start,
        )
        parts.append(arr.reshape((len(chunk), *spec.shape)))
    return parts[0] if len(parts) == 1 else np.concatenate(parts)
