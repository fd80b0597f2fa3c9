"""Segmentation fine-tuning: encoder in patch order, loss, IoU, label fraction, freezing, lr decay, resume."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mf360.finetune import (
    EpochBatches,
    FinetuneConfig,
    FinetuneError,
    FinetuneHooks,
    FusedBackbone,
    LidarEncoder,
    PointScorer,
    SegmentationNet,
    SegNetConfig,
    confusion_matrix,
    evaluate_pixels,
    finetune,
    from_checkpoint,
    from_scratch,
    from_source,
    load_segmentation_net,
    param_groups,
    predict,
    scores_from_confusion,
    segmentation_loss,
    select_label_fraction,
    write_seg_eval,
)
from mf360.model import MaskedFusion360, get_config
from mf360.shards.record import SCHEMA_VERSION
from mf360.train.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    REQUIRED_KEYS,
    save_checkpoint,
)

SIZE = (16, 64)
K = 5


@pytest.fixture(autouse=True)
def _one_thread():
    """Small convolutions run many times slower with 2 threads on a loaded 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _config(**overrides):
    return get_config("tiny", lidar_size=SIZE, camera_size=SIZE, **overrides)


def _batches(epoch: int, n_batches: int = 2, batch: int = 2, seed: int = 0):
    """A learnable toy task: the class follows the signs of the first two channels (4 classes)."""
    gen = torch.Generator().manual_seed(seed * 1000 + epoch)
    out = []
    for _ in range(n_batches):
        lidar = torch.randn(batch, 3, *SIZE, generator=gen)
        valid = torch.rand(batch, *SIZE, generator=gen) > 0.2
        label = 1 + (lidar[:, 0] > 0).long() + 2 * (lidar[:, 1] > 0).long()
        label[~valid] = 0
        out.append({"lidar": lidar, "valid": valid, "label": label})
    return out


# -- encoder --------------------------------------------------------------------------------------


@pytest.mark.parametrize("fusion", ["token", "none"])
def test_encoder_equals_mae_encoder_in_patch_order(fusion: str) -> None:
    torch.manual_seed(0)
    mae = MaskedFusion360(_config(fusion=fusion)).eval()
    encoder = LidarEncoder(mae.config).eval()
    encoder.load_mae_state(mae.state_dict())
    lidar = torch.randn(2, 3, *SIZE)
    with torch.no_grad():
        tokens = encoder(lidar)
        n, length = 2, mae.num_patches
        # Increasing noise keeps every patch in place: forward_encoder's tokens in patch order.
        ordered = torch.arange(length, dtype=torch.float32).expand(n, -1)
        latent, mask, _, _ = mae.forward_encoder(lidar, 0.0, noise=ordered)
        assert not mask.any()
        assert torch.equal(tokens, latent[:, 1:])
        # Random noise: forward_encoder's order is shuffled; ours is that order undone.
        latent, _, ids_restore, _ = mae.forward_encoder(
            lidar, 0.0, generator=torch.Generator().manual_seed(1)
        )
        unshuffled = torch.gather(
            latent[:, 1:], 1, ids_restore[..., None].expand(-1, -1, tokens.shape[2])
        )
        assert not torch.allclose(latent[:, 1:], tokens, atol=1e-3)
        torch.testing.assert_close(unshuffled, tokens, atol=1e-5, rtol=1e-5)


def test_encoder_rejects_another_size() -> None:
    small = MaskedFusion360(get_config("small", lidar_size=SIZE, camera_size=SIZE))
    with pytest.raises(RuntimeError, match="size mismatch"):
        LidarEncoder(_config()).load_mae_state(small.state_dict())
    with pytest.raises(ValueError, match="missing"):
        LidarEncoder(_config()).load_mae_state({"decoder_embed.weight": torch.zeros(1)})


def _checkpoint(tmp_path: Path, mae: MaskedFusion360, name: str) -> Path:
    """A training checkpoint of `mae` with every key the loader requires (it refuses incomplete
    ones); only the model part and the statistics matter to these tests."""
    state: dict = dict.fromkeys(REQUIRED_KEYS)
    state.update(
        format=CHECKPOINT_FORMAT,
        checkpoint_version=CHECKPOINT_VERSION,
        schema_version=SCHEMA_VERSION,
        preset="test",
        model_config=mae.config.to_dict(),
        model=mae.state_dict(),
        step=7,
        stats={"marker": 1.5},
    )
    return save_checkpoint(tmp_path / f"{name}.pt", state)


