"""Tests of mf360.model against independent references written here (CPU, tiny configs)."""

from __future__ import annotations

import math

import pytest
import torch

from mf360.model import (
    PRESETS,
    MaskedFusion360,
    ModelConfig,
    build_model,
    count_parameters,
    get_config,
    mask_to_noise,
    patchify,
    reconstruct,
    sincos_pos_embed_2d,
    unpatchify,
)

# A non-square LiDAR grid (2 x 8 patches) and a camera grid that differs from it (4 x 8).
SMALL = dict(
    lidar_size=(16, 64),
    camera_size=(32, 64),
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
    """These tensors are tiny: one thread is as fast, and immune to OpenMP spinning when other
    jobs share the two cores (2 threads were 30-80x slower on a loaded CI box)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def small_model(seed: int = 0, **overrides: object) -> MaskedFusion360:
    torch.manual_seed(seed)
    return build_model("tiny", **{**SMALL, **overrides}).eval()


def small_batch(cfg: ModelConfig, n: int = 2, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    lidar = torch.randn(n, cfg.lidar_channels, *cfg.lidar_size, generator=g)
    valid = torch.rand(n, 1, *cfg.lidar_size, generator=g) > 0.3
    camera = torch.randn(n, cfg.camera_channels, *cfg.camera_size, generator=g)
    return lidar, valid, camera


def patchify_reference(imgs: torch.Tensor, p: int) -> torch.Tensor:
    """Loop version: patch r * cols + c holds pixels (r*p + i, c*p + j), index (i*p + j)*C + ch."""
    n, c, h, w = imgs.shape
    rows, cols = h // p, w // p
    out = torch.empty(n, rows * cols, p * p * c, dtype=imgs.dtype)
    for r in range(rows):
        for cc in range(cols):
            for i in range(p):
                for j in range(p):
                    for ch in range(c):
                        out[:, r * cols + cc, (i * p + j) * c + ch] = imgs[
                            :, ch, r * p + i, cc * p + j
                        ]
    return out


def test_patchify_matches_reference_on_non_square_grid() -> None:
    imgs = torch.randn(2, 3, 8, 20)  # 2 x 5 grid of 4 x 4 patches
    x = patchify(imgs, 4)
    assert x.shape == (2, 10, 48)
    torch.testing.assert_close(x, patchify_reference(imgs, 4), rtol=0, atol=0)
    torch.testing.assert_close(unpatchify(x, 4, (2, 5)), imgs, rtol=0, atol=0)


def test_model_patchify_uses_rectangular_grid() -> None:
    model = small_model()
    assert model.grid_size == (2, 8)  # 16 x 64 / 8, not a square 4 x 4
    imgs = torch.randn(2, 3, 16, 64)
    x = model.patchify(imgs)
    torch.testing.assert_close(x, patchify_reference(imgs, 8), rtol=0, atol=0)
    torch.testing.assert_close(model.unpatchify(x), imgs, rtol=0, atol=0)
    with pytest.raises(ValueError):
        unpatchify(x, 8, (4, 8))


def sincos_reference(dim: int, rows: int, cols: int) -> torch.Tensor:
    """Element by element: first D/2 channels from the column, last D/2 from the row."""
    quarter = dim // 4
    out = torch.empty(rows * cols, dim, dtype=torch.float64)
    for r in range(rows):
        for c in range(cols):
            for k in range(quarter):
                omega = 10000.0 ** (-k / quarter)
                out[r * cols + c, k] = math.sin(c * omega)
                out[r * cols + c, quarter + k] = math.cos(c * omega)
                out[r * cols + c, 2 * quarter + k] = math.sin(r * omega)
                out[r * cols + c, 3 * quarter + k] = math.cos(r * omega)
    return out.float()


def test_sincos_embedding_matches_formula_on_rectangular_grid() -> None:
    torch.testing.assert_close(sincos_pos_embed_2d(16, (3, 5)), sincos_reference(16, 3, 5))
    model = small_model()
    # Class token slot is zero, then the 2 x 8 grid.
    pos = model.decoder_pos_embed[0]
    assert pos.shape == (17, 32)
    torch.testing.assert_close(pos[0], torch.zeros(32))
    torch.testing.assert_close(pos[1:], sincos_reference(32, 2, 8))
    torch.testing.assert_close(model.pos_embed[0, 1:], sincos_reference(32, 2, 8))
    assert "pos_embed" not in dict(model.named_parameters())


@pytest.mark.parametrize("ratio", [0.5, 0.75, 0.3, 0.0])
def test_random_masking_keeps_round_count_and_lowest_noise(ratio: float) -> None:
    model = small_model()
    n, length, dim = 3, 37, 4
    x = torch.randn(n, length, dim)
    noise = torch.rand(n, length, generator=torch.Generator().manual_seed(1))
    x_vis, mask, ids_restore, noise_out = model.random_masking(x, ratio, noise=noise)
    keep = round(length * (1 - ratio))
    assert x_vis.shape == (n, keep, dim)
    assert torch.equal(noise_out, noise)
    for b in range(n):
        order = sorted(range(length), key=lambda i: noise[b, i].item())
        visible = order[:keep]
        expected_mask = torch.ones(length)
        expected_mask[visible] = 0
        assert torch.equal(mask[b], expected_mask)
        assert torch.equal(x_vis[b], x[b, visible])
        # ids_restore undoes the shuffle.
        shuffled = x[b, order]
        assert torch.equal(shuffled[ids_restore[b]], x[b])
    again = model.random_masking(x, ratio, noise=noise)[1]
    assert torch.equal(again, mask)


def test_random_masking_generator_is_reproducible() -> None:
    model = small_model()
    x = torch.randn(2, 64, 4)
    m1 = model.random_masking(x, 0.5, generator=torch.Generator().manual_seed(7))[1]
    m2 = model.random_masking(x, 0.5, generator=torch.Generator().manual_seed(7))[1]
    m3 = model.random_masking(x, 0.5, generator=torch.Generator().manual_seed(8))[1]
    assert torch.equal(m1, m2)
    assert not torch.equal(m1, m3)
    assert torch.equal(m1.sum(1), torch.tensor([32.0, 32.0]))


def test_encoder_sees_only_visible_patches() -> None:
    model = small_model()
    lidar, _, _ = small_batch(model.config)
    noise = torch.rand(2, 16, generator=torch.Generator().manual_seed(3))
    latent, mask, _, _ = model.forward_encoder(lidar, 0.5, noise=noise)
    assert latent.shape == (2, 1 + 8, 32)

    pixel_mask = model.unpatchify(mask[..., None].expand(-1, -1, 8 * 8 * 3))  # 1 on masked pixels
    changed = lidar + 5.0 * torch.randn_like(lidar) * pixel_mask
    latent2 = model.forward_encoder(changed, 0.5, noise=noise)[0]
    torch.testing.assert_close(latent2, latent, rtol=0, atol=0)

    # Control: touching a visible patch does change the encoding.
    visible = lidar + 5.0 * torch.randn_like(lidar) * (1 - pixel_mask)
    assert not torch.allclose(model.forward_encoder(visible, 0.5, noise=noise)[0], latent)


def loss_reference(lidar, pred, mask, valid, norm_pix: bool = False) -> float:
    """Loop over masked patches and their valid pixels."""
    n, c, _, w = lidar.shape
    p = 8
    cols = w // p
    total, count = 0.0, 0
    for b in range(n):
        for idx in range(mask.shape[1]):
            if mask[b, idx] == 0:
                continue
            r, cc = divmod(idx, cols)
            ys, xs = slice(r * p, (r + 1) * p), slice(cc * p, (cc + 1) * p)
            vpatch = valid[b, 0, ys, xs]
            target = lidar[b, :, ys, xs].double()  # [C, p, p]
            if norm_pix:
                for ch in range(c):
                    vals = target[ch][vpatch]
                    if len(vals) == 0:
                        continue
                    mean = vals.mean()
                    var = vals.var() if len(vals) > 1 else ((vals - mean) ** 2).sum()
                    target[ch] = (target[ch] - mean) / math.sqrt(var + 1e-6)
            for i in range(p):
                for j in range(p):
                    if not vpatch[i, j]:
                        continue
                    for ch in range(c):
                        d = pred[b, idx, (i * p + j) * c + ch].double() - target[ch, i, j]
                        total += float(d * d)
                        count += 1
    return total / max(count, 1)


@pytest.mark.parametrize("norm_pix", [False, True])
def test_loss_equals_masked_valid_mse(norm_pix: bool) -> None:
    model = small_model(norm_pix_loss=norm_pix)
    lidar, valid, _ = small_batch(model.config)
    valid[0, 0, :8, :8] = False  # patch 0 of sample 0 has no valid pixel
    valid[1, 0, 8:, 8:16] = False
    valid[1, 0, 8, 8] = True  # a patch with a single valid pixel
    g = torch.Generator().manual_seed(5)
    pred = torch.randn(2, 16, 192, generator=g)
    mask = (torch.rand(2, 16, generator=g) > 0.5).float()
    mask[0, 0] = 1
    mask[1, 9] = 1
    loss = model.forward_loss(lidar, pred, mask, valid)
    assert loss.dtype == torch.float32
    assert loss.item() == pytest.approx(
        loss_reference(lidar, pred, mask, valid, norm_pix), rel=1e-5
    )
    # (N, H, W) validity gives the same.
    torch.testing.assert_close(model.forward_loss(lidar, pred, mask, valid[:, 0]), loss)


def test_invalid_pixels_do_not_affect_loss() -> None:
    model = small_model()
    lidar, valid, camera = small_batch(model.config)
    out = model(lidar, valid, camera, noise=torch.rand(2, 16))
    pixel_mask = model.unpatchify(out.mask[..., None].expand(-1, -1, 192)).bool()
    # Invalid pixels of masked patches: not seen by the encoder and not scored.
    junk = torch.where(~valid & pixel_mask, torch.full_like(lidar, 100.0), lidar)
    assert not torch.equal(junk, lidar)
    out2 = model(junk, valid, camera, noise=out.noise)
    assert out2.loss.item() == pytest.approx(out.loss.item(), rel=1e-6)
    # With a fixed prediction, any invalid pixel may change.
    anywhere = torch.where(valid, lidar, torch.full_like(lidar, -50.0))
    torch.testing.assert_close(
        model.forward_loss(anywhere, out.pred, out.mask, valid),
        model.forward_loss(lidar, out.pred, out.mask, valid),
    )
    # Control: the same change counts when the pixels are declared valid.
    all_valid = torch.ones_like(valid)
    assert model.forward_loss(junk, out.pred, out.mask, all_valid) > 2 * out.loss
    # A masked patch without valid pixels: its prediction does not matter.
    idx = int(out.mask[0].nonzero()[0])
    r, c = divmod(idx, 8)
    valid_hole = valid.clone()
    valid_hole[0, 0, r * 8 : (r + 1) * 8, c * 8 : (c + 1) * 8] = False
    pred2 = out.pred.clone()
    pred2[0, idx] += 10.0
    torch.testing.assert_close(
        model.forward_loss(lidar, pred2, out.mask, valid_hole),
        model.forward_loss(lidar, out.pred, out.mask, valid_hole),
    )


@pytest.mark.parametrize(
    ("fusion", "decoder_depth"),
    # decoder_depth=0: each token can only get the camera through its own fusion (the authors'
    # code fused token 0 alone and would fail here); "cls" needs the decoder to spread it.
    [("token", 0), ("token", 1), ("cls", 1)],
)
def test_every_decoder_token_depends_on_camera(fusion: str, decoder_depth: int) -> None:
    model = small_model(fusion=fusion, decoder_depth=decoder_depth)
    lidar, valid, camera = small_batch(model.config)
    camera.requires_grad_(True)
    out = model(lidar, valid, camera, noise=torch.rand(2, 16))
    for b in range(2):
        for idx in range(16):
            (grad,) = torch.autograd.grad(out.pred[b, idx].sum(), camera, retain_graph=True)
            assert grad[b].abs().sum() > 0, f"token {idx} of sample {b} ignores the camera"
            # Samples do not mix.
            assert grad[1 - b].abs().sum() == 0


def test_lidar_only_model_ignores_camera() -> None:
    model = small_model(fusion="none")
    assert model.camera_encoder is None and model.fusion is None
    lidar, valid, camera = small_batch(model.config)
    out = model(lidar, valid, camera, noise=torch.rand(2, 16))
    out_none = model(lidar, valid, None, noise=out.noise)
    torch.testing.assert_close(out_none.pred, out.pred, rtol=0, atol=0)


@pytest.mark.parametrize("fusion", ["token", "cls"])
def test_zero_camera_pass_reuses_mask(fusion: str) -> None:
    model = small_model(fusion=fusion)
    lidar, valid, camera = small_batch(model.config)
    out = model(lidar, valid, camera, generator=torch.Generator().manual_seed(0))
    no_cam = model(lidar, valid, torch.zeros_like(camera), noise=out.noise)
    assert torch.equal(no_cam.mask, out.mask)
    assert not torch.allclose(no_cam.pred, out.pred)
    # An explicit mask gives the same mask and, with the same camera, the same prediction.
    explicit = model(lidar, valid, camera, mask=out.mask)
    assert torch.equal(explicit.mask, out.mask)
    torch.testing.assert_close(explicit.pred, out.pred)
    noise, ratio = mask_to_noise(out.mask)
    assert ratio == 0.5
    assert torch.equal(model.random_masking(torch.randn(2, 16, 4), ratio, noise=noise)[1], out.mask)
    with pytest.raises(ValueError):
        mask_to_noise(torch.tensor([[1, 0, 0], [1, 1, 0]]))


def test_reconstruct_pastes_predictions_into_masked_patches() -> None:
    model = small_model()
    lidar, valid, camera = small_batch(model.config)
    out = model(lidar, valid, camera)
    image = reconstruct(out, lidar)
    assert image.shape == lidar.shape
    for b in range(2):
        for idx in range(16):
            r, c = divmod(idx, 8)
            got = image[b, :, r * 8 : (r + 1) * 8, c * 8 : (c + 1) * 8]
            if out.mask[b, idx]:
                want = out.pred[b, idx].reshape(8, 8, 3).permute(2, 0, 1)
            else:
                want = lidar[b, :, r * 8 : (r + 1) * 8, c * 8 : (c + 1) * 8]
            torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_tiny_model_overfits_one_batch() -> None:
    model = small_model().train()
    cfg = model.config
    g = torch.Generator().manual_seed(0)
    # Smooth panoramas (what LiDAR looks like) and a camera that sees the same scene.
    base = torch.randn(2, 3, 4, 8, generator=g)
    lidar = torch.nn.functional.interpolate(base, size=cfg.lidar_size, mode="bilinear")
    camera = torch.nn.functional.interpolate(base.flip(1), size=cfg.camera_size, mode="bilinear")
    valid = torch.rand(2, 1, *cfg.lidar_size, generator=g) > 0.1
    noise = torch.rand(2, cfg.num_patches, generator=g)
    opt = torch.optim.AdamW(model.param_groups(0.05), lr=3e-3)
    first = model(lidar, valid, camera, noise=noise).loss.item()
    for _ in range(100):
        loss = model(lidar, valid, camera, noise=noise).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    last = model(lidar, valid, camera, noise=noise).loss.item()
    assert last < first / 5, (first, last)


def block_params(d: int, h: int, a: int) -> int:
    """Pre-norm block: 2 LayerNorms, qkv (d -> 3a, bias), proj (a -> d), MLP d -> h -> d."""
    return 2 * 2 * d + (3 * d * a + 3 * a) + (a * d + d) + (d * h + h) + (h * d + d)


def cross_block_params(d: int, dc: int, da: int, h: int) -> int:
    """Cross block: LayerNorms of queries and context, q, kv, proj; MLP (with its LayerNorm) if h."""
    attn = 2 * d + 2 * dc + (d * da + da) + (dc * 2 * da + 2 * da) + (da * d + d)
    return attn + (2 * d + (d * h + h) + (h * d + d) if h else 0)


def params_formula(cfg: ModelConfig) -> int:
    p, c = cfg.patch_size, cfg.lidar_channels
    de, dc, df, dd = cfg.encoder_dim, cfg.camera_dim, cfg.fusion_dim, cfg.decoder_dim

    def hidden(explicit: int | None, width: int) -> int:
        return int(width * cfg.mlp_ratio) if explicit is None else explicit

    def attn(heads: int, head_dim: int | None, width: int) -> int:
        return width if head_dim is None else heads * head_dim

    he, ae = hidden(cfg.encoder_mlp_dim, de), attn(cfg.encoder_heads, cfg.encoder_head_dim, de)
    hd, ad = hidden(cfg.decoder_mlp_dim, dd), attn(cfg.decoder_heads, cfg.decoder_head_dim, dd)
    total = (p * p * c * de + de) + de + cfg.encoder_depth * block_params(de, he, ae) + 2 * de
    total += (de * dd + dd) + dd + cfg.decoder_depth * block_params(dd, hd, ad) + 2 * dd
    total += dd * p * p * c + p * p * c
    if cfg.fusion == "none":
        return total
    hc, ac = hidden(cfg.camera_mlp_dim, dc), attn(cfg.camera_heads, cfg.camera_head_dim, dc)
    af = attn(cfg.fusion_heads, cfg.fusion_head_dim, df)
    pc, cc = cfg.camera_patch_size, cfg.camera_channels
    total += (pc * pc * cc * dc + dc) + cfg.camera_depth * block_params(dc, hc, ac) + 2 * dc
    total += dc * df + df  # camera projection to the fusion width
    if cfg.fusion == "token":
        hf = hidden(cfg.fusion_mlp_dim, dd)
        total += cfg.fusion_depth * cross_block_params(dd, df, af, hf)
    else:
        hf = hidden(cfg.fusion_mlp_dim, df)
        total += (dd * df + df) + cfg.fusion_depth * cross_block_params(df, df, af, hf)
        total += df * dd + dd
    return total


def authors_params(depth: int = 8) -> int:
    """KIT-MRT/masked-fusion-360's FusionMAE at the paper's sizes, counted from vit-pytorch
    1.5.3's modules: ViT(dim 2048, heads 8, dim_head 64, mlp_dim 2048, 1000 classes) for LiDAR
    and camera, a decoder Transformer(1024, heads 8, dim_head 64, mlp_dim 4096), a
    CrossTransformer(1024, 1024, depth 2, heads 8, dim_head 128), learned positions."""

    def vit_block(d: int, heads: int, dh: int, mlp: int) -> int:
        inner = heads * dh
        return (2 * d + d * 3 * inner + inner * d + d) + (2 * d + d * mlp + mlp + mlp * d + d)

    def vit(d: int) -> int:
        patch = 2 * 192 + (192 * d + d) + 2 * d  # LayerNorm, Linear, LayerNorm
        blocks = depth * vit_block(d, 8, 64, 2048) + 2 * d
        return patch + 1025 * d + d + blocks + (d * 1000 + 1000)  # positions, cls, head

    cross_attn = 2 * 1024 + 1024 * 1024 + 1024 * 2048 + (1024 * 1024 + 1024)  # q, kv no bias
    decoder = depth * vit_block(1024, 8, 64, 4096) + 2 * 1024
    # enc_to_dec twice, mask token, decoder positions (an Embedding of the encoder's 1 + L
    # positions), to_pixels.
    extra = 2 * (2048 * 1024 + 1024) + 1024 + 1025 * 1024 + (1024 * 192 + 192)
    return 2 * vit(2048) + decoder + 2 * 2 * cross_attn + extra


def test_paper_preset_is_the_authors_network() -> None:
    cfg = PRESETS["paper"]
    assert (cfg.encoder_dim, cfg.encoder_depth, cfg.camera_dim, cfg.camera_depth) == (
        2048,
        8,
        2048,
        8,
    )
    assert (cfg.fusion, cfg.fusion_dim, cfg.fusion_depth, cfg.decoder_dim, cfg.decoder_depth) == (
        "cls",
        1024,
        2,
        1024,
        8,
    )
    assert (cfg.encoder_mlp_dim, cfg.camera_mlp_dim, cfg.decoder_mlp_dim) == (2048, 2048, 4096)
    assert cfg.attn_dim("encoder") == cfg.attn_dim("decoder") == 8 * 64
    assert cfg.attn_dim("fusion") == 8 * 128
    assert cfg.lidar_grid == (8, 128) and cfg.camera_grid == (8, 128)
    with torch.device("meta"):
        model = build_model("paper")
    assert sum(p.numel() for p in model.parameters()) == params_formula(cfg)
    assert count_parameters("paper") == params_formula(cfg)
    # 316.9 M in the authors' network; mf360 has no classification heads, no camera-side cross
    # attention and fixed positions (docs/model.md derives the difference).
    assert authors_params() == 316_867_472
    assert abs(count_parameters("paper") / authors_params() - 1) < 0.05
    assert count_parameters("large") == params_formula(PRESETS["large"]) > 900e6


def test_mlp_and_head_widths_are_validated_and_used() -> None:
    cfg = get_config("tiny", **SMALL, encoder_mlp_dim=40, decoder_head_dim=8, fusion_mlp_dim=0)
    assert count_parameters(cfg) == params_formula(cfg)
    model = MaskedFusion360(cfg)
    assert model.blocks[0].mlp.fc1.out_features == 40
    assert model.decoder_blocks[0].attn.qkv.out_features == 3 * cfg.decoder_heads * 8
    assert model.fusion.blocks[0].mlp is None
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    assert "encoder_mlp_dim" not in get_config("tiny").to_dict()  # old checkpoints compare equal
    for bad, match in (
        ({"encoder_mlp_dim": 0}, "encoder_mlp_dim"),
        ({"fusion_mlp_dim": -1}, "fusion_mlp_dim"),
        ({"camera_head_dim": 0}, "camera_head_dim"),
        ({"mlp_ratio": 0.0}, "mlp_ratio"),
    ):
        with pytest.raises(ValueError, match=match):
            get_config("tiny", **bad)
    # With head_dim set, the width need not divide by the heads.
    assert get_config("tiny", encoder_heads=3, encoder_head_dim=16).attn_dim("encoder") == 48


@pytest.mark.parametrize("fusion", ["token", "cls", "none"])
def test_parameter_count_formula_for_each_fusion(fusion: str) -> None:
    cfg = get_config("tiny", **{**SMALL, "fusion": fusion, "fusion_depth": 2})
    assert count_parameters(cfg) == params_formula(cfg)


def test_bf16_autocast_forward_backward() -> None:
    model = small_model(fusion="token").train()
    lidar, valid, camera = small_batch(model.config)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(lidar, valid, camera, noise=torch.rand(2, 16))
    assert out.loss.dtype == torch.float32 and torch.isfinite(out.loss)
    out.loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_compiles_without_graph_breaks() -> None:
    model = small_model(fusion="cls").train()
    lidar, valid, camera = small_batch(model.config)
    noise = torch.rand(2, 16)
    compiled = torch.compile(model, backend="aot_eager", fullgraph=True)
    out = compiled(lidar, valid, camera, noise=noise)
    ref = model(lidar, valid, camera, noise=noise)
    torch.testing.assert_close(out.loss, ref.loss)
    torch.testing.assert_close(out.mask, ref.mask)
    out.loss.backward()


def test_config_validation_and_round_trip() -> None:
    cfg = get_config("small", lidar_size=(32, 512), fusion="cls")
    assert cfg.lidar_grid == (4, 64) and cfg.num_patches == 256
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="lidar_size"):
        get_config("tiny", lidar_size=(60, 1024))
    with pytest.raises(ValueError, match="decoder_depth"):
        get_config("tiny", fusion="cls", decoder_depth=0)
    with pytest.raises(ValueError, match="unknown"):
        build_model("huge")
    with pytest.raises(ValueError, match="unknown"):
        get_config("tiny", embed_dim=3)
    model = small_model()
    with pytest.raises(ValueError, match="expected input"):
        model(torch.zeros(1, 3, 16, 32), None, torch.zeros(1, 3, 32, 64))


def test_grid_locality_bias_matches_brute_force_and_steers_the_fusion() -> None:
    from mf360.model.fusion import grid_locality_bias

    # LiDAR grid 2 x 8, camera grid 4 x 8 covering the same panorama (SMALL): brute-force bias
    # from cell centres in panorama coordinates, columns wrapping around.
    sigma = 1.5
    bias = grid_locality_bias((2, 8), (4, 8), sigma)
    assert bias.shape == (1 + 16, 32) and torch.all(bias[0] == 0)
    for q in range(16):
        qr, qc = divmod(q, 8)
        for k in range(32):
            kr, kc = divmod(k, 8)
            dr = ((qr + 0.5) / 2 - (kr + 0.5) / 4) * 2
            dc = abs((qc + 0.5) / 8 - (kc + 0.5) / 8)
            dc = min(dc, 1 - dc) * 8
            assert math.isclose(
                float(bias[1 + q, k]), -(dr**2 + dc**2) / (2 * sigma**2), abs_tol=1e-5
            )
    # A very narrow bias: each LiDAR patch token's prediction depends only on the two camera
    # tokens of its own cell (decoder_depth 0, so nothing mixes after the fusion).
    model = small_model(fusion="token", decoder_depth=0, fusion_locality_patches=0.05)
    lidar, _, camera = small_batch(model.config)
    tokens = model.forward_camera(camera).detach().requires_grad_(True)  # [2, 32, D]
    latent, _, ids_restore, _ = model.forward_encoder(lidar, 0.5, torch.rand(2, 16))
    pred = model.forward_decoder(latent, ids_restore, tokens)
    for idx in (0, 5, 11):
        (grad,) = torch.autograd.grad(pred[0, idx].sum(), tokens, retain_graph=True)
        per_token = grad[0].abs().sum(dim=1)  # [32]
        qr, qc = divmod(idx, 8)
        own = [(2 * qr) * 8 + qc, (2 * qr + 1) * 8 + qc]
        assert torch.all(per_token[own] > 0)
        assert float(per_token.sum() - per_token[own].sum()) < 1e-6 * float(per_token[own].sum())
    # Off (the default) leaves the model as it was: no bias buffer.
    assert small_model(fusion="token").fusion.attn_bias is None
    with pytest.raises(ValueError, match="fusion_locality_patches"):
        ModelConfig(fusion_locality_patches=-1.0)


@pytest.mark.parametrize(
    ("fusion", "decoder_base"), [("token", "none"), ("token", "interp"), ("none", "interp")]
)
def test_fused_tokens_are_the_unmasked_decoder_of_forward(fusion: str, decoder_base: str) -> None:
    """`forward_fused` is the decoder of `forward` with nothing masked, in patch order: the
    prediction `forward` makes from an all-zero mask (its own masking, shuffle and unshuffle) is
    `decoder_pred` of the fused tokens, plus the input itself as the interp prior."""
    model = small_model(fusion=fusion, decoder_base=decoder_base)
    lidar, valid, camera = small_batch(model.config)
    lidar = lidar * valid  # forward reads every pixel; forward_fused zeroes the invalid ones
    out = model(lidar, valid, camera if fusion != "none" else None, mask=torch.zeros(2, 16))
    tokens = model.forward_fused(lidar, valid, camera if fusion != "none" else None)
    assert tokens.shape == (2, 16, model.config.decoder_dim)
    pred = model.decoder_pred(tokens)
    if decoder_base == "interp":
        pred = pred + model.patchify(lidar)
    torch.testing.assert_close(pred, out.pred, rtol=1e-5, atol=1e-5)


def test_fused_tokens_carry_the_camera_patch_by_patch() -> None:
    model = small_model(fusion="token")
    lidar, valid, camera = small_batch(model.config)
    camera.requires_grad_(True)
    tokens = model.forward_fused(lidar, valid, camera)
    # A token's plain sum is 0 after a fresh LayerNorm: read it through fixed random weights.
    weight = torch.randn(tokens.shape[-1], generator=torch.Generator().manual_seed(1))
    for b in range(2):
        for idx in range(16):
            (grad,) = torch.autograd.grad(tokens[b, idx] @ weight, camera, retain_graph=True)
            assert grad[b].abs().sum() > 0 and grad[1 - b].abs().sum() == 0
    with pytest.raises(ValueError, match="needs a camera"):
        model.forward_fused(lidar, valid)
    # The LiDAR encoder alone never sees the camera (what the "encoder" backbone fine-tunes).
    lidar_tokens = model.forward_features(lidar, valid, camera).lidar_tokens
    (grad,) = torch.autograd.grad((lidar_tokens @ weight).sum(), camera, allow_unused=True)
    assert grad is None
