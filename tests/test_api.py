"""The public API (`mf360.open_dataset`, `load_model`, `forward_features`, `project_scan`,
`reconstruct`) against independent references, and every example of docs/api.md run as written."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from helpers.fakeshards import make_dataset
from torch.utils.data import DataLoader

import mf360
from mf360.shards.dataset import ShardDataset
from mf360.shards.manifest import read_manifest, shard_paths
from mf360.shards.reader import DataError
from mf360.shards.record import LIDAR_CHANNELS, column_to_numpy, read_specs

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder with `shards/` (fake dataset, several shards and row groups) and `run/` (2 steps)."""
    from mf360.train.config import TrainConfig
    from mf360.train.loop import train

    root = tmp_path_factory.mktemp("api")
    make_dataset(root / "shards", {"train": 24, "val": 8, "test": 8}, rows_per_shard=8)
    train(
        TrainConfig(
            shards_dir=str(root / "shards"),
            out_dir=str(root / "run"),
            epochs=1,
            max_steps=2,
            batch_size=2,
            device="cpu",
            num_workers=0,
            val_split=None,
            seed=0,
        )
    )
    return root


def brute_rows(shards: Path, split: str) -> pa.Table:
    """Every row of a split, shards concatenated in manifest order, with plain pyarrow."""
    manifest = read_manifest(shards)
    return pa.concat_tables(pq.read_table(p) for p in shard_paths(shards, manifest, split))


def test_import_loads_no_torch() -> None:
    code = "import sys, mf360; mf360.__version__; print('torch' in sys.modules, 'pyarrow' in sys.modules)"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert out.stdout.split() == ["False", "False"]
    assert {"open_dataset", "load_model", "project_scan", "reconstruct"} <= set(dir(mf360))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        mf360.nope  # noqa: B018


def test_importing_the_shards_package_loads_no_torch_nor_pyarrow() -> None:
    code = "import sys, mf360.shards; print('torch' in sys.modules, 'pyarrow' in sys.modules)"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert out.stdout.split() == ["False", "False"]


def test_view_matches_pyarrow(workdir: Path) -> None:
    shards = workdir / "shards"
    table = brute_rows(shards, "train")
    specs = read_specs(table.schema)
    view = mf360.open_dataset(shards, "train")
    assert len(view) == table.num_rows == 24
    for i in [0, 5, 8, 23, -1, 3]:  # across shards and row groups, backwards too
        row = i % len(view)
        frame = view[i]
        want = np.stack(
            [column_to_numpy(table.column(c).slice(row, 1), specs[c])[0] for c in LIDAR_CHANNELS]
        )
        assert frame["lidar"].dtype == np.float32 and frame["lidar"].shape == (3, 64, 256)
        np.testing.assert_array_equal(frame["lidar"], want)
        for c in ("camera", "camera_valid"):
            np.testing.assert_array_equal(
                frame[c], column_to_numpy(table.column(c).slice(row, 1), specs[c])[0]
            )
        assert frame["sample_id"] == row
        assert frame["frame"] == table.column("frame")[row].as_py()
        assert frame["sequence"] == table.column("sequence")[row].as_py()
    with pytest.raises(IndexError):
        view[24]
    view.close()


def test_view_dataloader_equals_streaming_loader(workdir: Path) -> None:
    view = mf360.open_dataset(workdir / "shards", "train")
    mapped = list(DataLoader(view, batch_size=4, num_workers=2))
    stream = view.iterable(batch_size=4, shuffle=False, drop_last=False)
    assert isinstance(stream, ShardDataset)
    streamed = list(DataLoader(stream, batch_size=None))
    assert len(mapped) == len(streamed) == 6
    for a, b in zip(mapped, streamed, strict=True):
        for key in ("lidar", "camera", "camera_valid", "sample_id", "frame"):
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, check_dtype=False)
        assert a["sequence"] == b["sequence"]