def test_init_from_checkpoint_takes_the_encoder_only(tmp_path: Path) -> None:
    for fusion in ("token", "none"):
        torch.manual_seed(3)
        mae = MaskedFusion360(_config(fusion=fusion))
        result = from_checkpoint(_checkpoint(tmp_path, mae, fusion), num_classes=K, seed=0)
        mae_state = mae.state_dict()
        for name, value in result.net.encoder.state_dict().items():
            assert torch.equal(value, mae_state[name]), name
        assert result.stats == {"marker": 1.5}
        assert f"fusion={fusion}, step 7" in result.source
        # The head starts the same as from scratch with the same seed (only the encoder differs).
        scratch = from_scratch(_config(fusion=fusion), K, seed=0)
        for name, value in result.net.head.state_dict().items():
            assert torch.equal(value, scratch.net.head.state_dict()[name]), name
        assert scratch.source == "scratch" and scratch.stats is None


@pytest.mark.parametrize("fusion", ["token", "none"])
def test_fused_backbone_is_the_mae_up_to_its_decoder_norm(fusion: str, tmp_path: Path) -> None:
    torch.manual_seed(0)
    mae = MaskedFusion360(_config(fusion=fusion, decoder_base="interp")).eval()
    result = from_checkpoint(
        _checkpoint(tmp_path, mae, fusion), num_classes=K, seed=0, backbone="fused"
    )
    net = result.net.eval()
    backbone = net.encoder
    assert isinstance(backbone, FusedBackbone) and net.needs_camera == (fusion != "none")
    # Every weight but the reconstruction outputs came from the checkpoint.
    mae_state = mae.state_dict()
    assert all(k.startswith("mae.") for k in backbone.state_dict())  # each weight stored once
    loaded = {k.removeprefix("mae."): v for k, v in backbone.state_dict().items()}
    assert set(mae_state) - set(loaded) == {"decoder_pred.weight", "decoder_pred.bias"}
    assert all(torch.equal(v, mae_state[k]) for k, v in loaded.items())
    lidar, camera = torch.randn(2, 3, *SIZE), torch.randn(2, 3, *SIZE)
    cam = camera if fusion != "none" else None
    with torch.no_grad():
        assert torch.equal(backbone(lidar, cam), mae.forward_fused(lidar, camera=cam))
    # The network trains end to end: every parameter gets a gradient (DDP needs that).
    net.train()
    label = torch.randint(1, K, (2, *SIZE))
    segmentation_loss(net(lidar, None, cam), label).backward()
    assert all(p.grad is not None for p in net.parameters())
    if fusion != "none":
        with pytest.raises(ValueError, match="camera"):
            net(lidar)


def test_fused_layer_decay_follows_the_data_path() -> None:
    """tiny: encoder and camera depth 2, decoder depth 2: layers 0 (patch embeddings) .. 6
    (decoder norm and head), each a factor 0.5 from the next."""
    net = SegmentationNet(SegNetConfig(_config(), K, "conv", backbone="fused"))
    assert net.encoder.depth == 5
    groups = param_groups(net, lr=1.0, weight_decay=0.05, layer_decay=0.5)
    lr_of = {id(p): g["lr"] for g in groups for p in g["params"]}
    named = dict(net.named_parameters())
    expected = {
        "encoder.mae.patch_embed.proj.weight": 2**-6,
        "encoder.mae.camera_encoder.patch_embed.proj.weight": 2**-6,
        "encoder.mae.blocks.0.attn.qkv.weight": 2**-5,
        "encoder.mae.camera_encoder.blocks.0.attn.qkv.weight": 2**-5,
        "encoder.mae.blocks.1.attn.qkv.weight": 2**-4,
        "encoder.mae.norm.weight": 2**-4,
        "encoder.mae.camera_encoder.norm.weight": 2**-4,
        "encoder.mae.decoder_embed.weight": 2**-3,
        "encoder.mae.fusion.blocks.0.attn.q.weight": 2**-3,
        "encoder.mae.decoder_blocks.0.attn.qkv.weight": 2**-2,
        "encoder.mae.decoder_blocks.1.attn.qkv.weight": 2**-1,
        "encoder.mae.decoder_norm.weight": 1.0,
        "head.classify.weight": 1.0,
    }
    for name, lr in expected.items():
        assert lr_of[id(named[name])] == lr, name
    assert sum(len(g["params"]) for g in groups) == len(named)


