"""SemanticKITTI: class map, labels, layout, calibration, dataset detection, and the label gather.

The gather is checked on the real frame against a brute force written here: for every pixel, the
nearest point that falls in it (float64 formula of record, float32 ranges, ties to the lower
index) and that point's learning-mapped label, the map read straight from the JSON data file.
"""

from __future__ import annotations

import json
import math
import shutil
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from mf360.datasets import detect_dataset
from mf360.datasets.base import SourceError
from mf360.datasets.calib_text import CalibrationError
from mf360.datasets.scan import LabelError, read_labels, read_scan, split_label
from mf360.datasets.semantickitti.calibration import read_calib
from mf360.datasets.semantickitti.frames import read_frame
from mf360.datasets.semantickitti.labels import load_class_map, read_training_labels
from mf360.datasets.semantickitti.layout import official_split, open_root, read_poses, read_times
from mf360.labels import carry_to_points, gather_labels, point_pixels
from mf360.projection import SphericalProjection

# From the semantic-kitti-api README / yaml, written out by hand: (raw id, training id, name).
KNOWN_MAP = [
    (0, 0, "unlabeled"),
    (1, 0, "outlier"),
    (10, 1, "car"),
    (13, 5, "bus"),
    (40, 9, "road"),
    (44, 10, "parking"),
    (52, 0, "other-structure"),
    (60, 9, "lane-marking"),
    (81, 19, "traffic-sign"),
    (99, 0, "other-object"),
    (252, 1, "moving-car"),
    (255, 8, "moving-motorcyclist"),
]
TRAINING_NAMES = (
    "unlabeled car bicycle motorcycle truck other-vehicle person bicyclist motorcyclist road "
    "parking sidewalk other-ground building fence vegetation trunk terrain pole traffic-sign"
).split()


def _json_learning_map() -> dict[int, int]:
    """The learning map read directly from the data file (independent of ClassMap's lookup table)."""
    text = resources.files("mf360").joinpath("data/semantic_kitti.json").read_text()
    return {int(k): v for k, v in json.loads(text)["learning_map"].items()}


# -- class map ---------------------------------------------------------------------------------


def test_class_map_matches_the_official_table() -> None:
    cm = load_class_map()
    assert cm.names == tuple(TRAINING_NAMES)
    assert cm.num_classes == 20
    for raw, train_id, name in KNOWN_MAP:
        assert cm.raw_names[raw] == name
        assert cm.learning_map[raw] == train_id
    assert cm.to_training(np.array([r for r, _, _ in KNOWN_MAP], np.uint16)).tolist() == [
        t for _, t, _ in KNOWN_MAP
    ]
    # Car is BGR [245, 150, 100] in the source; we expose RGB.
    assert cm.colors_rgb[1].tolist() == [100, 150, 245]
    assert cm.unknown_ids(np.array([10, 7, 300], np.uint16)) == [7, 300]
    assert cm.to_training(np.array([7], np.uint16)).tolist() == [0]
    assert "semantic-kitti-api" in cm.source["repository"] and cm.source["licence"] == "MIT"
    assert (resources.files("mf360") / "data" / "semantic_kitti.LICENSE").is_file()


def test_official_split() -> None:
    expected = {n: "train" for n in (0, 1, 2, 3, 4, 5, 6, 7, 9, 10)}
    expected[8] = "val"
    expected.update({n: "test" for n in range(11, 22)})
    for n in range(0, 25):
        assert official_split(f"{n:02d}") == expected.get(n), n


# -- labels --------------------------------------------------------------------------------------


def test_real_labels(semantickitti_dir: Path) -> None:
    scan = read_scan(semantickitti_dir / "000000.bin")
    raw = read_labels(semantickitti_dir / "000000.label", scan.shape[0])
    assert raw.shape == (124_668,) and raw.dtype == np.uint32
    semantic, instance = split_label(raw)
    readme_ids = [0, 1, 10, 40, 44, 48, 50, 51, 52, 60, 70, 71, 72, 80, 81, 99, 255]
    assert np.unique(semantic).tolist() == readme_ids
    assert np.array_equal(instance.astype(np.uint32) * 65536 + semantic, raw)
    mapping = _json_learning_map()
    train = read_training_labels(semantickitti_dir / "000000.label", scan.shape[0])
    assert np.array_equal(train, [mapping[int(s)] for s in semantic])


