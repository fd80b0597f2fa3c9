"""Reading scans: KITTI .bin, and .pcd / .ply through open3d."""

from __future__ import annotations

import re

import numpy as np
import pytest

from mf360.datasets.scan import ScanError, read_scan


def random_points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.normal(size=(n, 3)) * 20, rng.random((n, 1))], axis=1).astype(
        np.float32
    )


def test_bin_round_trip(tmp_path):
    points = random_points(1000)
    points[3] = [np.nan, np.inf, -np.inf, 0.5]  # kept: the projection counts them
    path = tmp_path / "0000000042.bin"
    points.tofile(path)
    read = read_scan(path)
    assert read.dtype == np.float32 and read.shape == (1000, 4)
    np.testing.assert_array_equal(read, points)
    assert read_scan(str(path)).shape == (1000, 4)  # str paths too


def test_truncated_bin_names_file_and_size(tmp_path):
    path = tmp_path / "0000000007.bin"
    path.write_bytes(random_points(10).tobytes()[:-6])
    with pytest.raises(
        ScanError, match=r"0000000007\.bin: size 154 bytes is not a multiple of 16"
    ) as info:
        read_scan(path)
    assert isinstance(info.value, ValueError)


def test_empty_bin_is_an_empty_scan(tmp_path):
    path = tmp_path / "empty.bin"
    path.write_bytes(b"")
    read = read_scan(path)
    assert read.shape == (0, 4) and read.dtype == np.float32


def test_missing_file_and_unknown_suffix(tmp_path):
    with pytest.raises(ScanError, match=r"nope\.bin"):
        read_scan(tmp_path / "nope.bin")
    with pytest.raises(ScanError, match=r"scan\.xyz.*unknown scan format"):
        read_scan(tmp_path / "scan.xyz")
    with pytest.raises(ScanError, match=r"nope\.pcd: no such file"):
        read_scan(tmp_path / "nope.pcd")


def test_real_scan(real_dir):
    points = read_scan(real_dir / "samples" / "velodyne_0000003000.bin")
    assert points.shape == (111_883, 4) and points.dtype == np.float32
    assert points[:, 3].min() >= 0 and points[:, 3].max() < 1  # intensity in [0, 1)
    np.testing.assert_array_equal(
        points[0], np.fromfile(real_dir / "samples" / "velodyne_0000003000.bin", "<f4", 4)
    )


@pytest.mark.parametrize("suffix", [".pcd", ".ply"])
def test_point_cloud_with_colours(tmp_path, suffix):
    import open3d as o3d

    points = random_points(200, seed=1)
    points[5, 0] = np.nan  # open3d keeps it: the reader asks it not to remove NaN / inf points
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3].astype(np.float64)))
    colours = np.random.default_rng(2).random((200, 3))
    cloud.colors = o3d.utility.Vector3dVector(colours)
    path = tmp_path / f"scan{suffix}"
    assert o3d.io.write_point_cloud(str(path), cloud)
    read = read_scan(path)
    assert read.dtype == np.float32 and read.shape == (200, 4)
    np.testing.assert_array_equal(read[:, :3], points[:, :3])
    # Colours are stored as 8-bit; intensity is the red channel scaled back to [0, 1].
    np.testing.assert_allclose(read[:, 3], np.round(colours[:, 0] * 255) / 255, atol=1e-6)


def test_point_cloud_without_colours_and_with_intensity(tmp_path):
    import open3d as o3d

    points = random_points(50, seed=3)
    plain = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3].astype(np.float64)))
    assert o3d.io.write_point_cloud(str(tmp_path / "plain.ply"), plain)
    read = read_scan(tmp_path / "plain.ply")
    np.testing.assert_array_equal(read[:, :3], points[:, :3])
    assert not read[:, 3].any()
    tensor = o3d.t.geometry.PointCloud(o3d.core.Tensor(points[:, :3]))
    tensor.point["intensity"] = o3d.core.Tensor(points[:, 3:4])
    assert o3d.t.io.write_point_cloud(str(tmp_path / "intensity.pcd"), tensor)
    np.testing.assert_array_equal(read_scan(tmp_path / "intensity.pcd"), points)


@pytest.mark.parametrize("name", ["garbage.pcd", "garbage.ply"])
def test_unreadable_point_cloud_names_file(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(b"this is not a point cloud\n")
    with pytest.raises(ScanError, match=re.escape(name)):
        read_scan(path)


def test_check_intensity_refuses_exactly_what_the_masks_refuse() -> None:
    """The fast path (min / max of all intensities) against the masked rule, brute force."""
    from mf360.datasets.scan import INTENSITY_RANGE, ScanError, check_intensity

    low, high = INTENSITY_RANGE
    rng = np.random.default_rng(7)
    for trial in range(200):
        points = rng.uniform(low, high, (50, 4)).astype(np.float32)
        k = rng.integers(0, 4)
        rows = rng.choice(50, k, replace=False)
        points[rows, 3] = rng.choice([np.nan, np.inf, -0.5, high + 1.0, 3e38], k)
        broken = rng.choice(50, rng.integers(0, 4), replace=False)
        points[broken, rng.integers(0, 3)] = rng.choice([np.nan, np.inf], len(broken))
        finite = [all(np.isfinite(p[:3])) for p in points]
        expected = sum(f and not (low <= p[3] <= high) for f, p in zip(finite, points, strict=True))
        if expected:
            with pytest.raises(ScanError, match=f"{expected} point\\(s\\) have an intensity"):
                check_intensity(points, f"trial{trial}.bin")
        else:
            check_intensity(points, f"trial{trial}.bin")
    check_intensity(np.zeros((0, 4), np.float32), "empty.bin")
