"""The loader's page decoder (mf360.shards.pages) against the arrays written and Arrow's reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mf360.shards.pages import decode_tensor_chunk
from mf360.shards.record import (
    SCHEMA_VERSION,
    TENSOR_ENCODINGS,
    FrameRecord,
    TensorSpec,
    _nested_lists,
    column_to_numpy,
    tensor_arrow_type,
)
from mf360.shards.verified_shard import VerifiedShard, describe_shard
from mf360.shards.writer import ShardWriter

SPECS = {
    "range_m": TensorSpec((64, 256), "float32"),  # 64 kB a row: chunks of several pages
    "label": TensorSpec((64, 256), "uint8"),
    "index": TensorSpec((64, 256), "int32"),
    "camera": TensorSpec((8, 256, 3), "uint8"),
    "camera_valid": TensorSpec((8, 256), "uint8"),
}
ROWS, GROUP = 45, 20  # row groups of 20, 20, 5


def _arrays(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {}
    for name, spec in SPECS.items():
        if spec.dtype == "float32":
            values = rng.standard_normal((ROWS, *spec.shape)).astype(np.float32)
            values[values < 0] = 0  # empty pixels, as in a panorama
        else:
            info = np.iinfo(spec.dtype)
            values = rng.integers(info.min, info.max, (ROWS, *spec.shape), endpoint=True)
        out[name] = values.astype(spec.dtype)
    return out


def _write(path: Path, arrays: dict[str, np.ndarray], encoding: str) -> dict:
    writer = ShardWriter(path, SPECS, GROUP, encoding=encoding)
    for i in range(ROWS):
        writer.add(
            FrameRecord(
                sequence="s",
                frame=i,
                timestamp_ns=i,
                split="train",
                num_valid=0,
                num_points=0,
                num_dropped=0,
                scan_file="",
                tensors={n: a[i] for n, a in arrays.items()},
            )
        )
    return writer.close(path.parent).to_json()


def _leaf_chunks(path: Path, group: int) -> dict[str, tuple]:
    parquet = pq.ParquetFile(path)
    out = {}
    for i in range(len(parquet.schema)):
        leaf = parquet.schema.column(i)
        name = leaf.path.split(".")[0]
        if name in SPECS:
            chunk = parquet.metadata.row_group(group).column(i)
            out[name] = (chunk, leaf.max_repetition_level, leaf.max_definition_level)
    return out


@pytest.mark.parametrize("encoding", TENSOR_ENCODINGS)
def test_pages_decode_every_tensor_column_of_both_encodings(encoding: str, tmp_path: Path) -> None:
    arrays = _arrays()
    path = tmp_path / "shard.parquet"
    entry = _write(path, arrays, encoding)
    data = memoryview(path.read_bytes())
    first = 0
    for group in range(3):
        rows = min(GROUP, ROWS - first)
        for name, (chunk, max_rep, max_def) in _leaf_chunks(path, group).items():
            got = decode_tensor_chunk(data, chunk, max_rep, max_def, SPECS[name], rows, True)
            assert got is not None, f"{name}: the writer's layout must take the fast path"
            assert got.dtype == np.dtype(SPECS[name].dtype) and got.shape == (
                rows,
                *SPECS[name].shape,
            )
            np.testing.assert_array_equal(got, arrays[name][first : first + rows], err_msg=name)
        first += rows
    # The same through the verified reader, and the same as Arrow's reading.
    table = pq.read_table(path)
    with VerifiedShard(path, entry, "hint", page_checksums=True) as shard:
        keys, tensors = shard.read_frames(1, SPECS, ["frame"])
    assert keys.column("frame").to_pylist() == list(range(GROUP, 2 * GROUP))
    for name, spec in SPECS.items():
        np.testing.assert_array_equal(tensors[name], arrays[name][GROUP : 2 * GROUP])
        np.testing.assert_array_equal(column_to_numpy(table[name], spec), arrays[name])


@pytest.mark.parametrize(
    "options",
    [
        {"use_dictionary": True},
        {"data_page_version": "2.0"},
        {"compression": "snappy"},
    ],
    ids=["dictionary", "page-v2", "snappy"],
)
def test_other_layouts_fall_back_to_arrow_with_the_same_values(
    options: dict, tmp_path: Path
) -> None:
    arrays = _arrays(1)
    spec = SPECS["range_m"]
    column = _nested_lists(arrays["range_m"], tensor_arrow_type(spec, "array"))
    path = tmp_path / "other.parquet"
    table = pa.table({"range_m": column}).replace_schema_metadata(
        {"mf360.schema_version": str(SCHEMA_VERSION)}
    )
    # Each case differs from what the writer does in the one property named.
    base = {"compression": "zstd", "use_dictionary": False}
    pq.write_table(table, path, row_group_size=ROWS, **{**base, **options})
    (chunk, max_rep, max_def) = _leaf_chunks(path, 0)["range_m"]
    data = memoryview(path.read_bytes())
    assert decode_tensor_chunk(data, chunk, max_rep, max_def, spec, ROWS) is None
    control = tmp_path / "control.parquet"  # the same without that property: decoded
    pq.write_table(table, control, row_group_size=ROWS, **base)
    (chunk, max_rep, max_def) = _leaf_chunks(control, 0)["range_m"]
    got = decode_tensor_chunk(memoryview(control.read_bytes()), chunk, max_rep, max_def, spec, ROWS)
    np.testing.assert_array_equal(got, arrays["range_m"])
    with VerifiedShard(path, describe_shard(path), "hint") as shard:
        _, tensors = shard.read_frames(0, {"range_m": spec})
    np.testing.assert_array_equal(tensors["range_m"], arrays["range_m"])


def test_a_page_with_nulls_is_left_to_arrow(tmp_path: Path) -> None:
    spec = TensorSpec((4, 8), "float32")
    values = np.arange(2 * 32, dtype=np.float32).reshape(2, 4, 8)
    flat = pa.array(values.reshape(-1), mask=np.arange(64) == 5)  # one null value
    column = pa.FixedSizeListArray.from_arrays(pa.FixedSizeListArray.from_arrays(flat, 8), 4)
    path = tmp_path / "nulls.parquet"
    pq.write_table(pa.table({"x": column}), path, use_dictionary=False, compression="zstd")
    (chunk, max_rep, max_def) = next(iter(_leaf_chunks_any(path).values()))
    assert (
        decode_tensor_chunk(memoryview(path.read_bytes()), chunk, max_rep, max_def, spec, 2) is None
    )
    with pytest.raises(ValueError, match="null"):
        column_to_numpy(pq.read_table(path)["x"], spec)


def _leaf_chunks_any(path: Path) -> dict[str, tuple]:
    parquet = pq.ParquetFile(path)
    leaf = parquet.schema.column(0)
    chunk = parquet.metadata.row_group(0).column(0)
    return {leaf.path: (chunk, leaf.max_repetition_level, leaf.max_definition_level)}


@pytest.mark.parametrize("encoding", TENSOR_ENCODINGS)
def test_page_checksums_catch_a_changed_byte(encoding: str, tmp_path: Path) -> None:
    path = tmp_path / "shard.parquet"
    _write(path, _arrays(2), encoding)
    chunk, max_rep, max_def = _leaf_chunks(path, 0)["camera"]
    data = bytearray(path.read_bytes())
    data[chunk.data_page_offset + chunk.total_compressed_size - 1] ^= 0xFF  # in the last page
    with pytest.raises(ValueError, match="CRC-32"):
        decode_tensor_chunk(memoryview(data), chunk, max_rep, max_def, SPECS["camera"], GROUP, True)


def test_a_dtype_the_column_does_not_store_is_left_to_arrow(tmp_path: Path) -> None:
    """int32 values are not reinterpreted as the float32 of the same width."""
    stored = TensorSpec((4, 8), "int32")
    column = _nested_lists(
        np.arange(64, dtype=np.int32).reshape(2, 4, 8), tensor_arrow_type(stored)
    )
    path = tmp_path / "int.parquet"
    pq.write_table(pa.table({"x": column}), path, use_dictionary=False, compression="zstd")
    (chunk, max_rep, max_def) = next(iter(_leaf_chunks_any(path).values()))
    data = memoryview(path.read_bytes())
    wrong = TensorSpec((4, 8), "float32")
    assert decode_tensor_chunk(data, chunk, max_rep, max_def, wrong, 2) is None
    right = decode_tensor_chunk(data, chunk, max_rep, max_def, stored, 2)
    np.testing.assert_array_equal(right, np.arange(64, dtype=np.int32).reshape(2, 4, 8))
