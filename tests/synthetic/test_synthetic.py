"""The synthetic KITTI-360 world: layout, calibration, cross-sensor consistency, realism, determinism.

One small debug world (2 sequences x 2 frames, 350 px fish-eyes) is generated once per module and
read back with the project's own KITTI-360 readers; references are the real KITTI-360 files, the
MEI model and independent formulas written here.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from mf360.datasets.kitti360.calibration import load_calibration
from mf360.datasets.kitti360.fisheye_yaml import read_fisheye_yaml
from mf360.datasets.kitti360.layout import open_root, parse_timestamp_ns, read_timestamps
from mf360.datasets.scan import read_scan
from mf360.fisheye.mei import MEICamera
from mf360.projection.spherical import SphericalProjection
from mf360.synthetic import rig
from mf360.synthetic.camera import fisheye_view
from mf360.synthetic.world import SynthConfig, SynthError, generate_world

SIZE = 350
FRAMES = 2
SEQUENCES = ("2013_05_28_drive_0000_sync", "2013_05_28_drive_0008_sync")
CALIB_FILES = (
    "calib_cam_to_pose.txt",
    "calib_cam_to_velo.txt",
    "calib_sick_to_velo.txt",
    "perspective.txt",
    "image_02.yaml",
    "image_03.yaml",
)


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "world"
    config = SynthConfig(sequences=2, frames=FRAMES, image_size=SIZE, debug=True, workers=1)
    generate_world(root, config)
    return root


def _frames(world: Path):
    """(sequence, frame name) of every frame in the world."""
    for seq in SEQUENCES:
        for f in range(FRAMES):
            yield seq, f"{f:010d}"


def _project(world: Path, seq: str, name: str, k: int):
    """LiDAR points projected into camera k with the written calibration (independent of the generator)."""
    calib = load_calibration(world / "calibration")
    points = read_scan(
        world / "data_3d_raw" / seq / "velodyne_points" / "data" / f"{name}.bin"
    ).astype(np.float64)
    surface = np.load(world / "debug" / seq / "velodyne_points" / f"{name}.surface.npy")
    transform = calib.velo_to_cam(k)
    cam_points = points[:, :3] @ transform[:3, :3].T + transform[:3, 3]
    uv, valid = MEICamera(calib.fisheye[k]).project(cam_points)
    col = np.floor(uv[valid, 0] + 0.5).astype(int)
    row = np.floor(uv[valid, 1] + 0.5).astype(int)
    debug = world / "debug" / seq / f"image_0{k}"
    depth = np.load(debug / f"{name}.depth.npy")[row, col]
    pixel_surface = np.load(debug / f"{name}.surface.npy")[row, col]
    dist = np.linalg.norm(cam_points[valid], axis=1)
    # Unoccluded: what the pixel shows lies at the point's distance (the cameras sit 0.5 m from the
    # scanner, so each sees surfaces the other cannot).
    unoccluded = (depth > 0) & (np.abs(dist - depth) < 0.05 * depth + 0.1)
    rgb = cv2.imread(str(world / "data_2d_raw" / seq / f"image_0{k}" / "data_rgb" / f"{name}.png"))
    grey = rgb[row, col, ::-1].astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    return {
        "n_points": points.shape[0],
        "in_image": int(valid.sum()),
        "unoccluded": unoccluded,
        "point_surface": surface[valid],
        "pixel_surface": pixel_surface,
        "intensity": points[valid, 3],
        "grey": grey,
    }


# ----------------------------------------------------------------------------- layout


def test_layout_reads_back_with_every_frame_paired(world: Path) -> None:
    dataset = open_root(world)
    assert dataset.sequences() == list(SEQUENCES)
    for seq in SEQUENCES:
        pairing = dataset.pair_frames(seq)
        assert [f.frame for f in pairing.frames] == list(range(FRAMES))
        assert pairing.unpaired == () and pairing.timestamp_problems == ()
        for ref in pairing.frames:
            assert ref.timestamp_ns > 0
            image = cv2.imread(str(ref.image_02_path), cv2.IMREAD_UNCHANGED)
            assert image.shape == (SIZE, SIZE, 3) and image.dtype == np.uint8
            assert read_scan(ref.scan_path).shape[1] == 4
    marker = json.loads((world / "synthetic.json").read_text())
    assert marker["splits"] == {"train": [SEQUENCES[0]], "test": [SEQUENCES[1]]}
    assert marker["complete"] is True
    # Debug outputs stay out of the KITTI-360 folders.
    assert not list((world / "data_3d_raw").rglob("*.npy"))
    assert not list((world / "data_2d_raw").rglob("*.npy"))


def test_timestamps_are_10_hz_with_cameras_a_few_ms_after_the_scan(world: Path) -> None:
    for seq in SEQUENCES:
        lines = (
            (world / "data_3d_raw" / seq / "velodyne_points" / "timestamps.txt")
            .read_text()
            .splitlines()
        )
        assert len(lines) == FRAMES
        assert all(
            len(line) == len("2013-05-28 09:57:31.995970538") and line.startswith("2013-05-28 ")
            for line in lines
        )
        velo = read_timestamps(
            world / "data_3d_raw" / seq / "velodyne_points" / "timestamps.txt"
        ).ns
        assert np.allclose(np.diff(velo), 100e6, atol=1e6)
        for cam in ("image_02", "image_03"):
            ns = read_timestamps(world / "data_2d_raw" / seq / cam / "timestamps.txt").ns
            assert ns.shape == (FRAMES,)
            delay_ms = (ns - velo) / 1e6
            assert np.all((delay_ms > 0.5) & (delay_ms < 10))
    # Sequences start at different times of the same day.
    firsts = {
        (world / "data_3d_raw" / s / "velodyne_points" / "timestamps.txt")
        .read_text()
        .split("\n")[0]
        for s in SEQUENCES
    }
    assert len(firsts) == 2
    assert all(parse_timestamp_ns(t) > parse_timestamp_ns("2013-05-28 00:00:00") for t in firsts)


def test_poses_move_the_ego_along_the_street_at_velodyne_height(world: Path) -> None:
    calib = load_calibration(world / "calibration")
    velo_to_pose = calib.cam_to_pose[0] @ np.linalg.inv(calib.cam0_to_velo)
    for seq in SEQUENCES:
        rows = [
            line.split()
            for line in (world / "data_poses" / seq / "poses.txt").read_text().splitlines()
        ]
        assert [int(r[0]) for r in rows] == list(range(FRAMES))
        assert all(len(r) == 13 for r in rows)
        poses = [
            np.vstack([np.array(r[1:], dtype=float).reshape(3, 4), [0, 0, 0, 1]]) for r in rows
        ]
        for pose in poses:
            rot = pose[:3, :3]
            np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-8)
            assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-8)
            # GPS/IMU z points down, so world z (up) is minus the pose's z axis.
            assert rot[2, 2] == pytest.approx(-1.0, abs=1e-3)
        step = np.linalg.norm(poses[1][:3, 3] - poses[0][:3, 3])
        assert 0.3 < step < 1.5  # 3 to 15 m/s at 10 Hz
        # The Velodyne sits 1.73 m above the road: its height above the ground (world z of the road
        # is constant) is the same in every frame.
        heights = [(pose @ velo_to_pose)[2, 3] for pose in poses]
        assert np.ptp(heights) < 1e-6


# ----------------------------------------------------------------------------- calibration


def test_bundled_calibration_is_byte_identical_to_the_real_files(real_dir: Path) -> None:
    texts = rig.calibration_texts(1400)
    for name in CALIB_FILES:
        assert texts[name].encode() == (real_dir / "calibration" / name).read_bytes(), name


def test_written_calibration_parses_to_the_real_values_scaled(world: Path, real_dir: Path) -> None:
    ours = load_calibration(world / "calibration")
    real = load_calibration(real_dir / "calibration")
    for k in range(4):
        np.testing.assert_array_equal(ours.cam_to_pose[k], real.cam_to_pose[k])
    np.testing.assert_array_equal(ours.cam0_to_velo, real.cam0_to_velo)
    assert (world / "calibration" / "calib_sick_to_velo.txt").read_bytes() == (
        real_dir / "calibration" / "calib_sick_to_velo.txt"
    ).read_bytes()
    s = SIZE / 1400
    for k in (2, 3):
        a, b = ours.fisheye[k], read_fisheye_yaml(real_dir / "calibration" / f"image_0{k}.yaml")
        assert (a.width, a.height) == (SIZE, SIZE)
        for key in ("xi", "k1", "k2", "p1", "p2"):
            assert getattr(a, key) == getattr(b, key)
        for key in ("gamma1", "gamma2", "u0", "v0"):
            assert getattr(a, key) == pytest.approx(getattr(b, key) * s, rel=1e-15)
        text = (world / "calibration" / f"image_0{k}.yaml").read_text()
        assert text.startswith("%YAML:1.0\nmodel_type: MEI\n")


# ----------------------------------------------------------------------------- cross-sensor


def test_lidar_points_land_on_the_same_surface_in_both_fisheyes(world: Path) -> None:
    for seq, name in _frames(world):
        for k in (2, 3):
            p = _project(world, seq, name, k)
            unocc = p["unoccluded"]
            # Non-vacuous: the cameras see most of what the scanner sees on their side.
            assert p["in_image"] > 0.3 * p["n_points"]
            assert unocc.sum() > 0.8 * p["in_image"]
            match = np.mean(p["pixel_surface"][unocc] == p["point_surface"][unocc])
            assert match >= 0.95, f"{seq} {name} image_0{k}: {match:.3f}"
            # The ids are informative: a point's surface and a random unoccluded pixel's rarely agree.
            shuffled = np.random.default_rng(0).permutation(p["pixel_surface"][unocc])
            assert np.mean(shuffled == p["point_surface"][unocc]) < 0.5


def _corr_tool():
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
    import camera_lidar_corr

    return camera_lidar_corr


def test_spearman_is_the_rank_correlation_with_average_ranks() -> None:
    corr = _corr_tool()
    # Ranks with ties (textbook): 10, 20, 20, 30 -> 1, 2.5, 2.5, 4.
    np.testing.assert_array_equal(corr.ranks(np.array([20, 10, 30, 20])), [2.5, 1, 4, 2.5])
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert corr.spearman(x, x**3) == pytest.approx(1.0)
    assert corr.spearman(x, -np.exp(x)) == pytest.approx(-1.0)
    # 1 - 6 sum d^2 / (n (n^2 - 1)) without ties: d = (0, 2, -1, -1, 0) -> 1 - 36 / 120 = 0.7.
    assert corr.spearman(x, np.array([1.0, 4.0, 2.0, 3.0, 5.0])) == pytest.approx(0.7)


def test_camera_luminance_and_lidar_intensity_barely_correlate_as_on_real_data(
    world: Path, real_dir: Path
) -> None:
    """Camera albedo and LiDAR reflectivity are separate material properties: the rank correlation
    of luminance and intensity at projected points is in the real range (|rho| <= 0.3), where one
    albedo driving both sensors gave +0.6 to +0.8. The real image_00 pair itself is checked too."""
    corr = _corr_tool()
    real = corr.real_pairs(real_dir)["image_00"]
    assert len(real.luminance) > 20_000
    assert abs(corr.spearman(real.luminance, real.intensity)) <= 0.3
    for name, frames in corr.world_pairs(world, FRAMES).items():
        pooled = corr.pooled(frames)
        assert len(pooled.luminance) > 50_000, name
        rho = corr.spearman(pooled.luminance, pooled.intensity)
        assert abs(rho) <= 0.3, (name, rho)


def test_reflectivity_is_drawn_apart_from_the_albedo() -> None:
    """Over many scenes' materials the two properties are independent (|rho| small); the camera's
    colours still differ between objects; retro-reflectors stay bright for both sensors."""
    from mf360.synthetic.scene import build_scene
    from mf360.synthetic.texture import RETRO_REFLECTIVITY

    corr = _corr_tool()
    albedo, refl, cars = [], [], []
    for seq in range(6):
        scene = build_scene(0, seq, 4.0)
        m = scene.materials
        albedo.append(m.albedo)
        refl.append(m.reflectivity)
        cars.append(m.rgb[m.albedo > 0.5])
    albedo_all, refl_all = np.concatenate(albedo), np.concatenate(refl)
    assert len(albedo_all) > 300
    assert abs(corr.spearman(albedo_all, refl_all)) < 0.2
    assert np.all((refl_all >= 0) & (refl_all <= 1))
    assert (
        np.ptp(albedo_all) > 0.6
        and np.unique(np.round(np.concatenate(cars), 2), axis=0).shape[0] > 5
    )
    retro = refl_all >= RETRO_REFLECTIVITY[0]
    assert retro.any() and np.all(albedo_all[retro] > 0.7)


def test_the_atmosphere_is_a_clear_days() -> None:
    """No range cue stronger than a clear day: a black and a white surface keep about 99 % of
    their contrast at the LiDAR's 80 m and more than 2 % (the visibility threshold) at 20 km."""
    from mf360.synthetic.render import aerial_perspective

    surfaces = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])

    def contrast(distance_m: float) -> float:
        seen = aerial_perspective(surfaces, np.full(2, distance_m))
        return float(np.mean(seen[1] - seen[0]))

    assert contrast(0.0) == pytest.approx(1.0)
    assert contrast(80.0) > 0.985
    assert contrast(20_000.0) > 0.02


