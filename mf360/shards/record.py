"""One shard row: the Arrow schema is derived from this dataclass and the channel registry.

A tensor column is stored in one of two encodings (`TENSOR_ENCODINGS`, chosen at conversion):

- ``array`` (default): nested fixed-size lists, one level per dimension, outermost first, typed
  as HF `datasets`' `Array2D` / `Array3D` extension type (`HFArrayType`), so HF `datasets`,
  polars, DuckDB and pyarrow read arrays of the right shape (docs/format.md). uint8 leaves are
  stored BYTE_STREAM_SPLIT (Parquet keeps them as INT32). mf360 decodes the values straight from
  the data pages, skipping the list levels (`mf360.shards.pages`), within ~4 % of ``binary``.
- ``binary``: an Arrow `fixed_size_binary` holding the C-order bytes of one array,
  little-endian; `np.frombuffer(...).reshape(shape)` recovers it. Other tools see bytes.

Either way the field metadata holds `shape`, `dtype`, `unit` (channels), `byte_order` and `doc`,
and the values are the same bytes.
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
# How tensor columns are laid out in the Parquet file (see the module docstring).
TENSOR_ENCODINGS = ("array", "binary")
DEFAULT_TENSOR_ENCODING = "array"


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


class HFArrayType(pa.ExtensionType):
    """HF `datasets`' `Array2D` .. `Array5D` type, under its extension name and serialization.

    `datasets` takes a column's feature from the schema metadata (key ``huggingface``) only when
    the file's Arrow type equals the feature's, and its `ArrayND` features are this extension
    type: so the shard carries it. Storage: nested fixed-size lists of nullable items (the
    nullability `datasets` compares; mf360 never writes a null). Never registered with pyarrow
    (`datasets` registers its own class under the name); without `datasets` pyarrow and polars
    read the storage (polars as an `Array` of the shape), DuckDB nested lists.
    """

    def __init__(self, shape: tuple[int, ...], dtype: str) -> None:
        self.shape, self.value_dtype = tuple(shape), dtype
        storage = pa.from_numpy_dtype(np.dtype(dtype))
        for size in reversed(self.shape):
            storage = pa.list_(storage, size)
        super().__init__(storage, f"datasets.features.features.Array{len(shape)}DExtensionType")

    def __arrow_ext_serialize__(self) -> bytes:
        return json.dumps((list(self.shape), self.value_dtype)).encode()

    @classmethod
    def __arrow_ext_deserialize__(cls, storage_type: pa.DataType, serialized: bytes) -> HFArrayType:
        shape, dtype = json.loads(serialized)
        return cls(tuple(shape), dtype)

    def __reduce__(self) -> tuple[Any, ...]:
        return HFArrayType, (self.shape, self.value_dtype)


def tensor_arrow_type(spec: TensorSpec, encoding: str = DEFAULT_TENSOR_ENCODING) -> pa.DataType:
    """The Arrow type of a tensor column of `spec` in `encoding` (one of `TENSOR_ENCODINGS`)."""
    if encoding == "binary":
        return pa.binary(spec.nbytes)
    if encoding != "array":
        raise ValueError(f"tensor encoding {encoding!r} is not one of {TENSOR_ENCODINGS}")
    if 2 <= len(spec.shape) <= 5:  # the ranks HF has ArrayND features for
        return HFArrayType(spec.shape, spec.dtype)
    arrow_type = pa.from_numpy_dtype(np.dtype(spec.dtype))
    for size in reversed(spec.shape):
        arrow_type = pa.list_(arrow_type, size)
    return arrow_type


def leaf_path(name: str, spec: TensorSpec, encoding: str) -> str:
    """The Parquet column path of tensor column `name`'s values (what writer options name)."""
    return name + ".list.element" * len(spec.shape) if encoding == "array" else name


def _hf_feature(arrow_type: pa.DataType) -> dict[str, Any]:
    """The HF `datasets` feature (as `Features.to_dict()` writes it) that reads `arrow_type`."""
    if isinstance(arrow_type, HFArrayType):
        rank = len(arrow_type.shape)
        shape, dtype = list(arrow_type.shape), arrow_type.value_dtype
        return {"shape": shape, "dtype": dtype, "_type": f"Array{rank}D"}
    if pa.types.is_fixed_size_list(arrow_type):
        feature = _hf_feature(arrow_type.value_type)
        return {"feature": feature, "length": arrow_type.list_size, "_type": "List"}
    if pa.types.is_fixed_size_binary(arrow_type):
        return {"dtype": "binary", "_type": "Value"}
    name = {pa.string(): "string", pa.float32(): "float32"}.get(arrow_type, str(arrow_type))
    return {"dtype": name, "_type": "Value"}


