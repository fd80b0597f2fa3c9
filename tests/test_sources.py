"""Dataset sources: the registry and detection, KITTI-360's class table and label files.

References are written here: the KITTI-360 ids and Cityscapes training classes of
kitti360Scripts' `labels.py` as listed in the project's notes, and label files written by the test.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from mf360.sources import FrameRef, FrameSkip, FrameSource, SourceError, open_source
from mf360.sources.kitti360 import Kitti360Source
from mf360.sources.kitti360_labels import load_kitti360_classes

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
