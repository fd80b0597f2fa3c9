"""Contract tests over every registry entry, the way timm's tests run over `list_models()`.

A new dataset, camera, channel, preset or fusion is tested here the moment it is registered: the
parameters are read from the registries themselves, not listed by hand.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from mf360.channels import CHANNELS, RESERVED_NAMES
from mf360.datasets import SOURCES, detect_dataset, open_source
from mf360.datasets.base import ClassTable, FrameSource, SourceError
from mf360.datasets.kitti360.cameras import CAMERAS

# -- datasets --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dataset_roots(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A small synthetic world in the layout of every registered dataset."""
    from mf360.synthetic.world import LAYOUTS, SynthConfig, generate_world

    missing = sorted(set(SOURCES) - set(LAYOUTS))
    assert missing == [], f"the synthetic world cannot write {missing}: add a layout"
    roots = {}
    for name in SOURCES:
        root = tmp_path_factory.mktemp(name) / "root"
        config = SynthConfig(
            sequences=1, frames=1, image_size=64, seed=0, workers=1, layout=name, perspective=True
        )
        generate_world(root, config)
        roots[name] = root
    return roots


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_a_dataset_is_detected_from_its_layout_and_refuses_an_empty_folder(
    name: str, dataset_roots: dict[str, Path], tmp_path: Path
) -> None:
    spec = SOURCES[name]
    assert spec.name == name and spec.layout
    assert detect_dataset(dataset_roots[name]) == name
    empty = tmp_path / "empty"
    empty.mkdir()
    assert spec.detect(empty) is False
    with pytest.raises(SourceError, match=str(empty)):
        spec.open(empty, True)


@pytest.mark.parametrize("name", sorted(SOURCES))
def test_a_dataset_source_keeps_the_frame_source_contract(
    name: str, dataset_roots: dict[str, Path]
) -> None:
    from mf360.cameras.model import RigCamera

    source = open_source(dataset_roots[name], name)
    assert isinstance(source, FrameSource) and source.name == name
    assert source.default_split in ("paper", "official")
    assert set(source.default_cameras) <= set(source.cameras())
    assert source.class_map is None or (
        isinstance(source.class_map, ClassTable) and source.class_map.names[0] == "unlabeled"
    )
    # The workers get a copy: the source must survive pickling.
    assert pickle.loads(pickle.dumps(source)).root == source.root
    (sequence,) = source.sequences()
    assert source.official_split(sequence) in ("train", "val", "test", None)
    cameras = source.cameras()[:1]
    listing = source.frames(sequence, cameras)
    assert listing.sequence == sequence and listing.frames and not listing.unpaired
    ref = listing.frames[0]
    assert set(ref.images) == set(cameras) and all(p.is_file() for p in ref.images.values())
    points, intensity = source.read_scan(ref)
    assert points.dtype == intensity.dtype == np.float32
    assert points.shape == (intensity.shape[0], 3) and points.shape[0] > 100
    attrs = source.read_point_attrs(ref, points.shape[0])
    for values in attrs.values():
        assert values.shape == (points.shape[0],)
    if "label" in attrs:
        assert attrs["label"].dtype == np.uint8 and source.class_map is not None
        assert attrs["label"].max() < source.class_map.num_classes
    group = source.calibration_group(ref)
    rig = source.rig_cameras(cameras, group)
    assert [cam.name for cam in rig] == list(cameras)
    assert all(isinstance(cam, RigCamera) for cam in rig)
    assert all(source.camera_kind(cam.name) in ("fisheye", "pinhole") for cam in rig)