def test_scan_has_no_points_on_sky_or_ego_and_covers_many_object_kinds(world: Path) -> None:
    kinds = json.loads((world / "debug" / SEQUENCES[0] / "surfaces.json").read_text())
    seen: set[str] = set()
    for seq, name in _frames(world):
        surface = np.load(world / "debug" / seq / "velodyne_points" / f"{name}.surface.npy")
        assert surface.min() >= 2  # 0 sky, 1 ego body: never returns
        if seq == SEQUENCES[0]:
            seen |= {kinds[str(i)] for i in np.unique(surface)}
    assert {"ground", "sidewalk", "building"} <= seen
    assert len(seen & {"car", "tree", "pole", "sign", "pedestrian", "hedge"}) >= 2


@pytest.fixture(scope="module")
def street():
    """Scene of seed 0, sequence 0 and one scan at t = 1 s with its per-point surface ids."""
    from mf360.synthetic.render import render_scan
    from mf360.synthetic.scene import build_scene

    scene = build_scene(0, 0, 4.0)
    scan = render_scan(scene, 1.0, np.random.default_rng(5))
    return scene, scan


def test_new_street_furniture_and_cyclists_are_labelled_and_placed(street) -> None:
    scene, _ = street
    kinds = scene.surface_kinds
    ids = {k: [i for i, kind in enumerate(kinds) if kind == k] for k in set(kinds)}
    for kind in ("bollard", "pole", "cyclist", "tree", "car", "pedestrian"):
        assert len(ids.get(kind, [])) >= 3, kind
    # Bollards: below 1.2 m, under 0.25 m across (one or two 8 x 8 patches at 64 x 512 from a
    # few metres), standing on the sidewalk next to the kerb.
    markings = scene.markings
    for sid in ids["bollard"]:
        v = scene.object_triangles(sid, 0.0).reshape(-1, 3)
        assert v[:, 2].max() < 1.35 and np.ptp(v[:, 0]) < 0.25 and np.ptp(v[:, 1]) < 0.25
        assert 0.0 < np.abs(v[:, 1]).min() - markings.road_half_width_m < 0.5
    # Cyclists move along x at 3-6.5 m/s, outside the road (no collision with the ego's lane).
    for sid in ids["cyclist"]:
        vel = scene.mover_velocity[scene.movers.surface == sid]
        assert np.allclose(vel, vel[0]) and 3.0 <= abs(vel[0, 0]) <= 6.5 and vel[0, 1] == 0
        v = scene.object_triangles(sid, 0.0).reshape(-1, 3)
        assert np.abs(v[:, 1]).min() > markings.road_half_width_m
        assert 1.6 < np.ptp(v[:, 2]) < 2.0


