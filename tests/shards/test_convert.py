"""`mf360 convert` end to end on synthetic worlds: content, determinism, resume, bad input, merge."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from helpers.procs import child_pids

from mf360.cli import main
from mf360.shards.convert import ConvertConfig, ConvertError, driver, run_conversion, val_draw
from mf360.shards.manifest import read_manifest
from mf360.shards.record import column_to_numpy, read_specs
from tests.conftest import copy_world

SEQ_TRAIN = "2013_05_28_drive_0000_sync"
SEQ_TEST = "2013_05_28_drive_0008_sync"


def _convert(root: Path, out: Path, **options) -> dict:
    options.setdefault("workers", 1)
    options.setdefault("rows_per_shard", 3)
    options.setdefault("row_group_size", 2)
    options.setdefault("width", 512)
    return run_conversion(ConvertConfig(root=root, out_dir=out, **options)).manifest


def _checksums(out: Path) -> dict[str, str]:
    import hashlib

    return {
        p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(out.glob("*/shard-*.parquet"))
    }


@pytest.fixture(scope="module")
def converted(synth_world: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("converted")
    return out, _convert(synth_world, out, val_fraction=0.3)


def test_rows_match_independent_projection_and_images(
    synth_world: Path, converted: tuple[Path, dict]
) -> None:
    from mf360.cameras.modes import build_matcher
    from mf360.datasets.kitti360.calibration import load_calibration
    from mf360.datasets.kitti360.cameras import fisheye_rig
    from mf360.projection.spherical import SphericalProjection

    out, manifest = converted
    assert manifest["complete"] and manifest["skipped"] == []
    counts = {split: info["frames"] for split, info in manifest["splits"].items()}
    assert counts["test"] == 4 and counts["train"] + counts["val"] == 4
    # The val draw is the documented hash rule, frame by frame.
    expected_val = sum(val_draw(0, SEQ_TRAIN, f) < 0.3 for f in range(4))
    assert counts["val"] == expected_val

    calib = load_calibration(synth_world / "calibration")
    matcher = build_matcher("crop", fisheye_rig(calib), 64, 512, 3.0, -25.0)
    projection = SphericalProjection(width=512)
    table = pq.read_table(out / manifest["splits"]["test"]["shards"][0]["file"])
    specs = read_specs(table.schema)
    for i in range(table.num_rows):
        row = {
            name: table[name][i].as_py()
            for name in (
                "sequence",
                "frame",
                "scan_file",
                "image_02_file",
                "image_03_file",
                "timestamp_ns",
            )
        }
        assert row["sequence"] == SEQ_TEST and row["scan_file"].endswith(f"{row['frame']:010d}.bin")
        points = np.fromfile(synth_world / row["scan_file"], dtype=np.float32).reshape(-1, 4)
        pano = projection.project(points)
        np.testing.assert_array_equal(
            column_to_numpy(table["range_m"], specs["range_m"])[i], pano.range_m
        )
        np.testing.assert_array_equal(
            column_to_numpy(table["intensity"], specs["intensity"])[i], pano.intensity
        )
        images = [
            cv2.imread(str(synth_world / row[f"image_0{k}_file"]))[:, :, ::-1] for k in (2, 3)
        ]
        camera, valid = matcher.apply(*images)
        np.testing.assert_array_equal(column_to_numpy(table["camera"], specs["camera"])[i], camera)
        np.testing.assert_array_equal(
            column_to_numpy(table["camera_valid"], specs["camera_valid"])[i], valid.astype(np.uint8)
        )
        stamp_line = (
            (synth_world / "data_3d_raw" / SEQ_TEST / "velodyne_points" / "timestamps.txt")
            .read_text()
            .splitlines()[row["frame"]]
        )
        seconds = np.datetime64(stamp_line.replace(" ", "T"), "ns").astype(np.int64)
        assert row["timestamp_ns"] == seconds


def test_stats_are_over_valid_train_pixels(converted: tuple[Path, dict]) -> None:
    out, manifest = converted
    values = {c: [] for c in ("range_m", "intensity", "height_m")}
    for shard in manifest["splits"]["train"]["shards"]:
        table = pq.read_table(out / shard["file"])
        specs = read_specs(table.schema)
        rng = column_to_numpy(table["range_m"], specs["range_m"])
        for c in values:
            values[c].append(column_to_numpy(table[c], specs[c])[rng > 0])
    for c, parts in values.items():
        v = np.concatenate(parts).astype(np.float64)
        assert manifest["stats"][c]["mean"] == pytest.approx(v.mean(), rel=1e-9)
        assert manifest["stats"][c]["std"] == pytest.approx(v.std(), rel=1e-6)


def test_plain_readers(converted: tuple[Path, dict]) -> None:
    import duckdb
    import pandas as pd

    out, manifest = converted
    frame = pd.read_parquet(out / "test", columns=["sequence", "frame", "num_valid"])
    assert list(frame["frame"]) == [0, 1, 2, 3]
    rows = duckdb.sql(
        f"SELECT split, count(*) FROM '{out}/*/shard-*.parquet' GROUP BY split ORDER BY split"
    ).fetchall()
    assert dict(rows) == {s: i["frames"] for s, i in manifest["splits"].items() if i["frames"]}
    field = pq.read_schema(out / "test" / "shard-00000.parquet").field("range_m")
    assert (
        json.loads(field.metadata[b"shape"]) == [64, 512] and field.metadata[b"dtype"] == b"float32"
    )
    assert (
        pq.ParquetFile(out / "test" / "shard-00000.parquet").metadata.num_row_groups == 2
    )  # 3 rows, groups of 2


def _record_split(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int, int]]:
    """Record each (shards to do, shards converted whole by workers) the driver chose."""
    chosen: list[tuple[int, int]] = []
    original = driver._worker_shards

    def recorded(shards, workers):
        whole = original(shards, workers)
        chosen.append((len(shards), whole))
        return whole

    monkeypatch.setattr(driver, "_worker_shards", recorded)
    return chosen


def test_bytes_do_not_depend_on_workers(
    synth_world: Path, converted: tuple[Path, dict], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out, manifest = converted
    chosen = _record_split(monkeypatch)
    again = _convert(synth_world, tmp_path / "w2", val_fraction=0.3, workers=2)
    # Both ways of splitting the work: whole shards in workers, then the rest frame by frame.
    [(shards, whole)] = chosen
    assert 0 < whole < shards
    assert _checksums(tmp_path / "w2") == _checksums(out)
    assert again["stats"] == manifest["stats"]
    assert again["splits"] == manifest["splits"] and again["skipped"] == manifest["skipped"]
    assert not list((tmp_path / "w2").glob("*/.*")), "no staged or partial file is left"


def test_frame_parallel_with_fewer_shards_than_workers(
    synth_world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # One shard (the test sequence's 4 frames), 2 workers: the workers convert frames and this
    # process writes the shard; same bytes and statistics as 1 worker.
    one = _convert(synth_world, tmp_path / "w1", sequences=(SEQ_TEST,), rows_per_shard=8)
    assert len(one["splits"]["test"]["shards"]) == 1
    # A killed run's leftovers: a staged shard and its writer's temporary file.
    leftovers = [tmp_path / "w2" / "test" / n for n in (".shard-00000.parquet.staged",
                 "..shard-00000.parquet.staged.partial")]  # fmt: skip
    for path in leftovers:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"left by a killed run")
    chosen = _record_split(monkeypatch)
    two = _convert(synth_world, tmp_path / "w2", sequences=(SEQ_TEST,), rows_per_shard=8, workers=2)
    assert chosen == [(1, 0)]
    assert _checksums(tmp_path / "w2") == _checksums(tmp_path / "w1")
    assert two["stats"] == one["stats"] and two["splits"] == one["splits"]
    assert not any(p.exists() for p in leftovers)


# Worked out by hand: shard i goes whole to a worker while the frames after it are at least
# (workers - 1) x its own, and from the first that fails all go frame by frame.
@pytest.mark.parametrize(
    ("sizes", "workers", "whole"),
    [
        ([8] * 10, 2, 9),  # the last shard is shared while a worker converts the 9th
        ([8] * 10, 4, 7),  # 24 frames after the 7th; the last 3 shards are shared by 4 workers
        ([58, 6], 2, 0),  # one big shard: whole, it would leave a worker idle after 6 frames
        ([8] * 7 + [2, 6], 2, 8),  # the bench's plan: the small val shard is shared
        ([6, 2, 2, 2], 2, 3),  # 6, 4 and 2 frames after the first three; the last is shared
        ([5, 3, 1], 1, 3),  # one worker never waits for another
        ([4], 3, 0),
    ],
)
def test_whole_shards_only_while_the_other_workers_have_as_much_work(
    sizes: list[int], workers: int, whole: int
) -> None:
    from mf360.shards.convert import PlannedShard

    shards = [PlannedShard("train", i, tuple(range(n))) for i, n in enumerate(sizes)]  # type: ignore[arg-type]
    assert driver._worker_shards(shards, workers) == whole


def _recorded_shards(out: Path) -> int:
    """Shards listed with a checksum in OUT's manifest (0 while it does not exist yet)."""
    try:
        manifest = json.loads((out / "manifest.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return 0
    return sum(1 for e in manifest["splits"].values() for s in e["shards"] if s.get("sha256"))


def test_kill_and_resume_gives_identical_dataset(synth_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "mf360", "convert", str(synth_world), "--out", str(out), "--workers", "1",
           "--rows-per-shard", "1", "--row-group-size", "1", "--width", "512", "--val-fraction", "0.3"]  # fmt: skip
    # Reference with the same shard size, uninterrupted.
    ref = tmp_path / "ref"
    subprocess.run([*cmd[:6], str(ref), *cmd[7:]], check=True, capture_output=True)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    # Wait for two shards recorded in the manifest: a shard file renamed into place but killed
    # before its manifest entry is (rightly) redone, so it would not count as resumed.
    while time.time() < deadline and _recorded_shards(out) < 2:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = json.loads((out / "manifest.json").read_text())
    assert not partial["complete"]
    done_before = len(list(out.glob("*/shard-*.parquet")))
    assert 2 <= done_before < 8
    # Damage one finished shard: the checksum must catch it and the shard be redone.
    victim = sorted(out.glob("*/shard-*.parquet"))[0]
    victim.write_bytes(victim.read_bytes()[:-10] + b"0123456789")
    result = subprocess.run(cmd, capture_output=True, text=True, check=True)
    assert "resuming" in result.stderr
    assert read_manifest(out)["complete"]
    assert _checksums(out) == _checksums(ref)
    assert (
        json.loads((out / "manifest.json").read_text())["splits"]
        == json.loads((ref / "manifest.json").read_text())["splits"]
    )


def test_changed_options_refused_unless_overwrite(synth_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    _convert(synth_world, out)
    with pytest.raises(ConvertError, match=r"other options \(width: 512 -> 256\).*--overwrite"):
        _convert(synth_world, out, width=256)
    manifest = _convert(synth_world, out, width=256, overwrite=True)
    assert manifest["tensors"]["range_m"]["shape"] == [64, 256]
    # Same options again: nothing to redo, same files.
    before = _checksums(out)
    _convert(synth_world, out, width=256)
    assert _checksums(out) == before


def _damage(world: Path) -> None:
    velo = world / "data_3d_raw" / SEQ_TRAIN / "velodyne_points"
    scan = velo / "data" / "0000000000.bin"
    scan.write_bytes(scan.read_bytes()[:-6])  # truncated: not a multiple of 16 bytes
    (velo / "data" / "0000000001.bin").write_bytes(b"")  # empty scan
    png = world / "data_2d_raw" / SEQ_TRAIN / "image_02" / "data_rgb" / "0000000002.png"
    png.write_bytes(png.read_bytes()[:200])  # corrupt PNG
    (
        world / "data_2d_raw" / SEQ_TEST / "image_03" / "data_rgb" / "0000000001.png"
    ).unlink()  # one sensor only
    stamps = world / "data_3d_raw" / SEQ_TEST / "velodyne_points" / "timestamps.txt"
    stamps.write_text("\n".join(stamps.read_text().splitlines()[:3]) + "\n")  # frame 3 has no line


def test_bad_frames_are_skipped_with_reasons(synth_world: Path, tmp_path: Path) -> None:
    world = copy_world(synth_world, tmp_path / "world")
    _damage(world)
    manifest = _convert(world, tmp_path / "out")
    reasons = {(s["sequence"], s["frame"]): s["reason"] for s in manifest["skipped"]}
    assert set(reasons) == {
        (SEQ_TRAIN, 0),
        (SEQ_TRAIN, 1),
        (SEQ_TRAIN, 2),
        (SEQ_TEST, 1),
        (SEQ_TEST, 3),
    }
    assert "0000000000.bin" in reasons[SEQ_TRAIN, 0] and "multiple of 16" in reasons[SEQ_TRAIN, 0]
    assert "empty" in reasons[SEQ_TRAIN, 1]
    assert "0000000002.png" in reasons[SEQ_TRAIN, 2] and "cannot decode" in reasons[SEQ_TRAIN, 2]
    assert "missing image_03" in reasons[SEQ_TEST, 1]
    assert "timestamps.txt" in reasons[SEQ_TEST, 3]
    assert sum(i["frames"] for i in manifest["splits"].values()) == 3
    # 2 workers, whole shards in workers (1 frame each): the same skips, reasons and shards.
    two = _convert(world, tmp_path / "out2", rows_per_shard=1, workers=2)
    one = _convert(world, tmp_path / "out1", rows_per_shard=1)
    assert two["skipped"] == one["skipped"] and two["splits"] == one["splits"]
    assert {(s["sequence"], s["frame"]): s["reason"] for s in two["skipped"]} == reasons
    # CLI: a summary, exit 0 normally and 1 under --strict.
    runner = CliRunner()
    args = [
        "convert",
        str(world),
        "--out",
        str(tmp_path / "cli"),
        "--workers",
        "1",
        "--width",
        "512",
    ]
    ok = runner.invoke(main, args)
    assert ok.exit_code == 0, ok.output
    assert "5 frame(s) skipped" in ok.output
    strict = runner.invoke(main, [*args, "--strict"])
    assert strict.exit_code == 1


def test_dataset_level_errors_name_the_path(synth_world: Path, tmp_path: Path) -> None:
    world = copy_world(synth_world, tmp_path / "world")
    (world / "calibration" / "image_02.yaml").write_text("%YAML:1.0\nmodel_type: MEI\n")
    with pytest.raises(ConvertError, match=r"image_02\.yaml: missing key"):
        _convert(world, tmp_path / "o1")
    runner = CliRunner()
    result = runner.invoke(
        main, ["convert", str(tmp_path / "absent"), "--out", str(tmp_path / "o2")]
    )
    assert result.exit_code != 0 and "absent" in result.output and "not found" in result.output
    assert not (tmp_path / "o2").exists() or not any((tmp_path / "o2").iterdir())


def test_partitions_merge_into_the_full_dataset(
    synth_world: Path, converted: tuple[Path, dict], tmp_path: Path
) -> None:
    from mf360.shards.merge import merge_datasets

    out_full, full = converted
    a = tmp_path / "a"
    b = tmp_path / "b"
    _convert(synth_world, a, val_fraction=0.3, sequences=(SEQ_TRAIN,))
    _convert(synth_world, b, val_fraction=0.3, sequences=(SEQ_TEST,))
    merged = merge_datasets([b, a], tmp_path / "merged")
    assert _checksums(tmp_path / "merged") == _checksums(out_full)
    assert merged["stats"] == full["stats"]
    assert {s: i["frames"] for s, i in merged["splits"].items()} == {
        s: i["frames"] for s, i in full["splits"].items()
    }


def test_inspect_prints_summary(converted: tuple[Path, dict]) -> None:
    out, manifest = converted
    result = CliRunner().invoke(main, ["inspect", str(out)])
    assert result.exit_code == 0
    assert (
        "range_m" in result.output
        and f"{manifest['stats']['range_m']['mean']:.4f}" in result.output
    )
    assert os.fspath(out) in result.output


def test_resume_redoes_shards_whose_frames_changed(synth_world: Path, tmp_path: Path) -> None:
    world = copy_world(synth_world, tmp_path / "world")
    out = tmp_path / "out"
    _convert(world, out)
    kept = (out / "train" / "shard-00000.parquet").read_bytes()
    # A frame of the test sequence loses its right image: every later test frame moves up a slot.
    (world / "data_2d_raw" / SEQ_TEST / "image_03" / "data_rgb" / "0000000000.png").unlink()
    manifest = _convert(world, out)
    frames = pq.read_table(out / "test" / "shard-00000.parquet", columns=["frame"])["frame"]
    assert frames.to_pylist() == [1, 2, 3]
    assert not (out / "test" / "shard-00001.parquet").exists()  # its frame moved into shard 0
    assert manifest["splits"]["test"]["frames"] == 3
    assert [s["frame"] for s in manifest["skipped"]] == [0]
    assert (out / "train" / "shard-00000.parquet").read_bytes() == kept


def _real_tree(real_dir: Path, root: Path, frames: int) -> Path:
    """A KITTI-360 tree of `frames` copies (hard links) of the real 1400 x 1400 sample."""
    import shutil

    shutil.copytree(real_dir / "calibration", root / "calibration")
    velo = root / "data_3d_raw" / SEQ_TRAIN / "velodyne_points"
    (velo / "data").mkdir(parents=True)
    (velo / "timestamps.txt").write_text(
        "".join(f"2013-05-28 10:00:00.{f:09d}\n" for f in range(frames))
    )
    for f in range(frames):
        os.link(real_dir / "samples" / "velodyne_0000003000.bin", velo / "data" / f"{f:010d}.bin")
    for cam in ("image_02", "image_03"):
        (root / "data_2d_raw" / SEQ_TRAIN / cam / "data_rgb").mkdir(parents=True)
        for f in range(frames):
            os.link(
                real_dir / "samples" / "fisheye_image_02.png",
                root / "data_2d_raw" / SEQ_TRAIN / cam / "data_rgb" / f"{f:010d}.png",
            )
    return root


def test_ctrl_c_with_workers_stops_promptly_and_resumes(real_dir: Path, tmp_path: Path) -> None:
    # 20 shards: after the last interrupt 12 are left, so a fast or starved run is still converting.
    root = _real_tree(real_dir, tmp_path / "kitti360", 160)
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "mf360",
        "convert",
        str(root),
        "--out",
        str(out),
        "--workers",
        "2",
        "--rows-per-shard",
        "8",
    ]
    # Interrupt at three moments (a hang depended on where the workers were): after 1, 4 and 8 shards.
    # On a hang, faulthandler (SIGABRT) writes every thread's stack to the log for the failure.
    env = {**os.environ, "PYTHONFAULTHANDLER": "1"}
    for shards_before in (1, 4, 8):
        log = tmp_path / f"convert-{shards_before}.log"
        with open(log, "w") as err:
            # SIGINT at its default in the child: a test run started in the background by a
            # shell without job control inherits SIGINT ignored, and so would the conversion
            # (Python then installs no KeyboardInterrupt handler and the Ctrl-C is lost).
            proc = subprocess.Popen(
                cmd, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True, env=env,
                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
            )  # fmt: skip
        deadline = time.time() + 120
        while time.time() < deadline and len(list(out.glob("*/shard-*.parquet"))) < shards_before:
            time.sleep(0.05)
        os.killpg(
            proc.pid, signal.SIGINT
        )  # what Ctrl-C in a terminal sends: the whole process group
        try:
            code = proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            tree = subprocess.run(["ps", "-o", "pid,ppid,stat,args", "-g", str(proc.pid)],
                                  capture_output=True, text=True).stdout  # fmt: skip
            os.kill(proc.pid, signal.SIGABRT)
            time.sleep(2)
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail(
                f"convert --workers 2 did not stop within 20 s of Ctrl-C (after {shards_before} "
                f"shards)\n{tree}\n{log.read_text()[-8000:]}"
            )
        assert code != 0, (
            f"exit 0 after Ctrl-C at {shards_before} shards\n{log.read_text()[-4000:]}"
        )
        assert not read_manifest(out)["complete"]
    result = subprocess.run(cmd, capture_output=True, text=True, check=True)
    assert "resuming" in result.stderr
    manifest = read_manifest(out)
    assert manifest["complete"] and sum(i["frames"] for i in manifest["splits"].values()) == 160


def _pool_workers(pid: int) -> list[int]:
    """Worker processes of a `convert --workers N` process: the children of its forkserver."""
    for child in child_pids(pid):
        try:
            cmdline = (Path("/proc") / str(child) / "cmdline").read_bytes()
        except OSError:
            continue
        if b"forkserver" in cmdline:
            return child_pids(child)
    return []


def test_killed_worker_ends_the_conversion_with_a_message_and_the_rerun_resumes(
    real_dir: Path, tmp_path: Path
) -> None:
    # Enough frames that the conversion is still running when the test, slowed by a loaded
    # machine, gets to kill a worker.
    root = _real_tree(real_dir, tmp_path / "kitti360", 160)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mf360", "convert", str(root), "--out", str(out), "--workers", "2",
           "--rows-per-shard", "4"]  # fmt: skip
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not list(out.glob("*/shard-*.parquet")):
            time.sleep(0.05)
        workers = _pool_workers(proc.pid)
        assert workers, "no pool worker found"
        os.kill(workers[0], signal.SIGKILL)  # what the out-of-memory killer does
        try:
            _, stderr = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            pytest.fail("convert --workers 2 hung after one of its workers was killed")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 1
    # The status comes through the fork server; when it has not arrived in time the message
    # leaves it out, but it never names a wrong one (e.g. the SIGTERM the executor sends the rest).
    assert re.search(r"a worker process died( \(killed by signal 9\))? while converting", stderr), (
        stderr
    )
    assert "run the same command again to resume" in stderr and "Traceback" not in stderr
    assert not read_manifest(out)["complete"]
    done = len(list(out.glob("*/shard-*.parquet")))
    result = subprocess.run(cmd, capture_output=True, text=True, check=True)
    assert "resuming" in result.stderr and f"{4 * done} frames are already" in result.stderr
    manifest = read_manifest(out)
    assert manifest["complete"] and sum(i["frames"] for i in manifest["splits"].values()) == 160
