"""Evaluation: masked MS-SSIM against references written here, controls, baselines, errors, CLI."""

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
from helpers.fakeshards import make_dataset

from mf360.cli import main
from mf360.model import MAEOutput, patchify
from mf360.shards.dataset import ShardDataset
from mf360.shards.normalize import NormStats
from mf360.train.baselines import copy_baseline, interp_baseline
from mf360.train.config import TrainConfig
from mf360.train.eval.inputs import CAMERA_INPUTS, INPUTS, paired_batches
from mf360.train.eval.passes import masked_patch_matrix, sample_noise
from mf360.train.eval.scores import Unprojection, evaluate_batches
from mf360.train.loop import train
from mf360.train.metrics import (
    chamfer_m,
    check_ssim_size,
    ms_ssim_authors,
    ms_ssim_full_image,
    ms_ssim_masked,
)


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

BETAS = np.array([0.0448, 0.2856, 0.3001]) / sum([0.0448, 0.2856, 0.3001])


def _unit(x: torch.Tensor) -> torch.Tensor:
    return ((x.double() + 3) / 6).clamp(0, 1)


def msssim_by_pytorch_msssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Independent check with pytorch-msssim's per-scale `_ssim` (valid convolution) on images
    padded as documented (columns wrapped, rows reflected, 5 px), plain 2x2 average pooling,
    channels averaged per scale, relu, weighted product over 3 scales."""
    ssim_module = pytest.importorskip("pytorch_msssim.ssim", reason="dev extra pytorch-msssim")
    _fspecial_gauss_1d, _ssim = ssim_module._fspecial_gauss_1d, ssim_module._ssim

    x, y = _unit(x), _unit(y)
    win = _fspecial_gauss_1d(11, 1.5).double().repeat(x.shape[1], 1, 1, 1)
    terms = []
    for scale in range(3):
        pad = [
            F.pad(F.pad(t, (5, 5, 0, 0), mode="circular"), (0, 0, 5, 5), mode="reflect")
            for t in (x, y)
        ]
        ssim, cs = _ssim(pad[0], pad[1], data_range=1.0, win=win, size_average=False)
        terms.append((ssim if scale == 2 else cs).mean(dim=1).clamp(min=0))
        x, y = F.avg_pool2d(x, 2), F.avg_pool2d(y, 2)
    return torch.prod(torch.stack(terms) ** torch.tensor(BETAS)[:, None], dim=0)


def masked_msssim_brute_force(x, y, valid, score) -> np.ndarray:
    """The documented definition with explicit loops: validity-weighted 2x2 pooling of images
    and weights, Gaussian windows over valid taps only around every scored pixel (row index
    reflected, column wrapped), SSIM / cs averaged over scored pixels by weight."""
    x, y = _unit(x).numpy(), _unit(y).numpy()
    v = valid.double().numpy()[:, 0]
    m = (score & valid).double().numpy()[:, 0]
    taps = np.exp(-((np.arange(11) - 5) ** 2) / (2 * 1.5**2))
    g = np.outer(taps / taps.sum(), taps / taps.sum())
    c1, c2 = 0.01**2, 0.03**2
    n, c = x.shape[:2]
    out = np.zeros(n)
    for i in range(n):
        xi, yi, vi, mi = x[i], y[i], v[i], m[i]
        total = 1.0
        for scale in range(3):
            h, w = vi.shape
            acc, weight = 0.0, 0.0
            for r, col in zip(*np.nonzero(mi), strict=True):
                rows = np.array(
                    [abs(r + d) if r + d < h else 2 * (h - 1) - (r + d) for d in range(-5, 6)]
                )
                cols = (col + np.arange(-5, 6)) % w
                gw = g * vi[np.ix_(rows, cols)]
                gw = gw / gw.sum()
                for ch in range(c):
                    a, b = xi[ch][np.ix_(rows, cols)], yi[ch][np.ix_(rows, cols)]
                    ma, mb = (gw * a).sum(), (gw * b).sum()
                    va = max((gw * a * a).sum() - ma**2, 0)
                    vb = max((gw * b * b).sum() - mb**2, 0)
                    cov = (gw * a * b).sum() - ma * mb
                    cs = (2 * cov + c2) / (va + vb + c2)
                    val = cs * (2 * ma * mb + c1) / (ma**2 + mb**2 + c1) if scale == 2 else cs
                    acc += mi[r, col] * val
                weight += mi[r, col] * c
            total *= max(acc / weight, 0.0) ** BETAS[scale]
            if scale < 2:

                def pool(t, h=h, w=w):
                    return t.reshape(t.shape[0], h // 2, 2, w // 2, 2).sum(axis=(2, 4))

                vs = pool(vi[None])[0]
                xi = pool(xi * vi) / np.maximum(vs, 1e-300)
                yi = pool(yi * vi) / np.maximum(vs, 1e-300)
                mi = pool(mi[None])[0] / 4
                vi = vs / 4
        out[i] = total
    return out


def test_ms_ssim_masked_with_everything_scored_matches_pytorch_msssim() -> None:
    gen = torch.Generator().manual_seed(0)
    target = torch.randn(3, 3, 64, 256, generator=gen)
    recon = target + 0.3 * torch.randn(3, 3, 64, 256, generator=gen)
    recon[2] = torch.randn(3, 64, 256, generator=gen)  # unrelated image: low score
    everything = torch.ones(3, 1, 64, 256, dtype=torch.bool)
    got = ms_ssim_masked(recon, target, everything, everything)
    want = msssim_by_pytorch_msssim(recon, target)
    torch.testing.assert_close(got.double(), want, rtol=2e-4, atol=2e-5)
    torch.testing.assert_close(ms_ssim_full_image(recon, target, everything), got)
    assert torch.allclose(
        ms_ssim_masked(target, target, everything, everything), torch.ones(3), atol=1e-5
    )
    assert got[2] < 0.5 < got[0]


def test_ms_ssim_masked_matches_the_brute_force_definition() -> None:
    gen = torch.Generator().manual_seed(4)
    target = torch.randn(2, 2, 24, 32, generator=gen)
    recon = target + 0.5 * torch.randn(2, 2, 24, 32, generator=gen)
    valid = torch.rand(2, 1, 24, 32, generator=gen) > 0.25
    masked = torch.zeros(2, 1, 24, 32, dtype=torch.bool)
    masked[0, :, :8, 8:16] = True
    masked[0, :, 16:, 24:] = True  # touches the bottom rows and wraps around the right edge
    masked[1, :, 8:16, :8] = True
    got = ms_ssim_masked(recon, target, valid, masked).double().numpy()
    want = masked_msssim_brute_force(recon, target, valid, masked)
    np.testing.assert_allclose(got, want, rtol=1e-4)


def test_ms_ssim_masked_never_looks_at_empty_pixels_or_far_visible_ones() -> None:
    gen = torch.Generator().manual_seed(1)
    target = torch.randn(2, 3, 64, 128, generator=gen)
    valid = torch.rand(2, 1, 64, 128, generator=gen) > 0.2
    recon = target + 0.2 * torch.randn(2, 3, 64, 128, generator=gen)
    masked = torch.zeros(2, 1, 64, 128, dtype=torch.bool)
    masked[..., 16:32, 32:48] = True
    base = ms_ssim_masked(recon, target, valid, masked)
    # Empty pixels: any value in the reconstruction or the target, the same score.
    junk_r = torch.where(valid, recon, torch.full_like(recon, 50.0))
    junk_t = torch.where(valid, target, torch.full_like(target, -7.0))
    torch.testing.assert_close(ms_ssim_masked(junk_r, junk_t, valid, masked), base)
    # Pixels far (beyond every scale's window) from the masked block do not count.
    far = recon.clone()
    far[..., :, 96:] = 9.0
    torch.testing.assert_close(ms_ssim_masked(far, target, valid, masked), base)
    assert float(ms_ssim_full_image(far, target, valid)[0]) < float(
        ms_ssim_full_image(recon, target, valid)[0]
    )
    # No masked valid pixel: not scored.
    assert torch.isnan(ms_ssim_masked(recon, target, valid, torch.zeros_like(masked))).all()


def test_torchmetrics_defaults_refuse_64_rows_so_the_configuration_is_needed() -> None:
    from torchmetrics.functional.image import multiscale_structural_similarity_index_measure

    x = torch.rand(1, 3, 64, 256)
    with pytest.raises(ValueError):
        multiscale_structural_similarity_index_measure(x, x, data_range=1.0)
    with pytest.raises(ValueError, match="at least 24 x 24"):
        check_ssim_size(16, 256)


def test_authors_protocol_scores_the_masked_patch_matrix_in_masking_order() -> None:
    from torchmetrics.functional.image import multiscale_structural_similarity_index_measure

    gen = torch.Generator().manual_seed(2)
    patches = torch.randn(2, 400, 192, generator=gen)
    noise = torch.rand(2, 400, generator=gen)
    mask = torch.zeros(2, 400)
    for i in range(2):
        mask[i, torch.argsort(noise[i])[200:]] = 1  # as MAE: the highest-noise half is masked
    got = masked_patch_matrix(patches, noise, mask)
    for i in range(2):
        order = [j for j in torch.argsort(noise[i]).tolist() if mask[i, j] == 1]
        torch.testing.assert_close(got[i], patches[i, order])
    pred = got + 0.3 * torch.randn(got.shape, generator=gen)
    scores = ms_ssim_authors(pred, got)
    want = multiscale_structural_similarity_index_measure(got[1][None, None], pred[1][None, None])
    assert float(scores[1]) == pytest.approx(float(want), rel=1e-6)
    assert torch.isnan(ms_ssim_authors(pred[:, :64], got[:, :64])).all()  # too small for 5 scales


# -- baselines -----------------------------------------------------------------------------


def _baselines_brute_force(lidar, masked, valid):
    x = lidar.numpy()
    src = (valid & ~masked).numpy()[:, 0]
    m = masked.numpy()[:, 0]
    copy, interp = x.copy(), x.copy()
    n, _, h, w = x.shape
    for i in range(n):
        for r in range(h):
            cols = np.nonzero(src[i, r])[0]
            for j in np.nonzero(m[i, r])[0]:
                if len(cols) == 0:
                    copy[i, :, r, j] = interp[i, :, r, j] = 0.0
                    continue
                dl = min((j - k) % w for k in cols)
                dr = min((k - j) % w for k in cols)
                left, right = (j - dl) % w, (j + dr) % w
                copy[i, :, r, j] = x[i, :, r, left if dl <= dr else right]
                if left == right:
                    interp[i, :, r, j] = x[i, :, r, left]
                else:
                    interp[i, :, r, j] = (x[i, :, r, left] * dr + x[i, :, r, right] * dl) / (
                        dl + dr
                    )
    return copy, interp


def test_baselines_match_a_brute_force_reference_on_a_tiny_panorama() -> None:
    gen = torch.Generator().manual_seed(3)
    lidar = torch.randn(2, 3, 5, 12, generator=gen)
    valid = torch.rand(2, 1, 5, 12, generator=gen) > 0.3
    masked = torch.rand(2, 1, 5, 12, generator=gen) > 0.5
    masked[0, :, 2] = True  # a row without any source
    masked[1, :, 3] = True
    masked[1, :, 3, 7] = False
    valid[1, :, 3, 7] = True  # a row with exactly one source
    masked[1, :, 4, :3] = True  # masked run across the wrap-around
    masked[1, :, 4, 9:] = True
    copy_want, interp_want = _baselines_brute_force(lidar, masked, valid)
    np.testing.assert_allclose(
        copy_baseline(lidar, masked, valid).numpy(), copy_want, rtol=1e-6, atol=1e-6
    )
    np.testing.assert_allclose(
        interp_baseline(lidar, masked, valid).numpy(), interp_want, rtol=1e-5, atol=1e-6
    )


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
        zero_camera_tokens: bool = False,
    ) -> MAEOutput:
        keep = round(noise.shape[1] * (1 - mask_ratio))
        mask = torch.ones_like(noise)
        mask.scatter_(1, torch.argsort(noise, dim=1)[:, :keep], 0.0)
        self.calls.append(
            {
                "camera": None if camera is None else camera.clone(),
                "zero_tokens": zero_camera_tokens,
                "noise": noise.clone(),
                "mask": mask,
                "lidar": lidar.clone(),
            }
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


def test_controls_change_only_the_camera_and_keep_the_masks(data_dir: Path) -> None:
    from mf360.shards.manifest import read_manifest

    stats = NormStats.from_manifest(read_manifest(data_dir))

    def make() -> Any:
        return iter(_batches(data_dir))

    batches, offset = paired_batches(make, 4)
    batches = list(batches)
    model = FakeModel(128, "mean")
    evaluate_batches(model, batches, stats, torch.device("cpu"), inputs=CAMERA_INPUTS, seed=5)
    assert offset == 2 and len(model.calls) == 2 * len(CAMERA_INPUTS)
    mean = torch.tensor(stats.camera_mean).view(1, 3, 1, 1)
    std = torch.tensor(stats.camera_std).view(1, 3, 1, 1)
    for b, batch in enumerate(batches):
        calls = dict(zip(CAMERA_INPUTS, model.calls[5 * b : 5 * b + 5], strict=True))
        for call in calls.values():  # the same LiDAR input and the same mask for every input
            assert torch.equal(call["mask"], calls["camera"]["mask"])
            assert torch.equal(call["lidar"], calls["camera"]["lidar"])
            assert torch.equal(call["noise"], sample_noise(batch["sample_id"], 128, 5))
        seen = batch["camera_valid"][:, None].bool()
        own = batch["camera"].permute(0, 3, 1, 2).float()
        torch.testing.assert_close(calls["camera"]["camera"], ((own - mean) / std) * seen)
        other = batch["camera_other"].permute(0, 3, 1, 2).float()
        other_seen = batch["camera_other_valid"][:, None].bool()
        torch.testing.assert_close(
            calls["camera_shuffled"]["camera"], ((other - mean) / std) * other_seen
        )
        assert not torch.equal(calls["camera_shuffled"]["camera"], calls["camera"]["camera"])
        assert torch.count_nonzero(calls["camera_zeros"]["camera"]) == 0
        torch.testing.assert_close(
            calls["camera_black"]["camera"], ((0 - mean) / std) * seen.float()
        )
        assert (
            calls["camera_tokens_zero"]["zero_tokens"]
            and calls["camera_tokens_zero"]["camera"] is None
        )
        assert not any(c["zero_tokens"] for n, c in calls.items() if n != "camera_tokens_zero")


def test_camera_shuffled_is_a_derangement_within_the_split(data_dir: Path) -> None:
    def make() -> Any:
        return iter(list(ShardDataset(data_dir, "train", 3, shuffle=False, drop_last=False)))

    batches, offset = paired_batches(make, 8)
    pairs = {}
    for batch in batches:
        for k, (sid, oid) in enumerate(
            zip(batch["sample_id"].tolist(), batch["camera_other_id"].tolist(), strict=True)
        ):
            pairs[sid] = oid
            own = {
                int(b["sample_id"][j]): b["camera"][j]
                for b in make()
                for j in range(len(b["sample_id"]))
            }
            assert torch.equal(batch["camera_other"][k], own[oid])
    order = [int(i) for b in make() for i in b["sample_id"]]
    assert offset == 4 and len(pairs) == 8
    assert sorted(pairs.values()) == sorted(pairs)  # a permutation
    for k, sid in enumerate(order):  # frame k gets frame (k + 4) mod 8 of the reading order
        assert pairs[sid] == order[(k + 4) % 8] != sid
    with pytest.raises(ValueError, match="at least 2 frames"):
        paired_batches(make, 1)


def test_camera_tokens_zero_reaches_the_fusion_as_zeros() -> None:
    from mf360.model import build_model

    torch.manual_seed(0)
    model = build_model("tiny", lidar_size=(32, 64), camera_size=(32, 64)).eval()
    seen: list[torch.Tensor] = []
    model.fusion.register_forward_pre_hook(lambda mod, args: seen.append(args[1].detach().clone()))
    lidar, camera = torch.randn(2, 3, 32, 64), torch.randn(2, 3, 32, 64)
    noise = torch.rand(2, model.num_patches)
    with torch.no_grad():
        normal = model(lidar, None, camera, noise=noise)
        zeroed = model(lidar, None, camera, noise=noise, zero_camera_tokens=True)
        without_image = model(lidar, None, None, noise=noise, zero_camera_tokens=True)
    assert seen[0].abs().sum() > 0
    assert seen[1].shape == (2, 32, 64) and torch.count_nonzero(seen[1]) == 0
    assert torch.equal(zeroed.pred, without_image.pred)  # the camera image is not used at all
    assert torch.equal(zeroed.mask, normal.mask) and not torch.allclose(zeroed.pred, normal.pred)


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
    inputs = ("camera", "camera_zeros", "copy_baseline", "interp_baseline")
    perfect = evaluate_batches(
        FakeModel(128, "perfect"),
        batches,
        stats,
        torch.device("cpu"),
        unprojection=unproj,
        inputs=inputs,
    ).summary()
    for p in ("camera", "camera_zeros"):
        assert perfect[p]["ms_ssim_masked"] == pytest.approx(1.0, abs=1e-5)
        assert perfect[p]["ms_ssim_full_image"] == pytest.approx(1.0, abs=1e-5)
        assert perfect[p]["range_mae_masked_m"] == pytest.approx(0.0, abs=1e-4)
        assert perfect[p]["chamfer_masked_m"] == pytest.approx(0.0, abs=1e-4)
        assert perfect[p]["mse_masked"] == pytest.approx(0.0, abs=1e-8)
        assert perfect[p]["frames"] == 4
    for p in ("copy_baseline", "interp_baseline"):
        assert 0 < perfect[p]["range_mae_masked_m"] and perfect[p]["ms_ssim_masked"] < 1
        assert math.isnan(perfect[p]["loss"])

    model = FakeModel(128, "mean")
    summary = evaluate_batches(
        model, batches, stats, torch.device("cpu"), unprojection=unproj, inputs=inputs
    ).summary()
    mean = summary["camera"]
    # By hand: masked valid pixels predicted at the train mean; the baselines by brute force.
    errs, ints, copy_errs = [], [], []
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
        valid = torch.from_numpy(phys[:, :1] > 0)
        norm = (
            (batch["lidar"] - torch.tensor(stats.lidar_mean).view(1, 3, 1, 1))
            / torch.tensor(stats.lidar_std).view(1, 3, 1, 1)
            * valid
        )
        copy, _ = _baselines_brute_force(
            norm,
            torch.from_numpy(pix[:, None])
            | (
                call["mask"].reshape(-1, 1, 8, 16).repeat_interleave(8, 2).repeat_interleave(8, 3)
                > 0
            ),
            valid,
        )
        copy_errs.append(
            np.abs(copy[:, 0] * stats.lidar_std[0] + stats.lidar_mean[0] - phys[:, 0])[pix]
        )
    assert mean["range_mae_masked_m"] == pytest.approx(np.concatenate(errs).mean(), rel=1e-5)
    assert mean["intensity_mae_masked"] == pytest.approx(np.concatenate(ints).mean(), rel=1e-5)
    assert summary["copy_baseline"]["range_mae_masked_m"] == pytest.approx(
        np.concatenate(copy_errs).mean(), rel=1e-4
    )
    assert mean["ms_ssim_masked"] < 0.95
    assert mean["chamfer_masked_m"] > 0.5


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


def test_evaluate_cli_writes_inputs_baselines_and_the_camera_benefit(
    data_dir: Path, tmp_path: Path
) -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _evaluate_cli(data_dir, tmp_path)
    finally:
        torch.set_num_threads(threads)


def _train_tiny(data_dir: Path, out: Path, fusion: str) -> None:
    train(
        TrainConfig(
            shards_dir=str(data_dir),
            out_dir=str(out),
            epochs=1,
            max_steps=2,
            batch_size=2,
            device="cpu",
            num_workers=0,
            val_split=None,
            fusion=fusion,
        )
    )


def _evaluate_cli(data_dir: Path, tmp_path: Path) -> None:
    run, lidar_run = tmp_path / "run", tmp_path / "lidar"
    _train_tiny(data_dir, run, "cls")
    _train_tiny(data_dir, lidar_run, "none")
    args = ["evaluate", str(run), str(data_dir), "--split", "val", "--split", "test"]
    args += ["--device", "cpu", "--batch-size", "2", "--mask-seeds", "0,1"]
    result = CliRunner().invoke(main, [*args, "--lidar-only", str(lidar_run)])
    assert result.exit_code == 0, result.output
    assert "fusion 'cls'" in result.output and "camera benefit" in result.output
    assert "camera_shuffled" in result.output and "± " in result.output
    with open(run / "eval.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0])[:4] == ["metric", "input", "split", "value"]
    assert {r["input"] for r in rows} == set(INPUTS)
    assert {r["split"] for r in rows} == {"val", "test"}
    report = json.loads((run / "eval.json").read_text())
    assert report["fusion"] == "cls" and report["mask_seeds"] == [0, 1]
    for split in ("val", "test"):
        assert set(report["results"][split]) == set(INPUTS)
        for name in INPUTS:
            r, seeds = report["results"][split][name], report["per_seed"][split][name]
            assert 0.0 <= r["ms_ssim_masked"] <= 1.0 and r["range_mae_masked_m"] > 0
            assert r["ms_ssim_masked"] == pytest.approx(np.mean(seeds["ms_ssim_masked"]))
            assert report["std"][split][name]["ms_ssim_masked"] == pytest.approx(
                np.std(seeds["ms_ssim_masked"], ddof=1)
            )
            assert r["frames"] == 4
    csv_value = {
        (r["metric"], r["input"], r["split"]): float(r["value"]) for r in rows if r["value"]
    }
    assert csv_value[("range_mae_masked_m", "camera", "test")] == pytest.approx(
        report["results"]["test"]["camera"]["range_mae_masked_m"]
    )
    assert report["results"]["val"]["camera"]["chamfer_masked_m"] > 0
    benefit = {(b["split"], b["metric"], b["other"]) for b in report["camera_benefit"]}
    assert ("test", "range_mae_masked_m", "lidar_only") in benefit
    assert ("val", "ms_ssim_masked", "camera_shuffled") in benefit
    # The baselines use no model: the same numbers whatever was trained.
    base = report["per_seed"]["test"]["copy_baseline"]["range_mae_masked_m"]
    result = CliRunner().invoke(
        main, ["evaluate", str(lidar_run), str(data_dir), *args[3:], "--out", str(tmp_path / "e2")]
    )
    assert result.exit_code == 0, result.output
    lidar_report = json.loads((tmp_path / "e2" / "eval.json").read_text())
    assert set(lidar_report["results"]["test"]) == {
        "lidar_only",
        "copy_baseline",
        "interp_baseline",
    }
    assert lidar_report["per_seed"]["test"]["copy_baseline"]["range_mae_masked_m"] == base
    assert (
        lidar_report["per_seed"]["test"]["lidar_only"] == report["per_seed"]["test"]["lidar_only"]
    )

    bad = CliRunner().invoke(main, [*args, "--lidar-only", str(run)])
    assert bad.exit_code != 0 and "fusion 'none'" in bad.output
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
        "camera"
    ]
    assert out["range_mae_masked_m"] == pytest.approx(0.0, abs=1e-3)
    assert out["ms_ssim_masked"] == pytest.approx(1.0, abs=1e-4)