def schema(
    specs: dict[str, TensorSpec],
    metadata: dict[str, Any] | None = None,
    cameras: tuple[str, ...] | list[str] = (),
    encoding: str = DEFAULT_TENSOR_ENCODING,
) -> pa.Schema:
    """The Arrow schema of a shard: keys, the tensor columns of `specs`, the other scalars.

    The schema metadata holds the version, the declarations of the stored channels
    (`mf360.channels`) and the camera names; `metadata` goes in as JSON (`mf360.options`). With
    the ``array`` `encoding` it also holds the HF `datasets` features (key `huggingface`).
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
        meta = {
            "shape": json.dumps(list(spec.shape)),
            "dtype": spec.dtype,
            "byte_order": "little",
            "encoding": encoding,
            "doc": doc,
            **extra,
        }
        arrow_type = tensor_arrow_type(spec, encoding)
        # Nullable for `datasets` (its features' fields are); no tensor is ever null.
        nullable = isinstance(arrow_type, pa.ExtensionType)
        fields.append(pa.field(name, arrow_type, nullable=nullable, metadata=meta))
    fields.extend(scalar(f.name) for f in SCALAR_FIELDS if f.name not in KEY_FIELDS)
    channels = [CHANNELS[name].describe() for name in specs if name in CHANNELS]
    meta = {
        "mf360.schema_version": str(SCHEMA_VERSION),
        "mf360.channels": json.dumps(channels),
        "mf360.cameras": json.dumps(list(cameras) if "camera" in specs else []),
    }
    if metadata:
        meta["mf360.options"] = json.dumps(metadata, sort_keys=True)
    if encoding == "array":
        features = {f.name: _hf_feature(f.type) for f in fields}
        meta["huggingface"] = json.dumps({"info": {"features": features}})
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
        arrow_type = table_schema.field(name).type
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
            blobs.append(np.ascontiguousarray(arr))
        if pa.types.is_fixed_size_binary(arrow_type):
            columns[name] = pa.array([b.tobytes() for b in blobs], type=arrow_type)
        else:
            columns[name] = _nested_lists(
                np.stack(blobs) if blobs else np.empty((0, *spec.shape), spec.dtype), arrow_type
            )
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


def _nested_lists(values: np.ndarray, arrow_type: pa.DataType) -> pa.Array:
    """(rows, *shape) array -> nested fixed-size lists of `arrow_type` over one values buffer."""
    if isinstance(arrow_type, pa.ExtensionType):
        return pa.ExtensionArray.from_storage(
            arrow_type, _nested_lists(values, arrow_type.storage_type)
        )
    types = []
    t = arrow_type
    while pa.types.is_fixed_size_list(t):
        types.append(t)
        t = t.value_type
    out: pa.Array = pa.array(values.reshape(-1).astype(values.dtype.newbyteorder("<"), copy=False))
    for list_type in reversed(types):
        out = pa.FixedSizeListArray.from_arrays(out, type=list_type)
    return out


def column_to_numpy(column: pa.ChunkedArray | pa.Array, spec: TensorSpec) -> np.ndarray:
    """A tensor column (either encoding) -> (rows, *shape) array, zero-copy where Arrow allows.

    Lists may be fixed-size (as stored) or variable (HF `datasets`' `ArrayND` type, which pyarrow
    uses for ``array`` shards once `datasets` is imported); either way dense, without nulls.
    """
    chunks = column.chunks if isinstance(column, pa.ChunkedArray) else [column]
    count = int(np.prod(spec.shape))
    dtype = np.dtype(spec.dtype).newbyteorder("<")
    parts = []
    for chunk in chunks:
        if isinstance(chunk, pa.ExtensionArray):
            chunk = chunk.storage
        if chunk.null_count:
            raise ValueError("tensor columns must not hold nulls")
        rows = len(chunk)
        if pa.types.is_fixed_size_list(chunk.type) or pa.types.is_list(chunk.type):
            while pa.types.is_fixed_size_list(chunk.type) or pa.types.is_list(chunk.type):
                chunk = chunk.flatten()  # a zero-copy slice of the child values
            if chunk.null_count or len(chunk) != rows * count:
                raise ValueError(f"a tensor column holds nulls or lists not of shape {spec.shape}")
            data, start = chunk.buffers()[1], chunk.offset * dtype.itemsize
        else:
            data, start = chunk.buffers()[1], chunk.offset * spec.nbytes
        arr = np.frombuffer(data, dtype=dtype, count=rows * count, offset=start)
        parts.append(arr.reshape((rows, *spec.shape)))
    return parts[0] if len(parts) == 1 else np.concatenate(parts)
