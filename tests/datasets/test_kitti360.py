"""KITTI-360 calibration parsing and frame pairing, against the real files and hand-built trees."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mf360.datasets.base import SourceError
from mf360.datasets.calib_text import CalibrationError
from mf360.datasets.kitti360.calibration import (
    load_calibration,
    read_cam_to_pose,
    read_perspective,
    read_single_transform,
)
from mf360.datasets.kitti360.fisheye_yaml import format_fisheye_yaml, read_fisheye_yaml
from mf360.datasets.kitti360.layout import (
    format_timestamp_ns,
    open_root,
    parse_timestamp_ns,
    read_timestamps,
)


def _numbers_after_colon(path: Path, key: str) -> np.ndarray:
    """Independent reader: split the line that starts with `key:` on whitespace."""
    for line in path.read_text().splitlines():
        if line.startswith(key + ":"):
            return np.array(line.split(":", 1)[1].split(), dtype=float)
    raise AssertionError(f"{key} not in {path}")


def test_cam_to_pose_matches_file_text(real_dir: Path) -> None:
    path = real_dir / "calibration" / "calib_cam_to_pose.txt"
    poses = read_cam_to_pose(path)
    for k in range(4):
        expected = _numbers_after_colon(path, f"image_{k:02d}").reshape(3, 4)
        np.testing.assert_array_equal(poses[k][:3, :4], expected)
        np.testing.assert_array_equal(poses[k][3], [0, 0, 0, 1])


def test_fisheye_yaml_real_values(real_dir: Path) -> None:
    intr = read_fisheye_yaml(real_dir / "calibration" / "image_02.yaml")
    text = (real_dir / "calibration" / "image_02.yaml").read_text()
    # Every numeric value must be parsed from the text exactly.
    for key in ("xi", "k1", "k2", "p1", "p2", "gamma1", "gamma2", "u0", "v0"):
        line = next(line for line in text.splitlines() if line.strip().startswith(key + ":"))
        assert getattr(intr, key) == float(line.split(":", 1)[1])
    assert (intr.width, intr.height, intr.camera_name) == (1400, 1400, "image_02")


def test_fisheye_yaml_round_trip(real_dir: Path, tmp_path: Path) -> None:
    intr = read_fisheye_yaml(real_dir / "calibration" / "image_03.yaml")
    out = tmp_path / "image_03.yaml"
    out.write_text(format_fisheye_yaml(intr))
    assert read_fisheye_yaml(out) == intr


def test_fisheye_yaml_no_space_quirk(tmp_path: Path, real_dir: Path) -> None:
    text = (
        (real_dir / "calibration" / "image_02.yaml")
        .read_text()
        .replace("xi: ", "xi:")
        .replace("k1: ", "k1:")
    )
    path = tmp_path / "image_02.yaml"
    path.write_text(text)
    assert read_fisheye_yaml(path) == read_fisheye_yaml(real_dir / "calibration" / "image_02.yaml")


def test_scaled_intrinsics(real_dir: Path) -> None:
    intr = read_fisheye_yaml(real_dir / "calibration" / "image_02.yaml")
    half = intr.scaled(700)
    assert (half.width, half.height) == (700, 700)
    assert half.gamma1 == pytest.approx(intr.gamma1 / 2) and half.v0 == pytest.approx(intr.v0 / 2)
    assert (half.xi, half.k1, half.k2, half.p1, half.p2) == (
        intr.xi,
        intr.k1,
        intr.k2,
        intr.p1,
        intr.p2,
    )


def test_velo_to_cam_chain(real_dir: Path) -> None:
    calib = load_calibration(real_dir / "calibration")
    cam_dir = real_dir / "calibration"
    pose = {
        k: np.vstack(
            [
                _numbers_after_colon(cam_dir / "calib_cam_to_pose.txt", f"image_{k:02d}").reshape(
                    3, 4
                ),
                [0, 0, 0, 1],
            ]
        )
        for k in range(4)
    }
    velo = np.vstack([np.loadtxt(cam_dir / "calib_cam_to_velo.txt").reshape(3, 4), [0, 0, 0, 1]])
    for k in range(4):
        expected = np.linalg.inv(pose[k]) @ pose[0] @ np.linalg.inv(velo)
        np.testing.assert_allclose(calib.velo_to_cam(k), expected, atol=1e-12)
    # Physical sanity from the README: image_02 looks left (+y of the Velodyne), image_03 right.
    optical_axis_in_velo = {k: calib.cam_to_velo(k)[:3, 2] for k in (2, 3)}
    assert optical_axis_in_velo[2][1] > 0.95
    assert optical_axis_in_velo[3][1] < -0.95
    # Camera 0 is the forward-looking perspective camera.
    assert calib.cam_to_velo(0)[:3, 2][0] > 0.95


def test_perspective(real_dir: Path) -> None:
    values = read_perspective(real_dir / "calibration" / "perspective.txt")
    np.testing.assert_array_equal(
        values["P_rect_00"],
        _numbers_after_colon(real_dir / "calibration" / "perspective.txt", "P_rect_00"),
    )
    assert "calib_time" not in values


def test_eleven_numbers_names_file_and_line(tmp_path: Path, real_dir: Path) -> None:
    src = (real_dir / "calibration" / "calib_cam_to_pose.txt").read_text().splitlines()
    src[2] = src[2].rsplit(" ", 2)[0]  # drop the last number of image_02
    path = tmp_path / "calib_cam_to_pose.txt"
    path.write_text("\n".join(src) + "\n")
    with pytest.raises(
        CalibrationError, match=r"calib_cam_to_pose\.txt:3: expected 12 numbers, found 11"
    ):
        read_cam_to_pose(path)


def test_non_number_and_not_rotation(tmp_path: Path) -> None:
    path = tmp_path / "calib_cam_to_velo.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 x 0\n")
    with pytest.raises(CalibrationError, match=r"calib_cam_to_velo\.txt:1: 'x' is not a number"):
        read_single_transform(path)
    path.write_text("2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(CalibrationError, match="not a rotation"):
        read_single_transform(path)


def test_yaml_missing_key(tmp_path: Path, real_dir: Path) -> None:
    text = (real_dir / "calibration" / "image_02.yaml").read_text()
    path = tmp_path / "image_02.yaml"
    path.write_text("\n".join(line for line in text.splitlines() if "gamma2" not in line))
    with pytest.raises(
        CalibrationError,
        match=r"image_02\.yaml: missing key 'gamma2' in section 'projection_parameters'",
    ):
        read_fisheye_yaml(path)
    path.write_text(text.replace("u0: 7.1694323510126321e+02", "u0: abc"))
    with pytest.raises(
        CalibrationError, match=r"image_02\.yaml:\d+: 'projection_parameters.u0' is 'abc'"
    ):
        read_fisheye_yaml(path)


def test_missing_calibration_file(tmp_path: Path, real_dir: Path) -> None:
    shutil.copytree(real_dir / "calibration", tmp_path / "calibration")
    (tmp_path / "calibration" / "image_03.yaml").unlink()
    with pytest.raises(CalibrationError, match=r"missing calibration file.*image_03\.yaml"):
        load_calibration(tmp_path / "calibration")


def test_timestamps_ns_exact() -> None:
    ns = parse_timestamp_ns("2013-05-28 09:57:31.995970538")
    # Independent: seconds of that UTC date from the epoch, computed by days.
    days = (np.datetime64("2013-05-28") - np.datetime64("1970-01-01")).astype(int)
    assert ns == ((days * 86400 + 9 * 3600 + 57 * 60 + 31) * 10**9 + 995970538)
    assert format_timestamp_ns(ns) == "2013-05-28 09:57:31.995970538"


def test_timestamps_problems(tmp_path: Path) -> None:
    path = tmp_path / "timestamps.txt"
    path.write_text(
        "2013-05-28 09:57:31.995970538\nnot a time\n\n2013-05-28 09:57:32.100000000\n\n"
    )
    stamps = read_timestamps(path)
    assert (
        stamps.ns.size == 4 and stamps.get(1) == -1 and stamps.get(2) == -1 and stamps.get(9) == -1
    )
    assert stamps.get(3) == parse_timestamp_ns("2013-05-28 09:57:32.1")
    assert len(stamps.problems) == 2 and "timestamps.txt:2" in stamps.problems[0]


def _touch_tree(root: Path, seq: str, scans: list[int], img2: list[int], img3: list[int]) -> None:
    velo = root / "data_3d_raw" / seq / "velodyne_points"
    (velo / "data").mkdir(parents=True)
    for f in scans:
        (velo / "data" / f"{f:010d}.bin").write_bytes(b"")
    (velo / "timestamps.txt").write_text(
        "".join(f"2013-05-28 10:00:{i:02d}.000000000\n" for i in range(max(scans) + 1))
    )
    for cam, ids in (("image_02", img2), ("image_03", img3)):
        d = root / "data_2d_raw" / seq / cam / "data_rgb"
        d.mkdir(parents=True)
        for f in ids:
            (d / f"{f:010d}.png").write_bytes(b"")
    (root / "calibration").mkdir(exist_ok=True)


def test_pairing_by_id_not_by_position(tmp_path: Path) -> None:
    seq = "2013_05_28_drive_0003_sync"
    # Frame 2 lacks image_02, frame 5 lacks the scan: zipping sorted globs would shift every later frame.
    _touch_tree(
        tmp_path, seq, scans=[0, 1, 2, 3, 4, 6], img2=[0, 1, 3, 4, 5, 6], img3=[0, 1, 2, 3, 4, 5, 6]
    )
    (tmp_path / "data_3d_raw" / seq / "velodyne_points" / "data" / "notes.txt").write_text(
        "ignored"
    )
    pairing = open_root(tmp_path).pair_frames(seq)
    assert [f.frame for f in pairing.frames] == [0, 1, 3, 4, 6]
    for f in pairing.frames:
        assert f.scan_path.stem == f.image_02_path.stem == f.image_03_path.stem == f"{f.frame:010d}"
        assert f.timestamp_ns == parse_timestamp_ns(f"2013-05-28 10:00:{f.frame:02d}")
    reasons = {u.frame: u.reason for u in pairing.unpaired}
    assert set(reasons) == {2, 5}
    assert "missing image_02" in reasons[2] and "missing velodyne" in reasons[5]


def test_pairing_the_perspective_camera(tmp_path: Path) -> None:
    """`image_00` frames live in data_rect/; pairing with it ignores the fish-eyes."""
    seq = "2013_05_28_drive_0003_sync"
    _touch_tree(tmp_path, seq, scans=[0, 1, 2], img2=[0], img3=[0])
    d = tmp_path / "data_2d_raw" / seq / "image_00" / "data_rect"
    d.mkdir(parents=True)
    for f in (1, 2, 3):
        (d / f"{f:010d}.png").write_bytes(b"")
    pairing = open_root(tmp_path).pair_frames(seq, {"image_00": "data_rect"})
    assert [f.frame for f in pairing.frames] == [1, 2]
    for f in pairing.frames:
        assert set(f.images) == {"image_00"}
        assert f.images["image_00"] == d / f"{f.frame:010d}.png"
    reasons = {u.frame: u.reason for u in pairing.unpaired}
    assert "missing image_00" in reasons[0] and "missing velodyne" in reasons[3]
    # The default still pairs the two fish-eyes.
    assert [f.frame for f in open_root(tmp_path).pair_frames(seq).frames] == [0]


def test_open_root_errors(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="not found"):
        open_root(tmp_path / "nope")
    with pytest.raises(SourceError, match="no calibration directory"):
        open_root(tmp_path)
    (tmp_path / "calibration").mkdir()
    (tmp_path / "data_3d_raw" / "something_else").mkdir(parents=True)
    with pytest.raises(SourceError, match="no sequences found"):
        open_root(tmp_path)
    _touch_tree(tmp_path, "2013_05_28_drive_0000_sync", [0], [0], [0])
    _touch_tree(tmp_path, "2013_05_28_drive_0008_sync", [0], [0], [0])
    assert open_root(tmp_path).sequences() == [
        "2013_05_28_drive_0000_sync",
        "2013_05_28_drive_0008_sync",
    ]
