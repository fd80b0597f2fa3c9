"""MEI fish-eye model against independent formulas, on the two real KITTI-360 cameras."""

from __future__ import annotations

import math
import warnings

import cv2
import numpy as np
import pytest

from mf360.cameras.model import angle_off_axis_deg
from mf360.datasets.calib_text import CalibrationError
from mf360.datasets.kitti360.calibration import load_calibration
from mf360.datasets.kitti360.fisheye_yaml import read_fisheye_yaml
from mf360.fisheye.mei import MEICamera

CAMERAS = (2, 3)


@pytest.fixture(scope="module", params=CAMERAS, ids=lambda k: f"image_0{k}")
def intr(request, real_dir):
    return read_fisheye_yaml(real_dir / "calibration" / f"image_0{request.param}.yaml")


def devkit_cam2image(points: np.ndarray, intr) -> np.ndarray:
    """The KITTI-360 devkit's CameraFisheye.cam2image, from its description (no p1, p2)."""
    norm = np.sqrt((points**2).sum(axis=1))
    x, y, z = (points / norm[:, None]).T
    x = x / (z + intr.xi)
    y = y / (z + intr.xi)
    ro2 = x * x + y * y
    factor = 1 + intr.k1 * ro2 + intr.k2 * ro2 * ro2
    return np.stack(
        [intr.gamma1 * x * factor + intr.u0, intr.gamma2 * y * factor + intr.v0], axis=1
    )


def omnidir_point(p: tuple[float, float, float], intr) -> tuple[float, float]:
    """One point through the full MEI model with OpenCV omnidir's tangential terms, in plain math."""
    n = math.sqrt(p[0] ** 2 + p[1] ** 2 + p[2] ** 2)
    xs, ys, zs = p[0] / n, p[1] / n, p[2] / n
    x, y = xs / (zs + intr.xi), ys / (zs + intr.xi)
    r2 = x * x + y * y
    rad = 1 + intr.k1 * r2 + intr.k2 * r2**2
    xd = x * rad + 2 * intr.p1 * x * y + intr.p2 * (r2 + 2 * x * x)
    yd = y * rad + intr.p1 * (r2 + 2 * y * y) + 2 * intr.p2 * x * y
    return intr.gamma1 * xd + intr.u0, intr.gamma2 * yd + intr.v0


def radial_rd(theta: np.ndarray, intr) -> np.ndarray:
    """Distorted radius on the normalised plane versus off-axis angle (NaN where z_s + xi <= 0)."""
    denom = np.cos(theta) + intr.xi
    ru = np.where(denom > 0, np.sin(theta) / np.where(denom > 0, denom, 1), np.nan)
    return ru * (1 + intr.k1 * ru**2 + intr.k2 * ru**4)


def directions(theta_deg: np.ndarray, phi_deg: np.ndarray) -> np.ndarray:
    t, p = np.radians(theta_deg), np.radians(phi_deg)
    return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], axis=-1)


def random_points(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.1, 100.0, size=(n, 1))


def test_tangential_false_matches_devkit(intr):
    points = random_points(50_000, seed=1)
    uv, valid = MEICamera(intr, tangential=False).project(points)
    expected = devkit_cam2image(points, intr)
    assert valid.mean() > 0.4  # the cameras see more than a hemisphere
    assert np.max(np.abs(uv[valid] - expected[valid])) < 1e-6
    # Defined but outside the image: still the devkit's coordinates.
    outside = ~valid & np.isfinite(uv).all(axis=1)
    assert outside.sum() > 100
    assert np.max(np.abs(uv[outside] - expected[outside])) < 1e-6


def test_full_model_matches_omnidir_formula(intr):
    points = random_points(3000, seed=2)
    uv, valid = MEICamera(intr).project(points)
    expected = np.array([omnidir_point(tuple(p), intr) for p in points])
    assert valid.sum() > 1000
    assert np.max(np.abs(uv[valid] - expected[valid])) < 1e-6
    # The tangential terms are there: they move pixels by a measurable amount.
    uv_radial, _ = MEICamera(intr, tangential=False).project(points)
    assert np.max(np.abs(uv[valid] - uv_radial[valid])) > 0.05