def test_scratch_of_a_runs_architecture_is_random(tmp_path: Path) -> None:
    torch.manual_seed(5)  # not the seed the scratch network is drawn with
    mae = MaskedFusion360(_config(fusion="token", decoder_depth=1))
    path = _checkpoint(tmp_path, mae, "run")
    built = from_source(f"scratch:{path}", K, lambda: _config(), seed=0, backbone="fused")
    assert built.net.config.encoder == mae.config and built.stats is None
    assert "architecture" in built.source
    weight = built.net.encoder.mae.decoder_embed.weight
    assert not torch.equal(weight, mae.decoder_embed.weight)
    # "scratch" takes the preset; a checkpoint its weights.
    assert (
        from_source("scratch", K, lambda: _config(), backbone="fused").net.config.encoder
        == _config()
    )
    loaded = from_source(str(path), K, lambda: _config(), backbone="fused").net.encoder.mae
    assert torch.equal(loaded.decoder_embed.weight, mae.decoder_embed.weight)


# -- heads and loss --------------------------------------------------------------------------------


@pytest.mark.parametrize("head", ["linear", "conv"])
def test_heads_give_full_resolution_logits(head: str) -> None:
    net = SegmentationNet(SegNetConfig(_config(), K, head))
    logits = net(torch.randn(2, 3, *SIZE), torch.ones(2, *SIZE, dtype=torch.bool))
    assert logits.shape == (2, K, *SIZE)
    pred = predict(logits)
    assert pred.min() >= 1 and pred.max() < K  # class 0 is never predicted
    if head == "linear":  # (D + 1) * p^2 * K, the formula of the docs
        assert sum(p.numel() for p in net.head.parameters()) == (64 + 1) * 64 * K


def test_conv_head_wraps_in_azimuth() -> None:
    """Rolling the panorama's columns by a patch rolls the logits the same way."""
    torch.manual_seed(0)
    net = SegmentationNet(SegNetConfig(_config(), K, "conv")).eval()
    net.encoder.pos_embed.zero_()  # positions are the only thing not equivariant to the roll
    lidar, valid = torch.randn(1, 3, *SIZE), torch.ones(1, *SIZE, dtype=torch.bool)
    with torch.no_grad():
        base = net(lidar, valid)
        rolled = net(lidar.roll(8, dims=3), valid)
    torch.testing.assert_close(rolled, base.roll(8, dims=3), atol=1e-5, rtol=1e-4)


def test_loss_ignores_class_zero() -> None:
    torch.manual_seed(0)
    logits = torch.randn(2, K, 4, 4, requires_grad=True)
    label = torch.randint(0, K, (2, 4, 4))
    label[0, 0, 0] = 0
    loss = segmentation_loss(logits, label)
    logp = F.log_softmax(logits.detach(), dim=1)
    keep = label != 0
    manual = -logp.permute(0, 2, 3, 1)[keep].gather(1, label[keep][:, None]).mean()
    torch.testing.assert_close(loss.detach(), manual)
    loss.backward()
    assert torch.equal(logits.grad.permute(0, 2, 3, 1)[~keep], torch.zeros(int((~keep).sum()), K))
    empty = torch.zeros_like(label)
    zero = segmentation_loss(logits, empty)
    assert float(zero.detach()) == 0.0
    zero.backward()  # still differentiable


# -- metrics -------------------------------------------------------------------------------------