def test_view_refuses_damage_and_unknown_split(workdir: Path, tmp_path: Path) -> None:
    import shutil

    shards = tmp_path / "shards"
    shutil.copytree(workdir / "shards", shards)
    with pytest.raises(DataError, match=r"no split 'vall'.*\['test', 'train', 'val'\]"):
        mf360.open_dataset(shards, "vall")
    manifest = read_manifest(shards)
    path = shard_paths(shards, manifest, "train")[1]
    entry = manifest["splits"]["train"]["shards"][1]
    ends = entry["digests"]["row_group_ends"]
    data = bytearray(path.read_bytes())
    data[ends[0] + 100] ^= 0xFF  # inside row group 1, the footer untouched
    path.write_bytes(bytes(data))
    view = mf360.open_dataset(shards, "train")  # footers still match: opens
    view[8]  # row group 0 of shard 1 is intact
    with pytest.raises(DataError, match=rf"{re.escape(str(path))}: row group 1 differs"):
        view[8 + 4]


def test_missing_inputs_name_the_file(tmp_path: Path) -> None:
    from mf360.shards.manifest import ManifestError
    from mf360.train.checkpoint import CheckpointError

    with pytest.raises(
        ManifestError, match=rf"{re.escape(str(tmp_path / 'manifest.json'))}: no manifest"
    ):
        mf360.open_dataset(tmp_path, "train")
    with pytest.raises(
        CheckpointError, match=rf"{re.escape(str(tmp_path / 'checkpoint.pt'))}: no checkpoint"
    ):
        mf360.load_model(tmp_path)


def test_load_model_returns_checkpoint_stats(workdir: Path) -> None:
    from mf360.model import MaskedFusion360, ModelConfig
    from mf360.shards.normalize import NormStats
    from mf360.train.checkpoint import load_checkpoint

    state = load_checkpoint(workdir / "run" / "checkpoint.pt")
    for arg in (workdir / "run" / "checkpoint.pt", workdir / "run"):
        model, stats, config = mf360.load_model(arg)
        assert isinstance(model, MaskedFusion360) and not model.training
        assert stats == NormStats.from_dict(state["stats"])
        assert stats == NormStats.from_manifest(read_manifest(workdir / "shards"))
        assert config == ModelConfig.from_dict(state["model_config"])
        for k, v in state["model"].items():
            torch.testing.assert_close(model.state_dict()[k], v, rtol=0, atol=0)


