"""The camera registry: fish-eye bytes as before, the pinhole on the real pair, a toy camera recipe."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from helpers.realpair import FRAME, SEQUENCE, build_real_tree

from mf360.cameras.crop import CropPlan, band_box
from mf360.cameras.model import RigCamera, in_image
from mf360.cameras.modes import build_matcher
from mf360.cameras.panorama import PanoramaRemap
from mf360.datasets.calib_text import CalibrationError
from mf360.datasets.kitti360.calibration import load_calibration, read_pinhole_cameras
from mf360.datasets.kitti360.cameras import (
    CAMERAS,
    CameraSpec,
    camera_spec,
    fisheye_rig,
    parse_camera_list,
    register_camera,
    rig_cameras,
    unregister_camera,
)
from mf360.shards.record import column_to_numpy, read_specs

FIXTURE = Path(__file__).resolve().parents[1] / "data" / "fisheye_matching_sha256.json"
FOV_UP, FOV_DOWN = 3.0, -25.0


# -- the fish-eyes: the same bytes as the code before the registry ----------------------------------


def _bundled_calibration(tmp_path: Path, size: int):
    from mf360.synthetic import rig

    folder = tmp_path / f"calib{size}"
    folder.mkdir()
    for name, text in rig.calibration_texts(size).items():
        (folder / name).write_text(text)
    return load_calibration(folder)


@pytest.mark.parametrize("size", [350, 1400])
def test_fisheye_matchers_give_the_bytes_of_the_previous_code(tmp_path: Path, size: int) -> None:
    """tests/data/fisheye_matching_sha256.json was written by the code of commit e0e2dfc (before the
    camera registry) with exactly these inputs: the bundled calibration, seeded random images, a
    made-up ego mask (bottom 20 %), both modes, two geometries."""
    expected = json.loads(FIXTURE.read_text())
    calib = _bundled_calibration(tmp_path, size)
    rng = np.random.default_rng(size)
    images = [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(2)]
    ego = {k: np.zeros((size, size), bool) for k in (2, 3)}
    for k in (2, 3):
        ego[k][int(size * 0.8) :] = True
    for mode in ("crop", "panorama"):
        for h, w, scale, masks in ((64, 1024, 1, None), (32, 256, 2, ego)):
            matcher = build_matcher(
                mode, fisheye_rig(calib), h, w, FOV_UP, FOV_DOWN, scale=scale, ego_masks=masks
            )
            camera, valid = matcher.apply(*images)
            key = f"{size}/{mode}/{h}x{w}/s{scale}/{'ego' if masks else 'noego'}"
            digest = hashlib.sha256(camera.tobytes() + valid.tobytes()).hexdigest()
            assert digest == expected[key], key


@pytest.mark.parametrize("mode", ["crop", "panorama"])
def test_default_fisheye_conversion_gives_the_tensor_bytes_of_the_previous_code(
    real_dir: Path, tmp_path: Path, mode: str
) -> None:
    """tests/data/fisheye_conversion_sha256.json: the tensors of this one-frame conversion (the real
    scan, the real image_02 as both fish-eyes, default options) made by the code of commit e0e2dfc."""
    from helpers.realpair import build_fisheye_tree

    from mf360.shards.convert import ConvertConfig, run_conversion

    expected = json.loads((FIXTURE.parent / "fisheye_conversion_sha256.json").read_text())
    root = build_fisheye_tree(real_dir, tmp_path / "tree")
    config = ConvertConfig(
        root=root,
        out_dir=tmp_path / "out",
        camera_mode=mode,
        workers=1,
        split="sequences",
        train_sequences=(SEQUENCE,),
    )
    manifest = run_conversion(config).manifest
    table = pq.read_table(tmp_path / "out" / manifest["splits"]["train"]["shards"][0]["file"])
    specs = read_specs(table.schema)
    for column in ("range_m", "intensity", "height_m", "camera", "camera_valid"):
        # The value's C-order little-endian bytes, whichever tensor encoding holds them.
        value = column_to_numpy(table[column], specs[column])[0]
        digest = hashlib.sha256(value.tobytes()).hexdigest()
        assert digest == expected[f"{mode}/{column}"], column
    assert manifest["cameras"]["names"] == ["image_02", "image_03"]
    assert manifest["cameras"]["panorama_lookup"] == "assumed_depth"


def test_one_camera_list() -> None:
    assert parse_camera_list("image_00, image_01") == ("image_00", "image_01")
    assert [s.kind for s in CAMERAS.values()].count("pinhole") == 2
    with pytest.raises(ValueError, match="unknown camera 'image_07'"):
        parse_camera_list("image_07")
    with pytest.raises(ValueError, match="twice"):
        parse_camera_list("image_00,image_00")
    with pytest.raises(ValueError, match="at least one"):
        parse_camera_list(" , ")


# -- perspective.txt -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def calib(real_dir: Path):
    return load_calibration(real_dir / "calibration")


def _matrices(real_dir: Path, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P_rect_0k, R_rect_0k (4x4) and cam_to_velo read here by hand from the real files."""
    values = {}
    for line in (real_dir / "calibration" / "perspective.txt").read_text().splitlines():
        key, _, rest = line.partition(":")
        if "_rect_" in key:
            values[key.strip()] = np.array([float(x) for x in rest.split()])
    p_rect = values[f"P_rect_{k:02d}"].reshape(3, 4)
    r_rect = np.eye(4)
    r_rect[:3, :3] = values[f"R_rect_{k:02d}"].reshape(3, 3)
    cam_to_velo = np.eye(4)
    text = (real_dir / "calibration" / "calib_cam_to_velo.txt").read_text()
    cam_to_velo[:3] = np.array([float(x) for x in text.split()]).reshape(3, 4)
    return p_rect, r_rect, cam_to_velo


