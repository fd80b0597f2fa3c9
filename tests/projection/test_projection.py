"""Spherical projection against a brute-force reference of the conventions (docs/conventions.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mf360.datasets.scan import read_scan
from mf360.projection import Panorama, SphericalProjection, spherical
from mf360.projection.pixels import formula_pixel_ids, pixel_ids
from mf360.projection.rings import unfold_rings


@pytest.fixture(params=["numpy", "numba"])
def backend(request, monkeypatch) -> str:
    """Runs a test once with the numpy reference path and once with the numba kernels."""
    if request.param == "numba" and spherical._compiled_kernels() is None:
        pytest.skip("numba is not installed")
    monkeypatch.setattr(spherical, "BACKEND", request.param)
    assert spherical.backend_in_use() == request.param
    return request.param


def brute_force(points: np.ndarray, h: int, w: int, fov_up_deg: float, fov_down_deg: float) -> dict:
    """The conventions written out point by point in plain Python floats (float64)."""
    fov_up, fov_down = math.radians(fov_up_deg), math.radians(fov_down_deg)
    fov = fov_up - fov_down
    best: dict[tuple[int, int], tuple[float, int]] = {}
    dropped = {"fov": 0, "origin": 0, "nonfinite": 0}
    for i, (x, y, z, intensity) in enumerate(points.tolist()):
        if not all(map(math.isfinite, (x, y, z, intensity))):
            dropped["nonfinite"] += 1
            continue
        r = math.sqrt(x * x + y * y + z * z)
        with np.errstate(over="ignore"):
            range32 = float(np.float32(r))  # stored range; ties are decided on it
        if math.isinf(range32):
            dropped["nonfinite"] += 1
            continue
        if r == 0:
            dropped["origin"] += 1
            continue
        row = math.floor((1 - (math.asin(z / r) - fov_down) / fov) * h)
        if not 0 <= row < h:
            dropped["fov"] += 1
            continue
        col = (
            math.floor(0.5 * (1 + -math.atan2(y, x) / math.pi) * w) % w
        )  # col == W is yaw = pi: column 0
        if (row, col) not in best or (range32, i) < best[(row, col)]:
            best[(row, col)] = (range32, i)
    index = np.full((h, w), -1, np.int64)
    for (row, col), (_, i) in best.items():
        index[row, col] = i
    return {"index": index, **dropped}


def assert_matches(pano: Panorama, points: np.ndarray, ref: dict) -> None:
    np.testing.assert_array_equal(pano.index, ref["index"])
    valid = ref["index"] >= 0
    np.testing.assert_array_equal(pano.valid, valid)
    winners = ref["index"][valid]
    xyz = points[winners, :3].astype(np.float64)
    np.testing.assert_array_equal(
        pano.range_m[valid], np.sqrt((xyz**2).sum(axis=1)).astype(np.float32)
    )
    np.testing.assert_array_equal(pano.intensity[valid], points[winners, 3])
    np.testing.assert_array_equal(pano.height_m[valid], points[winners, 2])
    for channel in (pano.range_m, pano.intensity, pano.height_m):
        assert channel.dtype == np.float32 and not channel[~valid].any()
    assert pano.index.dtype == np.int32 and pano.valid.dtype == bool
    assert pano.num_points == points.shape[0]
    assert (pano.num_dropped_fov, pano.num_dropped_origin, pano.num_dropped_nonfinite) == (
        ref["fov"],
        ref["origin"],
        ref["nonfinite"],
    )
    assert pano.num_dropped == ref["fov"] + ref["origin"] + ref["nonfinite"]


def tricky_points(seed: int, n: int = 4000) -> np.ndarray:
    """Random points plus collisions, exact duplicates (equal ranges), axis and edge cases, NaN, inf, origin."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n, 3)) * rng.choice([0.5, 5.0, 60.0], size=(n, 1))
    points = np.concatenate([base, rng.random((n, 1))], axis=1)
    same_ray = points[: n // 4] * np.array([1.5, 1.5, 1.5, 1.0])  # same direction, farther
    duplicates = points[
        rng.integers(0, n, n // 4)
    ]  # equal range in the same pixel: lower index wins
    swapped = points[: n // 8][:, [1, 0, 2, 3]]  # equal range, mirrored azimuth
    special = np.array(
        [
            [1, 0, 0, 0.1],  # yaw 0: column W/2
            [0, 1, 0, 0.1],  # left: column W/4
            [0, -1, 0, 0.1],  # right: column 3W/4
            [-1, 0.0, 0, 0.1],  # straight back, yaw -pi: column 0
            [-1, -0.0, 0, 0.1],  # straight back, yaw +pi: also column 0
            [-2, -0.0, 0, 0.2],
            [-0.0, 1, 0, 0.1],
            [0, 0, 1, 0.1],  # straight up
            [0, 0, -1, 0.1],  # straight down
            [3, 4, 0, 0.3],  # pitch exactly 0
            [0, 0, 0, 0.5],  # origin
            [-0.0, 0, -0.0, 0.5],  # origin
            [np.nan, 1, 1, 0.1],
            [1, np.inf, 1, 0.1],
            [1, 1, -np.inf, 0.1],
            [1, 1, 1, np.nan],  # non-finite intensity
            [3e38, 3e38, 0, 0.1],  # range beyond float32
            [1e-44, 1e-44, 1e-45, 0.1],  # subnormal coordinates
        ]
    )
    points = np.concatenate([points, same_ray, duplicates, swapped, special])
    return points[rng.permutation(points.shape[0])].astype(np.float32)


@pytest.mark.parametrize(
    ("h", "w", "fov_up_deg", "fov_down_deg"),
    [
        (64, 1024, 3.0, -25.0),
        (8, 16, 3.0, -25.0),
        (5, 7, 0.0, -30.0),
        (6, 12, 30.0, 0.0),
        (3, 4, 90.0, -90.0),
    ],
)
def test_project_equals_brute_force_on_tricky_points(h, w, fov_up_deg, fov_down_deg, backend):
    points = tricky_points(seed=h * 1000 + w)
    pano = SphericalProjection(h, w, fov_up_deg, fov_down_deg).project(points)
    assert_matches(pano, points, brute_force(points, h, w, fov_up_deg, fov_down_deg))
    assert pano.row_mode == "elevation" and pano.note == ""


def test_fov_edges_and_azimuth_wrap(backend):
    # pitch == fov_up is inside (row 0); pitch == fov_down is outside (it would be row H).
    level = np.array([[5.0, 0.0, 0.0, 1.0]], np.float32)
    top = SphericalProjection(4, 8, fov_up_deg=0.0, fov_down_deg=-10.0).project(level)
    assert top.valid[0, 4] and top.valid.sum() == 1 and top.num_dropped_fov == 0
    bottom = SphericalProjection(4, 8, fov_up_deg=10.0, fov_down_deg=0.0).project(level)
    assert not bottom.valid.any() and bottom.num_dropped_fov == 1
    # Straight back is column 0 whatever the sign of y = 0 (yaw = -pi and yaw = +pi).
    back = np.array([[-5.0, 0.0, 0.0, 1.0], [-5.0, -0.0, 0.0, 2.0]], np.float32)
    pano = SphericalProjection(4, 8, fov_up_deg=1.0, fov_down_deg=-1.0).project(back)
    assert pano.valid.sum() == 1 and pano.index[2, 0] == 0  # same pixel, same range: lower index


def test_columns_look_back_left_forward_right(backend):
    w = 16
    points = np.array([[-1, 0, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0], [0, -1, 0, 0]], np.float32)
    pano = SphericalProjection(2, w, fov_up_deg=1.0, fov_down_deg=-1.0).project(points)
    cols = {int(pano.index[r, c]): c for r, c in zip(*np.nonzero(pano.valid), strict=True)}
    assert cols == {0: 0, 1: w // 4, 2: w // 2, 3: 3 * w // 4}


BORDER_CASES = [(64, 2048, 3.0, -25.0), (16, 7, 10.0, -10.0), (32, 4096, 45.0, 0.0)]


def near_border_points(h: int, w: int, up: float, down: float, n: int = 200_000) -> np.ndarray:
    """(n, 4) float32 points within 1e-9 .. 1e-5 rad of every row and column border, at ranges
    from 1e-30 to 1e30 m; intensity = a distinct value per point."""
    rng = np.random.default_rng(h * w)
    fov_up, fov_down = math.radians(up), math.radians(down)
    yaw = np.pi * (2 * rng.integers(0, w + 1, n) / w - 1)
    pitch = fov_up - rng.integers(0, h + 1, n) * (fov_up - fov_down) / h
    yaw += rng.choice([0, 1e-9, -1e-9, 1e-7, -1e-7, 1e-5], n) * rng.random(n)
    pitch += rng.choice([0, 1e-9, -1e-9, 1e-7, -1e-7, 1e-5], n) * rng.random(n)
    r = rng.choice([1e-30, 1e-3, 1.0, 50.0, 1e6, 1e30], n) * (1 + rng.random(n))
    xyz = np.stack(
        [r * np.cos(pitch) * np.cos(yaw), -r * np.cos(pitch) * np.sin(yaw), r * np.sin(pitch)], 1
    )
    return np.concatenate([xyz, np.arange(n)[:, None] / n], axis=1).astype(np.float32)


@pytest.mark.parametrize(("h", "w", "up", "down"), BORDER_CASES)
def test_lookup_table_path_equals_float64_formula_near_every_border(h, w, up, down):
    fov_up, fov_down = math.radians(up), math.radians(down)
    x, y, z, _ = near_border_points(h, w, up, down).T
    range_m = np.sqrt(
        x.astype(np.float64) ** 2 + y.astype(np.float64) ** 2 + z.astype(np.float64) ** 2
    )
    fast = pixel_ids(x, y, z, range_m.astype(np.float32), h, w, fov_up, fov_down)
    np.testing.assert_array_equal(fast, formula_pixel_ids(x, y, z, h, w, fov_up, fov_down))


def formula_winners(points: np.ndarray, h: int, w: int, up: float, down: float) -> np.ndarray:
    """(H, W) int64 winning point per pixel, -1 empty: pixels from the numpy float64 formula,
    nearest wins (float32 range), ties to the lower index, by sorting (finite points, r > 0)."""
    x, y, z = points[:, :3].T
    pix = formula_pixel_ids(x, y, z, h, w, math.radians(up), math.radians(down))
    r32 = np.sqrt((points[:, :3].astype(np.float64) ** 2).sum(axis=1)).astype(np.float32)
    idx = np.arange(points.shape[0])
    order = np.lexsort((idx, r32, pix))
    first = order[np.r_[True, np.diff(pix[order]) != 0]]
    first = first[pix[first] >= 0]
    out = np.full(h * w, -1, np.int64)
    out[pix[first]] = first
    return out.reshape(h, w)


@pytest.mark.parametrize(("h", "w", "up", "down"), BORDER_CASES)
def test_projection_near_every_border_equals_the_formula(h, w, up, down, backend):
    """The whole projection (numpy tables or numba kernels) on the near-border points."""
    points = near_border_points(h, w, up, down, n=100_000)
    pano = SphericalProjection(h, w, up, down).project(points)
    np.testing.assert_array_equal(pano.index, formula_winners(points, h, w, up, down))
    x, y, z = points[:, :3].T
    outside = formula_pixel_ids(x, y, z, h, w, math.radians(up), math.radians(down)) < 0
    assert pano.num_dropped_fov == int(outside.sum()) > 0
    np.testing.assert_array_equal(pano.intensity[pano.valid], points[pano.index[pano.valid], 3])


def test_tiny_ranges_near_every_border_equal_the_formula(backend):
    """Ranges below 2^-100 m (normal and subnormal float32): the compiled kernel's float32
    quotients lose their accuracy there and must hand such points to the float64 formula."""
    h, w, up, down = BORDER_CASES[0]
    points = near_border_points(h, w, up, down, n=20_000)
    rng = np.random.default_rng(7)
    scale = rng.choice([1e-32, 1e-36, 1e-40, 1e-43], size=(points.shape[0], 1))
    points[:, :3] = (
        points[:, :3].astype(np.float64) / np.abs(points[:, :3]).max(1, keepdims=True) * scale
    ).astype(np.float32)
    pano = SphericalProjection(h, w, up, down).project(points)
    np.testing.assert_array_equal(pano.index, formula_winners(points, h, w, up, down))
    x, y, z = points[:, :3].T
    outside = formula_pixel_ids(x, y, z, h, w, math.radians(up), math.radians(down)) < 0
    finite_r = (points[:, :3] != 0).any(axis=1)
    assert pano.num_dropped_fov == int((outside & finite_r).sum())


def test_numba_and_numpy_paths_agree_on_synthetic_hdl64_scans():
    """Synthetic HDL-64E scans of a street (the shape of real scans), several sizes and both row modes."""
    if spherical._compiled_kernels() is None:
        pytest.skip("numba is not installed")
    from mf360.synthetic.render import render_scan
    from mf360.synthetic.scene import build_scene

    scene = build_scene(seed=3, sequence=0, duration_s=2.0)
    rng = np.random.default_rng(0)
    for t_s in (0.0, 1.0):
        points = render_scan(scene, t_s, rng).points
        for h, w, rows in [(64, 1024, "elevation"), (64, 2048, "elevation"), (64, 1024, "ring")]:
            panos = {}
            for name in ("numpy", "numba"):
                spherical.BACKEND = name
                try:
                    panos[name] = SphericalProjection(h, w, rows=rows).project(points)
                finally:
                    spherical.BACKEND = "auto"
            a, b = panos["numpy"], panos["numba"]
            assert a.row_mode == b.row_mode == rows
            for field in ("range_m", "intensity", "height_m", "index", "valid"):
                np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
            assert (a.num_dropped_fov, a.num_dropped) == (b.num_dropped_fov, b.num_dropped)
            if rows == "elevation":
                np.testing.assert_array_equal(a.index, formula_winners(points, h, w, 3.0, -25.0))


def test_compiled_panorama_has_the_fields_and_layout_of_a_checked_one():
    """The kernel's panorama skips `__post_init__`: it must still carry every field, each channel
    (H, W), C-contiguous, of the dtype the checked numpy-path panorama has."""
    if spherical._compiled_kernels() is None:
        pytest.skip("numba is not installed")
    from mf360.channels import panorama_fields

    points = np.random.default_rng(5).normal(size=(500, 4)).astype(np.float32)
    panos = {}
    for name in ("numpy", "numba"):
        spherical.BACKEND = name
        try:
            panos[name] = SphericalProjection(16, 64, 10.0, -30.0).project(points)
        finally:
            spherical.BACKEND = "auto"
    a, b = vars(panos["numpy"]), vars(panos["numba"])
    assert a.keys() == b.keys() and set(panorama_fields()) <= b.keys()
    for key, value in a.items():
        if isinstance(value, np.ndarray):
            assert (b[key].shape, b[key].dtype) == ((16, 64), value.dtype), key
            assert b[key].flags.c_contiguous and b[key].flags.writeable, key
            np.testing.assert_array_equal(b[key], value)
        else:
            assert b[key] == value and type(b[key]) is type(value), key


def test_backend_falls_back_to_numpy_without_numba(monkeypatch, real_points):
    monkeypatch.setattr(spherical, "_compiled_kernels", lambda: None)
    monkeypatch.setattr(spherical, "BACKEND", "auto")
    assert spherical.backend_in_use() == "numpy"
    pano = SphericalProjection().project(real_points)
    np.testing.assert_array_equal(pano.index, formula_winners(real_points, 64, 1024, 3.0, -25.0))
    monkeypatch.setattr(spherical, "BACKEND", "numba")
    with pytest.raises(ImportError, match="numba"):
        SphericalProjection().project(real_points)
    monkeypatch.setattr(spherical, "BACKEND", "fast")
    with pytest.raises(ValueError, match="MF360_PROJECTION"):
        SphericalProjection().project(real_points)


@pytest.fixture(scope="module")
def real_points(real_dir) -> np.ndarray:
    return read_scan(real_dir / "samples" / "velodyne_0000003000.bin")


@pytest.mark.parametrize("w", [1024, 2048])
def test_project_equals_brute_force_on_real_scan(real_points, w, backend):
    pano = SphericalProjection(64, w).project(real_points)
    assert_matches(pano, real_points, brute_force(real_points, 64, w, 3.0, -25.0))
    assert pano.num_dropped_fov > 0  # the real scan reaches 5.7 deg, above the 3 deg top edge


def test_ring_rows_on_real_scan(real_points, backend):
    pano = SphericalProjection(rows="ring").project(real_points)
    assert pano.row_mode == "ring" and pano.note == ""
    assert pano.valid.any(axis=1).all()  # every ring fills a row
    assert pano.num_dropped == 0  # ring rows drop nothing for the FOV
    # Rings are stored one after the other, top laser first: row k's points all precede row k + 1's.
    first = [pano.index[r][pano.valid[r]].min() for r in range(64)]
    last = [pano.index[r][pano.valid[r]].max() for r in range(64)]
    assert all(last[r] < first[r + 1] for r in range(63))
    # Rows are ordered by elevation: mean sin(pitch) of each row's points strictly decreases.
    sin_pitch = np.where(pano.valid, pano.height_m / np.where(pano.valid, pano.range_m, 1), 0)
    mean = sin_pitch.sum(axis=1) / pano.valid.sum(axis=1)
    assert np.all(np.diff(mean) < 0)
    # Columns follow the same azimuth rule as elevation rows.
    rows, cols = np.nonzero(pano.valid)
    p = real_points[pano.index[rows, cols]].astype(np.float64)
    expected = np.floor(0.5 * (1 + -np.arctan2(p[:, 1], p[:, 0]) / np.pi) * 1024).astype(int) % 1024
    np.testing.assert_array_equal(cols, expected)


def real_rings(points: np.ndarray) -> np.ndarray:
    xyz = points[:, :3].astype(np.float64)
    yaw = -np.arctan2(xyz[:, 1], xyz[:, 0])
    ring, reason = unfold_rings(yaw, xyz[:, 2] / np.linalg.norm(xyz, axis=1), 64)
    assert reason == ""
    return ring


def test_real_rings_wrap_once_at_the_back_and_are_cut_straight_ahead(real_points):
    """Independent of the seam rule: within a laser's sweep the azimuth jumps by ~2 pi exactly once."""
    ring = real_rings(real_points)
    assert ring[-1] == 63 and np.all(np.diff(ring) >= 0)
    yaw = -np.arctan2(real_points[:, 1].astype(np.float64), real_points[:, 0])
    jumps = np.flatnonzero(np.abs(np.diff(yaw)) > np.pi) + 1
    np.testing.assert_array_equal(np.bincount(ring[jumps], minlength=64), np.ones(64))
    assert np.all(np.cos(yaw[jumps]) < -0.8)  # the wrap is at the back, far from the cut
    # KITTI cuts the scan facing forward: each ring starts at yaw <~ 0 and ends at yaw >~ 0 (the
    # sweep runs towards negative yaw), within a few milliradians for lasers that see ahead.
    starts = np.flatnonzero(np.diff(ring)) + 1
    assert np.all(yaw[starts] <= 1e-4) and np.all(yaw[starts - 1] >= -1e-4)
    assert np.median(np.abs(yaw[starts])) < 5e-3


def test_ring_rows_survive_dropped_points_and_bottom_first_storage(real_points):
    rng = np.random.default_rng(3)
    ring_pano = SphericalProjection(rows="ring").project(real_points)
    bad = real_points[rng.integers(0, real_points.shape[0], 50)].copy()
    bad[:25, 0] = np.nan
    bad[25:, :3] = 0.0
    where = np.sort(rng.integers(0, real_points.shape[0], 50))
    noisy = np.insert(real_points, where, bad, axis=0)
    pano = SphericalProjection(rows="ring").project(noisy)
    assert pano.row_mode == "ring" and (pano.num_dropped_nonfinite, pano.num_dropped_origin) == (
        25,
        25,
    )
    np.testing.assert_array_equal(pano.range_m, ring_pano.range_m)
    # The same rings stored bottom laser first: the lowest laser's returns start 0.5 rad after the
    # cut (the bonnet), so the seam must be moved back to the cut; row 0 is still the top laser.
    ring = real_rings(real_points)
    order = np.argsort(63 - ring, kind="stable")
    flipped_ring = np.empty_like(ring)
    flipped_ring[order] = 63 - real_rings(real_points[order])
    np.testing.assert_array_equal(flipped_ring, ring)
    flipped = SphericalProjection(rows="ring").project(real_points[order])
    assert flipped.row_mode == "ring"
    np.testing.assert_array_equal(flipped.range_m, ring_pano.range_m)
    np.testing.assert_array_equal(
        order[flipped.index[flipped.valid]], ring_pano.index[ring_pano.valid]
    )


def test_ring_rows_fall_back_to_elevation(real_points):
    shuffled = real_points[np.random.default_rng(0).permutation(real_points.shape[0])]
    pano = SphericalProjection(rows="ring").project(shuffled)
    assert pano.row_mode == "elevation" and "not stored ring by ring" in pano.note
    assert_matches(pano, shuffled, brute_force(shuffled, 64, 1024, 3.0, -25.0))
    top_54 = real_points[real_rings(real_points) < 54]
    pano = SphericalProjection(rows="ring").project(top_54)
    assert pano.row_mode == "elevation" and "found 54 rings, expected 64" in pano.note
    pano = SphericalProjection(height=32, rows="ring").project(real_points)
    assert pano.row_mode == "elevation" and "more than 32 rings" in pano.note


def test_unproject_round_trip(real_points):
    projection = SphericalProjection(64, 1024)
    pano = projection.project(real_points)
    back = projection.unproject(pano)
    assert back.shape == (int(pano.valid.sum()), 4) and back.dtype == np.float32
    original = real_points[pano.index[pano.valid]]
    r = pano.range_m[pano.valid].astype(np.float64)
    # The winner lies inside its pixel: at most half a pixel from the centre in yaw and in pitch.
    fov = math.radians(3.0 + 25.0)
    bound = r * (np.pi / 1024 + fov / (2 * 64)) + 1e-5 * r
    error = np.linalg.norm(back[:, :3].astype(np.float64) - original[:, :3], axis=1)
    assert np.all(error <= bound)
    assert error.max() > 0.1 * bound.max()  # a real error, not a copy of the input
    np.testing.assert_array_equal(back[:, 3], original[:, 3])
    # Pixel centres project back to their own pixels with the same range.
    again = projection.project(back)
    np.testing.assert_array_equal(again.valid, pano.valid)
    np.testing.assert_allclose(again.range_m, pano.range_m, rtol=1e-6)


def test_unproject_refuses_ring_rows_and_other_sizes(real_points):
    with pytest.raises(ValueError, match="elevation rows"):
        SphericalProjection(rows="ring").unproject(
            SphericalProjection(rows="ring").project(real_points)
        )
    with pytest.raises(ValueError, match="this projection is"):
        SphericalProjection(64, 2048).unproject(SphericalProjection(64, 1024).project(real_points))


def test_empty_and_all_dropped_scans(backend):
    for rows in ("elevation", "ring"):
        pano = SphericalProjection(8, 16, rows=rows).project(np.zeros((0, 4), np.float32))
        assert pano.valid.shape == (8, 16) and not pano.valid.any() and np.all(pano.index == -1)
        assert pano.num_points == 0 and pano.num_dropped == 0 and not pano.range_m.any()
        assert pano.row_mode == "elevation"
    assert "too few" in pano.note
    dropped = np.array(
        [
            [np.nan, 0, 0, 1],
            [1, 1, np.inf, 1],
            [0, 0, 0, 1],
            [0, 0, 0, 2],
            [1, 0, 5, 1],
            [1, 0, -5, 1],
        ],
        np.float32,
    )
    pano = SphericalProjection(8, 16).project(dropped)
    assert not pano.valid.any() and np.all(pano.index == -1) and not pano.intensity.any()
    assert (pano.num_dropped_nonfinite, pano.num_dropped_origin, pano.num_dropped_fov) == (2, 2, 2)
    assert pano.num_dropped == 6 and pano.num_points == 6
    assert SphericalProjection(8, 16).unproject(pano).shape == (0, 4)


def test_float64_input_is_projected_as_float32(backend):
    points = tricky_points(seed=5, n=500)
    a = SphericalProjection(8, 16).project(points.astype(np.float64))
    b = SphericalProjection(8, 16).project(points)
    np.testing.assert_array_equal(a.index, b.index)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"height": 0},
        {"width": -3},
        {"height": 2.5},
        {"width": True},
        {"fov_up_deg": -25.0, "fov_down_deg": -25.0},
        {"fov_up_deg": 3.0, "fov_down_deg": 10.0},
        {"fov_up_deg": 95.0},
        {"fov_down_deg": float("nan")},
        {"rows": "rings"},
    ],
)
def test_invalid_projection_settings(kwargs):
    with pytest.raises(ValueError):
        SphericalProjection(**kwargs)


def test_invalid_points():
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        SphericalProjection().project(np.zeros((5, 3), np.float32))
    with pytest.raises(ValueError, match="real numbers"):
        SphericalProjection().project(np.zeros((5, 4), complex))


def test_colorize_uses_the_colour_map_and_marks_empty_pixels():
    import matplotlib

    from mf360.viz.colormap import colorize

    values = np.linspace(0.0, 10.0, 24).reshape(4, 6).astype(np.float32)
    valid = np.ones((4, 6), bool)
    valid[0, 0] = False
    image = colorize(values, valid, vmin=0.0, vmax=10.0)
    assert image.shape == (4, 6, 3) and image.dtype == np.uint8
    assert tuple(image[0, 0]) == (40, 40, 40)
    expected = np.round(
        np.asarray(matplotlib.colormaps["viridis"](np.rint(values[2, 3] / 10 * 255) / 255)[:3])
        * 255
    )
    np.testing.assert_array_equal(image[2, 3], expected.astype(np.uint8))
    # Default limits are the 1st / 99th percentiles of the valid pixels: an outlier does not set them.
    values[3, 5] = 1e6
    auto = colorize(values, valid)
    low, high = np.percentile(values[valid], [1, 99])
    np.testing.assert_array_equal(auto, colorize(values, valid, vmin=low, vmax=high))
    assert tuple(colorize(values, np.zeros_like(valid))[1, 1]) == (40, 40, 40)


def test_cli_project_writes_npz_pngs_and_summary(real_dir, tmp_path):
    import cv2
    import matplotlib
    from click.testing import CliRunner

    from mf360.cli import main

    scan = real_dir / "samples" / "velodyne_0000003000.bin"
    result = CliRunner().invoke(
        main, ["project", str(scan), "--out", str(tmp_path / "out"), "--rows", "ring"]
    )
    assert result.exit_code == 0, result.output
    pano = SphericalProjection(rows="ring").project(read_scan(scan))
    assert (
        f"{int(pano.valid.sum()):,} of 65,536 pixels valid" in result.output
        and "rows: ring" in result.output
    )
    with np.load(tmp_path / "out" / "panorama.npz") as npz:
        assert sorted(npz.files) == ["height_m", "index", "intensity", "range_m", "valid"]
        np.testing.assert_array_equal(npz["range_m"], pano.range_m)
        np.testing.assert_array_equal(npz["index"], pano.index)
    for name in ("range_m", "intensity", "height_m"):
        image = cv2.cvtColor(cv2.imread(str(tmp_path / "out" / f"{name}.png")), cv2.COLOR_BGR2RGB)
        # The panorama pixel for pixel (viridis at the 1st / 99th percentile, empty pixels grey,
        # rows repeated 4 times), inside a figure with axes and a colour bar around it.
        values = getattr(pano, name).astype(np.float64)
        lo, hi = np.percentile(values[pano.valid], [1, 99])
        lut = np.round(matplotlib.colormaps["viridis"](np.linspace(0, 1, 256))[:, :3] * 255)
        block = lut.astype(np.uint8)[
            np.rint(np.clip((values - lo) / (hi - lo), 0, 1) * 255).astype(int)
        ]
        block[~pano.valid] = (40, 40, 40)
        block = np.repeat(block, 4, axis=0)
        score = cv2.matchTemplate(image.astype(np.float32), block.astype(np.float32), cv2.TM_SQDIFF)
        _, _, (col, row), _ = cv2.minMaxLoc(score)
        np.testing.assert_array_equal(image[row : row + 256, col : col + 1024], block)
        assert image.shape[1] > 1024 + 60 and col > 30  # room for the elevation axis and the bar
        bar = image[row : row + 256, col + 1024 :]
        assert len(np.unique(bar.reshape(-1, 3), axis=0)) > 50  # a colour bar, not a blank margin
    first = (tmp_path / "out" / "panorama.npz").read_bytes()
    CliRunner().invoke(
        main, ["project", str(scan), "--out", str(tmp_path / "out"), "--rows", "ring"]
    )
    assert (tmp_path / "out" / "panorama.npz").read_bytes() == first  # deterministic bytes


def test_cli_project_reports_bad_scans(tmp_path):
    from click.testing import CliRunner

    from mf360.cli import main

    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\0" * 20)
    result = CliRunner().invoke(main, ["project", str(bad), "--out", str(tmp_path / "out")])
    assert result.exit_code == 1 and "bad.bin" in result.output and "20 bytes" in result.output
    result = CliRunner().invoke(
        main, ["project", str(bad), "--out", str(tmp_path), "--fov-up-deg", "-30"]
    )
    assert result.exit_code == 2 and "fov_up_deg" in result.output


def test_a_point_is_dropped_for_one_reason_only(backend) -> None:
    # The origin with a NaN intensity is non-finite, not also "at the origin".
    points = np.array(
        [[0, 0, 0, np.nan], [1, 0, 0, 1], [np.nan, 0, 0, 1], [0, 0, 0, 0.5]], np.float32
    )
    pano = SphericalProjection().project(points)
    assert (pano.num_dropped_nonfinite, pano.num_dropped_origin) == (2, 1)
    assert pano.num_dropped == 3 and int(pano.valid.sum()) == 1


def test_compiled_ring_sweep_equals_numpy(real_points):
    """`unfold_rings` with the numba loops (sweep, steps, seam) gives the numpy path's rings,
    reasons and refusals: also stored bottom laser first (the seam moves back past the bonnet)
    and shuffled (refused: steps go backwards)."""
    kernels = spherical._compiled_kernels()
    if kernels is None:
        pytest.skip("numba is not installed")
    from mf360.synthetic.render import render_scan
    from mf360.synthetic.scene import build_scene

    bottom_first = real_points[np.argsort(63 - real_rings(real_points), kind="stable")]
    shuffled = real_points[np.random.default_rng(0).permutation(real_points.shape[0])]
    scans = [real_points, real_points[::-1], real_points[5000:60000], bottom_first, shuffled]
    scans.append(
        render_scan(
            build_scene(seed=1, sequence=0, duration_s=1.0), 0.0, np.random.default_rng(1)
        ).points
    )
    for points in scans:
        xyz = points[:, :3].astype(np.float64)
        yaw = -np.arctan2(xyz[:, 1], xyz[:, 0])
        sin_pitch = xyz[:, 2] / np.linalg.norm(xyz, axis=1)
        for max_rings in (64, 30):
            a, why_a = unfold_rings(yaw, sin_pitch, max_rings)
            b, why_b = unfold_rings(yaw, sin_pitch, max_rings, kernels)
            assert why_a == why_b
            if a is None:
                assert b is None
            else:
                np.testing.assert_array_equal(a, b)
    assert unfold_rings(yaw, sin_pitch, 30, kernels)[1] == "found more than 30 rings"
    # The two added cases reach the paths they are there for: a refusal, a seam that moves.
    from mf360.projection import rings

    def angles(points):
        xyz = points[:, :3].astype(np.float64)
        return -np.arctan2(xyz[:, 1], xyz[:, 0]), xyz[:, 2] / np.linalg.norm(xyz, axis=1)

    why = unfold_rings(*angles(shuffled), 64, kernels)[1]
    assert why.startswith("scan is not stored ring by ring")
    yaw, sin_pitch = angles(bottom_first)
    step = np.empty(yaw.size - 1)
    kernels.wrapped_steps(yaw, step)
    ring, past_seam = np.empty(yaw.size, np.intp), np.empty(yaw.size)
    assert (
        kernels.sweep_rings(yaw, step, 1.0 if step.sum() >= 0 else -1.0, 64, ring, past_seam) == 64
    )
    move = rings._refine_seam(ring, past_seam, sin_pitch, kernels)
    assert move.any()
    np.testing.assert_array_equal(move, rings._refine_seam(ring, past_seam, sin_pitch))
