"""Streaming dataset and normalisation, checked against direct pyarrow reads and the formulas."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from helpers.fakeshards import make_dataset
from torch.utils.data import DataLoader

from mf360.shards.dataset import ShardDataset
from mf360.shards.manifest import read_manifest
from mf360.shards.normalize import (
    NormStats,
    denormalize_camera,
    denormalize_lidar,
    normalize_camera,
    normalize_lidar,
)
from mf360.shards.reader import DataError
from mf360.shards.sampling import shuffle_buffer_order

ROWS = {"train": 44, "val": 6}  # 44 = 2 full shards + 12 rows: 11 row groups of 4


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("shards")
    make_dataset(out, ROWS, width=128, camera_size=(32, 128), rows_per_shard=16, row_group_size=4)
    return out


@pytest.fixture(scope="module")
def reference(data_dir: Path) -> dict[str, np.ndarray]:
    """Every train row read independently: pyarrow tables, row by row as Python lists."""
    manifest = json.loads((data_dir / "manifest.json").read_text())
    rows: dict[str, list] = {
        k: [] for k in ("range_m", "intensity", "height_m", "camera", "camera_valid", "frame")
    }
    for entry in manifest["splits"]["train"]["shards"]:
        table = pq.read_table(data_dir / entry["file"]).to_pydict()
        for i in range(len(table["frame"])):
            for name in ("range_m", "intensity", "height_m"):
                rows[name].append(np.asarray(table[name][i], np.float32).reshape(64, 128))
            rows["camera"].append(np.asarray(table["camera"][i], np.uint8).reshape(32, 128, 3))
            rows["camera_valid"].append(
                np.asarray(table["camera_valid"][i], np.uint8).reshape(32, 128)
            )
            rows["frame"].append(table["frame"][i])
    return {k: np.stack(v) if k != "frame" else np.array(v) for k, v in rows.items()}


def _ids(batches: list[dict]) -> list[list[int]]:
    return [b["sample_id"].tolist() for b in batches]


def _run(ds: ShardDataset, workers: int) -> list[dict]:
    return list(DataLoader(ds, batch_size=None, num_workers=workers))


def test_batches_hold_the_rows_of_their_ids(
    data_dir: Path, reference: dict[str, np.ndarray]
) -> None:
    ds = ShardDataset(data_dir, "train", 5, seed=3, shuffle_buffer=6)
    batches = list(ds)
    assert len(batches) == 44 // 5
    for b in batches:
        ids = b["sample_id"].numpy()
        assert b["lidar"].dtype == torch.float32 and tuple(b["lidar"].shape) == (5, 3, 64, 128)
        expected = np.stack(
            [reference["range_m"][ids], reference["intensity"][ids], reference["height_m"][ids]],
            axis=1,
        )
        np.testing.assert_array_equal(b["lidar"].numpy(), expected)
        np.testing.assert_array_equal(b["camera"].numpy(), reference["camera"][ids])
        np.testing.assert_array_equal(b["camera_valid"].numpy(), reference["camera_valid"][ids])
        np.testing.assert_array_equal(b["frame"].numpy(), reference["frame"][ids])
        assert b["sequence"] == ["2013_05_28_drive_0000_sync"] * 5
    seen = np.concatenate(_ids(batches))
    assert len(set(seen.tolist())) == len(seen)
    assert sorted(seen.tolist()) != seen.tolist()  # shuffled


def test_unshuffled_no_drop_reads_every_row_in_order(data_dir: Path) -> None:
    ds = ShardDataset(data_dir, "train", 8, shuffle=False, drop_last=False)
    ids = np.concatenate(_ids(list(ds)))
    np.testing.assert_array_equal(ids, np.arange(44))


@pytest.mark.parametrize("world, workers", [(2, 2), (3, 1)])
def test_ranks_and_workers_get_disjoint_row_groups_and_equal_batch_counts(
    data_dir: Path, world: int, workers: int
) -> None:
    per_rank = []
    for rank in range(world):
        ds = ShardDataset(
            data_dir,
            "train",
            3,
            seed=1,
            rank=rank,
            world_size=world,
            num_workers=workers,
            shuffle_buffer=4,
        )
        ds.set_epoch(2)
        per_rank.append(_ids(_run(ds, workers)))
        assert len(per_rank[-1]) == ds.batches_in_epoch(2)
    assert len({len(b) for b in per_rank}) == 1, "every rank must take the same number of steps"
    all_ids = [i for batches in per_rank for b in batches for i in b]
    assert len(all_ids) == len(set(all_ids))
    # Row groups (4 consecutive ids) are never split between ranks.
    owner = {}
    for rank, batches in enumerate(per_rank):
        for i in (i for b in batches for i in b):
            assert owner.setdefault(i // 4, rank) == rank


def test_stream_is_reproducible_and_changes_with_epoch_and_seed(data_dir: Path) -> None:
    def stream(seed: int, epoch: int) -> list[list[int]]:
        ds = ShardDataset(data_dir, "train", 4, seed=seed, num_workers=2)
        ds.set_epoch(epoch)
        return _ids(_run(ds, 2))

    first = stream(7, 0)
    assert stream(7, 0) == first
    assert stream(7, 1) != first
    assert stream(8, 0) != first


@pytest.mark.filterwarnings("ignore:This DataLoader will create")
@pytest.mark.parametrize("workers", [0, 2, 3])
def test_resume_skips_exactly_the_consumed_batches(data_dir: Path, workers: int) -> None:
    ds = ShardDataset(data_dir, "train", 2, seed=5, num_workers=workers, shuffle_buffer=5)
    ds.set_epoch(1)
    full = _ids(_run(ds, workers))
    for skip in (1, 4, 5, len(full) - 1):
        ds.set_epoch(1, skip_batches=skip)
        assert _ids(_run(ds, workers)) == full[skip:], f"skip {skip}"


def test_shuffle_buffer_is_bounded_and_a_permutation() -> None:
    rng = np.random.default_rng(0)
    sizes = [4, 4, 3, 4, 1, 4, 4]
    starts = np.cumsum([0, *sizes[:-1]])
    blocks = [s + np.arange(n) for s, n in zip(starts, sizes, strict=True)]
    block_of = np.repeat(np.arange(len(sizes)), sizes)
    cum = np.cumsum(sizes)
    for buffer_rows in (0, 3, 6, 100):
        out = shuffle_buffer_order(
            blocks, buffer_rows, np.random.default_rng(rng.integers(1 << 30))
        )
        assert sorted(out.tolist()) == list(range(cum[-1]))
        for t in range(cum[-1] - buffer_rows):
            # Output t is emitted once more than t + buffer_rows ids have entered the buffer.
            entered_by = int(np.searchsorted(cum, t + buffer_rows, side="right"))
            assert block_of[out[t]] <= entered_by
        if buffer_rows == 0:
            for b, block in enumerate(blocks):
                assert set(out[starts[b] : starts[b] + sizes[b]].tolist()) == set(block.tolist())


def test_too_few_rows_for_the_layout_is_a_clear_error(data_dir: Path) -> None:
    with pytest.raises(DataError, match="row group"):
        ShardDataset(data_dir, "val", 4, world_size=2, num_workers=1)


def test_shard_with_other_shapes_than_the_manifest_is_named(data_dir: Path, tmp_path: Path) -> None:
    other = tmp_path / "other"
    make_dataset(
        other, {"train": 4}, width=64, camera_size=(32, 64), rows_per_shard=4, row_group_size=4
    )
    data = tmp_path / "data"
    shutil.copytree(data_dir, data)
    shutil.copyfile(other / "train" / "shard-00000.parquet", data / "train" / "other.parquet")
    manifest = read_manifest(data)
    # The manifest describes the other file exactly (digests included): only the shapes differ.
    manifest["splits"]["train"]["shards"] = [
        {**read_manifest(other)["splits"]["train"]["shards"][0], "file": "train/other.parquet"}
    ]
    with pytest.raises(DataError, match=r"other\.parquet: column range_m"):
        ShardDataset(data, "train", 2, manifest=manifest)


# -- normalisation --------------------------------------------------------------------------


def _stats() -> NormStats:
    return NormStats((10.0, 0.4, -1.5), (5.0, 0.2, 2.0), (100.0, 120.0, 90.0), (50.0, 60.0, 40.0))


def test_normalize_lidar_matches_the_formula_and_masks_empty_pixels() -> None:
    rng = np.random.default_rng(0)
    phys = rng.uniform(0.5, 40, (2, 3, 8, 16)).astype(np.float32)
    phys[:, :, 2:4, 5:9] = 0.0  # empty pixels
    x, valid = normalize_lidar(torch.from_numpy(phys), _stats())
    mean, std = np.array([10.0, 0.4, -1.5]), np.array([5.0, 0.2, 2.0])
    want = (phys - mean[None, :, None, None]) / std[None, :, None, None]
    want_valid = phys[:, :1] > 0
    want = np.where(want_valid, want, 0.0)
    np.testing.assert_allclose(x.numpy(), want, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(valid.numpy(), want_valid)
    back = denormalize_lidar(x, _stats(), valid)
    np.testing.assert_allclose(back.numpy(), phys, rtol=1e-5, atol=1e-5)


def test_normalize_camera_is_channel_first_and_zero_where_unseen() -> None:
    rng = np.random.default_rng(1)
    cam = rng.integers(0, 256, (2, 4, 6, 3), dtype=np.uint8)
    seen = rng.integers(0, 2, (2, 4, 6), dtype=np.uint8)
    x = normalize_camera(torch.from_numpy(cam), torch.from_numpy(seen), _stats())
    mean, std = np.array([100.0, 120.0, 90.0]), np.array([50.0, 60.0, 40.0])
    want = (cam.astype(np.float64) - mean) / std * seen[..., None]
    np.testing.assert_allclose(x.numpy(), np.moveaxis(want, -1, 1), rtol=1e-6, atol=1e-6)
    full = normalize_camera(torch.from_numpy(cam), None, _stats())
    np.testing.assert_allclose(denormalize_camera(full, _stats()).numpy(), cam, atol=1e-4)


def test_stats_from_manifest_and_round_trip(data_dir: Path) -> None:
    manifest = read_manifest(data_dir)
    stats = NormStats.from_manifest(manifest)
    assert stats.lidar_mean[0] == pytest.approx(manifest["stats"]["range_m"]["mean"])
    assert stats.camera_std == tuple(manifest["stats"]["camera"]["std"])
    assert NormStats.from_dict(stats.to_dict()) == stats


def _open_shards(root: Path) -> set[str]:
    """Shard files this process maps or holds open (/proc/self/maps and /proc/self/fd)."""
    held = set()
    for line in Path("/proc/self/maps").read_text().splitlines():
        parts = line.split(maxsplit=5)
        if len(parts) == 6 and parts[5].startswith(str(root)):
            held.add(parts[5])
    for fd in Path("/proc/self/fd").iterdir():
        try:
            target = str(fd.readlink())
        except OSError:
            continue
        if target.startswith(str(root)):
            held.add(target)
    return held


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc (Linux)")
def test_shards_are_released_after_their_last_row_group(data_dir: Path) -> None:
    root = data_dir.resolve()
    ds = ShardDataset(root, "train", 2, seed=5, shuffle_buffer=4, drop_last=False)
    groups, batches = ds.stream_batches(0, 0)
    # Reference: after batch t the stream has read every row group up to the last one holding an
    # id of batches 0..t; a shard may stay open only while a later row group of it is still unread.
    position = {g: i for i, g in enumerate(groups)}
    read_upto = -1
    seen_open = 0
    for t, batch in enumerate(ds):
        ids = batch["sample_id"].numpy()
        read_upto = max(read_upto, max(position[int(ds._group_of_id[i])] for i in ids))
        allowed = {
            str(ds.paths[ds.row_groups[g].shard])
            for g in groups[: read_upto + 1]
            if any(
                ds.row_groups[h].shard == ds.row_groups[g].shard for h in groups[read_upto + 1 :]
            )
        }
        held = _open_shards(root)
        seen_open += bool(held)
        assert held <= allowed, f"batch {t}: {sorted(held - allowed)} still open"
    assert t == len(batches) - 1 and seen_open > 0
    assert _open_shards(root) == set()


def test_the_loader_trims_the_heap_every_trim_every_batches(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mf360 import _malloc

    calls: list[int] = []
    monkeypatch.setattr(_malloc, "trim", lambda: calls.append(1))
    monkeypatch.setattr(_malloc, "TRIM_EVERY", 3)
    batches = list(ShardDataset(data_dir, "train", 2, shuffle=False, drop_last=False))
    assert len(batches) >= 6 and len(calls) == len(batches) // 3
    calls.clear()
    monkeypatch.setattr(_malloc, "TRIM_EVERY", 0)  # off
    assert list(ShardDataset(data_dir, "train", 2, shuffle=False)) and not calls
    monkeypatch.undo()
    _malloc.trim()  # the real one runs anywhere (a no-op off glibc)
