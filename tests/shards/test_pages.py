"""The loader's page decoder (mf360.shards.pages) against the arrays written and Arrow's reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from mf360.shards.pages import _struct, decode_tensor_chunk
from mf360.shards.record import (
    SCHEMA_VERSION,
    TENSOR_ENCODINGS,
    FrameRecord,
    TensorSpec,
    _nested_lists,
    column_to_numpy,
    leaf_path,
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


def _page_types(path: Path, name: str) -> set[int]:
    """The PageType of every page in `name`'s first column chunk (0: v1 data, 3: v2 data)."""
    chunk = _leaf_chunks_any(path, name)[0]
    data, pos, end = memoryview(path.read_bytes()), chunk.data_page_offset, 0
    end = chunk.data_page_offset + chunk.total_compressed_size
    types = set()
    while pos < end:
        header, body = _struct(data, pos)
        types.add(header[1])
        pos = body + header[3]
    return types


def test_the_writer_pins_v1_pages_whatever_pyarrow_defaults_to(tmp_path: Path) -> None:
    path = tmp_path / "shard.parquet"
    _write(path, _arrays(), "array")
    assert _page_types(path, "range_m") == {0}  # v1 data pages: the golden digests' layout


@pytest.mark.parametrize(
    "options",
    [{"data_page_version": "1.0"}, {"data_page_version": "2.0"}, {}],
    ids=["page-v1", "page-v2", "installed-pyarrow-defaults"],
)
@pytest.mark.parametrize("split", [False, True], ids=["plain", "byte-stream-split"])
def test_v1_v2_and_default_pages_take_the_fast_path_with_crcs_checked(
    options: dict, split: bool, tmp_path: Path
) -> None:
    """Shards written by any pyarrow's defaults decode on the fast path, CRC-32s checked."""
    arrays = _arrays(3)
    for name in ("range_m", "label"):
        spec = SPECS[name]
        column = _nested_lists(arrays[name], tensor_arrow_type(spec, "array"))
        path = tmp_path / f"{name}.parquet"
        encoding = {"column_encoding": {leaf_path(name, spec, "array"): "BYTE_STREAM_SPLIT"}}
        pq.write_table(
            pa.table({name: column}),
            path,
            row_group_size=ROWS,
            compression="zstd",
            use_dictionary=False,
            write_page_checksum=True,
            data_page_size=16 << 10,  # several pages per chunk
            **(encoding if split else {}),
            **options,
        )
        expected = {"1.0": {0}, "2.0": {3}}.get(options.get("data_page_version"))
        if expected:
            assert _page_types(path, name) == expected
        chunk, max_rep, max_def = _leaf_chunks_any(path, name)
        data = memoryview(path.read_bytes())
        got = decode_tensor_chunk(data, chunk, max_rep, max_def, spec, ROWS, True)
        assert got is not None, "must take the fast path"
        np.testing.assert_array_equal(got, arrays[name])
        damaged = bytearray(data)  # a byte in the last page's values: its CRC-32 must catch it
        damaged[chunk.data_page_offset + chunk.total_compressed_size - 1] ^= 0xFF
        with pytest.raises(ValueError, match="CRC-32"):
            decode_tensor_chunk(memoryview(damaged), chunk, max_rep, max_def, spec, ROWS, True)


def test_an_uncompressed_v2_page_in_a_compressed_chunk_is_decoded(tmp_path: Path) -> None:
    """v2 pages may store values uncompressed (`is_compressed` false) inside a zstd chunk."""
    spec = TensorSpec((64, 256), "float32")
    values = np.random.default_rng(4).random(
        (ROWS, *spec.shape), dtype=np.float32
    )  # incompressible
    column = _nested_lists(values, tensor_arrow_type(spec, "array"))
    path = tmp_path / "v2-raw.parquet"
    options = {"data_page_version": "2.0", "compression": "zstd", "use_dictionary": False}
    try:
        pq.write_table(pa.table({"x": column}), path, min_compression_savings=0.5, **options)
    except TypeError:
        pytest.skip("this pyarrow always compresses v2 pages (no min_compression_savings)")
    chunk, max_rep, max_def = _leaf_chunks_any(path, "x")
    data = memoryview(path.read_bytes())
    header, _ = _struct(data, chunk.data_page_offset)
    assert header[1] == 3 and header[8][7] is False  # a v2 page that says "not compressed"
    got = decode_tensor_chunk(data, chunk, max_rep, max_def, spec, ROWS)
    np.testing.assert_array_equal(got, values)


@pytest.mark.parametrize(
    "options",
    [{"use_dictionary": True}, {"compression": "snappy"}],
    ids=["dictionary", "snappy"],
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
    (chunk, max_rep, max_def) = _leaf_chunks_any(path)
    assert (
        decode_tensor_chunk(memoryview(path.read_bytes()), chunk, max_rep, max_def, spec, 2) is None
    )
    with pytest.raises(ValueError, match="null"):
        column_to_numpy(pq.read_table(path)["x"], spec)


def _leaf_chunks_any(path: Path, name: str | None = None) -> tuple:
    """(chunk, max repetition, max definition) of the first leaf (of column `name`), group 0."""
    parquet = pq.ParquetFile(path)
    i = next(
        i
        for i in range(len(parquet.schema))
        if name is None or parquet.schema.column(i).path.split(".")[0] == name
    )
    leaf = parquet.schema.column(i)
    chunk = parquet.metadata.row_group(0).column(i)
    return chunk, leaf.max_repetition_level, leaf.max_definition_level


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
    (chunk, max_rep, max_def) = _leaf_chunks_any(path)
    data = memoryview(path.read_bytes())
    wrong = TensorSpec((4, 8), "float32")
    assert decode_tensor_chunk(data, chunk, max_rep, max_def, wrong, 2) is None
    right = decode_tensor_chunk(data, chunk, max_rep, max_def, stored, 2)
    np.testing.assert_array_equal(right, np.arange(64, dtype=np.int32).reshape(2, 4, 8))
