"""Evaluation: MS-SSIM against a reference written here, the no-camera pass, physical errors, CLI."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from click.testing import CliRunner
from fakeshards import make_dataset

from mf360.cli import main
from mf360.model import MAEOutput, patchify
from mf360.shards.dataset import ShardDataset
from mf360.shards.normalize import NormStats
from mf360.train.config import TrainConfig
from mf360.train.evaluate import Unprojection, evaluate_batches, sample_noise
from mf360.train.loop import train
from mf360.train.metrics import chamfer_m, ms_ssim


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("shards")
    make_dataset(
        out,
        {"train": 8, "val": 4, "test": 4},
        width=128,
        camera_size=(32, 128),
        rows_per_shard=8,
        row_group_size=2,
    )
    return out


# -- MS-SSIM -------------------------------------------------------------------------------


def reference_ms_ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Wang et al.'s MS-SSIM with the documented choices: inputs mapped by (v + 3) / 6 and clipped
    to [0, 1], Gaussian window sigma 1.5 (11 taps) with reflect padding, 3 scales, weights
    (0.0448, 0.2856, 0.3001) / sum, contrast terms on the unpadded interior, negatives clipped."""
    x, y = ((x + 3) / 6).clamp(0, 1).double(), ((y + 3) / 6).clamp(0, 1).double()
    taps = torch.arange(11, dtype=torch.float64) - 5
    g = torch.exp(-(taps**2) / (2 * 1.5**2))
    g = g / g.sum()
    c = x.shape[1]
    window = torch.outer(g, g).expand(c, 1, 11, 11)
    betas = torch.tensor([0.0448, 0.2856, 0.3001], dtype=torch.float64)
    betas = betas / betas.sum()
    c1, c2 = 0.01**2, 0.03**2
    terms = []
    for scale in range(3):
        xp, yp = F.pad(x, (5, 5, 5, 5), mode="reflect"), F.pad(y, (5, 5, 5, 5), mode="reflect")

        def blur(t: torch.Tensor) -> torch.Tensor:
            return F.conv2d(t, window, groups=c)

        mx, my = blur(xp), blur(yp)
        vx = (blur(xp * xp) - mx**2).clamp(min=0)
        vy = (blur(yp * yp) - my**2).clamp(min=0)
        cov = blur(xp * yp) - mx * my
        cs = (2 * cov + c2) / (vx + vy + c2)
        lum = (2 * mx * my + c1) / (mx**2 + my**2 + c1)
        if scale < 2:
            terms.append(cs[..., 5:-5, 5:-5].flatten(1).mean(1))
        else:
            terms.append((lum * cs).flatten(1).mean(1))
        x, y = F.avg_pool2d(x, 2), F.avg_pool2d(y, 2)
    stack = torch.stack(terms).clamp(min=0)  # [scales, N]
    return torch.prod(stack ** betas[:, None], dim=0)


def test_ms_ssim_matches_the_reference_on_64_row_panoramas() -> None:
    gen = torch.Generator().manual_seed(0)
    target = torch.randn(3, 3, 64, 256, generator=gen)
    recon = target + 0.3 * torch.randn(3, 3, 64, 256, generator=gen)
    recon[2] = torch.randn(3, 64, 256, generator=gen)  # unrelated image: low score
    got = ms_ssim(recon, target)
    want = reference_ms_ssim(recon, target)
    torch.testing.assert_close(got.double(), want, rtol=1e-4, atol=1e-5)
    assert torch.allclose(ms_ssim(target, target), torch.ones(3), atol=1e-5)
    assert got[2] < got[0]


def test_torchmetrics_defaults_refuse_64_rows_so_the_configuration_is_needed() -> None:
    from torchmetrics.functional.image import multiscale_structural_similarity_index_measure

    x = torch.rand(1, 3, 64, 256)
    with pytest.raises(ValueError):
        multiscale_structural_similarity_index_measure(x, x, data_range=1.0)


def test_ms_ssim_ignores_empty_pixels() -> None:
    gen = torch.Generator().manual_seed(1)
    target = torch.randn(2, 3, 64, 128, generator=gen)
    valid = torch.rand(2, 1, 64, 128, generator=gen) > 0.2
    recon = target + 0.2 * torch.randn(2, 3, 64, 128, generator=gen)
    garbage = torch.where(valid, recon, torch.full_like(recon, 50.0))
    torch.testing.assert_close(ms_ssim(garbage, target, valid), ms_ssim(recon, target, valid))


# -- physical errors ---------------------------------------------------------------------------


def test_chamfer_matches_brute_force() -> None:
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(70, 3)) + 0.1
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    want = 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean())
    assert chamfer_m(a, b) == pytest.approx(want, rel=1e-9)
    assert math.isnan(chamfer_m(a[:0], b))