def test_iou_against_a_hand_computed_confusion_matrix() -> None:
    target = torch.tensor([0, 1, 1, 2, 2, 2, 3, 0, 1, 1])
    pred = torch.tensor([1, 1, 2, 2, 2, 1, 3, 3, 1, 0])
    conf = confusion_matrix(target, pred, 5)
    # Truth 0 is not counted; the last labelled pixel, predicted 0, is a miss of class 1.
    expected = [
        [0, 0, 0, 0, 0],
        [1, 2, 1, 0, 0],
        [0, 1, 2, 0, 0],
        [0, 0, 0, 1, 0],
        [0, 0, 0, 0, 0],
    ]
    assert conf.tolist() == expected
    scores = scores_from_confusion(conf)
    # class 1: TP 2, FP 1 (a 2 called 1), FN 2 -> 2/5; class 2: TP 2, FP 1, FN 1 -> 1/2;
    # class 3: 1/1; class 4 never occurs -> NaN, out of the mean.
    assert scores.iou[1:4].tolist() == [2 / 5, 1 / 2, 1.0]
    assert math.isnan(scores.iou[0]) and math.isnan(scores.iou[4])
    assert scores.miou == pytest.approx((2 / 5 + 1 / 2 + 1) / 3)
    assert scores.accuracy == pytest.approx(5 / 8) and scores.labelled == 8
    report = scores.to_dict(("ignore", "a", "b", "c", "d"))
    assert report["iou"] == {"a": 0.4, "b": 0.5, "c": 1.0, "d": None}


def test_point_scorer_carries_pixel_predictions_to_every_point() -> None:
    pixel_pred = np.array([[1, 2], [3, 1]], np.uint8)
    pixels = np.array([0, 0, 1, 3, -1, 2], np.int32)  # points 0 and 1 share a pixel (occlusion)
    labels = np.array([1, 2, 2, 0, 3, 3], np.uint8)
    scorer = PointScorer(4)
    scorer.add(pixel_pred, pixels, labels)
    # Points: 1->1 hit, 2->1 miss (occluded, takes the pixel's 1), 2->2 hit, ignored, 3 dropped
    # (predicted 0: a miss), 3->3 hit.
    expected = np.zeros((4, 4), np.int64)
    for t, p in ((1, 1), (2, 1), (2, 2), (3, 0), (3, 3)):
        expected[t, p] += 1
    assert np.array_equal(scorer.confusion.numpy(), expected)
    assert scorer.dropped_labelled == 1
    assert scorer.scores().iou[1] == pytest.approx(1 / 2)


def test_evaluate_pixels_matches_a_direct_count() -> None:
    torch.manual_seed(0)
    net = SegmentationNet(SegNetConfig(_config(), K, "linear"))
    batches = _batches(0)
    scores = evaluate_pixels(net, batches, K)
    with torch.no_grad():
        pairs = [(b["label"], predict(net(b["lidar"], b["valid"]))) for b in batches]
    expected = np.zeros((K, K), np.int64)
    for label, pred in pairs:
        for t, p in zip(label.reshape(-1).tolist(), pred.reshape(-1).tolist(), strict=True):
            if t:
                expected[t, p] += 1
    assert np.array_equal(scores.confusion, expected)


# -- label fraction ------------------------------------------------------------------------------


def test_label_fraction_is_seeded_reproducible_and_nested() -> None:
    keys = [f"00:{i:06d}" for i in range(200)]
    tenth = select_label_fraction(keys, 0.1, seed=4)
    assert len(tenth) == 20 and len(set(tenth)) == 20 and set(tenth) <= set(keys)
    assert select_label_fraction(keys, 0.1, seed=4) == tenth
    assert select_label_fraction(keys[::-1], 0.1, seed=4) == tenth[::-1]  # order of keys only
    assert set(tenth) <= set(select_label_fraction(keys, 0.3, seed=4))
    assert set(select_label_fraction(keys, 0.1, seed=5)) != set(tenth)
    assert select_label_fraction(keys, 1.0, seed=4) == keys
    assert len(select_label_fraction(keys[:3], 0.01, seed=0)) == 1
    with pytest.raises(ValueError, match="fraction"):
        select_label_fraction(keys, 0.0, seed=0)


# -- optimisation --------------------------------------------------------------------------------