def test_label_count_and_size_errors_name_the_file(semantickitti_dir: Path, tmp_path: Path) -> None:
    src = (semantickitti_dir / "000000.label").read_bytes()
    short = tmp_path / "short.label"
    short.write_bytes(src[:-4])
    with pytest.raises(LabelError, match=r"short\.label: 124667 labels for a scan of 124668"):
        read_labels(short, 124_668)
    odd = tmp_path / "odd.label"
    odd.write_bytes(src[:-2])
    with pytest.raises(LabelError, match=r"odd\.label: size .* not a multiple of 4"):
        read_labels(odd)
    with pytest.raises(LabelError, match=r"missing\.label"):
        read_labels(tmp_path / "missing.label")


# -- layout --------------------------------------------------------------------------------------


def _write_scan(path: Path, n: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(n)
    rng.normal(size=(n, 4)).astype("<f4").tofile(path)


def _write_label(path: Path, n: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.full(n, 40, "<u4").tofile(path)


def _semantickitti_tree(root: Path) -> Path:
    seq = root / "sequences" / "00"
    for frame, n in ((0, 5), (1, 6), (2, 7), (3, 8)):
        _write_scan(seq / "velodyne" / f"{frame:06d}.bin", n)
    _write_label(seq / "labels" / "000000.label", 5)
    _write_label(seq / "labels" / "000001.label", 5)  # one short: does not fit its scan
    _write_label(seq / "labels" / "000003.label", 8)
    _write_label(seq / "labels" / "000009.label", 3)  # no scan
    (seq / "image_2").mkdir()
    (seq / "image_2" / "000000.png").write_bytes(b"")
    (seq / "times.txt").write_text("0.0\n1.036e-01\nbad\n")
    (seq / "velodyne" / "notes.txt").write_text("ignored")
    _write_scan(root / "sequences" / "11" / "velodyne" / "000000.bin", 4)
    (root / "sequences" / "12").mkdir()  # no velodyne: not a sequence
    return root


def test_pairing_reports_every_skipped_frame(tmp_path: Path) -> None:
    dataset = open_root(_semantickitti_tree(tmp_path / "sk"))
    assert dataset.sequences() == ["00", "11"]
    seq = dataset.pair_frames("00")
    assert seq.has_labels
    assert [(f.frame, f.label_path.name) for f in seq.frames] == [
        (0, "000000.label"),
        (3, "000003.label"),
    ]
    assert seq.frames[0].image_path.name == "000000.png" and seq.frames[1].image_path is None
    assert seq.frames[0].time_s == 0.0 and math.isnan(seq.frames[1].time_s)
    assert seq.frames[0].key == "00:000000"
    reasons = {s.frame: s.reason for s in seq.skipped}
    assert set(reasons) == {1, 2, 9}
    assert "000001.label: 5 labels for a scan of 6 points" in reasons[1]
    assert "000002.bin: no label file" in reasons[2]
    assert "000009.label: label file without a scan" in reasons[9]
    assert seq.problems and "times.txt:3: malformed time" in seq.problems[0]

    with_image = dataset.pair_frames("00", need_image=True)
    assert [f.frame for f in with_image.frames] == [0]
    assert "no image image_2/000003.png" in {s.frame: s.reason for s in with_image.skipped}[3]

    test_seq = dataset.pair_frames("11")
    assert not test_seq.has_labels and test_seq.frames[0].label_path is None
    assert not dataset.pair_frames("11", need_labels=True).frames


def test_open_root_errors(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="not found"):
        open_root(tmp_path / "none")
    root = _semantickitti_tree(tmp_path / "sk")
    with pytest.raises(SourceError, match="not at a sequence"):
        open_root(root / "sequences")


def test_times_and_poses(tmp_path: Path) -> None:
    times = tmp_path / "times.txt"
    times.write_text("0.000000e+00\n1.036594e-01\n\n")
    values, problems = read_times(times)
    assert values.tolist() == [0.0, 0.1036594] and problems == ()
    assert read_times(tmp_path / "absent.txt")[0].size == 0

    poses = tmp_path / "poses.txt"
    second = [1, 0, 0, 0.5, 0, 1, 0, -0.25, 0, 0, 1, 2.0]
    poses.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" + " ".join(map(str, second)) + "\n")
    out = read_poses(poses)
    assert out.shape == (2, 4, 4)
    assert np.array_equal(out[1][:3].ravel(), second) and np.array_equal(out[1][3], [0, 0, 0, 1])
    poses.write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(SourceError, match=r"poses.txt:1: expected 12"):
        read_poses(poses)


# -- calibration ---------------------------------------------------------------------------------

# KITTI odometry sequence 00's calib.txt values (public), as a test input.
P2 = [718.856, 0, 607.1928, 45.38225, 0, 718.856, 185.2157, -0.1130887, 0, 0, 1, 0.003779761]
TR = [
    4.276802385584e-04,
    -9.999672484946e-01,
    -8.084491683471e-03,
    -1.198459927713e-02,
    -7.210626507497e-03,
    8.081198471645e-03,
    -9.999413164504e-01,
    -5.403984729748e-02,
    9.999738645903e-01,
    4.859485810390e-04,
    -7.206933692422e-03,
    -2.921968648686e-01,
]


def _calib_text(skip: str = "") -> str:
    lines = []
    for key in ("P0", "P1", "P2", "P3", "Tr"):
        if key != skip:
            values = TR if key == "Tr" else P2
            lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in values))
    return "\n".join(lines) + "\n"