@pytest.mark.parametrize("tangential", [True, False])
def test_round_trip_pixels(intr, tangential):
    cam = MEICamera(intr, tangential=tangential)
    rng = np.random.default_rng(3)
    rows, cols = np.mgrid[0 : intr.height : 3, 0 : intr.width : 3]
    uv = np.stack([cols.ravel(), rows.ravel()], axis=1) + rng.uniform(
        -0.5, 0.5, size=(cols.size, 2)
    )
    rays, valid = cam.unproject(uv)
    assert valid.mean() > 0.8
    np.testing.assert_allclose(np.linalg.norm(rays[valid], axis=1), 1.0, atol=1e-12)
    uv_back, valid_back = cam.project(rays[valid] * 7.0)
    assert valid_back.all()
    assert np.max(np.abs(uv_back - uv[valid])) < 1e-6
    # Invalid in-image pixels are exactly those beyond the fold-back radius (radial model).
    if not tangential:
        rd = np.hypot((uv[:, 0] - intr.u0) / intr.gamma1, (uv[:, 1] - intr.v0) / intr.gamma2)
        theta = np.radians(np.linspace(0, cam.max_angle_deg, 200_001))
        rd_fold = np.nanmax(radial_rd(theta, intr))
        clear = np.abs(rd - rd_fold) > 1e-6
        np.testing.assert_array_equal(valid[clear], rd[clear] < rd_fold)


def test_round_trip_rays(intr):
    cam = MEICamera(intr)
    rng = np.random.default_rng(4)
    theta = np.degrees(
        np.arccos(rng.uniform(math.cos(math.radians(cam.max_angle_deg - 0.5)), 1, 20_000))
    )
    rays = directions(theta, rng.uniform(0, 360, theta.size))
    uv, valid = cam.project(rays)
    back, valid_back = cam.unproject(uv[valid])
    assert valid.sum() > 10_000 and valid_back.all()
    cos = np.clip(np.sum(back * rays[valid], axis=1), -1, 1)
    assert np.degrees(np.max(np.arccos(cos))) < 1e-5


def test_fold_back_angle(intr):
    cam = MEICamera(intr, tangential=False)
    theta_deg = np.linspace(0.0, 179.9, 1_799_001)
    rd = radial_rd(np.radians(theta_deg), intr)
    first_drop = np.argmax(~(np.diff(rd) > 0))  # first step where r_d stops increasing (or NaN)
    assert abs(cam.max_angle_deg - theta_deg[first_drop]) < 2e-4
    assert 110 < cam.max_angle_deg < 117  # the README's range for the real cameras

    # Pixel radius from project() increases monotonically up to the fold-back.
    inside = directions(np.linspace(0.01, cam.max_angle_deg - 1e-6, 20_000), np.full(20_000, 45.0))
    uv, _ = cam.project(inside)
    radius = np.hypot(uv[:, 0] - intr.u0, uv[:, 1] - intr.v0)
    assert np.all(np.diff(radius) > 0)

    # Just inside vs just past, along diagonals where the fold-back circle lies inside the image.
    phi = np.array([45.0, 135.0, 225.0, 315.0])
    uv_in, valid_in = cam.project(directions(np.full(4, cam.max_angle_deg - 1e-3), phi))
    uv_out, valid_out = cam.project(directions(np.full(4, cam.max_angle_deg + 1e-3), phi))
    assert valid_in.all() and np.isfinite(uv_in).all()
    assert not valid_out.any() and np.isnan(uv_out).all()
    # Past the fold-back the formula maps to radii already used by smaller angles.
    assert radial_rd(np.radians(cam.max_angle_deg + 2.0), intr) < radial_rd(
        np.radians(cam.max_angle_deg), intr
    )


@pytest.mark.parametrize("xi, k1, k2", [(0.9, -0.3, 0.0), (1.8, 0.05, -0.6), (0.0, 0.0, 0.0)])
def test_fold_back_from_distortion_or_pinhole(xi, k1, k2):
    """Synthetic cameras where the distortion (or the pinhole's 90 deg) sets the fold-back."""
    from mf360.cameras.intrinsics import FisheyeIntrinsics

    intr = FisheyeIntrinsics(
        "synthetic", 1400, 1400, xi, k1, k2, 0.0, 0.0, 300.0, 300.0, 700.0, 700.0
    )
    cam = MEICamera(intr)
    theta_deg = np.linspace(0.0, 179.9, 1_799_001)
    rd = radial_rd(np.radians(theta_deg), intr)
    first_drop = np.argmax(~(np.diff(rd) > 0))
    assert abs(cam.max_angle_deg - theta_deg[first_drop]) < 2e-4
    rows, cols = np.mgrid[0:1400:7, 0:1400:7]
    uv = np.stack([cols.ravel(), rows.ravel()], axis=1).astype(np.float64)
    rays, valid = cam.unproject(uv)
    assert valid.any()
    uv_back, valid_back = cam.project(rays[valid])
    assert valid_back.all() and np.max(np.abs(uv_back - uv[valid])) < 1e-6
    assert np.degrees(np.arccos(rays[valid][:, 2])).max() < cam.max_angle_deg


def test_behind_the_mirror_invalid(intr):
    cam = MEICamera(intr)
    z_limit = -1.0 / intr.xi
    beyond = np.degrees(np.arccos(z_limit - np.array([1e-6, 0.01, 0.3])))
    points = np.concatenate([directions(beyond, np.array([0.0, 90.0, 200.0])), [[0.0, 0.0, -1.0]]])
    uv, valid = cam.project(points)
    assert not valid.any() and np.isnan(uv).all()