def _readme_projection(real_dir: Path, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) Velodyne points -> image_00 (u, v) and camera z: P_rect_00 @ R_rect_00 @ inv(cam_to_velo)."""
    p_rect, r_rect, cam_to_velo = _matrices(real_dir, 0)
    homog = np.concatenate([xyz, np.ones((xyz.shape[0], 1))], axis=1)
    cam = homog @ (r_rect @ np.linalg.inv(cam_to_velo)).T
    pix = cam @ p_rect.T
    return pix[:, :2] / pix[:, 2:3], cam[:, 2]


def test_perspective_txt_is_parsed(real_dir: Path, calib, tmp_path: Path) -> None:
    for k in (0, 1):
        p_rect, r_rect, _ = _matrices(real_dir, k)
        intr = calib.perspective[k]
        assert (intr.width, intr.height) == (1408, 376)
        np.testing.assert_array_equal(intr.projection, p_rect)
        np.testing.assert_array_equal(intr.rect, r_rect[:3, :3])
    broken = tmp_path / "perspective.txt"
    text = (real_dir / "calibration" / "perspective.txt").read_text()
    broken.write_text("\n".join(x for x in text.splitlines() if not x.startswith("P_rect_01")))
    with pytest.raises(CalibrationError, match=r"perspective.txt: missing key 'P_rect_01'"):
        read_pinhole_cameras(broken)


def test_pinhole_projects_as_the_readme_formula(real_dir: Path, calib) -> None:
    (cam,) = rig_cameras(calib, ["image_00"])
    points = np.fromfile(real_dir / "samples" / "velodyne_0000003000.bin", np.float32).reshape(
        -1, 4
    )
    xyz = points[:, :3].astype(np.float64)
    uv, valid = cam.project_velo(xyz)
    ref_uv, z = _readme_projection(real_dir, xyz)
    front = z > 0
    np.testing.assert_allclose(uv[front], ref_uv[front], atol=1e-9)
    inside = front & in_image(ref_uv, 1408, 376)
    np.testing.assert_array_equal(valid, inside)
    assert 27_000 < valid.sum() < 28_500  # README: about 27,700 points land in the image
    # unproject inverts project on the image.
    rays, ok = cam.model.unproject(uv[valid])
    assert ok.all()
    back, _ = cam.model.project(rays * 7.0)
    np.testing.assert_allclose(back, uv[valid], atol=1e-9)


# -- the real pair through `mf360 convert --cameras image_00` --------------------------------------


@pytest.fixture(scope="module")
def real_tree(real_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_real_tree(real_dir, tmp_path_factory.mktemp("real") / "kitti360")


def _convert(root: Path, out: Path, mode: str, width: int = 1024) -> tuple[dict, pq.Table]:
    from mf360.shards.convert import ConvertConfig, run_conversion

    config = ConvertConfig(
        root=root,
        out_dir=out,
        width=width,
        cameras=("image_00",),
        camera_mode=mode,
        split="sequences",
        train_sequences=(SEQUENCE,),
        workers=1,
    )
    manifest = run_conversion(config).manifest
    return manifest, pq.read_table(out / manifest["splits"]["train"]["shards"][0]["file"])


def _bilinear(image: np.ndarray, u: float, v: float) -> np.ndarray:
    """The four-neighbour bilinear colour at (u, v) of a float64 image, neighbours clamped to it."""
    h, w = image.shape[:2]
    x0, y0 = math.floor(u), math.floor(v)
    fx, fy = u - x0, v - y0
    xs = [min(max(x, 0), w - 1) for x in (x0, x0 + 1)]
    ys = [min(max(y, 0), h - 1) for y in (y0, y0 + 1)]
    img = image
    return (
        img[ys[0], xs[0]] * (1 - fx) * (1 - fy)
        + img[ys[0], xs[1]] * fx * (1 - fy)
        + img[ys[1], xs[0]] * (1 - fx) * fy
        + img[ys[1], xs[1]] * fx * fy
    )


def _remap_reference(image: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, C) bilinear colours at (N, 2) pixel coordinates and how far `cv2.remap` may be from them:
    OpenCV moves a coordinate onto a 1/32-pixel grid, so by up to 1/32 of the four neighbours'
    spread along each axis, plus a level of rounding."""
    want = np.array([_bilinear(image, u, v) for u, v in uv])
    x0, y0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    taps = np.stack([image[y0 + dy, x0 + dx] for dy in (0, 1) for dx in (0, 1)])
    return want, 1.0 + (taps.max(axis=0) - taps.min(axis=0)) / 16


