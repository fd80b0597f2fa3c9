"""FOV-matched camera images (crop | panorama) from the real KITTI-360 calibration."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest

from mf360.cameras.crop import CropPlan
from mf360.cameras.geometry import panorama_rays
from mf360.cameras.modes import build_matcher
from mf360.cameras.panorama import PanoramaRemap
from mf360.datasets.kitti360.calibration import load_calibration
from mf360.datasets.kitti360.cameras import fisheye_rig, fov_box
from mf360.fisheye.mei import MEICamera

H, W, FOV_UP, FOV_DOWN = 32, 256, 3.0, -25.0
DEPTH_M = 10.0


@pytest.fixture(scope="module")
def calib(real_dir):
    return load_calibration(real_dir / "calibration")


@pytest.fixture(scope="module")
def ego(real_dir):
    return {k: np.load(real_dir / "samples" / f"ego_mask_image_0{k}.npy") for k in (2, 3)}


@pytest.fixture(scope="module")
def crop_plan(calib, ego):
    return CropPlan.build(fisheye_rig(calib), H, W, FOV_UP, FOV_DOWN, ego_masks=ego)


def hand_ray(row: float, col: float, height: int, width: int) -> np.ndarray:
    """Velodyne ray through panorama pixel centre (row, col), inverting DESIGN.md's formulas."""
    yaw = ((col + 0.5) / width * 2 - 1) * math.pi
    pitch = math.radians(FOV_DOWN + (1 - (row + 0.5) / height) * (FOV_UP - FOV_DOWN))
    return np.array(
        [math.cos(pitch) * math.cos(-yaw), math.cos(pitch) * math.sin(-yaw), math.sin(pitch)]
    )


def hand_project(p: np.ndarray, intr) -> tuple[float, float, float]:
    """(u, v, off-axis angle in deg) of a camera-frame point, straight from the MEI formulas."""
    n = math.sqrt(float(p @ p))
    xs, ys, zs = p / n
    x, y = xs / (zs + intr.xi), ys / (zs + intr.xi)
    r2 = x * x + y * y
    rad = 1 + intr.k1 * r2 + intr.k2 * r2 * r2
    xd = x * rad + 2 * intr.p1 * x * y + intr.p2 * (r2 + 2 * x * x)
    yd = y * rad + intr.p1 * (r2 + 2 * y * y) + 2 * intr.p2 * x * y
    return intr.gamma1 * xd + intr.u0, intr.gamma2 * yd + intr.v0, math.degrees(math.acos(zs))


def to_camera(calib, k: int, p_velo: np.ndarray) -> np.ndarray:
    # Independent of the code under test: the chain of the README, homogeneous coordinates.
    velo_to_cam = (
        np.linalg.inv(calib.cam_to_pose[k])
        @ calib.cam_to_pose[0]
        @ np.linalg.inv(calib.cam0_to_velo)
    )
    return (velo_to_cam @ np.append(p_velo, 1.0))[:3]


def coordinate_image(size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) float32 whose pixel (row j, col i) holds (i, j, 1): remap returns source coordinates."""
    rows, cols = np.mgrid[0 : size[0], 0 : size[1]].astype(np.float32)
    return np.stack([cols, rows, np.ones_like(rows)], axis=-1)


def test_panorama_rays_follow_design_formulas():
    rays = panorama_rays(H, W, FOV_UP, FOV_DOWN).reshape(-1, 3)
    yaw = -np.arctan2(rays[:, 1], rays[:, 0])
    col = np.floor(0.5 * (1 + yaw / np.pi) * W)
    pitch = np.arcsin(rays[:, 2])
    row = np.floor((1 - (pitch - np.radians(FOV_DOWN)) / np.radians(FOV_UP - FOV_DOWN)) * H)
    rows, cols = np.mgrid[0:H, 0:W]
    np.testing.assert_array_equal(row, rows.ravel())
    np.testing.assert_array_equal(col, cols.ravel())


def test_panorama_rays_land_in_their_pixel_of_spherical_projection():
    """Cross-check with the project's own LiDAR projection: one point per pixel, each in its pixel."""
    from mf360.projection.spherical import SphericalProjection

    rays = panorama_rays(H, W, FOV_UP, FOV_DOWN).reshape(-1, 3) * DEPTH_M
    points = np.concatenate([rays, np.arange(rays.shape[0])[:, None]], axis=1).astype(np.float32)
    pano = SphericalProjection(H, W, FOV_UP, FOV_DOWN).project(points)
    assert pano.valid.all()
    np.testing.assert_array_equal(pano.index.ravel(), np.arange(H * W))


