"""The data model: channel registry, typed manifest, schema v2, and the bytes the redesign kept."""

from __future__ import annotations

import json
import re
import shutil
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mf360 import __version__
from mf360.channels import (
    CHANNELS,
    DEFAULT_STORED,
    LIDAR_INPUT,
    Channel,
    ChannelError,
    PanoramaField,
    channel,
    gather_channels,
)
from mf360.labels import point_pixels
from mf360.projection.spherical import SphericalProjection
from mf360.shards.manifest import (
    Manifest,
    ManifestError,
    ShardEntry,
    load_manifest,
    read_manifest,
)
from mf360.shards.record import (
    LIDAR_CHANNELS,
    SCHEMA_VERSION,
    TensorSpec,
    schema_cameras,
    schema_channels,
    tensor_specs,
)

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

import make_convert_digests as digests  # noqa: E402

FIXTURE = REPO / "tests" / "data" / "convert_digests_v1.json"


@pytest.fixture(scope="module")
def digest_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The fixture's synthetic world, regenerated with today's code."""
    fixture = json.loads(FIXTURE.read_text())
    return digests.make_world(tmp_path_factory.mktemp("dm") / "world", fixture["world"])


@pytest.mark.parametrize("name", sorted(json.loads(FIXTURE.read_text())["conversions"]))
def test_conversion_keeps_the_tensor_bytes_of_schema_v1(
    digest_world: Path, tmp_path: Path, name: str
) -> None:
    """Every tensor value the schema-v1 code wrote (tools/make_convert_digests.py) is unchanged."""
    expected = json.loads(FIXTURE.read_text())["conversions"][name]
    got = digests.tensor_digests(
        digests.convert(digest_world, tmp_path / name, expected["options"])
    )
    assert sorted(got) == sorted(expected["rows"])
    for key, columns in expected["rows"].items():
        assert {c: got[key][c] for c in columns} == columns, key


def _convert(world: Path, out: Path, **options: Any) -> Manifest:
    from mf360.shards.convert import ConvertConfig, run_conversion

    run_conversion(ConvertConfig(root=world, out_dir=out, workers=1, **options))
    return load_manifest(out)


def _scan(world: Path, sequence: str, frame: int) -> np.ndarray:
    from mf360.datasets.scan import read_scan

    return read_scan(
        world / "data_3d_raw" / sequence / "velodyne_points" / "data" / f"{frame:010d}.bin"
    )


def _one_step(data: Path, out: Path, **options: Any) -> Any:
    """A one-step CPU training run of the tiny preset on `data` (no validation)."""
    from mf360.train.config import TrainConfig

    return TrainConfig(
        shards_dir=str(data),
        out_dir=str(out),
        batch_size=2,
        epochs=1,
        max_steps=1,
        device="cpu",
        num_workers=0,
        val_split=None,
        **options,
    )


# -- the channel registry --------------------------------------------------------------------------


def test_registry_declares_every_channel_once() -> None:
    assert LIDAR_INPUT == ("range_m", "intensity", "height_m") == DEFAULT_STORED
    assert LIDAR_CHANNELS is LIDAR_INPUT
    assert [c.name for c in CHANNELS.values()] == list(CHANNELS)
    assert {n: CHANNELS[n].kind for n in ("label", "index")} == {
        "label": "categorical",
        "index": "categorical",
    }
    assert (CHANNELS["label"].dtype, CHANNELS["label"].empty) == ("uint8", 0)
    assert (CHANNELS["index"].dtype, CHANNELS["index"].empty) == ("int32", -1)
    assert not any(CHANNELS[n].model_input for n in ("label", "index"))
    assert CHANNELS["range_m"].axis_label == "range [m]"
    assert CHANNELS["intensity"].axis_label == "intensity"
    from mf360.train.eval.scores import METRICS

    # The evaluation's per-channel metrics are named from the registry, as before it.
    maes = [CHANNELS[n].masked_mae_metric for n in LIDAR_INPUT]
    assert maes == ["range_mae_masked_m", "intensity_mae_masked", "height_mae_masked_m"]
    assert METRICS[1:4] == tuple(maes)
    with pytest.raises(ChannelError, match="unknown channel 'rgb'; known: range_m"):
        channel("rgb")
    with pytest.raises(ChannelError, match="reserved"):
        Channel("camera", "", "uint8", "categorical", "x", PanoramaField("index"), 0)
    with pytest.raises(ChannelError, match="only a continuous channel"):
        Channel("ids", "", "uint8", "categorical", "x", PanoramaField("index"), 0, True)
    with pytest.raises(ChannelError, match="must include range_m"):
        tensor_specs(4, 8, channels=("intensity",))
    assert list(tensor_specs(4, 8, 2, 2, ("index", "range_m"))) == [
        "range_m",
        "index",
        "camera",
        "camera_valid",
    ]


def _brute_force_winners(projection: SphericalProjection, points: np.ndarray) -> np.ndarray:
    """(H, W) index of each pixel's winning point by a loop: nearest, ties to the lower index."""
    pixels = point_pixels(projection, points)  # the formula of record, per point
    r = np.sqrt((points[:, :3].astype(np.float64) ** 2).sum(axis=1)).astype(np.float32)
    best = np.full(projection.height * projection.width, -1, np.int64)
    for i in range(points.shape[0]):
        p = pixels[i]
        if p >= 0 and (best[p] < 0 or r[i] < r[best[p]]):
            best[p] = i
    return best.reshape(projection.height, projection.width)


