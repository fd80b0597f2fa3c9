"""ShardWriter with its background row-group thread: order, content, errors, compression level."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow.parquet as pq
import pytest
from helpers.fakeshards import make_frame

from mf360.shards.record import FrameRecord, column_to_numpy, read_specs, tensor_specs
from mf360.shards.writer import ShardWriter

H, W, CAM = 16, 64, (16, 64)


def records(n: int, seed: int = 0) -> list[FrameRecord]:
    rng = np.random.default_rng(seed)
    out = []
    for frame in range(n):
        arrays = make_frame(rng, H, W, CAM)
        out.append(
            FrameRecord(
                sequence="2013_05_28_drive_0000_sync",
                frame=frame,
                timestamp_ns=frame,
                split="train",
                num_valid=int((arrays["range_m"] > 0).sum()),
                num_points=0,
                num_dropped=0,
                scan_file=f"{frame}.bin",
                image_02_file=f"{frame}_02.png",
                image_03_file=f"{frame}_03.png",
                **arrays,
            )
        )
    return out


@pytest.mark.parametrize("level", [1, 3])
def test_rows_come_back_in_order_with_their_tensors(tmp_path, level):
    rows = records(11)
    writer = ShardWriter(
        tmp_path / "s.parquet", tensor_specs(H, W, *CAM), 4, compression_level=level
    )
    for r in rows:
        writer.add(r)
    assert writer.num_rows == 11
    info = writer.close(relative_to=tmp_path)
    assert (info.rows, info.row_groups) == (11, 3)  # 4 + 4 + 3
    table = pq.read_table(tmp_path / "s.parquet")
    meta = pq.ParquetFile(tmp_path / "s.parquet").metadata
    assert [meta.row_group(i).num_rows for i in range(meta.num_row_groups)] == [4, 4, 3]
    assert table.column("frame").to_pylist() == list(range(11))
    specs = read_specs(table.schema)
    for name in ("range_m", "camera", "camera_valid"):
        got = column_to_numpy(table.column(name), specs[name])
        np.testing.assert_array_equal(got, np.stack([getattr(r, name) for r in rows]))
    assert not list(tmp_path.glob(".*partial"))


def test_an_error_in_the_background_reaches_the_caller_and_abort_cleans_up(tmp_path):
    rows = records(6)
    rows[1] = dataclasses.replace(rows[1], range_m=rows[1].range_m[:, :10])  # wrong shape
    path = tmp_path / "bad.parquet"
    writer = ShardWriter(path, tensor_specs(H, W, *CAM), 2)
    with pytest.raises(ValueError, match=r"0000_sync:1: range_m"):
        for r in rows:  # the group of rows 0-1 fails in the writer thread
            writer.add(r)
        writer.close(relative_to=tmp_path)
    writer.abort()
    assert not path.exists() and not list(tmp_path.glob(".*partial"))


def test_abort_while_a_group_is_in_flight_leaves_nothing(tmp_path):
    path = tmp_path / "a.parquet"
    writer = ShardWriter(path, tensor_specs(H, W, *CAM), 2)
    for r in records(5):
        writer.add(r)
    writer.abort()
    assert not path.exists() and not list(tmp_path.iterdir())