def test_calib(tmp_path: Path) -> None:
    path = tmp_path / "calib.txt"
    path.write_text(_calib_text())
    calib = read_calib(path)
    np.testing.assert_array_equal(calib.projections["P2"], np.reshape(P2, (3, 4)))
    np.testing.assert_array_equal(calib.velo_to_cam0[:3].ravel(), TR)
    # A point 10 m ahead of the Velodyne lands near the image centre, in front of the camera.
    u, v, w = calib.velo_to_image("P2") @ np.array([10.0, 0.0, 0.0, 1.0])
    assert w > 0 and 550 < u / w < 650 and 150 < v / w < 250
    path.write_text(_calib_text(skip="Tr"))
    with pytest.raises(CalibrationError, match=r"calib\.txt: missing line 'Tr:'"):
        read_calib(path)


@pytest.mark.parametrize(
    ("index", "value", "message"),
    [
        (0, 1e300, r"calib\.txt:3: P2: focal length fx = 1e\+300 px is outside"),
        (5, -718.856, r"calib\.txt:3: P2: focal length fy = -718\.856 px is outside"),
        (2, 1e9, r"calib\.txt:3: P2: principal point cx = 1e\+09 px is outside"),
        (3, 718.856 * 50, r"calib\.txt:3: P2: a baseline beyond 10 m"),
        (10, 0.0, r"calib\.txt:3: P2: the last row does not start 0 0 1"),
    ],
)
def test_calib_values_have_physical_bounds(
    tmp_path: Path, index: int, value: float, message: str
) -> None:
    """Finite numbers that no camera has are refused with the file, line and key."""
    path = tmp_path / "calib.txt"
    lines = _calib_text().splitlines()
    numbers = list(P2)
    numbers[index] = value
    lines[2] = "P2: " + " ".join(f"{v:.12e}" for v in numbers)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(CalibrationError, match=message):
        read_calib(path)
    far = list(TR)
    far[3] = 1e6  # Tr's x translation: a million metres
    path.write_text(
        _calib_text().replace(
            _calib_text().splitlines()[4], "Tr: " + " ".join(f"{v:.12e}" for v in far)
        )
    )
    with pytest.raises(CalibrationError, match=r"calib\.txt:5: Tr: a translation beyond 10 m"):
        read_calib(path)


# -- detection -----------------------------------------------------------------------------------


def test_detect_dataset(tmp_path: Path) -> None:
    sk = _semantickitti_tree(tmp_path / "sk")
    assert detect_dataset(sk) == "semantickitti"
    kitti = tmp_path / "k360"
    (kitti / "data_3d_raw" / "2013_05_28_drive_0000_sync").mkdir(parents=True)
    assert detect_dataset(kitti) == "kitti360"
    with pytest.raises(SourceError, match="not a known dataset layout"):
        detect_dataset(tmp_path / "sk" / "sequences")
    shutil.copytree(sk / "sequences", kitti / "sequences")
    with pytest.raises(SourceError, match="--dataset"):
        detect_dataset(kitti)


# -- label gather on the real frame ----------------------------------------------------------------


def _brute_force_winners(points: np.ndarray, h: int, w: int, up_deg: float, down_deg: float):
    """(H*W,) winning point per pixel (-1 empty) and (N,) pixel per point (-1 dropped)."""
    x, y, z = (points[:, k].astype(np.float64) for k in range(3))
    r = np.sqrt(x * x + y * y + z * z)
    range32 = r.astype(np.float32)
    up, down = math.radians(up_deg), math.radians(down_deg)
    row = np.floor((1 - (np.arcsin(z / r) - down) / (up - down)) * h)
    col = np.floor(0.5 * (1 + -np.arctan2(y, x) / math.pi) * w) % w
    inside = (row >= 0) & (row < h)
    pix = np.where(inside, row * w + col, -1).astype(np.int64)
    order = np.lexsort((np.arange(len(points)), range32, pix))  # by pixel, then range, then index
    first = np.ones(order.size, bool)
    first[1:] = pix[order][1:] != pix[order][:-1]
    winners = np.full(h * w, -1, np.int64)
    chosen = order[first & (pix[order] >= 0)]
    winners[pix[chosen]] = chosen
    return winners, pix