def test_layer_decay_groups() -> None:
    net = SegmentationNet(SegNetConfig(_config(), K, "conv"))  # tiny: depth 2
    groups = param_groups(net, lr=1.0, weight_decay=0.05, layer_decay=0.5)
    lr_of = {id(p): g["lr"] for g in groups for p in g["params"]}
    decay_of = {id(p): g["weight_decay"] for g in groups for p in g["params"]}
    named = dict(net.named_parameters())
    assert lr_of[id(named["encoder.patch_embed.proj.weight"])] == 0.125
    assert lr_of[id(named["encoder.cls_token"])] == 0.125
    assert lr_of[id(named["encoder.blocks.0.attn.qkv.weight"])] == 0.25
    assert lr_of[id(named["encoder.blocks.1.mlp.fc1.weight"])] == 0.5
    assert lr_of[id(named["encoder.norm.weight"])] == 1.0
    assert all(lr_of[id(p)] == 1.0 for n, p in named.items() if n.startswith("head."))
    assert decay_of[id(named["encoder.blocks.0.attn.qkv.bias"])] == 0.0
    assert decay_of[id(named["encoder.cls_token"])] == 0.0
    assert decay_of[id(named["encoder.blocks.0.attn.qkv.weight"])] == 0.05
    assert sum(len(g["params"]) for g in groups) == len(named)


def test_freeze_encoder_really_freezes(tmp_path: Path) -> None:
    init = from_scratch(_config(), K, seed=0)
    encoder_before = {k: v.clone() for k, v in init.net.encoder.state_dict().items()}
    head_before = {k: v.clone() for k, v in init.net.head.state_dict().items()}
    cfg = FinetuneConfig(str(tmp_path / "run"), total_steps=3, lr=1e-2, freeze_encoder=True)
    result = finetune(init.net, _batches, cfg)
    for name, value in result.net.encoder.state_dict().items():
        assert torch.equal(value, encoder_before[name]), name
    assert all(p.grad is None and not p.requires_grad for p in result.net.encoder.parameters())
    assert any(not torch.equal(v, head_before[k]) for k, v in result.net.head.state_dict().items())
    # Not frozen: the encoder moves.
    init = from_scratch(_config(), K, seed=0)
    result = finetune(
        init.net, _batches, FinetuneConfig(str(tmp_path / "b"), total_steps=3, lr=1e-2)
    )
    assert any(
        not torch.equal(v, encoder_before[k]) for k, v in result.net.encoder.state_dict().items()
    )


def test_head_steps_hold_the_backbone_then_train_it(tmp_path: Path) -> None:
    """LP-FT: for `head_steps` steps only the head moves (and the backbone's lr is 0); then the
    backbone follows its own warm-up; a run stopped after the head phase and resumed ends with
    the weights of one run straight through."""
    init = from_scratch(_config(), K, seed=0)
    before = {k: v.clone() for k, v in init.net.encoder.state_dict().items()}
    head_before = {k: v.clone() for k, v in init.net.head.state_dict().items()}
    cfg = FinetuneConfig(
        str(tmp_path / "a"), total_steps=3, lr=1e-2, head_steps=2, checkpoint_every=1
    )
    with pytest.raises(ValueError, match="head_steps"):
        FinetuneConfig(str(tmp_path / "x"), total_steps=2, head_steps=2)
    with pytest.raises(KeyboardInterrupt):  # stopped after the head-only steps
        finetune(init.net, _batches, cfg, hooks=_Interrupt(at=2))
    assert all(torch.equal(v, before[k]) for k, v in init.net.encoder.state_dict().items())
    assert any(not torch.equal(v, head_before[k]) for k, v in init.net.head.state_dict().items())
    resumed = finetune(
        from_scratch(_config(), K, seed=0).net, _batches, dataclasses.replace(cfg, resume=True)
    )
    assert any(not torch.equal(v, before[k]) for k, v in resumed.net.encoder.state_dict().items())
    straight = finetune(
        from_scratch(_config(), K, seed=0).net,
        _batches,
        dataclasses.replace(cfg, out_dir=str(tmp_path / "b")),
    )
    for k, v in straight.net.state_dict().items():
        assert torch.equal(v, resumed.net.state_dict()[k]), k
    # Without head steps the backbone moves from the first step.
    moved = finetune(
        from_scratch(_config(), K, seed=0).net,
        _batches,
        FinetuneConfig(str(tmp_path / "c"), total_steps=1, lr=1e-2, warmup_steps=0),
    )
    assert any(not torch.equal(v, before[k]) for k, v in moved.net.encoder.state_dict().items())


