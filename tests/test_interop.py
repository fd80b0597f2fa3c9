"""Shards outside mf360: pyarrow, HF `datasets`, polars and DuckDB read the tensors as arrays.

The reference is mf360's own reader (`mf360.open_dataset`, digests verified) on the same shards,
and, for the two encodings, each other: `--tensor-encoding array` must hold the very values of
the default binary encoding.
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
from mf360.shards.record import read_specs

REPO = Path(__file__).resolve().parents[1]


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
    return _convert_cli(
        synth_world, tmp_path_factory.mktemp("arr") / "S", "--tensor-encoding", "array"
    )


@pytest.fixture(scope="module")
def binary_shards(synth_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _convert_cli(synth_world, tmp_path_factory.mktemp("bin") / "S")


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


@pytest.mark.parametrize("encoding", ["array", "binary"])
def test_field_metadata_states_shape_dtype_unit_and_byte_order(
    encoding: str, array_shards: Path, binary_shards: Path
) -> None:
    shards = array_shards if encoding == "array" else binary_shards
    schema = pq.read_schema(_shard_files(shards)[0])
    specs = read_specs(schema)
    assert {"range_m", "intensity", "height_m", "camera", "camera_valid"} <= set(specs)
    for name, spec in specs.items():
        meta = {k.decode(): v.decode() for k, v in schema.field(name).metadata.items()}
        assert meta["byte_order"] == "little"
        assert meta["encoding"] == encoding
        if name in CHANNELS:
            assert meta["unit"] == CHANNELS[name].unit
            assert spec.dtype == CHANNELS[name].dtype
        if encoding == "array":
            # Nested fixed-size lists, one level per dimension, outermost first.
            arrow_type, sizes = schema.field(name).type, []
            while hasattr(arrow_type, "list_size"):
                sizes.append(arrow_type.list_size)
                arrow_type = arrow_type.value_type
            assert tuple(sizes) == spec.shape
            assert arrow_type.to_pandas_dtype() == np.dtype(spec.dtype)
    assert schema.field("range_m").metadata[b"unit"] == b"m"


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


def test_hf_datasets_reads_arrays_of_the_right_shape(
    array_shards: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf"))
    datasets = pytest.importorskip(
        "datasets", reason="HF datasets not installed (pip install .[interop])"
    )
    ref = _reference(array_shards)
    ds = datasets.load_dataset(
        "parquet",
        data_files=_shard_files(array_shards),
        split="train",
        cache_dir=str(tmp_path / "hf"),
    ).with_format("numpy")
    assert len(ds) == len(ref)
    spec = read_specs(pq.read_schema(_shard_files(array_shards)[0]))
    for i in range(len(ds)):
        row = ds[i]
        key = (str(row["sequence"]), int(row["frame"]))
        for name, value in ref[key].items():
            got = row[name]
            assert isinstance(got, np.ndarray), name
            assert got.shape == spec[name].shape, name
            # HF's numpy formatter gives every float column as float32 and every integer one as
            # int64 (its documented defaults); the values are the stored ones.
            kind = np.float32 if np.dtype(spec[name].dtype).kind == "f" else np.int64
            assert got.dtype == kind, name
            np.testing.assert_array_equal(got, value, err_msg=f"{key} {name}")
    batch = ds[:]["range_m"] if isinstance(ds[:], dict) else ds["range_m"][:]
    assert batch.shape == (len(ref), *spec["range_m"].shape) and batch.dtype == np.float32
    assert ds[0]["camera"].shape == spec["camera"].shape and spec["camera"].shape[-1] == 3
    # The arrow format keeps the stored uint8.
    camera = ds.with_format("arrow")[:1]["camera"]
    assert str(camera.type.value_type.value_type.value_type) == "uint8"


def test_polars_reads_arrays_of_the_right_shape(array_shards: Path) -> None:
    pl = pytest.importorskip("polars", reason="polars not installed (pip install .[interop])")
    ref = _reference(array_shards)
    df = pl.read_parquet(_shard_files(array_shards))
    spec = read_specs(pq.read_schema(_shard_files(array_shards)[0]))
    assert df.schema["range_m"] == pl.Array(pl.Float32, spec["range_m"].shape)
    assert df.schema["camera"] == pl.Array(pl.UInt8, spec["camera"].shape)
    keys = list(zip(df["sequence"].to_list(), df["frame"].to_list(), strict=True))
    assert sorted(keys) == sorted(ref)
    for name in ref[keys[0]]:
        values = df[name].to_numpy()
        assert values.shape == (len(keys), *spec[name].shape)
        for i, key in enumerate(keys):
            np.testing.assert_array_equal(values[i], ref[key][name], err_msg=f"{key} {name}")


def test_duckdb_recipe(array_shards: Path) -> None:
    """docs/format.md's DuckDB recipe: the column is FLOAT[][]; numpy gets (H, W) per row."""
    duckdb = pytest.importorskip("duckdb", reason="duckdb not installed (pip install .[dev])")
    ref = _reference(array_shards)
    glob = str(array_shards / "train" / "*.parquet")
    con = duckdb.connect()
    kind = con.execute(f"SELECT typeof(range_m) FROM read_parquet('{glob}') LIMIT 1").fetchall()[0][
        0
    ]
    spec = read_specs(pq.read_schema(_shard_files(array_shards)[0]))
    assert kind == "FLOAT[][]"  # DuckDB reads Parquet lists as lists; numpy restores the shape
    rows = con.execute(f"SELECT sequence, frame, range_m FROM read_parquet('{glob}')").fetchall()
    assert len(rows) == len(ref)
    for sequence, frame, range_m in rows:
        value = np.array(range_m, dtype=np.float32)
        assert value.shape == spec["range_m"].shape
        np.testing.assert_array_equal(value, ref[(sequence, frame)]["range_m"])


def test_hf_features_in_schema_metadata_describe_the_columns(array_shards: Path) -> None:
    datasets = pytest.importorskip(
        "datasets", reason="HF datasets not installed (pip install .[interop])"
    )
    schema = pq.read_schema(_shard_files(array_shards)[0])
    features = datasets.Features.from_dict(
        json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    )
    assert list(features) == schema.names
    inferred = datasets.Features.from_arrow_schema(schema)
    assert features == inferred