def test_forward_features_patch_order(workdir: Path) -> None:
    from mf360.finetune.encoder import LidarEncoder
    from mf360.shards.normalize import normalize_camera, normalize_lidar

    model, stats, config = mf360.load_model(workdir / "run")
    view = mf360.open_dataset(workdir / "shards", "test")
    batch = next(iter(DataLoader(view, batch_size=2)))
    lidar, valid = normalize_lidar(batch["lidar"], stats)
    camera = normalize_camera(batch["camera"], batch["camera_valid"], stats)
    with torch.no_grad():
        feats = model.forward_features(lidar, valid, camera)
        # Reference 1: the masked encoder at ratio 0, unshuffled with its own ids_restore.
        latent, mask, ids_restore, _ = model.forward_encoder(lidar, 0.0)
        tokens = latent[:, 1:]
        unshuffled = torch.gather(tokens, 1, ids_restore[..., None].expand_as(tokens))
        # Reference 2: the fine-tuning encoder loaded from the same weights.
        encoder = LidarEncoder(config).eval()
        encoder.load_mae_state(model.state_dict())
        finetune = encoder(lidar)
        camera_ref = model.forward_camera(camera)
    rows, cols = feats.grid
    assert (rows, cols) == (64 // config.patch_size, 256 // config.patch_size)
    assert feats.lidar_tokens.shape == (2, rows * cols, config.encoder_dim)
    assert mask.sum() == 0
    torch.testing.assert_close(feats.lidar_tokens, unshuffled, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(feats.lidar_tokens, finetune, rtol=0, atol=0)
    torch.testing.assert_close(feats.camera_tokens, camera_ref, rtol=0, atol=0)
    assert model.forward_features(lidar).camera_tokens is None
    # `valid` zeroes the empty pixels: garbage there gives the same tokens.
    noisy = torch.where(valid, lidar, torch.full_like(lidar, 7.0))
    with torch.no_grad():
        again = model.forward_features(noisy, valid)
        squeezed = model.forward_features(noisy, valid[:, 0])  # (N, H, W) valid
    torch.testing.assert_close(again.lidar_tokens, feats.lidar_tokens, rtol=0, atol=0)
    torch.testing.assert_close(squeezed.lidar_tokens, feats.lidar_tokens, rtol=0, atol=0)
    with pytest.raises(ValueError, match="does not fit lidar"):
        model.forward_features(lidar, valid[:1])


def test_project_scan_pixel_formula() -> None:
    # Points at known angles; the pixel from DESIGN.md's convention written out here.
    h, w, up, down = 64, 1024, 3.0, -25.0
    az_deg = np.array([0.3, 80.0, -40.0, 179.0])  # off column edges
    el_deg = np.array([0.0, -10.0, 2.5, -24.9])
    r = np.array([10.0, 5.0, 20.0, 30.0])
    az, el = np.deg2rad(az_deg), np.deg2rad(el_deg)
    pts = np.stack(
        [
            r * np.cos(el) * np.cos(az),
            r * np.cos(el) * np.sin(az),
            r * np.sin(el),
            [0.1, 0.2, 0.3, 0.4],
        ],
        axis=1,
    ).astype(np.float32)
    pano = mf360.project_scan(pts, height=h, width=w, fov_up_deg=up, fov_down_deg=down)
    assert pano.range_m.shape == (h, w) and pano.valid.sum() == 4
    for k in range(4):
        row = math.floor((up - el_deg[k]) / (up - down) * h)
        col = math.floor((0.5 * (1.0 - az[k] / math.pi)) * w) % w
        assert pano.index[row, col] == k
        assert pano.range_m[row, col] == pytest.approx(r[k], rel=1e-5)


def test_reconstruct_matches_viz(workdir: Path) -> None:
    from mf360.viz.frames import read_frames
    from mf360.viz.recon import reconstruct_frames

    model, stats, _ = mf360.load_model(workdir / "run")
    shards = workdir / "shards"
    view = mf360.open_dataset(shards, "test")
    got = mf360.reconstruct(model, stats, [view[1], view[6]], seed=3)
    want = reconstruct_frames(
        model, stats, read_frames(shards, read_manifest(shards), "test", [1, 6]), seed=3
    )
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a.masked, b.masked)
        for p in ("with_camera", "without_camera"):
            np.testing.assert_array_equal(a.panoramas[p], b.panoramas[p])
            assert a.ms_ssim[p] == b.ms_ssim[p]


def doc_blocks() -> list[str]:
    text = (REPO / "docs" / "api.md").read_text(encoding="utf-8")
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_docs_api_examples_run(workdir: Path, monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    blocks = doc_blocks()
    assert len(blocks) >= 6
    monkeypatch.chdir(workdir)
    namespace: dict[str, object] = {"__name__": "__docs__"}
    for i, code in enumerate(blocks):
        try:
            exec(compile(code, f"docs/api.md block {i}", "exec"), namespace)
        except Exception as err:
            pytest.fail(f"docs/api.md python block {i} fails: {err!r}\n{code}")
    out = capsys.readouterr().out
    assert "torch.Size([4, 3, 64, 256]) torch.float32" in out
    assert namespace["feature_map"].shape[0] == 2  # type: ignore[union-attr]
    assert namespace["pano"].range_m.shape == (64, 1024)  # type: ignore[union-attr]