def test_training_learns_the_toy_task(tmp_path: Path) -> None:
    init = from_scratch(_config(), K, seed=0)
    before = evaluate_pixels(init.net, _batches(99, seed=1), K).miou
    cfg = FinetuneConfig(str(tmp_path / "run"), total_steps=60, lr=3e-3, log_every=20)
    result = finetune(init.net, _batches, cfg)
    after = evaluate_pixels(result.net, _batches(99, seed=1), K).miou
    assert after > before + 0.2, (before, after)
    assert [row["step"] for row in result.history] == [20, 40, 60]
    assert result.history[-1]["loss"] < result.history[0]["loss"]
    assert result.history[-1]["lr"] == pytest.approx(cfg.min_lr)  # cosine ends at its floor


# -- resume --------------------------------------------------------------------------------------


class _Interrupt(FinetuneHooks):
    def __init__(self, at: int):
        self.at = at

    def on_step(self, step: int, loss: float) -> None:
        if step == self.at:
            raise KeyboardInterrupt


def test_resume_gives_the_weights_of_an_uninterrupted_run(tmp_path: Path) -> None:
    def run(out: Path, **kw):
        init = from_scratch(_config(), K, seed=0)
        cfg = FinetuneConfig(
            str(out), total_steps=7, lr=3e-3, warmup_steps=2, layer_decay=0.7, log_every=1, **kw
        )
        return init, cfg

    init, cfg = run(tmp_path / "whole")
    whole = finetune(init.net, _batches, cfg, extra={"fraction": 0.1})

    init, cfg = run(tmp_path / "cut", checkpoint_every=3)
    with pytest.raises(KeyboardInterrupt):
        finetune(init.net, _batches, cfg, hooks=_Interrupt(at=4))  # checkpoint at 3, mid-epoch 1
    init, cfg = run(tmp_path / "cut", checkpoint_every=3, resume=True)
    resumed = finetune(init.net, _batches, cfg, extra={"fraction": 0.1})

    assert resumed.step == whole.step == 7
    for name, value in whole.net.state_dict().items():
        assert torch.equal(value, resumed.net.state_dict()[name]), name
    assert resumed.history == whole.history

    net, extra = load_segmentation_net(tmp_path / "cut")
    assert extra == {"fraction": 0.1}
    x = _batches(0)[0]
    with torch.no_grad():
        assert torch.equal(net(x["lidar"], x["valid"]), whole.net.eval()(x["lidar"], x["valid"]))


def test_resume_refuses_another_schedule_and_overwrite_rules(tmp_path: Path) -> None:
    init = from_scratch(_config(), K, seed=0)
    finetune(init.net, _batches, FinetuneConfig(str(tmp_path), total_steps=2))
    with pytest.raises(FinetuneError, match="already holds"):
        finetune(init.net, _batches, FinetuneConfig(str(tmp_path), total_steps=2))
    fresh = from_scratch(_config(), K, seed=0)
    with pytest.raises(FinetuneError, match=r"lr: 0\.0005 -> 0\.001"):
        finetune(
            fresh.net, _batches, FinetuneConfig(str(tmp_path), total_steps=2, lr=1e-3, resume=True)
        )
    other = from_scratch(_config(), K, head="linear", seed=0)
    with pytest.raises(FinetuneError, match="another network"):
        finetune(other.net, _batches, FinetuneConfig(str(tmp_path), total_steps=2, resume=True))
    with pytest.raises(FinetuneError, match="nothing to resume"):
        finetune(
            fresh.net, _batches, FinetuneConfig(str(tmp_path / "x"), total_steps=2, resume=True)
        )
    with pytest.raises(FinetuneError, match="no batches"):
        finetune(fresh.net, lambda epoch: [], FinetuneConfig(str(tmp_path / "y"), total_steps=2))


# -- the real SemanticKITTI frame, end to end through one forward pass ------------------------------


