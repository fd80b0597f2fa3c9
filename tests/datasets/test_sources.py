"""Dataset sources: the registry and detection, KITTI-360's class table and label files.

References are written here: the KITTI-360 ids and Cityscapes training classes of
kitti360Scripts' `labels.py` as listed in the project's notes, and label files written by the test.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers.toy_dataset.source import TOY_COLOUR, TOY_K, TOY_VELO_TO_CAM, ToySource

from mf360.datasets import open_source
from mf360.datasets.base import FrameRef, FrameSkip, FrameSource, SourceError
from mf360.datasets.kitti360.labels import load_kitti360_classes
from mf360.datasets.kitti360.source import Kitti360Source

SEQ_TRAIN = "2013_05_28_drive_0000_sync"

# KITTI-360 semantic id -> (name, Cityscapes trainId); trainId 255 = ignored in training.
KITTI360_IDS = {
    0: ("unlabeled", 255),
    6: ("ground", 255),
    7: ("road", 0),
    8: ("sidewalk", 1),
    9: ("parking", 255),
    11: ("building", 2),
    12: ("wall", 3),
    13: ("fence", 4),
    17: ("pole", 5),
    20: ("traffic sign", 7),
    21: ("vegetation", 8),
    22: ("terrain", 9),
    23: ("sky", 10),
    24: ("person", 11),
    25: ("rider", 12),
    26: ("car", 13),
    27: ("truck", 14),
    33: ("bicycle", 18),
    34: ("garage", 2),  # shares building's training class
}
CITYSCAPES_19 = (
    "road sidewalk building wall fence pole traffic_light traffic_sign vegetation terrain sky "
    "person rider car truck bus train motorcycle bicycle"
).split()


def _training_id(train_id: int) -> int:
    """mf360's rule, written out: trainId + 1, and 255 -> 0 (ignore)."""
    return 0 if train_id == 255 else train_id + 1


def test_kitti360_class_table_has_the_kitti360scripts_ids() -> None:
    table = load_kitti360_classes()
    assert table.num_classes == 20
    assert table.names[0] == "unlabeled"
    assert [n.replace(" ", "_") for n in table.names[1:]] == CITYSCAPES_19
    for raw, (name, train_id) in KITTI360_IDS.items():
        assert table.raw_names[raw] == name
        assert table.learning_map[raw] == _training_id(train_id)
    raw = np.array([*KITTI360_IDS, 999, 65535], np.uint16)
    want = [_training_id(t) for _, t in KITTI360_IDS.values()] + [0, 0]  # unknown ids: ignore
    assert table.to_training(raw).tolist() == want
    assert table.colors_rgb[table.names.index("car")].tolist() == [0, 0, 142]
    assert table.colors_rgb[0].tolist() == [0, 0, 0]
    assert "kitti360Scripts" in table.source["repository"]


def test_frame_ref_keys_and_fisheye_properties(tmp_path: Path) -> None:
    images = {"image_02": tmp_path / "a.png", "image_03": tmp_path / "b.png"}
    ref = FrameRef("s", 42, tmp_path / "x.bin", images, -1)
    assert ref.key == "s:0000000042"
    assert (ref.image_02_path, ref.image_03_path) == (images["image_02"], images["image_03"])
    assert FrameRef("08", 7, tmp_path / "x.bin", {}, -1, frame_digits=6).key == "08:000007"
    with pytest.raises(KeyError):
        _ = FrameRef("s", 1, tmp_path / "x.bin", {"image_00": tmp_path / "c.png"}, -1).image_02_path


def test_open_source_detects_names_and_refuses(tmp_path: Path) -> None:
    kitti = tmp_path / "k360"
    (kitti / "data_3d_raw" / SEQ_TRAIN).mkdir(parents=True)
    source = open_source(kitti, check=False)
    assert isinstance(source, Kitti360Source) and isinstance(source, FrameSource)
    assert source.sequences() == [SEQ_TRAIN]
    with pytest.raises(SourceError, match="no calibration directory"):
        open_source(kitti)  # checked: the calibration is needed
    sk = tmp_path / "sk"
    (sk / "sequences" / "08" / "velodyne").mkdir(parents=True)
    assert open_source(sk).name == "semantickitti"
    assert open_source(sk, "semantickitti").sequences() == ["08"]
    with pytest.raises(SourceError, match="unknown dataset 'nuscenes'"):
        open_source(sk, "nuscenes")
    with pytest.raises(SourceError, match="not a known dataset layout"):
        open_source(tmp_path / "sk" / "sequences")
    with pytest.raises(SourceError, match="dataset root not found"):
        open_source(tmp_path / "missing")