def test_points_on_thin_objects_lie_on_their_mesh(street) -> None:
    """Every scan point labelled as a pole or bollard lies on that cylinder (axis and radius from
    its own vertices), within the 1 cm range noise; the street-frame transform is the ego's."""
    scene, scan = street
    kinds = scene.surface_kinds
    street_from_velo = scene.ego.street_from_velo(1.0)
    pts = (
        scan.points[:, :3].astype(np.float64) @ street_from_velo[:3, :3].T + street_from_velo[:3, 3]
    )
    checked = 0
    for sid in np.unique(scan.surface):
        if kinds[sid] not in ("bollard", "pole"):
            continue
        tris = scene.object_triangles(int(sid), 1.0)
        v = tris.reshape(-1, 3)
        mine = pts[scan.surface == sid]
        if kinds[sid] == "pole" and np.ptp(v[:, 0]) > 0.25:
            continue  # a lamp post with an arm: not a single cylinder
        centre = 0.5 * (v[:, :2].min(axis=0) + v[:, :2].max(axis=0))
        radius = np.linalg.norm(v[:, :2] - centre, axis=1).max()
        rho = np.linalg.norm(mine[:, :2] - centre, axis=1)
        on_side = mine[:, 2] < v[:, 2].max() - 0.02
        # An 8-sided prism: the side faces lie between radius * cos(pi / 8) and radius.
        assert np.all(rho[on_side] <= radius + 0.05), (kinds[sid], rho.max(), radius)
        assert np.all(rho[on_side] >= radius * np.cos(np.pi / 8) - 0.05)
        assert np.all((mine[:, 2] >= v[:, 2].min() - 0.05) & (mine[:, 2] <= v[:, 2].max() + 0.05))
        checked += len(mine)
    assert checked >= 20  # the scan does hit several thin objects