class FakeModel(torch.nn.Module):
    """Stands in for MaskedFusion360: masks from the noise as MAE does; predicts the target
    ("perfect") or the normalised mean 0 ("mean"); records every call."""

    def __init__(self, width: int, mode: str) -> None:
        super().__init__()
        self.config = SimpleNamespace(
            mask_ratio=0.5, fusion="token", norm_pix_loss=False, patch_size=8
        )
        self.grid_size = (8, width // 8)
        self.num_patches = 8 * (width // 8)
        self.mode = mode
        self.calls: list[dict[str, torch.Tensor]] = []

    def patchify(self, x: torch.Tensor) -> torch.Tensor:
        return patchify(x, 8)

    def forward(
        self,
        lidar: torch.Tensor,
        valid: torch.Tensor,
        camera: torch.Tensor,
        mask_ratio: float,
        noise: torch.Tensor,
    ) -> MAEOutput:
        keep = round(noise.shape[1] * (1 - mask_ratio))
        mask = torch.ones_like(noise)
        mask.scatter_(1, torch.argsort(noise, dim=1)[:, :keep], 0.0)
        self.calls.append(
            {"camera": camera.clone(), "noise": noise.clone(), "mask": mask, "lidar": lidar.clone()}
        )
        target = patchify(lidar, 8)
        if self.mode == "perfect":
            pred = target
        elif self.mode == "perfect_norm_pix":
            pred = _norm_pix(target, patchify(valid.float().expand(-1, 3, -1, -1), 8))
        else:
            pred = torch.zeros_like(target)
        return MAEOutput(torch.zeros(()), pred, mask, noise)


def _norm_pix(target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """MAE's norm_pix_loss target per patch and channel over valid pixels (unbiased variance)."""
    out = torch.zeros_like(target)
    for n in range(target.shape[0]):
        for p in range(target.shape[1]):
            for c in range(3):
                v = target[n, p, c::3][weight[n, p, c::3] > 0]
                if len(v):
                    var = v.var(unbiased=True) if len(v) > 1 else torch.tensor(0.0)
                    out[n, p, c::3] = (target[n, p, c::3] - v.mean()) / torch.sqrt(var + 1e-6)
    return out


def _batches(data_dir: Path, split: str = "val") -> list[dict[str, Any]]:
    return list(ShardDataset(data_dir, split, 2, shuffle=False, drop_last=False))


def test_no_camera_pass_zeroes_the_camera_and_keeps_the_mask(data_dir: Path) -> None:
    from mf360.shards.manifest import read_manifest

    model = FakeModel(128, "mean")
    stats = NormStats.from_manifest(read_manifest(data_dir))
    evaluate_batches(model, _batches(data_dir), stats, torch.device("cpu"), seed=5)
    assert len(model.calls) == 4  # 2 batches x (with, without)
    for with_cam, without in zip(model.calls[::2], model.calls[1::2], strict=True):
        assert with_cam["camera"].abs().sum() > 0
        assert torch.count_nonzero(without["camera"]) == 0
        assert torch.equal(with_cam["mask"], without["mask"])
        assert torch.equal(with_cam["lidar"], without["lidar"])
        assert float(with_cam["mask"].mean()) == pytest.approx(0.5)


def test_masks_follow_the_sample_not_the_batch() -> None:
    a = sample_noise(torch.tensor([3, 7, 9]), 64, seed=1)
    b = sample_noise(torch.tensor([9, 3]), 64, seed=1)
    assert torch.equal(a[0], b[1]) and torch.equal(a[2], b[0])
    assert not torch.equal(a[0], sample_noise(torch.tensor([3]), 64, seed=2)[0])


def test_perfect_and_mean_predictions_score_as_computed_by_hand(data_dir: Path) -> None:
    from mf360.shards.manifest import read_manifest

    manifest = read_manifest(data_dir)
    stats = NormStats.from_manifest(manifest)
    unproj = Unprojection.from_manifest(manifest)
    batches = _batches(data_dir)
    perfect = evaluate_batches(
        FakeModel(128, "perfect"), batches, stats, torch.device("cpu"), unprojection=unproj
    ).summary()
    for p in ("with_camera", "without_camera"):
        assert perfect[p]["ms_ssim"] == pytest.approx(1.0, abs=1e-5)
        assert perfect[p]["range_mae_m"] == pytest.approx(0.0, abs=1e-4)
        assert perfect[p]["chamfer_m"] == pytest.approx(0.0, abs=1e-4)
        assert perfect[p]["frames"] == 4

    model = FakeModel(128, "mean")
    mean = evaluate_batches(
        model, batches, stats, torch.device("cpu"), unprojection=unproj
    ).summary()["with_camera"]
    # By hand: masked valid pixels predicted at the train mean.
    errs, ints = [], []
    for batch, call in zip(batches, model.calls[::2], strict=True):
        phys = batch["lidar"].numpy()
        pix = (
            call["mask"]
            .reshape(-1, 8, 16)
            .repeat_interleave(8, 1)
            .repeat_interleave(8, 2)
            .numpy()
            .astype(bool)
        )
        pix &= phys[:, 0] > 0
        errs.append(np.abs(phys[:, 0][pix] - stats.lidar_mean[0]))
        ints.append(np.abs(phys[:, 1][pix] - stats.lidar_mean[1]))
    assert mean["range_mae_m"] == pytest.approx(np.concatenate(errs).mean(), rel=1e-5)
    assert mean["intensity_mae"] == pytest.approx(np.concatenate(ints).mean(), rel=1e-5)
    assert mean["ms_ssim"] < 0.95
    assert mean["chamfer_m"] > 0.5


def test_unprojected_points_fall_back_into_their_pixels(data_dir: Path) -> None:
    from mf360.shards.manifest import read_manifest

    unproj = Unprojection.from_manifest(read_manifest(data_dir))
    rng = np.random.default_rng(3)
    range_m = rng.uniform(2, 50, (64, 128))
    pixels = rng.random((64, 128)) < 0.3
    pts = unproj.points(range_m, pixels)
    # DESIGN.md: yaw = -atan2(y, x), col = floor(0.5 (1 + yaw / pi) W); row from pitch over 3 .. -25 deg.
    yaw = -np.arctan2(pts[:, 1], pts[:, 0])
    col = np.floor(0.5 * (1 + yaw / np.pi) * 128).astype(int)
    r = np.linalg.norm(pts, axis=1)
    pitch = np.arcsin(pts[:, 2] / r)
    fov_down, fov = np.deg2rad(-25.0), np.deg2rad(28.0)
    row = np.floor((1 - (pitch - fov_down) / fov) * 64).astype(int)
    want_row, want_col = np.nonzero(pixels)
    np.testing.assert_array_equal(row, want_row)
    np.testing.assert_array_equal(col, want_col)
    np.testing.assert_allclose(r, range_m[pixels], rtol=1e-5)


# -- CLI -----------------------------------------------------------------------------------


def test_evaluate_cli_writes_the_papers_table(data_dir: Path, tmp_path: Path) -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _evaluate_cli(data_dir, tmp_path)
    finally:
        torch.set_num_threads(threads)


def _evaluate_cli(data_dir: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    train(
        TrainConfig(
            shards_dir=str(data_dir),
            out_dir=str(run),
            epochs=1,
            max_steps=2,
            batch_size=2,
            device="cpu",
            num_workers=0,
            val_split=None,
        )
    )
    result = CliRunner().invoke(
        main,
        [
            "evaluate",
            str(run),
            str(data_dir),
            "--split",
            "val",
            "--split",
            "test",
            "--device",
            "cpu",
            "--batch-size",
            "2",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "with camera features" in result.output and "without camera features" in result.output
    with open(run / "eval.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["metric", "input", "val", "test"]
    ssim = {r["input"]: r for r in rows if r["metric"] == "ms_ssim"}
    assert set(ssim) == {"with camera features", "without camera features"}
    for r in ssim.values():
        assert 0.0 <= float(r["val"]) <= 1.0 and 0.0 <= float(r["test"]) <= 1.0
    report = json.loads((run / "eval.json").read_text())
    assert report["results"]["test"]["without_camera"]["frames"] == 4
    assert report["results"]["val"]["with_camera"]["chamfer_m"] > 0

    other = tmp_path / "other"
    make_dataset(
        other,
        {"train": 2, "val": 2},
        width=64,
        camera_size=(32, 64),
        rows_per_shard=2,
        row_group_size=2,
    )
    result = CliRunner().invoke(
        main, ["evaluate", str(run / "checkpoint.pt"), str(other), "--device", "cpu"]
    )
    assert result.exit_code != 0
    assert "trained on range_m" in result.output


def test_norm_pix_predictions_are_mapped_back_with_the_patch_statistics(data_dir: Path) -> None:
    from mf360.shards.manifest import read_manifest

    stats = NormStats.from_manifest(read_manifest(data_dir))
    model = FakeModel(128, "perfect_norm_pix")
    model.config.norm_pix_loss = True
    out = evaluate_batches(model, _batches(data_dir)[:1], stats, torch.device("cpu")).summary()[
        "with_camera"
    ]
    assert out["range_mae_m"] == pytest.approx(0.0, abs=1e-3)
    assert out["ms_ssim"] == pytest.approx(1.0, abs=1e-4)
