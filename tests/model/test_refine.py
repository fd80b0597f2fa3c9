"""The decoder options beyond the paper: the interpolation prior, the pixel head, L1 / Huber."""

from __future__ import annotations

import pytest
import torch

from mf360.model import ModelConfig, build_model, reconstruct
from mf360.model.refine import HUBER_DELTA, masked_pixels
from mf360.train.config import TrainConfig

# Camera pixel-aligned with the panorama (the `panorama` camera mode), a 2 x 8 patch grid.
SMALL = dict(
    lidar_size=(16, 64),
    camera_size=(16, 64),
    encoder_dim=32,
    encoder_depth=1,
    encoder_heads=2,
    camera_dim=32,
    camera_depth=1,
    camera_heads=2,
    fusion_dim=16,
    fusion_depth=1,
    fusion_heads=2,
    decoder_dim=32,
    decoder_depth=1,
    decoder_heads=2,
)


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def batch(n: int = 2, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    valid = torch.rand(n, 1, 16, 64, generator=g) > 0.3
    lidar = torch.randn(n, 3, 16, 64, generator=g) * valid
    camera = torch.randn(n, 3, 16, 64, generator=g)
    return lidar, valid, camera


def row_interp_reference(
    x: torch.Tensor, masked: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """Loop version of the row interpolation: nearest source left / right, circular distance."""
    out = x.clone()
    n, _, h, w = x.shape
    for b in range(n):
        for r in range(h):
            src = [j for j in range(w) if valid[b, 0, r, j] and not masked[b, 0, r, j]]
            for j in range(w):
                if not masked[b, 0, r, j]:
                    continue
                if not src:
                    out[b, :, r, j] = 0
                    continue
                dl = min((j - s) % w for s in src)
                dr = min((s - j) % w for s in src)
                left, right = (j - dl) % w, (j + dr) % w
                if left == right:
                    out[b, :, r, j] = x[b, :, r, left]
                else:
                    out[b, :, r, j] = (x[b, :, r, left] * dr + x[b, :, r, right] * dl) / (dl + dr)
    return out


@pytest.mark.parametrize("fusion", ["token", "none"])
def test_untrained_interp_decoder_reconstructs_the_row_interpolation(fusion: str) -> None:
    torch.manual_seed(0)
    model = build_model("tiny", **SMALL, fusion=fusion, decoder_base="interp").eval()
    lidar, valid, camera = batch()
    out = model(lidar, valid, camera, generator=torch.Generator().manual_seed(1))
    masked = masked_pixels(out.mask, model.grid_size, 8)
    expected = row_interp_reference(lidar, masked, valid)
    torch.testing.assert_close(reconstruct(out, lidar), expected, atol=1e-5, rtol=1e-5)


def test_interp_decoder_learns_corrections() -> None:
    """Training lowers the loss from the prior's, and the prediction leaves the prior."""
    torch.manual_seed(0)
    model = build_model("tiny", **SMALL, fusion="none", decoder_base="interp", loss="l1")
    lidar, valid, _ = batch()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    gen = torch.Generator().manual_seed(3)
    noise = torch.rand(2, 16, generator=gen)
    first = None
    for _ in range(20):
        out = model(lidar, valid, None, noise=noise)
        first = float(out.loss.detach()) if first is None else first
        opt.zero_grad()
        out.loss.backward()
        opt.step()
    assert float(out.loss) < first
    with torch.no_grad():
        out = model(lidar, valid, None, noise=noise)
        masked = masked_pixels(out.mask, model.grid_size, 8)
        prior = row_interp_reference(lidar, masked, valid)
        assert (reconstruct(out, lidar) - prior).abs().max() > 1e-3


def test_pixel_head_starts_as_identity_and_sees_only_a_pixel_aligned_camera() -> None:
    torch.manual_seed(0)
    base = build_model("tiny", **SMALL, decoder_base="interp").eval()
    torch.manual_seed(0)
    head = build_model("tiny", **SMALL, decoder_base="interp", pixel_head_depth=2).eval()
    assert head.config.pixel_head_sees_camera
    lidar, valid, camera = batch()
    noise = torch.rand(2, 16, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        a = reconstruct(base(lidar, valid, camera, noise=noise), lidar)
        out = head(lidar, valid, camera, noise=noise)
        torch.testing.assert_close(reconstruct(out, lidar), a)  # zero-initialised last conv
        for p in head.pixel_head.parameters():
            p.normal_(0, 0.1)
        one = reconstruct(head(lidar, valid, camera, noise=noise), lidar)
        other = reconstruct(head(lidar, valid, camera.flip(-1), noise=noise), lidar)
        masked = masked_pixels(out.mask, head.grid_size, 8).expand_as(one)
        assert (one - other)[masked].abs().max() > 1e-4  # the camera pixels reach it
        torch.testing.assert_close(one[~masked], lidar[~masked])  # visible patches: the input
    # A camera of another size (crop mode) is not fed to the head; LiDAR-only never.
    crop = ModelConfig(**{**SMALL, "camera_size": (32, 64)}, pixel_head_depth=2)
    assert not crop.pixel_head_sees_camera
    assert not ModelConfig(**SMALL, fusion="none", pixel_head_depth=2).pixel_head_sees_camera


@pytest.mark.parametrize("kind", ["l1", "huber", "mse"])
def test_loss_kinds_over_masked_valid_pixels(kind: str) -> None:
    model = build_model("tiny", **SMALL, loss=kind)
    lidar, valid, _ = batch()
    g = torch.Generator().manual_seed(5)
    pred = torch.randn(2, 16, 192, generator=g)
    mask = (torch.rand(2, 16, generator=g) > 0.5).float()
    recon = model.unpatchify(pred)
    scored = (masked_pixels(mask, model.grid_size, 8) & valid).expand_as(lidar)
    d = (recon - lidar)[scored].double()
    if kind == "l1":
        expected = d.abs().mean()
    elif kind == "mse":
        expected = (d * d).mean()
    else:
        a = d.abs()
        expected = torch.where(a < HUBER_DELTA, 0.5 * a * a, HUBER_DELTA * (a - 0.5 * HUBER_DELTA))
        expected = (expected / HUBER_DELTA).mean()
    assert float(model.forward_loss(lidar, pred, mask, valid)) == pytest.approx(
        float(expected), rel=1e-5
    )


def test_config_options_validated_and_left_out_at_defaults() -> None:
    plain = ModelConfig(**SMALL)
    assert not {"loss", "decoder_base", "pixel_head_depth", "pixel_head_width"} & set(
        plain.to_dict()
    )
    cfg = ModelConfig(**SMALL, loss="l1", decoder_base="interp", pixel_head_depth=2)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    for bad in (
        dict(loss="l2"),
        dict(decoder_base="mean"),
        dict(pixel_head_depth=-1),
        dict(pixel_head_kernel=4),
        dict(norm_pix_loss=True, decoder_base="interp"),
    ):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ModelConfig(**SMALL, **bad)
    run = TrainConfig("s", "o", loss="huber", decoder_base="interp", pixel_head_depth=3)
    over = run.model_overrides()
    assert over["loss"] == "huber" and over["decoder_base"] == "interp"
    assert over["pixel_head_depth"] == 3 and over["pixel_head_width"] == 32
    assert "loss" not in TrainConfig("s", "o").model_overrides()