def test_panorama_remap_lands_where_the_model_says(calib):
    remap = PanoramaRemap.build(fisheye_rig(calib), H, W, FOV_UP, FOV_DOWN, scale=2)
    size = (calib.fisheye[2].height, calib.fisheye[2].width)
    out, valid = remap.apply(coordinate_image(size), coordinate_image(size) + np.float32([0, 0, 1]))
    assert out.shape == (2 * H, 2 * W, 3) and out.dtype == np.float32
    rng = np.random.default_rng(0)
    checked = 0
    for row, col in zip(rng.integers(0, 2 * H, 60), rng.integers(0, 2 * W, 60), strict=True):
        p_velo = hand_ray(row, col, 2 * H, 2 * W) * DEPTH_M
        seen = {}
        for k in (2, 3):
            u, v, angle = hand_project(to_camera(calib, k, p_velo), calib.fisheye[k])
            if angle < 110 and 0 <= u < size[1] - 1 and 0 <= v < size[0] - 1:
                seen[k] = (angle, u, v)
        if not seen:
            continue
        k = min(seen, key=lambda c: seen[c][0])
        assert valid[row, col]
        assert out[row, col, 2] == pytest.approx(k - 1)  # channel 2 says which camera was sampled
        # Bilinear remap of a linear ramp is exact up to cv2's 1/32 px coordinate quantisation.
        assert abs(out[row, col, 0] - seen[k][1]) < 0.04
        assert abs(out[row, col, 1] - seen[k][2]) < 0.04
        checked += 1
    assert checked > 50
    # The left half of the panorama comes from image_02, the right half from image_03.
    assert np.all(remap.camera[:, 2 * W // 4] == 2) and np.all(remap.camera[:, 3 * 2 * W // 4] == 3)


def test_panorama_uint8_and_ego_mask(calib, ego, real_dir):
    import cv2

    image = cv2.imread(str(real_dir / "samples" / "fisheye_image_02.png"))[:, :, ::-1].copy()
    plain = build_matcher("panorama", fisheye_rig(calib), H, W, FOV_UP, FOV_DOWN)
    masked = build_matcher("panorama", fisheye_rig(calib), H, W, FOV_UP, FOV_DOWN, ego_masks=ego)
    assert isinstance(masked, PanoramaRemap)
    out, valid = masked.apply(image, image)
    assert out.shape == (H, W, 3) and out.dtype == np.uint8 and valid.dtype == np.bool_
    assert np.all(out[~valid] == 0)
    assert plain.valid.all()  # the two fish-eyes see the whole band
    assert (~masked.valid).sum() > 0 and np.all(masked.valid <= plain.valid)
    # Every pixel still valid samples a source pixel off the ego body of the camera it uses.
    for k in (2, 3):
        use = masked.camera == k
        uv = np.floor(masked.maps[k][use] + 0.5).astype(int)
        assert not ego[k][uv[:, 1], uv[:, 0]].any()
    # A camera masked out entirely: every ray is taken from the other one or dropped.
    all_masked = build_matcher(
        "panorama", fisheye_rig(calib), H, W, FOV_UP, FOV_DOWN, ego_masks={3: np.ones_like(ego[3])}
    )
    assert set(np.unique(all_masked.camera)) <= {-1, 2}
    assert np.all(all_masked.valid == (all_masked.camera == 2))


@pytest.mark.parametrize("k", [2, 3])
def test_crop_box_contains_the_fov_boundary(calib, k):
    box = fov_box(calib, k, FOV_UP, FOV_DOWN)
    intr = calib.fisheye[k]
    yaws = np.linspace(-math.pi, 0, 721) if k == 2 else np.linspace(0, math.pi, 721)
    pts = []
    for pitch_deg in (FOV_UP, FOV_DOWN):
        p = math.radians(pitch_deg)
        for yaw in yaws:
            ray = np.array(
                [math.cos(p) * math.cos(-yaw), math.cos(p) * math.sin(-yaw), math.sin(p)]
            )
            pts.append(hand_project(to_camera(calib, k, ray * DEPTH_M), intr)[:2])
    for yaw in (yaws[0], yaws[-1]):
        for pitch_deg in np.linspace(FOV_DOWN, FOV_UP, 57):
            p = math.radians(pitch_deg)
            ray = np.array(
                [math.cos(p) * math.cos(-yaw), math.cos(p) * math.sin(-yaw), math.sin(p)]
            )
            pts.append(hand_project(to_camera(calib, k, ray * DEPTH_M), intr)[:2])
    uv = np.floor(np.array(pts) + 0.5)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
    assert inside.mean() > 0.99
    u, v = uv[inside, 0], uv[inside, 1]
    assert np.all((u >= box.col0) & (u < box.col1) & (v >= box.row0) & (v < box.row1))
    # Tight: the boundary touches every side of the box (to a pixel).
    assert u.min() - box.col0 <= 1 and box.col1 - 1 - u.max() <= 1
    assert v.min() - box.row0 <= 1 and box.row1 - 1 - v.max() <= 1


@pytest.mark.parametrize("k", [2, 3])
def test_crop_columns_follow_panorama_azimuth(calib, k):
    """Within each half, fish-eye u grows with the panorama column, so crops need no flip."""
    cols = np.arange(0, W // 2) + (0 if k == 2 else W // 2)
    u = [
        hand_project(to_camera(calib, k, hand_ray(H / 2, c, H, W) * DEPTH_M), calib.fisheye[k])[0]
        for c in cols
    ]
    assert np.all(np.diff(u) > 0)


def test_crop_output_places_image_02_then_image_03(calib, crop_plan):
    size = (calib.fisheye[2].height, calib.fisheye[2].width)
    out, valid = crop_plan.apply(
        coordinate_image(size), coordinate_image(size) + np.float32([0, 0, 1])
    )
    assert out.shape == (H, W, 3) and valid.shape == (H, W)
    for half, k in enumerate((2, 3)):
        box = crop_plan.boxes[k]
        part = out[:, half * W // 2 : (half + 1) * W // 2]
        ok = valid[:, half * W // 2 : (half + 1) * W // 2]
        j = np.arange(W // 2)
        expected_u = (
            box.col0 - 0.5 + (j + 0.5) * box.shape[1] / (W // 2)
        )  # INTER_AREA: cell centres (cv2 rounds its weights: ~0.01 px)
        expected_v = box.row0 - 0.5 + (np.arange(H) + 0.5) * box.shape[0] / H
        np.testing.assert_allclose(
            part[..., 0][ok], np.broadcast_to(expected_u, (H, W // 2))[ok], atol=0.05
        )
        np.testing.assert_allclose(
            part[..., 1][ok], np.broadcast_to(expected_v[:, None], (H, W // 2))[ok], atol=0.05
        )
        np.testing.assert_allclose(part[..., 2][ok], k - 1, rtol=1e-5)


def test_crop_ego_mask_zeroes_and_invalidates(calib, ego, crop_plan):
    plain = build_matcher("crop", fisheye_rig(calib), H, W, FOV_UP, FOV_DOWN)
    assert isinstance(plain, CropPlan)
    white = np.full((calib.fisheye[2].height, calib.fisheye[2].width, 3), 255, np.uint8)
    out, valid = crop_plan.apply(white, white)
    assert out.dtype == np.uint8 and out.shape == (H, W, 3)
    assert np.all(out[valid] == 255)  # no ego (or off-circle) pixel leaks into a valid one
    assert (~valid).sum() > 0 and np.all(valid <= plain.valid)
    # The ego car is at the bottom: invalid pixels lie in the lower part of the band.
    rows = np.nonzero((~valid & plain.valid).any(axis=1))[0]
    assert rows.min() >= H // 2
    for k in (2, 3):
        box = crop_plan.boxes[k]
        ego_in_box = ego[k][box.row0 : box.row1, box.col0 : box.col1]
        assert ego_in_box.any() and not crop_plan.source_valid[k][ego_in_box].any()
    # Pixels outside the fold-back circle are not valid sources either.
    cam = MEICamera(calib.fisheye[3])
    box = crop_plan.boxes[3]
    corner = np.array([[box.col0, box.row0], [box.col1 - 1, box.row0]], dtype=np.float64)
    np.testing.assert_array_equal(
        cam.unproject(corner)[1], plain.source_valid[3][[0, 0], [0, box.shape[1] - 1]]
    )


def test_no_scan_input_and_deterministic(calib):
    for fn in (
        build_matcher,
        PanoramaRemap.build,
        CropPlan.build,
        PanoramaRemap.apply,
        CropPlan.apply,
    ):
        names = set(inspect.signature(fn).parameters)
        assert not names & {"scan", "points", "range_m", "lidar", "panorama"}, fn
    a = build_matcher("panorama", fisheye_rig(calib), H, W, FOV_UP, FOV_DOWN)
    b = build_matcher("panorama", fisheye_rig(calib), H, W, FOV_UP, FOV_DOWN)
    assert all(a.maps[k].tobytes() == b.maps[k].tobytes() for k in (2, 3))
    assert a.camera.tobytes() == b.camera.tobytes()


def test_bad_input_is_reported(calib, crop_plan):
    with pytest.raises(ValueError, match="camera mode"):
        build_matcher("fisheye", fisheye_rig(calib), H, W, FOV_UP, FOV_DOWN)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="even output width"):
        build_matcher("crop", fisheye_rig(calib), H, W + 1, FOV_UP, FOV_DOWN)
    with pytest.raises(ValueError, match="fov_up_deg"):
        build_matcher("panorama", fisheye_rig(calib), H, W, -25.0, 3.0)
    with pytest.raises(ValueError, match="scale"):
        build_matcher("panorama", fisheye_rig(calib), H, W, FOV_UP, FOV_DOWN, scale=0)
    with pytest.raises(ValueError, match="image_03"):
        crop_plan.apply(np.zeros((1400, 1400, 3), np.uint8), np.zeros((700, 700, 3), np.uint8))
    with pytest.raises(ValueError, match="ego mask of image_02"):
        build_matcher(
            "panorama",
            fisheye_rig(calib),
            H,
            W,
            FOV_UP,
            FOV_DOWN,
            ego_masks={2: np.zeros((10, 10), bool)},
        )