def test_real_frame_pixel_and_point_scores_agree(semantickitti_dir: Path) -> None:
    """On the winning points, point-level scoring must equal pixel-level scoring exactly."""
    from mf360.datasets.scan import read_scan
    from mf360.datasets.semantickitti.labels import load_class_map, read_training_labels
    from mf360.labels import gather_labels, point_pixels
    from mf360.projection import SphericalProjection

    points = read_scan(semantickitti_dir / "000000.bin")
    train = read_training_labels(semantickitti_dir / "000000.label", len(points))
    projection = SphericalProjection(64, 1024, 3.0, -25.0)
    pano = projection.project(points)
    labels = gather_labels(pano, train)
    lidar = torch.from_numpy(np.stack([pano.range_m, pano.intensity, pano.height_m]))[None]
    valid = torch.from_numpy(pano.valid)[None]
    v = valid[:, None].expand_as(lidar)
    mean = torch.stack([c[m].mean() for c, m in zip(lidar[0], v[0], strict=True)]).view(1, 3, 1, 1)
    std = torch.stack([c[m].std() for c, m in zip(lidar[0], v[0], strict=True)]).view(1, 3, 1, 1)
    lidar = ((lidar - mean) / std) * v

    num_classes = load_class_map().num_classes
    torch.manual_seed(0)
    net = SegmentationNet(SegNetConfig(get_config("tiny"), num_classes, "conv"))
    label = torch.from_numpy(labels.label.astype(np.int64))[None]
    pixel = evaluate_pixels(net, [{"lidar": lidar, "valid": valid, "label": label}], num_classes)
    with torch.no_grad():
        pred = predict(net.eval()(lidar, valid))[0].numpy()

    pixels = point_pixels(projection, points)
    won = labels.index[labels.index >= 0]
    winners = PointScorer(num_classes)
    winners.add(pred, pixels[won], train[won])
    assert np.array_equal(winners.confusion.numpy(), pixel.confusion)

    every = PointScorer(num_classes)
    every.add(pred, pixels, train)
    assert every.scores().labelled == int(np.count_nonzero(train))  # occluded points included
    assert every.dropped_labelled == int(np.count_nonzero((pixels < 0) & (train != 0)))
    assert every.scores().labelled > 2 * pixel.labelled  # most labelled points are occluded


def test_epoch_batches_are_a_seeded_function_of_the_epoch() -> None:
    frames = [
        {
            "lidar": torch.full((3, *SIZE), float(i)),
            "valid": torch.ones(SIZE, dtype=torch.bool),
            "label": torch.full(SIZE, i % K),
        }
        for i in range(7)
    ]
    batches = EpochBatches(frames, batch_size=3, seed=2)
    first = batches(0)
    assert len(first) == 2 and first[0]["lidar"].shape == (3, 3, *SIZE)
    ids = [int(v) for b in first for v in b["lidar"][:, 0, 0, 0]]
    assert ids == batches.order(0)[:6] and len(set(ids)) == 6
    again = batches(0)
    assert all(torch.equal(a["lidar"], b["lidar"]) for a, b in zip(first, again, strict=True))
    assert batches.order(1) != batches.order(0) and sorted(batches.order(1)) == list(range(7))
    assert EpochBatches(frames, 3, seed=3).order(0) != batches.order(0)
    assert len(EpochBatches(frames, 3, seed=2, drop_last=False)(0)) == 3


# -- reports and pictures ------------------------------------------------------------------------


def _hand_scores():
    target = torch.tensor([0, 1, 1, 2, 2, 2, 3, 0, 1, 1])
    pred = torch.tensor([1, 1, 2, 2, 2, 1, 3, 3, 1, 0])
    return scores_from_confusion(confusion_matrix(target, pred, 5))


def test_seg_eval_files(tmp_path: Path) -> None:
    import csv
    import json

    names = ("ignore", "a", "b", "c", "d")
    pixel = _hand_scores()
    json_path, csv_path = write_seg_eval(tmp_path / "eval", names, pixel, pixel, {"split": "val"})
    report = json.loads(json_path.read_text())
    assert report["meta"] == {"split": "val"} and report["classes"] == list(names)
    assert report["pixel"]["miou"] == pytest.approx((0.4 + 0.5 + 1.0) / 3)
    assert report["point"]["iou"] == {"a": 0.4, "b": 0.5, "c": 1.0, "d": None}
    assert report["pixel"]["confusion"][1] == [1, 2, 1, 0, 0]
    rows = list(csv.reader(csv_path.read_text().splitlines()))
    assert rows[0] == ["class", "pixel_iou", "point_iou"]
    assert rows[1] == ["a", "0.400000", "0.400000"] and rows[4] == ["d", "", ""]
    assert rows[-1][0] == "mIoU" and float(rows[-1][1]) == pytest.approx(report["pixel"]["miou"])