def test_gather_labels_real_frame_against_brute_force(semantickitti_dir: Path) -> None:
    points = read_scan(semantickitti_dir / "000000.bin")
    semantic, _ = split_label(read_labels(semantickitti_dir / "000000.label", len(points)))
    train = load_class_map().to_training(semantic)
    projection = SphericalProjection(64, 1024, 3.0, -25.0)
    pano = projection.project(points)
    out = gather_labels(pano, train)

    winners, pix = _brute_force_winners(points, 64, 1024, 3.0, -25.0)
    mapping = _json_learning_map()
    expected = np.array(
        [mapping[int(semantic[i])] if i >= 0 else 0 for i in winners], np.uint8
    ).reshape(64, 1024)
    assert out.label.dtype == np.uint8 and out.index.dtype == np.int32
    assert np.array_equal(out.index.ravel(), winners)
    assert np.array_equal(out.label, expected)
    # The frame has several labelled classes and empty pixels stay 0.
    assert len(np.unique(out.label[pano.valid])) >= 10
    assert not out.label[~pano.valid].any()

    # Every point's pixel (occluded ones too) and carrying the labels back.
    pixels = point_pixels(projection, points)
    assert np.array_equal(pixels, pix)
    assert int((pixels < 0).sum()) == pano.num_dropped
    back = carry_to_points(out.label, pixels)
    won = winners[winners >= 0]
    assert np.array_equal(back[won], train[won])  # a winning point gets its own label back
    assert not back[pixels < 0].any()


def test_gather_labels_rejects_wrong_counts() -> None:
    projection = SphericalProjection(4, 8)
    pano = projection.project(np.array([[5.0, 0.0, -0.5, 0.3]], np.float32))
    with pytest.raises(ValueError, match=r"need one per point"):
        gather_labels(pano, np.array([1, 2], np.uint8))
    with pytest.raises(ValueError, match="unsigned"):
        gather_labels(pano, np.array([1], np.int64))


def test_carry_to_points_by_hand() -> None:
    pred = np.array([[1, 2], [3, 4]], np.uint8)
    pixels = np.array([3, -1, 0, 0, 2], np.int32)
    assert carry_to_points(pred, pixels).tolist() == [4, 0, 1, 1, 3]
    assert carry_to_points(pred, pixels, fill=255).tolist() == [4, 255, 1, 1, 3]
    with pytest.raises(ValueError, match="pixel ids"):
        carry_to_points(pred, np.array([4], np.int32))


def test_read_frame_from_a_tree_of_the_real_frame(semantickitti_dir: Path, tmp_path: Path) -> None:
    seq = tmp_path / "sk" / "sequences" / "08"
    (seq / "velodyne").mkdir(parents=True)
    (seq / "labels").mkdir()
    shutil.copy(semantickitti_dir / "000000.bin", seq / "velodyne" / "000000.bin")
    shutil.copy(semantickitti_dir / "000000.label", seq / "labels" / "000000.label")
    frames = open_root(tmp_path / "sk").pair_frames("08")
    assert [f.frame for f in frames.frames] == [0] and not frames.skipped
    scan = read_frame(frames.frames[0])
    semantic = (np.fromfile(semantickitti_dir / "000000.label", "<u4") & 0xFFFF).tolist()
    mapping = _json_learning_map()
    assert scan.points.shape == (124_668, 4)
    assert np.array_equal(scan.labels, [mapping[s] for s in semantic])
    assert scan.unknown_ids == ()
    # A label file cut short after pairing (sizes are checked then) is refused when read.
    (seq / "labels" / "000000.label").write_bytes(
        (semantickitti_dir / "000000.label").read_bytes()[:-8]
    )
    with pytest.raises(LabelError, match="124666 labels for a scan of 124668"):
        read_frame(frames.frames[0])
    assert "124666 labels" in open_root(tmp_path / "sk").pair_frames("08").skipped[0].reason


# -- the SemanticKITTI source and its conversion -------------------------------------------------


