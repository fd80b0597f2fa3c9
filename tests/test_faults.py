"""Nothing corrupt gets through: verified shards and checkpoints, clear errors, no tracebacks.

The cases live in tests/helpers/faultcases.py; `python tools/fault_report.py` prints the same runs as the
tables of docs/reliability.md.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import faultcases

from mf360.shards.convert import ConvertConfig, ConvertError, run_conversion
from mf360.shards.dataset import ShardDataset
from mf360.shards.manifest import check_complete, read_manifest
from mf360.shards.merge import MergeError, merge_datasets
from mf360.shards.reader import DataError
from mf360.train.checkpoint import (
    CHECKPOINT_NAME,
    PREVIOUS_NAME,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from mf360.train.config import TrainConfig
from mf360.train.loop import NonFiniteError, train
from tests.conftest import copy_world

SEQ_TRAIN = "2013_05_28_drive_0000_sync"


@pytest.fixture(scope="module")
def env(synth_world: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("faults")
    data = faultcases.small_dataset(base / "data")
    checkpoint = faultcases.small_checkpoint(data, base / "run")
    return {"data": data, "checkpoint": checkpoint, "world": synth_world}


def test_every_byte_flip_is_caught_and_names_the_file(env: dict[str, Path], tmp_path: Path) -> None:
    counts = faultcases.flip_trial(env["data"], tmp_path, flips=40, seed=0, verify=True)
    # Digests cover every byte of a shard, so every flip is caught, none delivered silently.
    assert counts.caught == counts.flips == 40
    assert counts.silent == 0 and counts.unchanged == 0
    assert counts.messages_name_file == counts.caught


@pytest.mark.parametrize("case", faultcases.CASES, ids=[c.name for c in faultcases.CASES])
def test_bad_input_gives_one_line_error(
    case: faultcases.Case, env: dict[str, Path], tmp_path: Path
) -> None:
    outcome = faultcases.run_case(case, tmp_path, env)
    assert not outcome.traceback, outcome.message
    assert outcome.exit_code == case.exit_code, outcome.message
    assert re.search(case.expect, outcome.message), outcome.message
    assert "Traceback" not in outcome.output and "weights_only=False" not in outcome.output
    assert outcome.leftovers == []


def test_failed_merge_leaves_no_manifest(env: dict[str, Path], tmp_path: Path) -> None:
    case = next(c for c in faultcases.CASES if c.name == "merge with a missing shard")
    faultcases.run_case(case, tmp_path, env)
    assert not (tmp_path / "merged" / "manifest.json").exists()
    assert (
        not list((tmp_path / "merged").glob("*/*.parquet"))
        if (tmp_path / "merged").exists()
        else True
    )


def test_merge_recomputes_digests_and_refuses_a_stale_sha(
    synth_world: Path, tmp_path: Path
) -> None:
    part = tmp_path / "a"
    run_conversion(
        ConvertConfig(root=synth_world, out_dir=part, workers=1, width=512, rows_per_shard=2,
                      sequences=(SEQ_TRAIN,), val_fraction=0.0)
    )  # fmt: skip
    good = read_manifest(part)
    manifest = json.loads(json.dumps(good))
    # A stale entry: what the manifest says is not what the file holds.
    manifest["splits"]["train"]["shards"][1]["sha256"] = "0" * 64
    (part / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(MergeError, match=r"a/train/shard-00001\.parquet: content differs"):
        merge_datasets([part], tmp_path / "m")
    assert not (tmp_path / "m" / "manifest.json").exists()
    manifest = json.loads(json.dumps(good))
    manifest["splits"]["train"]["shards"][0]["digests"]["footer"] = "0" * 32  # a damaged digest
    (part / "manifest.json").write_text(json.dumps(manifest))
    merged = merge_datasets([part], tmp_path / "m")
    # The merged manifest describes its own files (recomputed), so the damaged digest is gone.
    want = good["splits"]["train"]["shards"][0]["digests"]
    assert merged["splits"]["train"]["shards"][0]["digests"] == want
    rows = sum(
        len(b["sample_id"])
        for b in ShardDataset(tmp_path / "m", "train", 1, shuffle=False, drop_last=False)
    )
    assert rows == good["splits"]["train"]["frames"]


def test_rerunning_convert_rewrites_only_the_damaged_shard(
    synth_world: Path, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    config = ConvertConfig(
        root=synth_world, out_dir=out, workers=1, width=512, rows_per_shard=2, row_group_size=1
    )
    run_conversion(config)
    shards = sorted(out.glob("*/shard-*.parquet"))
    original = {p: p.read_bytes() for p in shards}
    stat_before = {p: (p.stat().st_ino, p.stat().st_mtime_ns) for p in shards}
    victim = shards[0]
    raw = bytearray(victim.read_bytes())
    raw[len(raw) // 3] ^= 0x01
    victim.write_bytes(bytes(raw))
    split = victim.parent.name
    with pytest.raises(
        DataError, match=re.escape(str(victim)) + r".*re-run the same `mf360 convert"
    ):
        list(ShardDataset(out, split, 1, shuffle=False, drop_last=False))
    result = run_conversion(config)
    assert result.shards_written == 1
    assert {p: p.read_bytes() for p in shards} == original
    for p in shards[1:]:
        assert (p.stat().st_ino, p.stat().st_mtime_ns) == stat_before[p]  # untouched


def test_incomplete_is_refused_unless_allowed_with_counts(
    env: dict[str, Path], tmp_path: Path
) -> None:
    data = tmp_path / "d"
    shutil.copytree(env["data"], data)
    manifest = read_manifest(data)
    manifest.update(complete=False, planned={"shards": 5, "frames": 20})
    with pytest.raises(DataError, match="incomplete"):
        ShardDataset(data, "train", 2, manifest=manifest)
    warning = check_complete(manifest, data, allow_incomplete=True)
    assert warning is not None and "3 of 5 shard(s), 12 of 20 frame(s)" in warning
    ds = ShardDataset(data, "train", 2, manifest=manifest, allow_incomplete=True)
    assert ds.num_samples == 8


def test_conversion_that_loses_most_frames_to_one_reason_fails(
    synth_world: Path, tmp_path: Path
) -> None:
    world = copy_world(synth_world, tmp_path / "w")
    data = world / "data_3d_raw" / SEQ_TRAIN / "velodyne_points" / "data"
    scans = sorted(data.glob("*.bin"))
    for scan in scans:  # every scan of one sequence truncated: half of all frames
        scan.write_bytes(scan.read_bytes()[:-6])
    total = len(list(world.glob("data_3d_raw/*/velodyne_points/data/*.bin")))
    config = ConvertConfig(
        root=world, out_dir=tmp_path / "o", workers=1, width=512, max_skip_fraction=0.4
    )
    lost = (
        f"{len(scans)} of {total} frames ({100 * len(scans) / total:.0f} %) skipped for one reason"
    )
    with pytest.raises(ConvertError, match=re.escape(lost) + ".*not a multiple of 16"):
        run_conversion(config)
    assert read_manifest(tmp_path / "o")["complete"]  # everything was written; only the exit fails
    run_conversion(
        ConvertConfig(
            root=world, out_dir=tmp_path / "o", workers=1, width=512, max_skip_fraction=0.6
        )
    )


def test_bad_intensities_skip_the_frame_and_leave_the_statistics_alone(
    synth_world: Path, tmp_path: Path
) -> None:
    world = copy_world(synth_world, tmp_path / "w")
    clean = run_conversion(
        ConvertConfig(
            root=world, out_dir=tmp_path / "clean", workers=1, width=512, val_fraction=0.0
        )
    )
    scan = world / "data_3d_raw" / SEQ_TRAIN / "velodyne_points" / "data" / "0000000001.bin"
    points = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
    points[:146, 3] = 3e38
    points.tofile(scan)
    result = run_conversion(
        ConvertConfig(root=world, out_dir=tmp_path / "bad", workers=1, width=512, val_fraction=0.0)
    )
    skipped = result.manifest["skipped"]
    assert [(s["sequence"], s["frame"]) for s in skipped] == [(SEQ_TRAIN, 1)]
    assert "146 point(s) have an intensity outside the sensor's range 0..1" in skipped[0]["reason"]
    stats = result.manifest["stats"]["intensity"]
    # Only valid values count: the mean stays between 0 and 1 and near the clean dataset's.
    assert 0 <= stats["mean"] <= 1
    assert abs(stats["mean"] - clean.manifest["stats"]["intensity"]["mean"]) < 0.1


# -- checkpoints -------------------------------------------------------------------------------


def _config(data: Path, out: Path, **kw: object) -> TrainConfig:
    base: dict[str, object] = {
        "epochs": 1,
        "batch_size": 2,
        "device": "cpu",
        "val_split": None,
        "seed": 0,
    }
    base.update(kw)
    return TrainConfig(shards_dir=str(data), out_dir=str(out), **base)  # type: ignore[arg-type]


def test_checkpoint_keeps_the_previous_one_and_cleans_stale_temps(
    env: dict[str, Path], tmp_path: Path
) -> None:
    run = tmp_path / "run"
    run.mkdir()
    stale = run / ".checkpoint.abc123.tmp.pt"  # what a run killed inside torch.save leaves
    stale.write_bytes(b"partial")
    train(_config(env["data"], run, checkpoint_every=2, max_steps=3))  # saves at 2, then 3
    assert not stale.exists()
    assert load_checkpoint(run / CHECKPOINT_NAME)["step"] == 3
    assert load_checkpoint(run / PREVIOUS_NAME)["step"] == 2
    assert sorted(p.name for p in run.iterdir() if p.name.startswith(".")) == []


def test_non_finite_training_stops_before_overwriting(env: dict[str, Path], tmp_path: Path) -> None:
    run = tmp_path / "run"
    # A learning rate that blows the weights up: step 1 is finite, later losses are not.
    config = _config(
        env["data"], run, lr=1e30, grad_clip=None, checkpoint_every=1, max_steps=4, log_every=1
    )
    with pytest.raises(
        NonFiniteError,
        match=r"became NaN or infinite; training stopped and nothing was overwritten",
    ) as info:
        train(config)
    kept = load_checkpoint(run)
    assert f"still holds step {kept['step']}" in str(info.value)
    assert all(torch.isfinite(v).all() for v in kept["model"].values())
    assert torch.isfinite(torch.tensor(kept["epoch_loss"])).all()


def test_save_then_load_round_trips_and_any_tensor_change_is_refused(
    env: dict[str, Path], tmp_path: Path
) -> None:
    state = load_checkpoint(env["checkpoint"])
    path = save_checkpoint(tmp_path / "c.pt", state)
    assert load_checkpoint(path)["content_digest"] == state["content_digest"]
    state["model"][next(iter(state["model"]))].view(-1)[0] += 1e-3
    torch.save(state, tmp_path / "changed.pt")  # the stored digest no longer matches
    with pytest.raises(CheckpointError, match="content differs from its digest"):
        load_checkpoint(tmp_path / "changed.pt")


# -- worker death -------------------------------------------------------------------------------


def test_stale_partial_is_removed_on_failure_paths(synth_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    with faultcases._disk_full(), pytest.raises(OSError):
        run_conversion(
            ConvertConfig(root=synth_world, out_dir=out, workers=1, width=512, rows_per_shard=3)
        )
    assert faultcases.leftovers(out) == []
    assert not read_manifest(out)["complete"]
    # The rerun after "freeing space" finishes and keeps what was done.
    result = run_conversion(
        ConvertConfig(root=synth_world, out_dir=out, workers=1, width=512, rows_per_shard=3)
    )
    assert result.shards_kept >= 1 and read_manifest(out)["complete"]


def test_helpers_see_the_digest_fields_they_need(env: dict[str, Path]) -> None:
    entry = read_manifest(env["data"])["splits"]["train"]["shards"][0]
    size = os.path.getsize(env["data"] / entry["file"])
    ends = entry["digests"]["row_group_ends"]
    # The row-group ranges and the footer tile the file: every byte is covered by one digest.
    assert len(ends) == entry["row_groups"] == len(entry["digests"]["row_groups"])
    assert ends == sorted(ends) and 4 <= ends[0] and ends[-1] < size


@pytest.mark.parametrize(
    "where", ["magic", "first data byte", "footer", "footer length", "last byte"]
)
def test_flips_outside_the_pages_are_caught_too(
    env: dict[str, Path], tmp_path: Path, where: str
) -> None:
    data = tmp_path / "d"
    shutil.copytree(env["data"], data)
    entry = read_manifest(data)["splits"]["train"]["shards"][1]
    path = data / entry["file"]
    size = path.stat().st_size
    footer_start = entry["digests"]["row_group_ends"][-1]
    offset = {"magic": 0, "first data byte": 4, "footer": footer_start + 10,
              "footer length": size - 6, "last byte": size - 1}[where]  # fmt: skip
    raw = bytearray(path.read_bytes())
    raw[offset] ^= 0x01
    path.write_bytes(bytes(raw))
    with pytest.raises(DataError, match=re.escape(str(path))):
        list(ShardDataset(data, "train", 2, shuffle=False, drop_last=False))


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("gamma2", "-5.0", r"'projection_parameters\.gamma2' is -5\.0, it must be > 0"),
        ("xi", "-0.1", r"'mirror_parameters\.xi' is -0\.1, it must be >= 0"),
        ("u0", "nan", r"'projection_parameters\.u0' is not finite"),
    ],
)
def test_calibration_values_that_make_no_camera_are_refused(
    real_dir: Path, tmp_path: Path, key: str, value: str, message: str
) -> None:
    from mf360.datasets.calib_text import CalibrationError
    from mf360.datasets.kitti360.fisheye_yaml import read_fisheye_yaml

    text = (real_dir / "calibration" / "image_03.yaml").read_text()
    bad = tmp_path / "image_03.yaml"
    bad.write_text(re.sub(rf"(\b{key}: )\S+", rf"\g<1>{value}", text, count=1))
    with pytest.raises(CalibrationError, match=r"image_03\.yaml:\d+: " + message):
        read_fisheye_yaml(bad)