def _winners(scan: np.ndarray, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Brute force (formula of DESIGN.md, FOV +3 / -25 deg): (H, W) index of each pixel's nearest
    point (lowest index on ties, -1 empty) and its float32 range (0 empty)."""
    x, y, z = (scan[:, k].astype(np.float64) for k in range(3))
    r = np.sqrt(x * x + y * y + z * z)
    rows = np.floor((1 - (np.arcsin(z / r) - np.radians(-25)) / np.radians(28)) * h).astype(int)
    cols = (np.floor(0.5 * (1 - np.arctan2(y, x) / np.pi) * w) % w).astype(int)
    inside = (rows >= 0) & (rows < h)
    winner = np.full((h, w), -1)
    order = np.lexsort((-np.arange(len(r)), -r.astype(np.float32)))  # far first, then high index
    order = order[inside[order]]
    winner[rows[order], cols[order]] = order  # the nearest, lowest index, is written last
    range_m = np.where(winner >= 0, r.astype(np.float32)[np.maximum(winner, 0)], 0)
    return winner, range_m.astype(np.float32)


@pytest.fixture()
def labelled_world(synth_world: Path, tmp_path: Path) -> Path:
    """A copy of the synthetic world whose training sequence alone has a label file per scan."""
    world = tmp_path / "world"
    shutil.copytree(synth_world, world)
    for labels in world.glob("data_3d_raw/*/velodyne_points/labels"):
        shutil.rmtree(labels)  # the synthetic world's own, if it writes them: only ours below
    velo = world / "data_3d_raw" / SEQ_TRAIN / "velodyne_points"
    (velo / "labels").mkdir()
    rng = np.random.default_rng(0)
    for scan in sorted((velo / "data").glob("*.bin")):
        n = scan.stat().st_size // 16
        semantic = rng.choice(np.array([*KITTI360_IDS, 999], np.uint32), size=n)
        instance = rng.integers(0, 50, size=n, dtype=np.uint32)
        (semantic | (instance << 16)).astype("<u4").tofile(velo / "labels" / f"{scan.stem}.label")
    return world


def test_kitti360_source_pairs_and_reads_label_files(labelled_world: Path) -> None:
    source = open_source(labelled_world)
    velo = labelled_world / "data_3d_raw" / SEQ_TRAIN / "velodyne_points"
    listing = source.frames(SEQ_TRAIN, ("image_02", "image_03"))
    assert listing.frames and not listing.unpaired
    ref = listing.frames[0]
    assert ref.label_path == velo / "labels" / f"{ref.frame:010d}.label"
    points, _ = source.read_scan(ref)
    raw = np.fromfile(ref.label_path, "<u4")
    want = np.array(
        [
            _training_id(KITTI360_IDS[int(v)][1]) if int(v) in KITTI360_IDS else 0
            for v in raw & 0xFFFF
        ],
        np.uint8,
    )
    attrs = source.read_point_attrs(ref, points.shape[0])
    assert set(attrs) == {"label"} and attrs["label"].dtype == np.uint8
    np.testing.assert_array_equal(attrs["label"], want)
    assert source.has_labels([SEQ_TRAIN])
    # The test sequence has no labels folder: its frames carry none.
    other = next(s for s in source.sequences() if s != SEQ_TRAIN)
    assert not source.has_labels([other])
    test_ref = source.frames(other, ("image_02",)).frames[0]
    assert test_ref.label_path is None and source.read_point_attrs(test_ref, 3) == {}

    # A label file that does not fit its scan: the frame is skipped with the file named.
    with pytest.raises(FrameSkip, match=rf"{ref.label_path.name}: {len(raw)} labels for a scan of"):
        source.read_point_attrs(ref, points.shape[0] + 1)
    # In a labelled sequence a scan without its label file is reported, not trained as unlabelled.
    ref.label_path.unlink()
    listing = source.frames(SEQ_TRAIN, ("image_02",))
    (missing,) = [u for u in listing.unpaired if u.frame == ref.frame]
    assert "missing labels" in missing.reason


def test_conversion_skips_a_frame_whose_label_file_does_not_fit(
    labelled_world: Path, tmp_path: Path
) -> None:
    from mf360.shards.convert import ConvertConfig, run_conversion

    labels = labelled_world / "data_3d_raw" / SEQ_TRAIN / "velodyne_points" / "labels"
    bad = sorted(labels.glob("*.label"))[1]
    bad.write_bytes(bad.read_bytes()[:-8])  # two labels short
    config = ConvertConfig(
        root=labelled_world, out_dir=tmp_path / "out", height=16, width=128, workers=1
    )
    result = run_conversion(config)
    (skip,) = result.skipped
    assert skip.sequence == SEQ_TRAIN and skip.frame == int(bad.stem)
    assert str(bad) in skip.reason and "labels for a scan of" in skip.reason
    converted = sum(s["frames"] for s in result.manifest["splits"].values())
    assert converted == sum(1 for _ in (labelled_world / "data_3d_raw").glob("*/*/data/*.bin")) - 1

    # The label channel: each pixel's winning point's training id (the map written out above).
    import pyarrow.parquet as pq

    from mf360.shards.record import column_to_numpy, read_specs

    assert result.manifest["options"]["channels"] == ["range_m", "intensity", "height_m", "label"]
    seen_labelled = seen_unlabelled = 0
    for split in result.manifest["splits"].values():
        for entry in split["shards"]:
            table = pq.read_table(tmp_path / "out" / entry["file"])
            labels = column_to_numpy(table["label"], read_specs(table.schema)["label"])
            for row, scan_file in enumerate(table["scan_file"].to_pylist()):
                scan = np.fromfile(labelled_world / scan_file, "<f4").reshape(-1, 4)
                winner, _ = _winners(scan, 16, 128)
                label_file = labels_of(labelled_world / scan_file)
                if label_file.is_file():
                    raw = np.fromfile(label_file, "<u4") & 0xFFFF
                    ids = [KITTI360_IDS[int(v)][1] if int(v) in KITTI360_IDS else 255 for v in raw]
                    train = np.array([_training_id(t) for t in ids], np.uint8)
                    want = np.where(winner >= 0, train[np.maximum(winner, 0)], 0)
                    seen_labelled += 1
                else:
                    want = np.zeros_like(winner)  # a sequence without labels: ignore everywhere
                    seen_unlabelled += 1
                np.testing.assert_array_equal(labels[row], want)
    assert seen_labelled == 3 and seen_unlabelled == 4


def labels_of(scan: Path) -> Path:
    """mf360's label file of a KITTI-360 scan (velodyne_points/labels/<stem>.label)."""
    return scan.parent.parent / "labels" / f"{scan.stem}.label"


# -- the recipe: a toy dataset, one folder (tests/helpers/toy_dataset/) plus one registry line --------------


def _toy_root(root: Path) -> Path:
    import cv2

    rng = np.random.default_rng(3)
    (root).mkdir()
    (root / "toy.txt").write_text("a toy dataset\n")
    for sequence, frames in (("a", 2), ("b", 1)):
        (root / sequence / "cam").mkdir(parents=True)
        for frame in range(frames):
            n = 3000
            azimuth, elevation = rng.uniform(-np.pi, np.pi, n), np.radians(rng.uniform(-24, 2, n))
            r = rng.uniform(2, 30, n)
            xyz = np.column_stack(
                [
                    r * np.cos(elevation) * np.cos(azimuth),
                    r * np.cos(elevation) * np.sin(azimuth),
                    r * np.sin(elevation),
                ]
            )
            scan = np.column_stack([xyz, rng.uniform(0, 1, n)]).astype(np.float32)
            np.save(root / sequence / f"{frame:04d}.npy", scan)
            image = np.zeros((60, 160, 3), np.uint8) + np.uint8(TOY_COLOUR)
            cv2.imwrite(str(root / sequence / "cam" / f"{frame:04d}.png"), image[:, :, ::-1])
    return root


@pytest.fixture()
def toy_source():
    from mf360.datasets import SourceSpec, register_source, unregister_source

    # The one registry line (a built-in dataset has it in mf360/datasets/__init__.py).
    yield register_source(
        SourceSpec.of_module("toy", "helpers.toy_dataset.source", "toy (toy.txt)")
    )
    unregister_source("toy")


def test_recipe_add_a_dataset_source(toy_source, tmp_path: Path) -> None:
    import pyarrow.parquet as pq
    from click.testing import CliRunner

    from mf360.cli import main
    from mf360.datasets import detect_dataset
    from mf360.shards.record import column_to_numpy, read_specs

    root = _toy_root(tmp_path / "toy")
    assert detect_dataset(root) == "toy"
    assert isinstance(ToySource(root), FrameSource)
    (root / "b" / "0007.npy").write_bytes(b"not a scan")
    (root / "b" / "cam" / "0007.png").write_bytes((root / "b" / "cam" / "0000.png").read_bytes())
    out = tmp_path / "out"

    def convert_args(dest: Path) -> list[str]:
        return ["convert", str(root), "--out", str(dest), "--height", "16", "--width", "256", "--workers", "1"]  # fmt: skip

    result = CliRunner().invoke(main, [*convert_args(out), "--camera-mode", "panorama"])
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["options"]["dataset"] == "toy" and manifest["options"]["cameras"] == ["cam"]
    assert (manifest["splits"]["train"]["frames"], manifest["splits"]["test"]["frames"]) == (2, 1)
    (skip,) = manifest["skipped"]
    assert (skip["sequence"], skip["frame"]) == ("b", 7) and "0007.npy: not a toy scan" in skip[
        "reason"
    ]

    table = pq.read_table(out / manifest["splits"]["train"]["shards"][0]["file"])
    specs = read_specs(table.schema)
    assert table["frame"].to_pylist() == [0, 1] and table["timestamp_ns"].to_pylist() == [
        0,
        100_000_000,
    ]
    for row in range(2):
        scan = np.load(root / "a" / f"{row:04d}.npy")
        range_m = column_to_numpy(table["range_m"], specs["range_m"])[row]
        valid = column_to_numpy(table["camera_valid"], specs["camera_valid"])[row].astype(bool)
        camera = column_to_numpy(table["camera"], specs["camera"])[row]
        _, want = _winners(scan, 16, 256)
        np.testing.assert_array_equal(range_m, want)
        # A pixel sees the camera exactly where the point 10 m along its centre ray projects into
        # it (calibration only: the scan's own points are never looked up).
        rows, cols = np.mgrid[0:16, 0:256]
        yaw = ((cols + 0.5) / 256 * 2 - 1) * np.pi
        pitch = np.radians(-25.0 + (1 - (rows + 0.5) / 16) * 28.0)
        ray = np.stack([np.cos(pitch) * np.cos(-yaw), np.cos(pitch) * np.sin(-yaw), np.sin(pitch)])
        cam = 10.0 * ray.reshape(3, -1).T @ TOY_VELO_TO_CAM[:3, :3].T + TOY_VELO_TO_CAM[:3, 3]
        uv = cam @ TOY_K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
        seen = (cam[:, 2] > 0) & (np.floor(u + 0.5) >= 0) & (np.floor(u + 0.5) < 160)
        seen &= (np.floor(v + 0.5) >= 0) & (np.floor(v + 0.5) < 60)
        np.testing.assert_array_equal(valid.ravel(), seen)
        assert seen.sum() > 50
        # Inside the image the colour is the image's; on its last half pixel OpenCV blends in its
        # constant (0) border.
        inner = (seen & (u >= 0) & (u <= 159) & (v >= 0) & (v <= 59)).reshape(16, 256)
        assert inner.sum() > 50 and np.all(camera[inner] == TOY_COLOUR)
        assert not camera[~valid].any()

    # The same source without its camera: LiDAR-only shards, the same range channel.
    lidar_only = tmp_path / "lidar"
    result = CliRunner().invoke(main, [*convert_args(lidar_only), "--cameras", "none"])
    assert result.exit_code == 0, result.output
    entry = json.loads((lidar_only / "manifest.json").read_text())["splits"]["train"]["shards"][0]
    other = pq.read_table(lidar_only / entry["file"])
    assert "camera" not in other.column_names and "camera_valid" not in other.column_names
    assert other["range_m"].to_pylist() == table["range_m"].to_pylist()


def test_split_rules_and_defaults_come_from_the_source(synth_world: Path, tmp_path: Path) -> None:
    from mf360.datasets.kitti360.layout import TEST_SEQUENCES, TRAIN_SEQUENCES
    from mf360.shards.convert import ConvertConfig, make_plan, val_draw

    source = open_source(synth_world)
    config = ConvertConfig(root=synth_world, out_dir=tmp_path / "o")
    resolved = config.for_source(source)
    assert (resolved.dataset, resolved.split, resolved.cameras) == (
        "kitti360",
        "paper",
        ("image_02", "image_03"),
    )
    sequences = source.sequences()
    assert sequences[0] in TRAIN_SEQUENCES and sequences[1] in TEST_SEQUENCES
    # official: KITTI-360's lists, no val; paper: the same test, val drawn per frame.
    for rule in ("official", "paper"):
        cfg = ConvertConfig(root=synth_world, out_dir=tmp_path / "o", split=rule, val_fraction=0.5)
        got = {
            (s.split, r.sequence, r.frame) for s in make_plan(cfg, source).shards for r in s.frames
        }
        want = set()
        for sequence in sequences:
            for frame in range(4):
                if sequence in TEST_SEQUENCES:
                    split = "test"
                elif rule == "paper" and val_draw(0, sequence, frame) < 0.5:
                    split = "val"
                else:
                    split = "train"
                want.add((split, sequence, frame))
        assert got == want
