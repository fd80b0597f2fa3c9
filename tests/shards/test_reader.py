"""The one shard reader (`mf360.shards.reader`) against pyarrow reading the Parquet files directly,
and its DDP split against a brute-force dealer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from helpers.fakeshards import make_dataset
from helpers.segshards import make_dataset as make_labelled

from mf360.shards.dataset import ShardDataset
from mf360.shards.reader import DataError, SplitReader, deal
from mf360.shards.verified_shard import VerifiedShard
from mf360.shards.view import FrameView

KEYS = ("sequence", "frame", "timestamp_ns")


@pytest.fixture(scope="module")
def plain(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("plain")
    # 27 rows: shards of 10, 10, 7 rows in row groups of 4 (4, 4, 2 | 4, 4, 2 | 4, 3).
    make_dataset(
        out, {"train": 27, "val": 5}, height=16, width=64, camera_size=(8, 32),
        rows_per_shard=10, row_group_size=4,
    )  # fmt: skip
    return out


@pytest.fixture(scope="module")
def labelled(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_labelled(
        tmp_path_factory.mktemp("seg"), {"train": 11, "val": 4}, camera_size=None,
        rows_per_shard=8, row_group_size=3,
    )[1]  # fmt: skip


def _pyarrow_rows(root: Path, split: str) -> dict[str, list]:
    """Every row of `split`, file by file in manifest order, as pyarrow decodes it (Python lists)."""
    manifest = json.loads((root / "manifest.json").read_text())
    rows: dict[str, list] = {}
    for entry in manifest["splits"][split]["shards"]:
        for name, values in pq.read_table(root / entry["file"]).to_pydict().items():
            rows.setdefault(name, []).extend(values)
    return rows


def _expected(root: Path, reader: SplitReader, name: str, ids: list[int]) -> np.ndarray:
    values = _pyarrow_rows(root, reader.split)[name]
    if name not in reader.specs:
        return np.array([values[i] for i in ids])
    spec = reader.specs[name]
    return np.stack([np.asarray(values[i], dtype=spec.dtype).reshape(spec.shape) for i in ids])


@pytest.mark.parametrize("checked", [True, False])
def test_any_columns_of_any_rows_are_pyarrows_rows(plain: Path, checked: bool) -> None:
    ids = [26, 0, 13, 13, 3, 9, 10, 20, 26]  # every shard, row-group edges, repeats, any order
    with SplitReader(plain, "train") as reader:
        assert len(reader) == 27 and [g.rows for g in reader.row_groups] == [4, 4, 2] * 2 + [4, 3]
        names = list(reader.specs)
        got = reader.read_rows(ids, names, KEYS, checked=checked)
        for name in (*names, *KEYS):
            want = _expected(plain, reader, name, ids)
            assert got[name].shape == want.shape, name
            np.testing.assert_array_equal(got[name], want, err_msg=name)
            if name in reader.specs:
                assert got[name].dtype == np.dtype(reader.specs[name].dtype)


def test_labels_and_index_are_just_columns(labelled: Path) -> None:
    ids = [10, 2, 5, 0]
    with SplitReader(labelled, "train") as reader:
        assert {"label", "index"} <= set(reader.specs)
        got = reader.read_rows(ids, ["label", "index", "range_m"], ("scan_file",))
        for name in ("label", "index", "range_m", "scan_file"):
            np.testing.assert_array_equal(got[name], _expected(labelled, reader, name, ids))


def test_every_layer_yields_the_readers_bytes(plain: Path) -> None:
    """ShardDataset, FrameView and read_rows give sample id i the same values."""
    with SplitReader(plain, "train") as reader:
        lidar = reader.layout.lidar
        direct = reader.read_rows(range(len(reader)), reader.layout.columns, ("frame",))
    with FrameView(plain, "train") as view:
        for i in (0, 5, 26):
            frame = view[i]
            np.testing.assert_array_equal(frame["lidar"], [direct[n][i] for n in lidar])
            np.testing.assert_array_equal(frame["camera"], direct["camera"][i])
            assert frame["frame"] == direct["frame"][i]
    for batch in ShardDataset(plain, "train", 4, seed=1, drop_last=False):
        ids = batch["sample_id"].numpy()
        np.testing.assert_array_equal(
            batch["lidar"].numpy(), np.stack([direct[n][ids] for n in lidar], axis=1)
        )
        np.testing.assert_array_equal(batch["frame"].numpy(), direct["frame"][ids])


def test_the_cache_holds_at_most_cache_bytes_least_recent_out_first(
    plain: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    decoded: list[int] = []
    original = VerifiedShard.read_frames

    def counting(self: VerifiedShard, index: int, *args: object, **kw: object) -> object:
        decoded.append(index)
        return original(self, index, *args, **kw)

    monkeypatch.setattr(VerifiedShard, "read_frames", counting)
    names = ("range_m",)
    with SplitReader(plain, "train") as reader:
        row_bytes = reader.specs["range_m"].nbytes
        # cache_bytes=0: the last row group stays, so its frames in turn decode it once.
        for i in range(4):
            reader.read_group(int(reader.locate([i])[0][0]), names, ())
        reader.read_group(1, names, ())
        reader.read_group(0, names, ())  # was dropped for group 1
        assert decoded == [0, 1, 0]
    with SplitReader(plain, "train", cache_bytes=8 * row_bytes) as reader:
        decoded.clear()
        for g in (0, 1, 0, 3, 1, 0):  # 0, 1 | 0 hit | 3 drops 1 | 1 drops 0 | 0 drops 3
            reader.read_group(g, names, ())
        assert len(decoded) == 5 and reader._cached_bytes == 8 * row_bytes
        reader.read_group(3, names, (), cache=False)  # a stream's read: not kept
        reader.read_group(3, names, ())
        reader.read_group(3, names, ())
        assert len(decoded) == 7
    with SplitReader(plain, "train", cache_bytes=8 * row_bytes) as reader:
        decoded.clear()
        # read_rows keeps only the rows asked for: a sparse subset costs its own rows.
        sparse = [0, 5, 9, 12, 20]  # five row groups, five rows
        reader.read_rows(sparse, names)
        reader.read_rows(sparse[::-1], names)
        assert len(decoded) == 5 and reader._cached_bytes == 5 * row_bytes
        np.testing.assert_array_equal(  # row 1 is not held: its group is read again
            reader.read_rows([1, 0], names)["range_m"],
            _expected(plain, reader, "range_m", [1, 0]),
        )
        assert len(decoded) == 6 and reader._cached_bytes == 6 * row_bytes


def test_open_shards_bounds_the_maps(plain: Path) -> None:
    def mapped(root: Path) -> set[str]:
        lines = Path("/proc/self/maps").read_text().splitlines()
        return {p[5] for p in (line.split(maxsplit=5) for line in lines) if len(p) == 6 and p[5].startswith(str(root))}  # fmt: skip

    if not Path("/proc/self/maps").exists():
        pytest.skip("needs /proc (Linux)")
    root = plain.resolve()
    with SplitReader(root, "train", open_shards=1) as reader:
        assert mapped(root) == set()  # opening checks the footers and unmaps them
        reader.read_rows(range(len(reader)), ["range_m"])
        assert mapped(root) == {str(reader.paths[-1])}
    assert mapped(root) == set()
    with SplitReader(root, "train", open_shards=None) as reader:
        reader.read_rows(range(len(reader)), ["range_m"])
        assert mapped(root) == {str(p) for p in reader.paths}
        reader.release(1)
        assert mapped(root) == {str(reader.paths[0]), str(reader.paths[2])}


def test_a_damaged_row_group_is_a_data_error_naming_the_file(plain: Path, tmp_path: Path) -> None:
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(plain, root)
    manifest = json.loads((root / "manifest.json").read_text())
    entry = manifest["splits"]["train"]["shards"][1]
    path = root / entry["file"]
    data = bytearray(path.read_bytes())
    data[entry["digests"]["row_group_ends"][0] + 50] ^= 0xFF  # inside row group 1 of shard 1
    path.write_bytes(bytes(data))
    with SplitReader(root, "train") as reader:
        reader.read_rows([10], ["range_m"])  # row group 0 of that shard is intact
        with pytest.raises(DataError, match=rf"{path}: row group 1 differs"):
            reader.read_rows([14], ["range_m"])
        with pytest.raises(IndexError, match="has 27 rows"):
            reader.read_rows([27], ["range_m"])


def _brute_force_deal(sizes: list[int], order: list[int], parts: int) -> list[list[int]]:
    """Each item in turn to the part whose items sum to the fewest rows, the lowest on ties."""
    out: list[list[int]] = [[] for _ in range(parts)]
    for item in order:
        loads = [(sum(sizes[i] for i in part), p) for p, part in enumerate(out)]
        out[min(loads)[1]].append(item)
    return out


@pytest.mark.parametrize("seed", range(6))
def test_deal_is_the_fewest_rows_rule(seed: int) -> None:
    rng = np.random.default_rng(seed)
    count, parts = int(rng.integers(0, 30)), int(rng.integers(1, 6))
    order = rng.permutation(count).tolist()
    uneven = rng.integers(1, 9, count).tolist()
    assert deal(np.array(uneven), order, parts) == _brute_force_deal(uneven, order, parts)
    even = [3] * count  # one size: round-robin
    assert deal(np.array(even), order, parts) == _brute_force_deal(even, order, parts)
    assert deal(np.array(even), order, parts) == [order[p::parts] for p in range(parts)]