def test_gather_takes_every_channel_from_the_winning_point() -> None:
    rng = np.random.default_rng(5)
    points = rng.normal(0.0, 8.0, (3000, 4)).astype(np.float32)
    points[:, 2] = rng.uniform(-3.0, 0.2, 3000)
    points[1500:1600] = points[1400:1500]  # exact duplicates: the lower index must win
    projection = SphericalProjection(16, 128)
    pano = projection.project(points)
    labels = rng.integers(1, 20, 3000).astype(np.uint8)
    got = gather_channels(pano, {"label": labels}, ["index", "label", "range_m", "height_m"])
    assert list(got) == ["range_m", "height_m", "label", "index"]  # registry order

    winners = _brute_force_winners(projection, points)
    seen = winners >= 0
    np.testing.assert_array_equal(got["index"], np.where(seen, winners, -1))
    np.testing.assert_array_equal(got["label"], np.where(seen, labels[winners], 0))
    np.testing.assert_array_equal(got["height_m"], np.where(seen, points[winners, 2], 0))
    assert got["label"].dtype == np.uint8 and got["index"].dtype == np.int32
    assert pano.channels(["label"], {"label": labels})["label"].tobytes() == got["label"].tobytes()

    with pytest.raises(ChannelError, match=r"channel label: needs the per-point attribute 'label'"):
        gather_channels(pano, {}, ["label"])
    with pytest.raises(ChannelError, match="one per point"):
        gather_channels(pano, {"label": labels[:10]}, ["label"])
    with pytest.raises(ChannelError, match="do not fit uint8"):
        gather_channels(pano, {"label": labels.astype(np.int64) + 300}, ["label"])


# -- shards: the stored channels, schema v2 ---------------------------------------------------------