def test_bollard_band_reads_brighter_than_its_dark_body(street) -> None:
    """The material drives intensity: the retro-reflective band of a bollard (whose height range
    comes from its material's triangles) reads much brighter than the black body."""
    scene, scan = street
    kinds = scene.surface_kinds
    mats = scene.materials
    street_from_velo = scene.ego.street_from_velo(1.0)
    pts = (
        scan.points[:, :3].astype(np.float64) @ street_from_velo[:3, :3].T + street_from_velo[:3, 3]
    )
    band, body = [], []
    for sid in np.unique(scan.surface):
        if kinds[sid] != "bollard":
            continue
        keep = scene.static.surface == sid
        tri_mat = scene.static.material[keep]
        bright = tri_mat[np.argmax(mats.reflectivity[tri_mat])]
        z = scene.static.vertices[keep][tri_mat == bright][..., 2]
        mine = scan.surface == sid
        in_band = (pts[mine, 2] > z.min() + 0.02) & (pts[mine, 2] < z.max() - 0.02)
        band.append(scan.points[mine, 3][in_band])
        body.append(scan.points[mine, 3][~in_band])
    band_i, body_i = np.concatenate(band), np.concatenate(body)
    assert len(band_i) >= 3 and len(body_i) >= 3
    assert band_i.mean() > body_i.mean() + 0.3