def _gradient_image(width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 image whose colour varies smoothly with the pixel (bilinear is testable)."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    return np.stack([(u * 0.2) % 256, (v * 0.6) % 256, ((u + v) * 0.1) % 256], -1).astype(np.uint8)


def _real_tree(semantickitti_dir: Path, root: Path, sequences: tuple[str, ...]) -> Path:
    """A SemanticKITTI tree whose every sequence holds the real frame twice, an image_2 and calib."""
    import cv2

    for sequence in sequences:
        seq = root / "sequences" / sequence
        for sub in ("velodyne", "labels", "image_2"):
            (seq / sub).mkdir(parents=True)
        for frame in (0, 1):
            shutil.copy(semantickitti_dir / "000000.bin", seq / "velodyne" / f"{frame:06d}.bin")
            if int(sequence) <= 10:
                shutil.copy(
                    semantickitti_dir / "000000.label", seq / "labels" / f"{frame:06d}.label"
                )
            image = _gradient_image(1241, 376)
            cv2.imwrite(str(seq / "image_2" / f"{frame:06d}.png"), image[:, :, ::-1])
        if int(sequence) > 10:
            shutil.rmtree(seq / "labels")  # the test split has no labels
        (seq / "calib.txt").write_text(_calib_text())
        (seq / "times.txt").write_text("0.0\n0.103730\n")
    return root


def test_source_lists_the_official_split_and_skips_bad_label_files(tmp_path: Path) -> None:
    from mf360.datasets import open_source
    from mf360.shards.convert import ConvertConfig, make_plan

    root = tmp_path / "sk"
    for sequence, frames in (("00", 3), ("08", 2), ("11", 2)):
        for frame in range(frames):
            _write_scan(root / "sequences" / sequence / "velodyne" / f"{frame:06d}.bin", 5)
            if sequence != "11":
                _write_label(root / "sequences" / sequence / "labels" / f"{frame:06d}.label", 5)
    bad = root / "sequences" / "00" / "labels" / "000001.label"
    _write_label(bad, 4)  # does not fit its 5-point scan
    source = open_source(root)
    assert source.name == "semantickitti" and source.default_cameras == ()
    assert source.sequence_name("8") == "08"
    plan = make_plan(ConvertConfig(root=root, out_dir=tmp_path / "out", cameras=()), source)
    got = {(s.split, r.key) for s in plan.shards for r in s.frames}
    assert got == {
        ("train", "00:000000"),
        ("train", "00:000002"),
        ("val", "08:000000"),
        ("val", "08:000001"),
        ("test", "11:000000"),
        ("test", "11:000001"),
    }
    ((seq, frame, reason),) = [(s.sequence, s.frame, s.reason) for s in plan.skipped]
    assert (seq, frame) == ("00", 1) and str(bad) in reason and "4 labels for a scan of 5" in reason
    refs = {r.key: r for s in plan.shards for r in s.frames}
    assert refs["00:000000"].label_path == root / "sequences" / "00" / "labels" / "000000.label"
    assert refs["11:000000"].label_path is None
    assert source.read_point_attrs(refs["11:000000"], 5) == {}
    np.testing.assert_array_equal(
        source.read_point_attrs(refs["00:000000"], 5)["label"], [_json_learning_map()[40]] * 5
    )
    assert source.has_labels(["00"]) and not source.has_labels(["11"])


def test_image_2_from_calib_is_the_p2_tr_projection(tmp_path: Path) -> None:
    from mf360.datasets.semantickitti.cameras import image_2_camera

    calib = read_calib(_write_calib(tmp_path))
    cam = image_2_camera(calib.projections["P2"], calib.velo_to_cam0, 1241, 376)
    rng = np.random.default_rng(0)
    points = np.column_stack(
        [rng.uniform(3, 40, 200), rng.uniform(-10, 10, 200), rng.uniform(-2, 2, 200)]
    )
    uv, valid = cam.project_velo(points)
    homog = (
        np.array(P2).reshape(3, 4) @ calib.velo_to_cam0 @ np.column_stack([points, np.ones(200)]).T
    )
    want = (homog[:2] / homog[2]).T
    np.testing.assert_allclose(uv, want, rtol=0, atol=1e-9)
    inside = (
        (homog[2] > 0) & (np.floor(want[:, 0] + 0.5) >= 0) & (np.floor(want[:, 0] + 0.5) < 1241)
    )
    inside &= (np.floor(want[:, 1] + 0.5) >= 0) & (np.floor(want[:, 1] + 0.5) < 376)
    np.testing.assert_array_equal(valid, inside)
    assert valid.sum() > 20


def _write_calib(tmp_path: Path) -> Path:
    path = tmp_path / "calib.txt"
    path.write_text(_calib_text())
    return path


def test_convert_detects_semantickitti_and_samples_image_2_at_the_assumed_depth(
    semantickitti_dir: Path, tmp_path: Path
) -> None:
    import pyarrow.parquet as pq
    from click.testing import CliRunner
    from test_cameras import _remap_reference  # the bilinear reference of the perspective tests

    from mf360.cli import main
    from mf360.shards.record import column_to_numpy, read_specs

    root = _real_tree(semantickitti_dir, tmp_path / "sk", ("08",))
    out = tmp_path / "out"
    args = ["convert", str(root), "--out", str(out), "--width", "512", "--workers", "1"]
    result = CliRunner().invoke(main, [*args, "--cameras", "image_2", "--camera-mode", "panorama"])
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["options"]["dataset"] == "semantickitti"
    assert manifest["options"]["split"] == "official"
    assert manifest["splits"]["val"]["frames"] == 2 and manifest["splits"]["train"]["frames"] == 0
    assert manifest["cameras"]["names"] == ["image_2"]
    assert manifest["cameras"]["kinds"] == ["pinhole"]
    table = pq.read_table(out / manifest["splits"]["val"]["shards"][0]["file"])
    assert table["sequence"].to_pylist() == ["08", "08"]
    assert table["timestamp_ns"].to_pylist() == [0, 103_730_000]
    assert json.loads(table["image_files"][0].as_py()) == {
        "image_2": "sequences/08/image_2/000000.png"
    }
    specs = read_specs(table.schema)
    camera = column_to_numpy(table["camera"], specs["camera"])[0].astype(np.float64)
    camera_valid = column_to_numpy(table["camera_valid"], specs["camera_valid"])[0].astype(bool)

    # Every pixel is looked up 10 m along its centre ray (calibration only, never the scan) ...
    er, ec = np.mgrid[0:64, 0:512].reshape(2, -1)
    yaw = ((ec + 0.5) / 512 * 2 - 1) * np.pi
    pitch = np.radians(-25.0 + (1 - (er + 0.5) / 64) * 28.0)
    xyz = 10.0 * np.stack(
        [np.cos(pitch) * np.cos(-yaw), np.cos(pitch) * np.sin(-yaw), np.sin(pitch)], 1
    )
    homog = np.array(P2).reshape(3, 4) @ read_calib(_write_calib(tmp_path)).velo_to_cam0
    proj = homog @ np.column_stack([xyz, np.ones(len(xyz))]).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (proj[:2] / proj[2]).T
    col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
    seen = (proj[2] > 0) & (col >= 0) & (col < 1241) & (row >= 0) & (row < 376)
    # ... valid exactly where that point projects into image_2 ...
    np.testing.assert_array_equal(camera_valid.ravel(), seen)
    assert seen.sum() > 1000
    image = _gradient_image(1241, 376).astype(np.float64)
    inner = np.flatnonzero(seen & (uv[:, 0] >= 0) & (uv[:, 0] <= 1239) & (uv[:, 1] <= 374))
    # ... and takes the bilinear colour there.
    want, tolerance = _remap_reference(image, uv[inner][::5])
    got = camera.reshape(-1, 3)[inner][::5]
    assert np.all(np.abs(got - want) <= tolerance + 1e-6)
    assert not camera[~camera_valid].any()


def test_convert_cli_checks_semantickitti_cameras_and_sequences(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from mf360.cli import main

    root = tmp_path / "sk"
    _write_scan(root / "sequences" / "08" / "velodyne" / "000000.bin", 5)
    base = ["convert", str(root), "--out", str(tmp_path / "out")]
    result = CliRunner().invoke(main, [*base, "--cameras", "image_02"])
    assert result.exit_code == 2
    assert "unknown camera 'image_02'; semantickitti offers: image_2 (or none)" in result.output
    result = CliRunner().invoke(main, [*base, "--sequences", "9"])
    assert result.exit_code == 2
    assert "--sequences: no sequence 09 in the root; it has 08" in result.output
    result = CliRunner().invoke(main, [*base, "--channels", "intensity,label"])
    assert result.exit_code == 2 and "must include range_m" in result.output
    result = CliRunner().invoke(main, [*base, "--channels", "range_m,colour"])
    assert result.exit_code == 2 and "colour" in result.output
    result = CliRunner().invoke(main, [*base, "--dataset", "kitti360"])
    assert result.exit_code == 1 and "no calibration directory" in result.output


def test_convert_lidar_only_stores_official_training_labels_and_the_index(
    semantickitti_dir: Path, tmp_path: Path
) -> None:
    """`mf360 convert ROOT OUT --store-index` on SemanticKITTI: no camera columns, `label` is the
    learning map of each pixel's winning point's raw label (brute force), `index` that point."""
    import pyarrow.parquet as pq
    from click.testing import CliRunner

    from mf360.cli import main
    from mf360.shards.record import column_to_numpy, read_specs

    root = _real_tree(semantickitti_dir, tmp_path / "sk", ("08", "11"))
    out = tmp_path / "out"
    args = [
        "convert",
        str(root),
        "--out",
        str(out),
        "--width",
        "512",
        "--workers",
        "1",
        "--store-index",
    ]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    # --channels chooses what is stored; --store-index adds the index to it.
    chosen = tmp_path / "chosen"
    result = CliRunner().invoke(main, [*args[:3], str(chosen), *args[4:], "--channels", "range_m"])
    assert result.exit_code == 0, result.output
    options = json.loads((chosen / "manifest.json").read_text())["options"]
    assert options["channels"] == ["range_m", "index"]
    # Worker processes get a copy of the source: the same bytes as one process.
    parallel = tmp_path / "parallel"
    result = CliRunner().invoke(
        main, [*args[:3], str(parallel), *args[4:-3], "--workers", "2", "--store-index"]
    )
    assert result.exit_code == 0, result.output
    shards = sorted(out.glob("*/shard-*.parquet"))
    assert len(shards) == 2
    for shard in shards:
        assert (parallel / shard.relative_to(out)).read_bytes() == shard.read_bytes()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["options"]["cameras"] == []
    assert manifest["options"]["channels"] == ["range_m", "intensity", "height_m", "label", "index"]
    assert (manifest["splits"]["val"]["frames"], manifest["splits"]["test"]["frames"]) == (2, 2)
    # The class table travels with the labels: names and the official raw -> training map.
    assert manifest["classes"]["names"] == TRAINING_NAMES
    assert {
        int(k): v for k, v in manifest["classes"]["learning_map"].items()
    } == _json_learning_map()
    assert "semantic-kitti-api" in manifest["classes"]["source"]["repository"]

    points = read_scan(semantickitti_dir / "000000.bin")
    winners, _ = _brute_force_winners(points, 64, 512, 3.0, -25.0)
    raw = np.fromfile(semantickitti_dir / "000000.label", "<u4") & 0xFFFF
    mapping = _json_learning_map()
    want = np.array([mapping[int(raw[i])] if i >= 0 else 0 for i in winners], np.uint8)
    for split, labelled in (("val", True), ("test", False)):
        table = pq.read_table(out / manifest["splits"][split]["shards"][0]["file"])
        assert "camera" not in table.column_names and "camera_valid" not in table.column_names
        options = json.loads(table.schema.metadata[b"mf360.options"])
        assert options["classes"]["names"] == TRAINING_NAMES
        specs = read_specs(table.schema)
        assert specs["label"].dtype == "uint8" and specs["index"].dtype == "int32"
        labels = column_to_numpy(table["label"], specs["label"])
        index = column_to_numpy(table["index"], specs["index"])
        for row in range(2):
            np.testing.assert_array_equal(index[row].ravel(), winners)
            # Sequence 11 (official test split) has no labels: every pixel is 0 (ignore).
            np.testing.assert_array_equal(labels[row].ravel(), want if labelled else 0)
    assert len(np.unique(want)) >= 10


def test_convert_skips_a_semantickitti_frame_whose_label_file_is_cut_short(
    semantickitti_dir: Path, tmp_path: Path
) -> None:
    from mf360.shards.convert import ConvertConfig, run_conversion

    root = _real_tree(semantickitti_dir, tmp_path / "sk", ("08",))
    bad = root / "sequences" / "08" / "labels" / "000001.label"
    bad.write_bytes(bad.read_bytes()[:-4])
    result = run_conversion(
        ConvertConfig(root=root, out_dir=tmp_path / "out", width=256, workers=1)
    )
    (skip,) = result.skipped
    assert (skip.sequence, skip.frame) == ("08", 1)
    assert skip.reason == f"{bad}: 124667 labels for a scan of 124668 points (000001.bin)"
    assert result.manifest["splits"]["val"]["frames"] == 1


# -- the synthetic world in both layouts -------------------------------------------------------------


@pytest.fixture(scope="module")
def twin_worlds(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """One synthetic world (one frame per sequence, with image_00 / image_01) written twice: in the
    KITTI-360 layout and in the SemanticKITTI layout (`mf360 synth --layout semantickitti`)."""
    from mf360.synthetic.world import SynthConfig, generate_world

    base = tmp_path_factory.mktemp("twins")
    roots = []
    for layout in ("kitti360", "semantickitti"):
        config = SynthConfig(
            sequences=2, frames=1, image_size=200, perspective=True, workers=1, layout=layout
        )
        generate_world(base / layout, config)
        roots.append(base / layout)
    return roots[0], roots[1]


def _kitti360_training_ids() -> dict[int, int]:
    """KITTI-360 id -> mf360 training id, read from the data file (trainId + 1, 255 -> 0)."""
    text = resources.files("mf360").joinpath("data/kitti360_labels.json").read_text()
    return {
        e["id"]: 0 if e["trainId"] == 255 else e["trainId"] + 1 for e in json.loads(text)["labels"]
    }


def test_synthetic_semantickitti_converts_like_its_kitti360_twin(
    twin_worlds: tuple[Path, Path], tmp_path: Path
) -> None:
    """`image_2` of the SemanticKITTI layout is `image_00` of the KITTI-360 layout: the panorama-mode
    conversions agree byte for byte on every channel but the labels, and each label column is its
    own dataset's map of the winning point's label (brute force)."""
    import pyarrow.parquet as pq

    from mf360.shards.convert import ConvertConfig, run_conversion
    from mf360.shards.record import column_to_numpy, read_specs

    kitti, semantic = twin_worlds
    common = dict(width=512, camera_mode="panorama", workers=1)
    k_out, s_out = tmp_path / "k", tmp_path / "s"
    k_manifest = run_conversion(
        ConvertConfig(root=kitti, out_dir=k_out, cameras=("image_00",), **common)
    ).manifest
    s_manifest = run_conversion(
        ConvertConfig(root=semantic, out_dir=s_out, cameras=("image_2",), **common)
    ).manifest
    assert s_manifest["options"]["split"] == "official"
    assert {k: v["frames"] for k, v in s_manifest["splits"].items()} == {
        "train": 1,
        "val": 1,
        "test": 0,
    }

    def rows(out: Path, manifest: dict) -> dict[str, dict[str, np.ndarray]]:
        """Scan file (relative to the root) -> the frame's tensors."""
        found = {}
        for split in manifest["splits"].values():
            for entry in split["shards"]:
                table = pq.read_table(out / entry["file"])
                specs = read_specs(table.schema)
                for i, scan in enumerate(table["scan_file"].to_pylist()):
                    tensors = {c: column_to_numpy(table[c], specs[c])[i] for c in specs}
                    found[scan] = tensors
        return found

    k_rows, s_rows = rows(k_out, k_manifest), rows(s_out, s_manifest)
    assert len(k_rows) == len(s_rows) == 2
    sk_map, k_map = _json_learning_map(), _kitti360_training_ids()
    k_names = [n.replace(" ", "-") for n in k_manifest["classes"]["names"]]
    s_names = s_manifest["classes"]["names"]
    shared = {"unlabeled", "road", "sidewalk", "building", "car", "pole", "terrain", "person"}
    for (k_scan, k), (s_scan, s) in zip(
        sorted(k_rows.items()), sorted(s_rows.items()), strict=True
    ):
        assert (kitti / k_scan).read_bytes() == (semantic / s_scan).read_bytes()
        for name in ("range_m", "intensity", "height_m", "camera", "camera_valid"):
            np.testing.assert_array_equal(k[name], s[name], err_msg=name)
        assert k["camera_valid"].sum() > 1000
        points = read_scan(kitti / k_scan)
        winners, _ = _brute_force_winners(points, 64, 512, 3.0, -25.0)
        for root, scan, labels, mapping in (
            (kitti, k_scan, k["label"], k_map),
            (semantic, s_scan, s["label"], sk_map),
        ):
            label_file = (root / scan).parent.parent / "labels" / f"{Path(scan).stem}.label"
            raw = np.fromfile(label_file, "<u4") & 0xFFFF
            want = [mapping.get(int(raw[i]), 0) if i >= 0 else 0 for i in winners]
            np.testing.assert_array_equal(labels.ravel(), want)
        # Where both tables have the class, both columns name the same one.
        for kk, ss in zip(k["label"].ravel(), s["label"].ravel(), strict=True):
            if k_names[kk] in shared:
                assert s_names[ss] == k_names[kk]
        assert len(set(k["label"].ravel().tolist())) >= 6