def test_out_of_image_and_pixel_convention(intr):
    cam = MEICamera(intr)
    # Pixel (i, j) covers [i - 0.5, i + 0.5): u = -0.49 is in column 0, u = -0.51 is outside.
    uv = np.array(
        [
            [-0.49, intr.v0],
            [-0.51, intr.v0],
            [intr.width - 0.51, intr.v0],
            [intr.width - 0.49, intr.v0],
        ]
    )
    rays, valid = cam.unproject(uv)
    np.testing.assert_array_equal(valid, [True, False, True, False])
    assert np.isfinite(rays).all()  # inside the fold-back circle: rays exist even off the image
    uv_back, valid_back = cam.project(rays)
    np.testing.assert_array_equal(valid_back, valid)
    np.testing.assert_allclose(uv_back, uv, atol=1e-6)


def test_non_finite_and_origin_input():
    intr = synthetic_intrinsics()
    cam = MEICamera(intr)
    points = np.array(
        [[np.nan, 0, 1], [np.inf, 1, 1], [0, 0, 0], [0.1, -0.2, 1.0], [1e308, 1e308, 1e308]]
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        uv, valid = cam.project(points)
        rays, valid_rays = cam.unproject(np.array([[np.nan, 3.0], [np.inf, 0.0], [700.0, 700.0]]))
        angles = angle_off_axis_deg(points)
    np.testing.assert_array_equal(valid, [False, False, False, True, True])
    assert np.isnan(uv[[0, 1, 2]]).all()
    # Only the direction matters, even where |p| overflows float64.
    np.testing.assert_allclose(uv[4], cam.project(np.array([[1.0, 1.0, 1.0]]))[0][0], atol=1e-9)
    np.testing.assert_array_equal(valid_rays, [False, False, True])
    assert np.isnan(rays[:2]).all()
    assert np.isnan(angles[[0, 1, 2]]).all()
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        cam.project(np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        cam.unproject(np.zeros(2))


def synthetic_intrinsics():
    """A synthetic MEI camera (no file needed) with the real image_02's parameters rounded."""
    from mf360.cameras.intrinsics import FisheyeIntrinsics

    return FisheyeIntrinsics(
        "synthetic", 1400, 1400, 2.2, 0.017, 1.65, 4e-4, 4e-4, 1336.0, 1336.0, 717.0, 706.0
    )


def test_angle_off_axis_matches_arccos():
    points = random_points(1000, seed=5)
    expected = np.degrees(np.arccos(points[:, 2] / np.linalg.norm(points, axis=1)))
    np.testing.assert_allclose(angle_off_axis_deg(points), expected, atol=1e-9)


def test_read_fisheye_yaml_errors_name_the_file(tmp_path, real_dir):
    with pytest.raises(CalibrationError, match=r"missing\.yaml"):
        MEICamera(read_fisheye_yaml(tmp_path / "missing.yaml"))
    cam = MEICamera(read_fisheye_yaml(real_dir / "calibration" / "image_03.yaml"), tangential=False)
    assert cam.intrinsics.camera_name == "image_03" and cam.tangential is False


@pytest.mark.parametrize("k", CAMERAS)
def test_ego_mask_rays_point_below_the_camera(real_dir, k):
    """The ego car's body is below the fish-eyes: its pixels must unproject to downward rays."""
    calib = load_calibration(real_dir / "calibration")
    cam = MEICamera(calib.fisheye[k])
    mask = np.load(real_dir / "samples" / f"ego_mask_image_0{k}.npy")
    rows, cols = np.nonzero(mask[::2, ::2])
    rays, valid = cam.unproject(np.stack([cols * 2, rows * 2], axis=1).astype(np.float64))
    assert valid.sum() > 10_000
    up_velo = calib.cam_to_velo(k)[:3, :3].T[:, 2]  # Velodyne +z in camera k's frame
    elevation_deg = np.degrees(np.arcsin(rays[valid] @ up_velo))
    assert elevation_deg.max() < 0


def test_fold_back_circle_lies_outside_the_lens_image(real_dir):
    """Beyond the fold-back circle the real image_02 is dark (the lens's image circle is smaller)."""
    cam = MEICamera(read_fisheye_yaml(real_dir / "calibration" / "image_02.yaml"))
    image = cv2.imread(str(real_dir / "samples" / "fisheye_image_02.png"), cv2.IMREAD_COLOR)
    grey = image.mean(axis=2)
    inside = cam.valid_pixel_mask()
    assert 0.5 < inside.mean() < 1.0
    assert grey[~inside].mean() < 30 < 80 < grey[inside].mean()