# ----------------------------------------------------------------------------- fish-eye images


def test_fisheye_black_past_fold_back_and_ego_body_at_the_bottom(
    world: Path, real_dir: Path
) -> None:
    calib = load_calibration(world / "calibration")
    for k in (2, 3):
        valid = MEICamera(calib.fisheye[k]).valid_pixel_mask()
        image = cv2.imread(
            str(world / "data_2d_raw" / SEQUENCES[0] / f"image_0{k}" / "data_rgb" / f"{0:010d}.png")
        )
        assert not image[~valid].any()  # black past the fold-back angle
        assert (image[valid].max(axis=1) > 0).mean() > 0.999
        surface = np.load(world / "debug" / SEQUENCES[0] / f"image_0{k}" / f"{0:010d}.surface.npy")
        assert np.all(surface[~valid] == -1) and np.all(surface[valid] >= 0)
        ego = surface == 1
        rows = np.nonzero(ego)[0]
        assert rows.mean() > 0.75 * SIZE and rows.min() > 0.5 * SIZE
        # Close to the real ego mask inside the fold-back circle.
        real = np.load(real_dir / "samples" / f"ego_mask_image_0{k}.npy")
        real = cv2.resize(
            real.astype(np.uint8), (SIZE, SIZE), interpolation=cv2.INTER_NEAREST
        ).astype(bool)
        real &= valid
        iou = (ego & real).sum() / (ego | real).sum()
        assert iou > 0.85, f"image_0{k}: IoU {iou:.3f}"
        # The sky is at the top.
        assert np.mean(surface[: SIZE // 5][valid[: SIZE // 5]] == 0) > 0.3
        np.testing.assert_array_equal(ego, fisheye_view(k, SIZE).ego_mask())


# ----------------------------------------------------------------------------- realism of the scans


def _rings(points: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) of each ring: a new ring where the azimuth in [0, 360) jumps back by > 180 deg."""
    az = np.mod(np.degrees(np.arctan2(points[:, 1], points[:, 0])), 360.0)
    starts = np.r_[0, np.flatnonzero(np.diff(az) < -180.0) + 1]
    return list(zip(starts, np.r_[starts[1:], len(points)], strict=True))


def _ring_geometry(points: np.ndarray) -> np.ndarray:
    """(R, 2): per ring, least-squares (laser height, elevation deg) of z = h + rho tan(e)."""
    out = []
    p = points.astype(np.float64)
    for s, e in _rings(points):
        rho = np.hypot(p[s:e, 0], p[s:e, 1])
        (h, slope), *_ = np.linalg.lstsq(np.c_[np.ones(e - s), rho], p[s:e, 2], rcond=None)
        out.append((h, np.degrees(np.arctan(slope))))
    return np.array(out)


def test_scans_are_stored_ring_by_ring_like_the_real_one(world: Path, real_dir: Path) -> None:
    real = read_scan(real_dir / "samples" / "velodyne_0000003000.bin")
    ours = read_scan(
        world / "data_3d_raw" / SEQUENCES[0] / "velodyne_points" / "data" / f"{0:010d}.bin"
    )
    real_rings, our_rings = _rings(real), _rings(ours)
    assert len(real_rings) == len(our_rings) == 64
    for points, rings in ((real, real_rings), (ours, our_rings)):
        az = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
        assert np.median([np.mod(az[s], 360) for s, _ in rings]) < 1.0  # rings start straight ahead
        step = np.diff(np.mod(az, 360))
        inner = np.ones(len(points) - 1, dtype=bool)
        inner[[e - 1 for _, e in rings[:-1]]] = False
        assert np.mean(step[inner] > 0) > 0.99  # counter-clockwise (towards +y) within a ring
    real_geo, our_geo = _ring_geometry(real), _ring_geometry(ours)
    # Highest ring first; same beam elevations and laser heights (noise: range noise only).
    assert np.all(np.diff(our_geo[:, 1]) < 0)
    np.testing.assert_allclose(our_geo[:, 1], real_geo[:, 1], atol=0.02)
    np.testing.assert_allclose(our_geo[:, 0], real_geo[:, 0], atol=0.005)
    # The project's ring unfolding recognises the synthetic scans as it does the real one.
    assert SphericalProjection(rows="ring").project(ours).row_mode == "ring"


def test_intensity_quantised_and_range_limited_like_the_real_data(world: Path) -> None:
    for seq, name in _frames(world):
        points = read_scan(world / "data_3d_raw" / seq / "velodyne_points" / "data" / f"{name}.bin")
        levels = points[:, 3].astype(np.float64) * 256
        np.testing.assert_array_equal(levels, np.round(levels))
        assert points[:, 3].min() >= 0 and points[:, 3].max() <= 255 / 256
        r = np.linalg.norm(points[:, :3].astype(np.float64), axis=1)
        assert (
            r.max() <= 80.25 and r.min() > 1.0
        )  # 80 m from the laser; the ego body hides the rest


def _scan_stats(points: np.ndarray) -> dict[str, np.ndarray | float]:
    p = points.astype(np.float64)
    r = np.linalg.norm(p[:, :3], axis=1)
    elevation = np.degrees(np.arcsin(p[:, 2] / r))
    pano = SphericalProjection(height=64, width=1024, fov_up_deg=3.0, fov_down_deg=-25.0).project(
        points
    )
    return {
        "count": float(len(p)),
        "range": np.histogram(r, [0, 5, 10, 20, 40, 80.5])[0] / len(p),
        "elevation": np.histogram(elevation, [-26, -20, -15, -10, -5, 0, 3, 10])[0] / len(p),
        "empty": 1.0 - pano.valid.mean(),
        "intensity_median": float(np.median(p[:, 3])),
        "range_median": float(np.median(r)),
        "zero_intensity": float(np.mean(p[:, 3] == 0)),
        "row0_fill": float(pano.valid[0].mean()),
    }


def test_scan_statistics_match_the_real_scan_within_bands(world: Path, real_dir: Path) -> None:
    real = _scan_stats(read_scan(real_dir / "samples" / "velodyne_0000003000.bin"))
    scans = [
        _scan_stats(
            read_scan(world / "data_3d_raw" / seq / "velodyne_points" / "data" / f"{name}.bin")
        )
        for seq, name in _frames(world)
    ]
    mean = {key: np.mean([s[key] for s in scans], axis=0) for key in real}
    # Bands (real values in docs/synthetic.md): point count within 15 %, every range-histogram
    # bin within 0.12, every elevation bin within 0.05, empty panorama pixels within 0.12,
    # median intensity within 0.06.
    assert abs(mean["count"] / real["count"] - 1) < 0.15
    assert np.all(np.abs(mean["range"] - real["range"]) < 0.12), (mean["range"], real["range"])
    assert np.all(np.abs(mean["elevation"] - real["elevation"]) < 0.05), (
        mean["elevation"],
        real["elevation"],
    )
    assert abs(mean["empty"] - real["empty"]) < 0.12, (mean["empty"], real["empty"])
    assert abs(mean["intensity_median"] - real["intensity_median"]) < 0.06
    # Median range within 1.5 m, zero-intensity points within 0.03, the top panorama row's fill
    # (tall things near the street: trees, facades, poles) within 0.15.
    assert abs(mean["range_median"] - real["range_median"]) < 1.5
    assert abs(mean["zero_intensity"] - real["zero_intensity"]) < 0.03
    assert abs(mean["row0_fill"] - real["row0_fill"]) < 0.15
    # Every single scan is within the point-count band too (100k-125k per the brief).
    assert all(100_000 <= s["count"] <= 125_000 for s in scans)


# ----------------------------------------------------------------------------- determinism, CLI


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_bytes_do_not_depend_on_workers_and_change_with_the_seed(tmp_path: Path) -> None:
    config = SynthConfig(sequences=2, frames=1, image_size=96, workers=1)
    generate_world(tmp_path / "a", config)
    generate_world(tmp_path / "b", SynthConfig(sequences=2, frames=1, image_size=96, workers=2))
    a, b = _digest(tmp_path / "a"), _digest(tmp_path / "b")
    # Per sequence: poses, 3 timestamps; per frame: scan, its label file, 2 fish-eye images.
    assert a == b and len(a) == len(CALIB_FILES) + 1 + 2 * (1 + 3 + 4)
    generate_world(
        tmp_path / "c", SynthConfig(sequences=2, frames=1, image_size=96, seed=1, workers=1)
    )
    c = _digest(tmp_path / "c")
    scans = [k for k in a if k.endswith(".bin")]
    assert all(a[k] != c[k] for k in scans)
    assert all(a[k] == c[k] for k in a if k.startswith("calibration"))


DIGESTS = Path(__file__).resolve().parents[1] / "data" / "synth_digests_v1.json"


def test_bytes_match_the_world_recorded_before_labels_existed(tmp_path: Path) -> None:
    """tests/data/synth_digests_v1.json (tools/synth_digests.py; first recorded before the label
    files were added, recorded again for generator version 3): every file it lists is written
    again with the same bytes; a file it does not list can only be a per-point label file."""
    import cv2

    record = json.loads(DIGESTS.read_text())
    config = SynthConfig(**record["config"])
    generate_world(tmp_path / "w", config)
    root = tmp_path / "w"
    files = {p.relative_to(root).as_posix(): p for p in sorted(root.rglob("*")) if p.is_file()}
    for name, expected in record["files"].items():
        assert name in files, name
        data = files[name].read_bytes()
        if name.endswith(".png"):
            # Encoded PNG bytes depend on OpenCV's libpng / zlib; the pixels do not.
            pixels = cv2.imread(str(files[name]), cv2.IMREAD_UNCHANGED)
            assert hashlib.sha256(pixels.tobytes()).hexdigest() == expected["pixels_sha256"], name
            if cv2.__version__ != record["opencv"]:
                continue
        assert hashlib.sha256(data).hexdigest() == expected["sha256"], name
    new = sorted(set(files) - set(record["files"]))
    assert all("/velodyne_points/labels/" in n and n.endswith(".label") for n in new), new


def test_root_protection_overwrite_and_resume(tmp_path: Path) -> None:
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "keep.txt").write_text("mine")
    config = SynthConfig(sequences=1, frames=2, image_size=64, workers=1)
    with pytest.raises(SynthError, match="not a synthetic world"):
        generate_world(foreign, config)
    assert (foreign / "keep.txt").read_text() == "mine"

    root = tmp_path / "world"
    generate_world(root, config)
    before = _digest(root)
    with pytest.raises(SynthError, match="--overwrite"):
        generate_world(root, config)
    with pytest.raises(SynthError, match="other options"):
        generate_world(root, SynthConfig(sequences=1, frames=3, image_size=64), resume=True)
    # Resume re-renders only what is missing, and gives the same bytes.
    lost = (
        root
        / "data_2d_raw"
        / "2013_05_28_drive_0000_sync"
        / "image_03"
        / "data_rgb"
        / "0000000001.png"
    )
    lost.unlink()
    summary = generate_world(root, config, resume=True)
    assert summary.rendered == 1
    assert _digest(root) == before
    # Overwrite replaces the world (here with fewer frames: no stale frame survives).
    generate_world(
        root, SynthConfig(sequences=1, frames=1, image_size=64, workers=1), overwrite=True
    )
    assert len(list((root / "data_3d_raw").rglob("*.bin"))) == 1


def test_config_validation_and_sequence_names() -> None:
    assert SynthConfig().sequence_numbers() == (0, 8)
    assert SynthConfig(sequences=1).sequence_numbers() == (0,)
    assert SynthConfig(sequences=3).sequence_numbers() == (0, 2, 8)
    assert SynthConfig(sequences=2, test_sequences=0).sequence_numbers() == (0, 2)
    assert SynthConfig(sequences=11, test_sequences=2).sequence_numbers() == (
        0,
        2,
        3,
        4,
        5,
        6,
        7,
        8,
        9,
        10,
        18,
    )
    for bad, pattern in (
        (SynthConfig(sequences=0), "--num-sequences"),
        (SynthConfig(frames=0), "--frames"),
        (SynthConfig(image_size=2000), "--image-size"),
        (SynthConfig(image_size=8), "--image-size"),
        (SynthConfig(sequences=2, test_sequences=3), "--test-sequences"),
        (SynthConfig(sequences=1, test_sequences=2), "--test-sequences"),
        (SynthConfig(sequences=12), "training sequences"),
    ):
        with pytest.raises(SynthError, match=pattern):
            bad.validate()


def test_cli_writes_a_world_and_reports_bad_options(tmp_path: Path) -> None:
    from mf360.cli import main

    runner = CliRunner()
    result = runner.invoke(
        main,
        [
            "synth",
            "--out",
            str(tmp_path / "w"),
            "--num-sequences",
            "1",
            "--frames",
            "1",
            "--image-size",
            "64",
            "--workers",
            "1",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "2013_05_28_drive_0000_sync" in result.output
    assert open_root(tmp_path / "w").pair_frames("2013_05_28_drive_0000_sync").frames
    result = runner.invoke(main, ["synth", "--out", str(tmp_path / "x"), "--image-size", "5000"])
    assert result.exit_code != 0 and "--image-size" in result.output
    shutil.rmtree(tmp_path / "w")


def _brute_force_hits(verts: np.ndarray, starts: np.ndarray, dirs: np.ndarray) -> tuple:
    """Every ray against every triangle (Möller-Trumbore, numpy): the reference of the BVH."""
    e1, e2 = verts[:, 1] - verts[:, 0], verts[:, 2] - verts[:, 0]  # [T, 3]
    p = np.cross(dirs[:, None, :], e2[None])  # [N, T, 3]
    det = np.einsum("tk,ntk->nt", e1, p)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = starts[:, None, :] - verts[None, :, 0]
        u = np.einsum("ntk,ntk->nt", s, p) * inv
        q = np.cross(s, e1[None])
        v = np.einsum("nk,ntk->nt", dirs, q) * inv
        t = np.einsum("tk,ntk->nt", e2, q) * inv
    ok = (np.abs(det) > 1e-12) & (u >= 0) & (u <= 1) & (v >= 0) & (u + v <= 1) & (t > 0)
    t = np.where(ok, t, np.inf)
    tri = np.where(np.isfinite(t.min(axis=1)), t.argmin(axis=1), -1)
    return tri, t.min(axis=1)


def test_bvh_caster_finds_the_brute_force_hits_and_agrees_with_embree() -> None:
    # The numba BVH replaces Embree where open3d is missing (a GPU machine): the same closest
    # triangle, distance and barycentric coordinates, on boxes, a sphere, thin poles and the
    # kind of 1 km ground strip the street has.
    from mf360.synthetic import raycast
    from mf360.synthetic.bvh import closest_hits
    from mf360.synthetic.mesh import Mesh, box, cylinder, sphere

    rng = np.random.default_rng(5)
    parts = [box((-500, -8, -0.1), (500, 8, 0.0), 2, 0)]
    for i in range(40):
        lo = np.array([rng.uniform(-60, 60), rng.uniform(-15, 15), 0.0])
        parts.append(box(lo, lo + rng.uniform(0.2, 6, 3), 3 + i, 1))
    ball = sphere(1.5, 50, 2)
    parts.append(ball.transformed(np.eye(3), np.array([4.0, 3.0, 2.0])))
    pole = cylinder(0.05, 0.0, 4.0, 51, 3)
    parts.append(pole.transformed(np.eye(3), np.array([-3.0, -2.0, 0.0])))
    mesh = Mesh.concat(parts)
    origin = np.array([0.0, 0.0, 1.7])
    dirs = rng.normal(size=(3000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    offsets = rng.uniform(-0.2, 0.2, size=(3000, 3))
    local = mesh.vertices - origin

    tri, t_m, uv = closest_hits(local, offsets, dirs, threads=2)
    ref_tri, ref_t = _brute_force_hits(local, offsets, dirs)
    assert (tri >= 0).sum() > 1000 and (tri < 0).sum() > 500  # hits and misses both tested
    np.testing.assert_array_equal(tri, ref_tri)
    np.testing.assert_allclose(t_m, ref_t, rtol=1e-12)  # einsum sums in another order
    hit = tri >= 0
    corners = local[tri[hit]]
    point = (
        (1 - uv[hit, 0:1] - uv[hit, 1:2]) * corners[:, 0]
        + uv[hit, 0:1] * corners[:, 1]
        + uv[hit, 1:2] * corners[:, 2]
    )
    np.testing.assert_allclose(point, offsets[hit] + dirs[hit] * t_m[hit, None], atol=1e-9)

    before = raycast.BACKEND
    try:
        raycast.BACKEND = "bvh"
        ours = raycast.cast_rays(mesh, origin, dirs, offsets=offsets)
        raycast.BACKEND = "embree"
        embree = raycast.cast_rays(mesh, origin, dirs, offsets=offsets)
    finally:
        raycast.BACKEND = before
    np.testing.assert_array_equal(ours.ray, embree.ray)
    same = ours.triangle == embree.triangle
    assert same.mean() > 0.999  # a ray through a shared edge may take either triangle
    np.testing.assert_allclose(ours.t_m[same], embree.t_m[same], rtol=0, atol=1e-9)
    # Curved surfaces interpolate normals with Embree's float32 (u, v) there, float64 here.
    np.testing.assert_allclose(ours.normal[same], embree.normal[same], atol=1e-4)