# -- cameras ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kitti360_calibration(tmp_path_factory: pytest.TempPathFactory):
    from mf360.datasets.kitti360.calibration import load_calibration
    from mf360.synthetic import rig

    folder = tmp_path_factory.mktemp("calibration")
    for file, text in rig.calibration_texts(256).items():
        (folder / file).write_text(text)
    return load_calibration(folder)


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_a_camera_builds_a_placed_model_that_round_trips(name: str, kitti360_calibration) -> None:
    spec = CAMERAS[name]
    cam = spec.build(kitti360_calibration)
    assert cam.name == spec.name == name and spec.kind in ("fisheye", "pinhole") and spec.folder
    height, width = cam.image_size
    assert height > 0 and width > 0
    # The optical axis 10 m out lands in the image, and its ray comes back.
    axis_cam = np.array([[0.0, 0.0, 10.0]])
    uv, valid = cam.model.project(axis_cam)
    assert valid.all()
    rays, ok = cam.model.unproject(uv)
    assert ok.all()
    np.testing.assert_allclose(rays[0], [0.0, 0.0, 1.0], atol=1e-6)
    # The Velodyne -> camera transform is rigid.
    rot = cam.velo_to_cam[:3, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-6)


# -- channels --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(CHANNELS))
def test_a_channel_gathers_its_declared_array(name: str) -> None:
    from mf360.projection.spherical import SphericalProjection

    channel = CHANNELS[name]
    assert channel.name == name and name not in RESERVED_NAMES
    assert channel.kind in ("continuous", "categorical")
    assert not (channel.kind == "categorical" and channel.model_input)
    dtype = np.dtype(channel.dtype)
    assert np.array(channel.empty).astype(dtype) == channel.empty  # the empty value fits
    rng = np.random.default_rng(0)
    n = 4000
    azimuth, elevation = rng.uniform(-np.pi, np.pi, n), np.radians(rng.uniform(-24, 2, n))
    r = rng.uniform(2, 40, n)
    points = np.column_stack(
        [
            r * np.cos(elevation) * np.cos(azimuth),
            r * np.cos(elevation) * np.sin(azimuth),
            r * np.sin(elevation),
            rng.uniform(0, 1, n),
        ]
    ).astype(np.float32)
    pano = SphericalProjection(height=16, width=128).project(points)
    attrs = {"points": points, "label": rng.integers(1, 5, n).astype(np.uint8)}
    out = channel.gather_from(pano, attrs)
    assert out.shape == (16, 128) and out.dtype == dtype
    assert np.all(out[~pano.valid] == channel.empty)


# -- model presets and fusions ---------------------------------------------------------------------


def _presets() -> list[str]:
    from mf360.model.presets import PRESETS

    return sorted(PRESETS)


def _fusions() -> list[str]:
    from mf360.model.fusion import FUSIONS

    return [*sorted(FUSIONS), "none"]


@pytest.mark.parametrize("preset", _presets())
def test_a_preset_is_a_valid_config_with_a_parameter_count(preset: str) -> None:
    from mf360.model.presets import count_parameters, get_config

    config = get_config(preset)
    assert count_parameters(preset) > 0
    # Rectangular grids: the panorama and the camera image are whole numbers of patches.
    assert all(s % config.patch_size == 0 for s in config.lidar_size)
    assert all(s % config.camera_patch_size == 0 for s in config.camera_size)


@pytest.mark.parametrize("fusion", _fusions())
def test_a_fusion_trains_one_step_and_only_uses_the_camera_if_it_has_one(fusion: str) -> None:
    import torch

    from mf360.model.presets import build_model

    torch.manual_seed(0)
    model = build_model("tiny", fusion=fusion, lidar_size=(16, 64), camera_size=(16, 64))
    cfg = model.config
    g = torch.Generator().manual_seed(0)
    lidar = torch.randn(2, cfg.lidar_channels, *cfg.lidar_size, generator=g)
    camera = torch.randn(2, cfg.camera_channels, *cfg.camera_size, generator=g)
    out = model(lidar, None, camera, generator=torch.Generator().manual_seed(1))
    assert torch.isfinite(out.loss)
    out.loss.backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)
    other = model(lidar, None, torch.zeros_like(camera), noise=out.noise)
    assert torch.equal(other.mask, out.mask)
    if fusion == "none":
        torch.testing.assert_close(other.pred, out.pred, rtol=0, atol=0)
    else:
        assert not torch.equal(other.pred, out.pred)
