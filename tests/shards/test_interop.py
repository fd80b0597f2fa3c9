"""Shards outside mf360: pyarrow, HF `datasets`, polars and DuckDB read the tensors as arrays.

The reference is mf360's own reader (`mf360.open_dataset`, digests verified) on the same shards,
and, for the two encodings, each other: the default `array` encoding must hold the very values of
`--tensor-encoding binary`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mf360.channels import CHANNELS
from mf360.shards.record import column_to_numpy, read_specs

REPO = Path(__file__).resolve().parents[2]


def _convert_cli(world: Path, out: Path, *extra: str) -> Path:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run(
        [
            sys.executable,
            "-m",
            "mf360",
            "convert",
            str(world),
            "--out",
            str(out),
            "--workers",
            "1",
            "-q",
            *extra,
        ],
        check=True,
        env=env,
        capture_output=True,
    )
    return out


@pytest.fixture(scope="module")
def array_shards(synth_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A conversion with the default options: the array encoding."""
    return _convert_cli(synth_world, tmp_path_factory.mktemp("arr") / "S")


@pytest.fixture(scope="module")
def binary_shards(synth_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _convert_cli(
        synth_world, tmp_path_factory.mktemp("bin") / "S", "--tensor-encoding", "binary"
    )


def _reference(shards: Path, split: str = "train") -> dict[tuple[str, int], dict[str, np.ndarray]]:
    """(sequence, frame) -> every tensor column, as mf360's map-style reader yields them."""
    import mf360

    view = mf360.open_dataset(shards, split)
    lidar = view.layout.lidar
    out = {}
    for i in range(len(view)):
        item = view[i]
        tensors = {name: item["lidar"][c] for c, name in enumerate(lidar)}
        tensors |= {name: item[name] for name in view.layout.others}
        out[(item["sequence"], item["frame"])] = tensors
    assert out, "the fixture world must have train frames"
    return out


def _shard_files(shards: Path, split: str = "train") -> list[str]:
    manifest = json.loads((shards / "manifest.json").read_text())
    return [str(shards / e["file"]) for e in manifest["splits"][split]["shards"] if e["rows"]]


def test_both_encodings_hold_the_same_values(array_shards: Path, binary_shards: Path) -> None:
    a, b = _reference(array_shards), _reference(binary_shards)
    assert a.keys() == b.keys()
    for key, tensors in a.items():
        assert tensors.keys() == b[key].keys()
        for name, value in tensors.items():
            assert value.dtype == b[key][name].dtype, name
            np.testing.assert_array_equal(value, b[key][name], err_msg=f"{key} {name}")


def test_default_conversion_is_the_array_encoding(array_shards: Path) -> None:
    manifest = json.loads((array_shards / "manifest.json").read_text())
    assert manifest["options"]["tensor_encoding"] == "array"
    schema = pq.read_schema(_shard_files(array_shards)[0])
    assert {schema.field(n).metadata[b"encoding"] for n in read_specs(schema)} == {b"array"}


@pytest.mark.parametrize("encoding", ["array", "binary"])
def test_field_metadata_states_shape_dtype_unit_and_byte_order(
    encoding: str, array_shards: Path, binary_shards: Path
) -> None:
    shards = array_shards if encoding == "array" else binary_shards
    schema = pq.read_schema(_shard_files(shards)[0])
    specs = read_specs(schema)
    assert {"range_m", "intensity", "height_m", "label", "camera", "camera_valid"} <= set(specs)
    for name, spec in specs.items():
        meta = {k.decode(): v.decode() for k, v in schema.field(name).metadata.items()}
        assert meta["byte_order"] == "little"
        assert meta["encoding"] == encoding
        if name in CHANNELS:
            assert meta["unit"] == CHANNELS[name].unit
            assert spec.dtype == CHANNELS[name].dtype
    assert schema.field("range_m").metadata[b"unit"] == b"m"


def test_array_columns_are_nested_lists_in_parquet(array_shards: Path) -> None:
    """Plain Parquet: one LIST level per dimension over the values; uint8 leaves (INT32 in
    Parquet) BYTE_STREAM_SPLIT, the others PLAIN; no dictionaries."""
    path = _shard_files(array_shards)[0]
    parquet = pq.ParquetFile(path)
    specs = read_specs(parquet.schema_arrow)
    leaves = {parquet.schema.column(i).path: i for i in range(len(parquet.schema))}
    group = parquet.metadata.row_group(0)
    for name, spec in specs.items():
        leaf = name + ".list.element" * len(spec.shape)
        assert leaf in leaves, name
        column = group.column(leaves[leaf])
        assert parquet.schema.column(leaves[leaf]).max_repetition_level == len(spec.shape)
        assert not column.has_dictionary_page, name
        want = "BYTE_STREAM_SPLIT" if np.dtype(spec.dtype).itemsize == 1 else "PLAIN"
        assert want in column.encodings, name
        physical = {"float32": "FLOAT", "int32": "INT32", "uint8": "INT32"}[spec.dtype]
        assert column.physical_type == physical, name


def test_pyarrow_without_datasets_reads_fixed_size_lists(array_shards: Path) -> None:
    """A fresh interpreter (no `datasets` extension types registered): fixed-size lists of the
    shape, HF's extension name kept in the field metadata, values (docs/format.md's recipe)
    equal to mf360's."""
    path = _shard_files(array_shards)[0]
    code = """
import json, sys, numpy as np, pyarrow.parquet as pq
table = pq.read_table(sys.argv[1])
out = {}
for field in table.schema:
    if b"shape" not in (field.metadata or {}):
        continue
    t, sizes = field.type, []
    while hasattr(t, "list_size"):
        sizes.append(t.list_size)
        t = t.value_type
    dtype = np.dtype(t.to_pandas_dtype())
    values = table[field.name].combine_chunks()  # docs/format.md's pyarrow recipe
    while hasattr(values.type, "list_size"):
        values = values.flatten()
    values = values.to_numpy().reshape(-1, *json.loads(field.metadata[b"shape"]))
    ext = field.metadata[b"ARROW:extension:name"].decode()
    out[field.name] = [sizes, dtype.name, ext, values.tobytes().hex()]
keys = list(zip(table["sequence"].to_pylist(), table["frame"].to_pylist()))
print(json.dumps({"keys": keys, "columns": out}))
"""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    result = subprocess.run(
        [sys.executable, "-c", code, path], env=env, capture_output=True, text=True, check=True
    )
    got = json.loads(result.stdout)
    ref = _reference(array_shards)
    specs = read_specs(pq.read_schema(path))
    assert set(got["columns"]) == set(specs)
    for name, (sizes, dtype, ext, hexed) in got["columns"].items():
        spec = specs[name]
        assert tuple(sizes) == spec.shape and dtype == spec.dtype, name
        assert ext == f"datasets.features.features.Array{len(spec.shape)}DExtensionType"
        want = np.stack([ref[tuple(k)][name] for k in got["keys"]])
        assert bytes.fromhex(hexed) == want.astype(want.dtype.newbyteorder("<")).tobytes(), name


def test_pyarrow_recipe_for_binary_shards(binary_shards: Path) -> None:
    """docs/format.md: np.frombuffer + the field metadata recovers a binary tensor column."""
    ref = _reference(binary_shards)
    for path in _shard_files(binary_shards):
        table = pq.read_table(path)
        for i in range(table.num_rows):
            key = (table["sequence"][i].as_py(), table["frame"][i].as_py())
            for name in ref[key]:
                meta = table.schema.field(name).metadata
                shape = json.loads(meta[b"shape"])
                dtype = np.dtype(meta[b"dtype"].decode()).newbyteorder("<")
                value = np.frombuffer(table[name][i].as_py(), dtype).reshape(shape)
                np.testing.assert_array_equal(value, ref[key][name])


def test_hf_datasets_builds_array_features_from_the_schema_metadata(
    array_shards: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf"))
    datasets = pytest.importorskip(
        "datasets", reason="HF datasets not installed (pip install .[interop])"
    )
    ref = _reference(array_shards)
    files = _shard_files(array_shards)
    ds = datasets.load_dataset(
        "parquet", data_files=files, split="train", cache_dir=str(tmp_path / "hf")
    )
    spec = read_specs(pq.read_schema(files[0]))
    for name, s in spec.items():
        array = {2: datasets.Array2D, 3: datasets.Array3D}[len(s.shape)]
        assert ds.features[name] == array(shape=s.shape, dtype=s.dtype), name
    assert ds.features["frame"] == datasets.Value("int32")
    assert ds.features["sequence"] == datasets.Value("string")
    assert len(ds) == len(ref)
    floats = [n for n, s in spec.items() if s.dtype == "float32"]
    small = [n for n, s in spec.items() if s.dtype == "uint8"]
    assert {"range_m", "intensity", "height_m"} <= set(floats)
    assert {"camera", "camera_valid", "label"} <= set(small)
    as_float = ds.with_format("numpy", columns=["sequence", "frame", *floats])
    # HF's numpy format gives integers as int64 by default; a dtype keeps the stored uint8.
    as_uint8 = ds.with_format("numpy", columns=small, dtype=np.uint8)
    for i in range(len(ds)):
        row, small_row = as_float[i], as_uint8[i]
        key = (str(row["sequence"]), int(row["frame"]))
        for name in floats:
            assert row[name].dtype == np.float32 and row[name].shape == spec[name].shape, name
            np.testing.assert_array_equal(row[name], ref[key][name], err_msg=f"{key} {name}")
        for name in small:
            got = small_row[name]
            assert got.dtype == np.uint8 and got.shape == spec[name].shape, name
            np.testing.assert_array_equal(got, ref[key][name], err_msg=f"{key} {name}")
    batch = as_float[:]["range_m"]
    assert batch.shape == (len(ref), *spec["range_m"].shape) and batch.dtype == np.float32
    # With `datasets` imported pyarrow gives its extension type (variable-size lists): mf360's
    # Arrow fallback and its page decoder still read the same values.
    table = pq.read_table(files[0])
    assert isinstance(
        table.schema.field("camera").type, datasets.features.features.Array3DExtensionType
    )
    keys = list(zip(table["sequence"].to_pylist(), table["frame"].to_pylist(), strict=True))
    for name, s in spec.items():
        values = column_to_numpy(table[name], s)
        for i, key in enumerate(keys):
            np.testing.assert_array_equal(values[i], ref[key][name], err_msg=f"{key} {name}")
    assert _reference(array_shards).keys() == ref.keys()


def test_hf_features_in_schema_metadata_describe_the_columns(array_shards: Path) -> None:
    datasets = pytest.importorskip(
        "datasets", reason="HF datasets not installed (pip install .[interop])"
    )
    schema = pq.read_schema(_shard_files(array_shards)[0])
    features = datasets.Features.from_dict(
        json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    )
    assert list(features) == schema.names
    # `datasets` uses the metadata's feature for a column only where its Arrow type is the file's.
    inferred = datasets.Features.from_arrow_schema(schema)
    assert features == inferred
    assert isinstance(inferred["camera"], datasets.Array3D)


def test_polars_reads_arrays_of_the_right_shape(array_shards: Path) -> None:
    pl = pytest.importorskip("polars", reason="polars not installed (pip install .[interop])")
    ref = _reference(array_shards)
    df = pl.read_parquet(_shard_files(array_shards))
    spec = read_specs(pq.read_schema(_shard_files(array_shards)[0]))
    # HF's extension type over polars' Array of the shape.
    assert df.schema["range_m"].ext_storage() == pl.Array(pl.Float32, spec["range_m"].shape)
    assert df.schema["camera"].ext_storage() == pl.Array(pl.UInt8, spec["camera"].shape)
    keys = list(zip(df["sequence"].to_list(), df["frame"].to_list(), strict=True))
    assert sorted(keys) == sorted(ref)
    for name in ref[keys[0]]:
        values = df[name].to_numpy()
        assert values.shape == (len(keys), *spec[name].shape)
        assert values.dtype == np.dtype(spec[name].dtype), name
        for i, key in enumerate(keys):
            np.testing.assert_array_equal(values[i], ref[key][name], err_msg=f"{key} {name}")


def test_duckdb_recipe(array_shards: Path) -> None:
    """docs/format.md's DuckDB recipe: FLOAT[][] / UTINYINT[][][] lists; numpy gets the shape."""
    duckdb = pytest.importorskip("duckdb", reason="duckdb not installed (pip install .[dev])")
    ref = _reference(array_shards)
    glob = str(array_shards / "train" / "*.parquet")
    con = duckdb.connect()
    kinds = con.execute(
        f"SELECT typeof(range_m), typeof(camera) FROM read_parquet('{glob}') LIMIT 1"
    ).fetchall()[0]
    spec = read_specs(pq.read_schema(_shard_files(array_shards)[0]))
    assert kinds == ("FLOAT[][]", "UTINYINT[][][]")  # DuckDB reads Parquet lists as lists
    rows = con.execute(
        f"SELECT sequence, frame, range_m, camera FROM read_parquet('{glob}')"
    ).fetchall()
    assert len(rows) == len(ref)
    for sequence, frame, range_m, camera in rows:
        value = np.array(range_m, dtype=np.float32)
        assert value.shape == spec["range_m"].shape
        np.testing.assert_array_equal(value, ref[(sequence, frame)]["range_m"])
        np.testing.assert_array_equal(
            np.array(camera, dtype=np.uint8), ref[(sequence, frame)]["camera"]
        )


def test_resuming_a_binary_conversion_without_the_option_names_it(
    synth_world: Path, binary_shards: Path
) -> None:
    """A conversion of an earlier version (binary, then the default, unrecorded) is not mixed
    with array shards: the message says how to resume it."""
    manifest = json.loads((binary_shards / "manifest.json").read_text())
    assert "tensor_encoding" not in manifest["options"]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    result = subprocess.run(
        [sys.executable, "-m", "mf360", "convert", str(synth_world), "--out", str(binary_shards)],
        env=env,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 1, result.stderr
    assert "tensor_encoding: None -> 'array'" in result.stderr
    assert "--tensor-encoding binary to resume" in result.stderr
    assert "Traceback" not in result.stderr