def test_real_pair_panorama_looks_every_pixel_up_at_the_assumed_depth(
    real_dir: Path, real_tree: Path, tmp_path: Path
) -> None:
    """Every panorama pixel, with a LiDAR point or without, takes the colour at the pinhole
    projection of the point 10 m along its centre ray: calibration only, never the scan's point."""
    manifest, table = _convert(real_tree, tmp_path / "pano", "panorama")
    specs = read_specs(table.schema)
    camera = column_to_numpy(table["camera"], specs["camera"])[0]
    camera_valid = column_to_numpy(table["camera_valid"], specs["camera_valid"])[0].astype(bool)
    assert json.loads(table["image_files"][0].as_py()) == {
        "image_00": f"data_2d_raw/{SEQUENCE}/image_00/data_rect/{FRAME:010d}.png"
    }
    image = cv2.imread(str(real_dir / "samples" / "image_00_0000003000.png"))[:, :, ::-1]
    image = image.astype(np.float64)
    er, ec = np.mgrid[0:64, 0:1024].reshape(2, -1)
    yaw = ((ec + 0.5) / 1024 * 2 - 1) * math.pi
    pitch = np.radians(FOV_DOWN + (1 - (er + 0.5) / 64) * (FOV_UP - FOV_DOWN))
    ray = np.stack([np.cos(pitch) * np.cos(-yaw), np.cos(pitch) * np.sin(-yaw), np.sin(pitch)], 1)
    uv, z = _readme_projection(real_dir, ray * 10.0)
    seen = (z > 0) & in_image(uv, 1408, 376)
    np.testing.assert_array_equal(camera_valid[er, ec], seen)
    assert 10_000 < seen.sum() < 14_000
    # Away from the image border (where OpenCV blends in its constant border), the bilinear colour.
    inner = np.flatnonzero(seen & (uv[:, 0] >= 0) & (uv[:, 0] <= 1406) & (uv[:, 1] <= 374))
    inner = inner[:: max(1, inner.size // 2000)]
    want, tolerance = _remap_reference(image, uv[inner])
    got = camera[er[inner], ec[inner]].astype(np.float64)
    assert np.all(np.abs(got - want) <= tolerance + 1e-6)
    assert np.mean(np.abs(got - want) <= 1.0 + 1e-6) > 0.95
    assert np.all(camera[~camera_valid] == 0)
    # The forward camera covers part of the circle, around the forward column W/2: recorded.
    info = manifest["cameras"]
    assert info["names"] == ["image_00"] and info["panorama_lookup"] == "assumed_depth"
    ((start, stop),) = info["panorama_columns_seen"]
    assert start < 512 < stop and 0.2 < info["panorama_column_fraction_seen"] < 0.35
    assert not camera_valid[:, :start].any() and not camera_valid[:, stop:].any()


def test_real_pair_crop_box_is_the_band_of_the_pinhole(real_dir: Path, calib, real_tree, tmp_path):
    """Every image pixel whose ray (10 m from the camera) lies in the vertical FOV, seen from the
    LiDAR, is in the box, which is tight; the box is recomputed here from the raw matrices."""
    p_rect, r_rect, cam_to_velo = _matrices(real_dir, 0)
    rows, cols = np.mgrid[0:376, 0:1408]
    pix = np.stack([cols.ravel(), rows.ravel(), np.ones(cols.size)], axis=1)
    rays = pix @ np.linalg.inv(p_rect[:, :3]).T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    cam = np.concatenate([rays * 10.0, np.ones((rays.shape[0], 1))], axis=1)
    velo = cam @ (cam_to_velo @ r_rect.T).T  # rectified camera -> Velodyne: inv(R_rect @ inv(c2v))
    pitch = np.degrees(np.arcsin(velo[:, 2] / np.linalg.norm(velo[:, :3], axis=1)))
    band = ((pitch >= FOV_DOWN) & (pitch <= FOV_UP)).reshape(376, 1408)
    r = np.flatnonzero(band.any(axis=1))
    c = np.flatnonzero(band.any(axis=0))
    (rig,) = rig_cameras(calib, ["image_00"])
    box = band_box(rig, FOV_UP, FOV_DOWN, 10.0)
    assert (box.row0, box.row1, box.col0, box.col1) == (r[0], r[-1] + 1, c[0], c[-1] + 1)
    assert 100 < box.row0 < 200 and box.row1 == 376  # the upper image is above the LiDAR FOV
    # The converted crop is that box resized (INTER_AREA) to the camera tensor.
    _, table = _convert(real_tree, tmp_path / "crop", "crop", width=512)
    camera = column_to_numpy(table["camera"], read_specs(table.schema)["camera"])[0]
    image = cv2.imread(str(real_dir / "samples" / "image_00_0000003000.png"))[:, :, ::-1]
    want = cv2.resize(
        np.ascontiguousarray(image[box.row0 : box.row1, box.col0 : box.col1]),
        (512, 64),
        interpolation=cv2.INTER_AREA,
    )
    np.testing.assert_array_equal(camera, want)


def test_two_perspective_cameras_side_by_side(calib) -> None:
    plan = build_matcher("crop", rig_cameras(calib, ["image_00", "image_01"]), 32, 256, 3.0, -25.0)
    assert isinstance(plan, CropPlan) and plan.valid.all()
    left = np.zeros((376, 1408, 3), np.uint8)
    out, _ = plan.apply(left, left + 200)
    assert np.all(out[:, :128] == 0) and np.all(out[:, 128:] == 200)


# -- how to add a camera (docs/architecture.md), done in the test --------------------------------------


@dataclass(frozen=True)
class OrthoToy:
    """A toy camera model: orthographic, 1 px = 0.1 m, 40 x 30 pixels, centre (19.5, 14.5)."""

    width: int = 40
    height: int = 30

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(points_cam, dtype=np.float64)
        uv = np.stack([p[:, 0] * 10 + 19.5, p[:, 1] * 10 + 14.5], axis=1)
        front = p[:, 2] > 0
        uv[~front] = np.nan
        return uv, front & in_image(uv, self.width, self.height)

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError("an orthographic camera has no rays through one centre")


def test_recipe_add_a_camera(calib) -> None:
    # 1. the model (above); 2. a spec that places it (here: 5 m ahead of the LiDAR, looking forward,
    # camera x = -velo y, y = -velo z, z = velo x); 3. register it. Modes and overlay need nothing else.
    velo_to_cam = np.array([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, -5.0], [0, 0, 0, 1]], float)
    spec = CameraSpec(
        name="toy_ortho",
        kind="orthographic",
        folder="data_rgb",
        build=lambda _calib: RigCamera(7, "toy_ortho", OrthoToy(), velo_to_cam),
        doc="test camera",
    )
    register_camera(spec)
    try:
        assert camera_spec("toy_ortho") is spec
        assert parse_camera_list("toy_ortho") == ("toy_ortho",)
        rig = rig_cameras(calib, ["toy_ortho"])
        remap = PanoramaRemap.build(rig, 8, 64, 3.0, -25.0, assumed_depth_m=10.0)
        assert set(np.unique(remap.camera)) <= {-1, 7}
        # The image holds its own pixel coordinates: the remap reads back where the toy model says.
        rows, cols = np.mgrid[0:30, 0:40].astype(np.float32)
        image = np.stack([cols, rows, np.zeros_like(rows)], axis=-1)
        out, valid = remap.apply(image)
        assert valid.any() and not valid[:, :16].any()  # nothing behind
        ray = remap.rays[valid] * 10.0
        np.testing.assert_allclose(out[valid][:, 0], -ray[:, 1] * 10 + 19.5, atol=0.05)
        np.testing.assert_allclose(out[valid][:, 1], -ray[:, 2] * 10 + 14.5, atol=0.05)
        with pytest.raises(ValueError, match="already registered"):
            register_camera(spec)
    finally:
        unregister_camera("toy_ortho")
    assert "toy_ortho" not in CAMERAS


# -- the synthetic world's perspective cameras ---------------------------------------------------------


def test_synthetic_perspective_cameras_see_the_scan_where_the_registry_projects_it(
    tmp_path: Path,
) -> None:
    """Scan points projected by the registry's image_00 / image_01 (from the world's own
    perspective.txt) land on pixels whose rendered depth is the point's distance to the camera."""
    from mf360.synthetic import perspective
    from mf360.synthetic.world import SynthConfig, generate_world, sequence_scene, sequence_timing

    config = SynthConfig(sequences=1, frames=1, image_size=700, perspective=True, workers=1)
    root = generate_world(tmp_path / "world", config).root
    seq = "2013_05_28_drive_0000_sync"
    calib = load_calibration(root / "calibration")
    scan = root / "data_3d_raw" / seq / "velodyne_points" / "data" / "0000000000.bin"
    xyz = np.fromfile(scan, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    scene = sequence_scene(0, 0, 1)
    timing = sequence_timing(0, 0, 1)
    for cam in rig_cameras(calib, ["image_00", "image_01"]):
        png = cv2.imread(str(perspective.image_path(root, seq, cam.id, 0)))
        assert png.shape == (188, 704, 3) == (*cam.image_size, 3)
        t_s = timing.scene_time_s(perspective.camera_ns(timing.velodyne_ns, cam.id)[0])
        depth = perspective.render_perspective(
            scene, cam.id, 700, t_s, np.random.default_rng(0)
        ).depth_m
        uv, valid = cam.project_velo(xyz)
        col, row = np.floor(uv[valid] + 0.5).astype(int).T
        centre = cam.to_velo(np.zeros((1, 3)))[0]
        want = np.linalg.norm(xyz[valid] - centre, axis=1)
        got = depth[row, col]
        rel = np.abs(got - want) / want
        assert valid.sum() > 5_000
        # Edges of objects and the half-pixel rounding make a few disagree; the thin street
        # furniture of synthetic generator 2 (posts, bollards, cyclists) adds edges: image_00 agreed
        # on 0.878 of the points (0.9 before it).
        assert np.median(rel) < 0.01 and np.mean(rel < 0.05) > 0.85, cam.name


# -- tools/real_pairs.py end to end on the shared pair -------------------------------------------------


def test_real_pairs_tool_end_to_end(real_dir: Path, tmp_path: Path) -> None:
    """Two frame ids (both the shared pair): train on the first, hold out the last, evaluate both
    models; the camera-column restriction partitions the scored pixels."""
    import sys

    import torch

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
    import real_pairs

    from mf360.shards.dataset import ShardDataset
    from mf360.shards.normalize import NormStats
    from mf360.train.eval.evaluate import camera_columns, load_model
    from mf360.train.eval.scores import evaluate_batches

    root = build_real_tree(real_dir, tmp_path / "kitti360", frames=(FRAME, FRAME + 1))
    out = tmp_path / "out"
    argv = [str(root), str(out), "--test-frames=1", "--gap-frames=0", "--steps=1", "--seeds=0"]
    argv += ["--batch-size=1", "--width=256", "--height=32", "--workers=1", "--mask-seeds=0"]
    argv += ["--device=cpu", "--threads=1"]
    # Training on the frames it tests on is refused unless asked for (--smoke).
    with pytest.raises(SystemExit, match="--smoke"):
        real_pairs.main([*argv, "--test-frames=2"])
    with pytest.raises(SystemExit, match="--smoke"):
        real_pairs.main([*argv, "--gap-frames=1"])
    assert real_pairs.main(argv) == 0
    train = json.loads((out / "shards-train" / "manifest.json").read_text())
    test = json.loads((out / "shards-test" / "manifest.json").read_text())
    assert train["splits"]["train"]["frames"] == 1 and test["splits"]["test"]["frames"] == 1
    held_out = pq.read_table(out / "shards-test" / test["splits"]["test"]["shards"][0]["file"])
    assert held_out["frame"].to_pylist() == [FRAME + 1]
    report = (out / "report.md").read_text()
    assert "lidar_only" in report and "camera_columns" in report and "SMOKE" not in report
    for scope in ("panorama", "camera_columns"):
        results = json.loads((out / "seed-0" / f"eval-{scope}" / "eval.json").read_text())
        assert {"camera", "lidar_only"} <= set(results["results"]["test"])
        combined = json.loads((out / f"eval-{scope}.json").read_text())
        assert combined["training_seeds"] == [0]
        camera = combined["per_training_seed"]["test"]["camera"]["range_mae_masked_m"]
        assert camera == [results["results"]["test"]["camera"]["range_mae_masked_m"]]

    # The restriction: all columns = none; columns C and not-C split the scored pixels and errors.
    model, state = load_model(out / "seed-0" / "run-fusion" / "checkpoint.pt", torch.device("cpu"))
    stats = NormStats.from_dict(state["stats"])
    cols = camera_columns(test)
    assert 0 < cols.sum() < 256

    def sums(columns):
        batches = ShardDataset(out / "shards-test", "test", 1, drop_last=False)
        s = evaluate_batches(
            model, batches, stats, torch.device("cpu"), inputs=("camera",), score_columns=columns
        )
        return s.sums["camera"]

    full, everything = sums(None), sums(torch.ones(256, dtype=torch.bool))
    inside, outside = sums(cols), sums(~cols)
    assert full["pixels"] == everything["pixels"] and full["abs_range"] == everything["abs_range"]
    assert 0 < inside["pixels"] < full["pixels"]
    assert inside["pixels"] + outside["pixels"] == full["pixels"]
    assert inside["abs_range"] + outside["abs_range"] == pytest.approx(full["abs_range"], rel=1e-9)


def test_convert_cli_reports_camera_problems(real_dir: Path, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from mf360.cli import main

    root = build_real_tree(real_dir, tmp_path / "kitti360")
    runner = CliRunner()
    result = runner.invoke(
        main, ["convert", str(root), "--out", str(tmp_path / "a"), "--cameras", "image_7"]
    )
    assert result.exit_code == 2 and "unknown camera 'image_7'" in result.output
    # The tree has image_00 frames only: the default fish-eyes find nothing to pair.
    result = runner.invoke(
        main, ["convert", str(root), "--out", str(tmp_path / "b"), "--workers", "1"]
    )
    assert result.exit_code == 1 and "no convertible frames" in result.output
    (root / "calibration" / "perspective.txt").unlink()
    args = [
        "convert",
        str(root),
        "--out",
        str(tmp_path / "c"),
        "--cameras",
        "image_00",
        "--workers",
        "1",
    ]
    args += ["--split", "sequences", "--train", "0"]
    result = runner.invoke(main, args)
    assert result.exit_code == 1
    assert "perspective.txt: not found, needed for camera image_00" in result.output
    assert "Traceback" not in result.output