def test_segmentation_figure_shows_prediction_truth_and_errors() -> None:
    from mf360.datasets.semantickitti.labels import load_class_map
    from mf360.viz.figures import EMPTY_RGB, MASKED_RGB
    from mf360.viz.segmentation import (
        CORRECT_RGB,
        WRONG_RGB,
        class_image,
        confusion_image,
        segmentation_figure,
    )

    cm = load_class_map()
    rng = np.random.default_rng(0)
    valid = rng.random(SIZE) > 0.1
    label = rng.integers(0, cm.num_classes, SIZE)
    pred = np.where(rng.random(SIZE) > 0.3, label, rng.integers(1, cm.num_classes, SIZE))
    pred[label == 0] = 1
    range_m = rng.uniform(2, 50, SIZE).astype(np.float32) * valid
    fig = segmentation_figure(range_m, valid, pred, label, cm.names, cm.colors_rgb, row_scale=2)
    boxes = fig.boxes
    assert len(boxes) == 5

    def panel(i):
        b = boxes[i]
        return fig.image[b.top : b.top + b.height, b.left : b.left + b.width]

    expected_pred = np.repeat(cm.colors_rgb[pred], 2, axis=0)
    expected_pred[np.repeat(~valid, 2, axis=0)] = EMPTY_RGB
    assert np.array_equal(panel(1), expected_pred)
    assert np.array_equal(panel(2), np.repeat(class_image(label, valid, cm.colors_rgb), 2, axis=0))
    errors = panel(3)[::2]
    r, c = np.argwhere(valid & (label != 0) & (pred == label))[0]
    assert tuple(errors[r, c]) == CORRECT_RGB
    r, c = np.argwhere(valid & (label != 0) & (pred != label))[0]
    assert tuple(errors[r, c]) == WRONG_RGB
    r, c = np.argwhere(valid & (label == 0))[0]
    assert tuple(errors[r, c]) == MASKED_RGB
    legend = panel(4)
    assert legend.shape[1] == SIZE[1] and (legend != 255).any()

    perfect = np.diag([0, 5, 5, 5, 5]).astype(np.int64)
    swapped = np.array(
        [[0] * 5, [0, 0, 5, 0, 0], [0, 5, 0, 0, 0], [0, 0, 0, 0, 5], [0, 0, 0, 5, 0]]
    )
    a = confusion_image(perfect, ("i", "a", "b", "c", "d"))
    b = confusion_image(swapped, ("i", "a", "b", "c", "d"))
    assert a.dtype == np.uint8 and a.shape == b.shape and not np.array_equal(a, b)
    # Cell (i, j) centre: the axes start 50 px from the top and 120 px from the left, 22 px cells.
    from matplotlib import colormaps

    def cell(image, i, j):
        return image[50 + 22 * i + 11, 120 + 22 * j + 11].astype(int)

    high = np.round(np.array(colormaps["viridis"](1.0)[:3]) * 255)
    low = np.round(np.array(colormaps["viridis"](0.0)[:3]) * 255)
    assert np.abs(cell(a, 0, 0) - high).max() <= 1 and np.abs(cell(a, 0, 1) - low).max() <= 1
    assert np.abs(cell(b, 0, 1) - high).max() <= 1 and np.abs(cell(b, 0, 0) - low).max() <= 1
    assert np.abs(cell(b, 3, 2) - high).max() <= 1


def test_comparison_table_mean_std_and_seeds() -> None:
    from mf360.finetune.report import comparison_table

    table = comparison_table({"scratch": {0: 0.5, 1: 0.7, 2: float("nan")}, "fusion": {0: 0.6}})
    lines = table.splitlines()
    assert lines[0] == "| init | mIoU mean ± std | seed 0 | seed 1 | seed 2 |"
    std = math.sqrt(((0.5 - 0.6) ** 2 + (0.7 - 0.6) ** 2) / 1)  # sample std of 0.5, 0.7
    assert lines[2] == f"| scratch | 0.600 ± {std:.3f} | 0.500 | 0.700 | n/a |"
    assert lines[3] == "| fusion | 0.600 | 0.600 | n/a | n/a |"