@pytest.fixture(scope="module")
def index_conversion(digest_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("dm") / "index"
    _convert(digest_world, out, channels=("range_m", "intensity", "height_m", "index"))
    return out


def test_the_index_channel_points_at_each_pixels_winning_point(
    digest_world: Path, index_conversion: Path
) -> None:
    from mf360.shards.view import FrameView

    manifest = load_manifest(index_conversion)
    assert manifest.channels == ("range_m", "intensity", "height_m", "index")
    assert manifest.lidar_channels == LIDAR_INPUT
    assert "index" not in manifest["stats"]  # categorical: no statistics
    with FrameView(index_conversion, "train") as view:
        item = view[0]
        assert item["lidar"].shape == (3, 64, 1024) and item["index"].dtype == np.int32
        points = _scan(digest_world, item["sequence"], item["frame"])
        index = item["index"]
        seen = index >= 0
        np.testing.assert_array_equal(seen, item["lidar"][0] > 0)
        winner = points[index[seen]]
        r = np.sqrt((winner[:, :3].astype(np.float64) ** 2).sum(axis=1)).astype(np.float32)
        np.testing.assert_array_equal(item["lidar"][0][seen], r)
        np.testing.assert_array_equal(item["lidar"][1][seen], winner[:, 3])
        np.testing.assert_array_equal(item["lidar"][2][seen], winner[:, 2])
        batch = next(iter(view.iterable(2, shuffle=False, drop_last=False)))
    assert set(batch) >= {"lidar", "camera", "camera_valid", "index", "sample_id"}
    assert tuple(batch["index"].shape) == (2, 64, 1024)
    np.testing.assert_array_equal(batch["index"][0].numpy(), index)


def test_schema_v2_carries_channel_declarations_and_camera_names(index_conversion: Path) -> None:
    import pyarrow.parquet as pq

    (path,) = sorted(index_conversion.glob("train/*.parquet"))
    schema = pq.read_schema(path)
    assert schema.metadata[b"mf360.schema_version"] == b"2" and SCHEMA_VERSION == 2
    declared = schema_channels(schema)
    assert [d["name"] for d in declared] == ["range_m", "intensity", "height_m", "index"]
    for d in declared:
        decl = CHANNELS[d["name"]]
        assert (d["unit"], d["dtype"], d["kind"], d["doc"]) == (
            decl.unit,
            decl.dtype,
            decl.kind,
            decl.doc,
        )
    assert schema_cameras(schema) == ["image_02", "image_03"]
    assert schema.field("range_m").metadata[b"unit"] == b"m"
    assert schema.field("index").metadata[b"kind"] == b"categorical"
    manifest = load_manifest(index_conversion)
    assert [d["name"] for d in manifest["channels"]] == list(manifest.channels)
    assert manifest.cameras == ("image_02", "image_03")


# -- the typed manifest ------------------------------------------------------------------------------


def test_typed_manifest_reads_what_the_json_holds(index_conversion: Path) -> None:
    raw = json.loads((index_conversion / "manifest.json").read_text())
    manifest = load_manifest(index_conversion)
    assert manifest.raw == raw and read_manifest(index_conversion) == raw
    assert manifest.split_rows("train") == sum(s["rows"] for s in raw["splits"]["train"]["shards"])
    (entry,) = manifest.entries("train")
    assert isinstance(entry, ShardEntry) and entry.raw == raw["splits"]["train"]["shards"][0]
    assert (entry.file, entry.rows, entry.sha256) == (
        raw["splits"]["train"]["shards"][0]["file"],
        raw["splits"]["train"]["shards"][0]["rows"],
        raw["splits"]["train"]["shards"][0]["sha256"],
    )
    assert manifest.specs["index"] == TensorSpec((64, 1024), "int32")
    assert manifest.projection == SphericalProjection(64, 1024, 3.0, -25.0)
    assert manifest["options"]["channels"] == list(manifest.channels)
    with pytest.raises(ManifestError, match="no split 'bogus'; have train, val, test"):
        manifest.entries("bogus")


# -- old data: a clear "re-convert" -------------------------------------------------------------------


def _as_version_1(src: Path, dst: Path) -> Path:
    """A copy of a conversion whose shard says schema 1 (and whose manifest lists that shard)."""
    import pyarrow.parquet as pq

    from mf360.shards.verified_shard import describe_shard

    shutil.copytree(src, dst)
    (path,) = sorted(dst.glob("train/*.parquet"))
    table = pq.read_table(path)
    meta = dict(table.schema.metadata)
    meta[b"mf360.schema_version"] = b"1"
    del meta[b"mf360.channels"], meta[b"mf360.cameras"]
    pq.write_table(table.replace_schema_metadata(meta), path, row_group_size=16)
    manifest = json.loads((dst / "manifest.json").read_text())
    entry = manifest["splits"]["train"]["shards"][0]
    entry.update(describe_shard(path))
    (dst / "manifest.json").write_text(json.dumps(manifest))
    return path


def test_version_1_shards_and_manifests_ask_to_reconvert(
    index_conversion: Path, tmp_path: Path
) -> None:
    from click.testing import CliRunner

    from mf360.cli import main
    from mf360.shards.dataset import ShardDataset
    from mf360.shards.reader import DataError
    from mf360.shards.view import FrameView

    shard = _as_version_1(index_conversion, tmp_path / "v1shard")
    wanted = (
        rf"re-convert with this version \(mf360 {__version__} reads schema 2, {shard.name} has 1\)"
    )
    with pytest.raises(DataError, match=wanted):
        FrameView(tmp_path / "v1shard", "train")
    with pytest.raises(DataError, match=wanted):
        ShardDataset(tmp_path / "v1shard", "train", 2)

    result = CliRunner().invoke(
        main, ["train", str(tmp_path / "v1shard"), "--out", str(tmp_path / "r")]
    )
    assert result.exit_code == 1 and "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("Error")]
    assert len(errors) == 1 and re.search(wanted, errors[0]), result.output

    old = tmp_path / "v1manifest"
    shutil.copytree(index_conversion, old)
    manifest = json.loads((old / "manifest.json").read_text())
    manifest["schema_version"] = 1
    (old / "manifest.json").write_text(json.dumps(manifest))
    for args in (["inspect", str(old)], ["train", str(old), "--out", str(tmp_path / "run")]):
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 1, result.output
        assert "Traceback" not in result.output
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert len(lines) == 1 and re.search(
            rf"manifest\.json: re-convert with this version \(mf360 {__version__} reads schema 2, manifest\.json has 1\)",
            lines[0],
        ), result.output


# -- LiDAR-only shards (converted with --cameras none) -------------------------------------------------


def test_lidar_only_shards_stream_without_camera_and_train_only_a_lidar_only_model(
    tmp_path: Path,
) -> None:
    from helpers.fakeshards import make_dataset

    from mf360.shards.dataset import ShardDataset
    from mf360.shards.normalize import NormStats
    from mf360.shards.view import FrameView
    from mf360.train.config import TrainConfig
    from mf360.train.loop import TrainError, train

    data = tmp_path / "lidar_only"
    make_dataset(data, {"train": 8, "val": 4}, height=16, width=64, cameras=False)
    manifest = load_manifest(data)
    assert not manifest.has_camera and manifest.cameras == () and "camera" not in manifest["stats"]
    stats = NormStats.from_manifest(manifest)
    assert not stats.has_camera and stats.lidar_channels == LIDAR_INPUT
    assert NormStats.from_dict(stats.to_dict()) == stats
    with FrameView(data, "train") as view:
        assert set(view[0]) == {"lidar", "sample_id", "frame", "sequence"}
    batch = next(iter(ShardDataset(data, "train", 2)))
    assert "camera" not in batch and tuple(batch["lidar"].shape) == (2, 3, 16, 64)

    def config(out: str, fusion: str) -> TrainConfig:
        return _one_step(data, tmp_path / out, fusion=fusion)

    with pytest.raises(
        TrainError, match=r"no camera images .* only a LiDAR-only model .*--fusion none"
    ):
        train(config("fusion", "token"))
    train(config("lidar", "none"))
    assert (tmp_path / "lidar" / "checkpoint.pt").is_file()


# -- how to add a channel (docs/architecture.md), done in the test ----------------------------------------


def _elevation_deg(pano: Any, point_attrs: Any) -> np.ndarray:
    """Toy gather rule: elevation of the winning point above the sensor's horizontal plane, degrees."""
    winners = point_attrs["points"][pano.index[pano.valid], :3].astype(np.float64)
    out = np.zeros(pano.valid.shape, np.float32)
    out[pano.valid] = np.degrees(np.arcsin(winners[:, 2] / np.linalg.norm(winners, axis=1)))
    return out


def test_recipe_add_a_channel(digest_world: Path, tmp_path: Path) -> None:
    from mf360.channels import register_channel, unregister_channel
    from mf360.shards.normalize import NormStats
    from mf360.shards.view import FrameView
    from mf360.train.checkpoint import load_checkpoint
    from mf360.train.loop import train

    # 1. the declaration and its gather rule; 2. register it (a built-in one goes into CHANNELS
    # in mf360/channels.py); 3. convert with it. Nothing else changes.
    toy = Channel(
        "elevation_deg",
        "deg",
        "float32",
        "continuous",
        "elevation of the point above the sensor's horizontal plane, degrees; 0 where empty",
        _elevation_deg,
        0.0,
        model_input=True,
    )
    register_channel(toy)
    try:
        with pytest.raises(ChannelError, match="already declared"):
            register_channel(toy)
        assert "elevation_deg" not in LIDAR_INPUT  # the default model input stays the same
        height, width, fov_up, fov_down = 16, 256, 3.0, -25.0
        out = tmp_path / "toy"
        manifest = _convert(
            digest_world,
            out,
            height=height,
            width=width,
            channels=("elevation_deg", "range_m", "intensity", "height_m", "index"),
        )
        assert manifest.channels == ("range_m", "intensity", "height_m", "index", "elevation_deg")
        assert manifest.lidar_channels == (*LIDAR_INPUT, "elevation_deg")
        with FrameView(out, "train") as view:
            frames = [view[i] for i in range(len(view))]
        values = []
        for item in frames:
            elevation, valid = item["lidar"][3], item["index"] >= 0
            # Every pixel's elevation lies in its row's band (row 0 the highest).
            rows = np.nonzero(valid)[0]
            top = fov_up - rows * (fov_up - fov_down) / height
            assert np.all(elevation[valid] <= top + 1e-4)
            assert np.all(elevation[valid] >= top - (fov_up - fov_down) / height - 1e-4)
            assert np.all(elevation[~valid] == 0)
            # ... and is the winning point's.
            points = _scan(digest_world, item["sequence"], item["frame"])[item["index"][valid]]
            r = np.linalg.norm(points[:, :3].astype(np.float64), axis=1)
            expected = np.degrees(np.arcsin(points[:, 2] / r)).astype(np.float32)
            np.testing.assert_array_equal(elevation[valid], expected)
            values.append(elevation[valid].astype(np.float64))
        # Statistics (train split, valid pixels) and the model's input channel count follow.
        train_values = np.concatenate(values[: manifest.split_rows("train")])
        stats = manifest["stats"]["elevation_deg"]
        assert stats["mean"] == pytest.approx(train_values.mean(), rel=1e-9)
        assert stats["std"] == pytest.approx(train_values.std(), rel=1e-6)
        assert NormStats.from_manifest(manifest).lidar_channels[-1] == "elevation_deg"
        train(_one_step(out, tmp_path / "run"))
        state = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
        assert state["model_config"]["lidar_channels"] == 4
        assert state["stats"]["lidar_channels"][-1] == "elevation_deg"
        # A model of four inputs refuses data of three (before any shape error in the network).
        from mf360.train.checkpoint import CheckpointError, check_data

        check_data(state, manifest, "run")
        plain = _convert(digest_world, tmp_path / "plain", height=height, width=width)
        with pytest.raises(
            CheckpointError,
            match=r"elevation_deg, the data's model inputs are range_m, intensity, height_m$",
        ):
            check_data(state, plain, "run")
    finally:
        unregister_channel("elevation_deg")
    assert "elevation_deg" not in CHANNELS
    with pytest.raises(ChannelError, match=r"declared in mf360/channels\.py"):
        unregister_channel("range_m")


# -- how to add a camera (docs/architecture.md), here through a whole conversion ---------------------------


class MirroredPinhole:
    """Toy camera model: a pinhole whose image is mirrored left-right (u' = W - 1 - u)."""

    def __init__(self, matrix: np.ndarray, width: int, height: int) -> None:
        self.matrix, self.width, self.height = matrix, width, height

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from mf360.cameras.model import in_image

        p = np.asarray(points_cam, dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            front = np.isfinite(p).all(axis=1) & (p[:, 2] > 0)
            fx, cx, fy, cy = (
                self.matrix[0, 0],
                self.matrix[0, 2],
                self.matrix[1, 1],
                self.matrix[1, 2],
            )
            u = fx * p[:, 0] / p[:, 2] + cx
            v = fy * p[:, 1] / p[:, 2] + cy
        uv = np.stack([self.width - 1 - u, v], axis=1)
        uv[~front] = np.nan
        return uv, front & in_image(uv, self.width, self.height)

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from mf360.cameras.model import in_image

        uv = np.asarray(uv, dtype=np.float64)
        fx, cx, fy, cy = self.matrix[0, 0], self.matrix[0, 2], self.matrix[1, 1], self.matrix[1, 2]
        rays = np.stack(
            [(self.width - 1 - uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, np.ones(len(uv))], axis=1
        )
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return rays, np.isfinite(uv).all(axis=1) & in_image(uv, self.width, self.height)


def test_recipe_add_a_camera_converts_like_the_camera_it_mirrors(
    digest_world: Path, tmp_path: Path
) -> None:
    import cv2
    import pyarrow.parquet as pq

    from mf360.cameras.model import RigCamera
    from mf360.datasets.kitti360.cameras import CameraSpec, register_camera, unregister_camera

    # The toy camera sees what image_00 sees, mirrored: its images are image_00's flipped.
    world = tmp_path / "world"
    shutil.copytree(digest_world, world)
    for src in sorted(world.glob("data_2d_raw/*/image_00/data_rect/*.png")):
        dst = src.parents[2] / "toy_mirror" / "data_rect" / src.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(dst), cv2.imread(str(src))[:, ::-1])

    def build(calib: Any) -> RigCamera:
        intr = calib.perspective[0]
        rect = np.eye(4)
        rect[:3, :3] = intr.rect
        model = MirroredPinhole(intr.projection[:, :3], intr.width, intr.height)
        return RigCamera(9, "toy_mirror", model, rect @ calib.velo_to_cam(0), None)

    register_camera(CameraSpec("toy_mirror", "mirrored-pinhole", "data_rect", build, "toy"))
    try:
        got = {}
        for name in ("image_00", "toy_mirror"):
            manifest = _convert(
                world, tmp_path / name, camera_mode="panorama", cameras=(name,), width=512
            )
            assert manifest.cameras == (name,)
            (path,) = sorted((tmp_path / name).glob("train/*.parquet"))
            assert schema_cameras(pq.read_schema(path)) == [name]
            got[name] = pq.read_table(path, columns=["camera", "camera_valid"]).to_pylist()
    finally:
        unregister_camera("toy_mirror")
    for ref, toy in zip(got["image_00"], got["toy_mirror"], strict=True):
        ref_valid, toy_valid = (np.asarray(r["camera_valid"], np.uint8).ravel() for r in (ref, toy))
        assert ref_valid.any() and np.mean(ref_valid == toy_valid) > 0.999
        both = np.repeat((ref_valid & toy_valid).astype(bool), 3)
        diff = np.abs(
            np.asarray(ref["camera"], np.uint8).astype(int).ravel()
            - np.asarray(toy["camera"], np.uint8).astype(int).ravel()
        )[both]
        assert diff.max() <= 1 and np.mean(diff == 0) > 0.99  # bilinear of mirrored weights


def test_version_1_checkpoints_ask_to_reconvert(tmp_path: Path) -> None:
    import torch
    from click.testing import CliRunner
    from helpers.fakeshards import make_dataset

    from mf360.cli import main
    from mf360.train.checkpoint import state_digest
    from mf360.train.loop import train

    data = tmp_path / "data"
    make_dataset(data, {"train": 4, "val": 2, "test": 2}, height=16, width=64, camera_size=(16, 64))
    run = tmp_path / "run"
    train(_one_step(data, run))
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    state["schema_version"] = 1
    state["content_digest"] = state_digest(state)  # an intact checkpoint of the old schema
    torch.save(state, tmp_path / "old.pt")
    result = CliRunner().invoke(main, ["evaluate", str(tmp_path / "old.pt"), str(data)])
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    errors = [line for line in result.output.splitlines() if line.startswith("Error")]
    assert len(errors) == 1 and re.search(
        rf"old\.pt: re-convert with this version \(mf360 {__version__} reads schema 2, old\.pt has 1\)",
        errors[0],
    ), result.output


def test_inspect_and_pictures_of_lidar_only_shards(tmp_path: Path) -> None:
    from click.testing import CliRunner
    from helpers.fakeshards import make_dataset

    from mf360.cli import main

    data = tmp_path / "lidar_only"
    make_dataset(data, {"train": 4, "val": 2, "test": 2}, height=16, width=64, cameras=False)
    result = CliRunner().invoke(main, ["inspect", str(data)])
    assert result.exit_code == 0, result.output
    assert "camera    none (LiDAR-only shards)" in result.output
    assert "channels  range_m [m], intensity, height_m [m]" in result.output
    out = tmp_path / "png"
    result = CliRunner().invoke(main, ["visualize", str(data), "--split", "val", "--index", "0", "--out", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.output
    names = sorted(re.sub(r"^\d{4}_.*_\d{10}_", "", p.name) for p in out.glob("*.png"))
    assert names == ["height_m.png", "intensity.png", "overview.png", "range_m.png"]
