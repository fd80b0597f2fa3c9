"""Where a segmentation network starts: a MaskedFusion360 checkpoint's backbone, or scratch."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from mf360.finetune.head import BackboneKind, HeadKind, SegmentationNet, SegNetConfig
from mf360.model.mae import ModelConfig
from mf360.train.checkpoint import load_checkpoint, resolve_checkpoint

SCRATCH = "scratch"  # `--init scratch`: no pre-trained weights


@dataclass
class InitResult:
    """A freshly built segmentation network and what it was built from.

    Attributes:
        net: the network (encoder loaded or initialised, head initialised from `seed`).
        source: "scratch" or "<checkpoint path> (fusion=token|cls|none, step S)".
        stats: the pre-training run's normalisation statistics (`NormStats.to_dict()`), None from
            scratch. Fine-tuning data must be normalised with them: the encoder saw no other.
    """

    net: SegmentationNet
    source: str
    stats: dict[str, Any] | None


def from_scratch(
    encoder: ModelConfig,
    num_classes: int,
    head: HeadKind = "conv",
    head_width: int = 64,
    seed: int = 0,
    backbone: BackboneKind = "encoder",
) -> InitResult:
    """A network with MAE-initialised backbone weights (the no-pre-training baseline)."""
    torch.manual_seed(seed)
    net = SegmentationNet(SegNetConfig(encoder, num_classes, head, head_width, backbone))
    return InitResult(net, "scratch", None)


def from_checkpoint(
    path: str | Path,
    num_classes: int,
    head: HeadKind = "conv",
    head_width: int = 64,
    seed: int = 0,
    backbone: BackboneKind = "encoder",
) -> InitResult:
    """A network whose backbone is loaded from a `mf360 train` checkpoint.

    Works for fusion and LiDAR-only (`fusion="none"`) checkpoints alike. With the "encoder"
    backbone only the LiDAR encoder's weights are read (the camera encoder, fusion and decoder are
    dropped); with "fused" everything but the reconstruction outputs.

    Raises:
        CheckpointError: not a readable mf360 training checkpoint (names the file).
    """
    path = resolve_checkpoint(path)
    state = load_checkpoint(path)
    config = ModelConfig.from_dict(state["model_config"])
    result = from_scratch(config, num_classes, head, head_width, seed, backbone)
    result.net.encoder.load_mae_state(state["model"])
    result.source = f"{path} (fusion={config.fusion}, step {state['step']})"
    result.stats = state.get("stats")
    return result


def scratch_architecture(source: str) -> str | None:
    """RUN of a "scratch:RUN" init source (random weights of RUN's architecture), else None."""
    prefix = SCRATCH + ":"
    return source[len(prefix) :] if source.startswith(prefix) else None


def is_scratch(source: str) -> bool:
    """Whether an init source gives random weights ("scratch" or "scratch:RUN")."""
    return source == SCRATCH or scratch_architecture(source) is not None


def from_source(
    source: str,
    num_classes: int,
    preset_config: Callable[[], ModelConfig],
    head: HeadKind = "conv",
    seed: int = 0,
    backbone: BackboneKind = "encoder",
) -> InitResult:
    """The network an init source names: "scratch" (random, `preset_config()`), "scratch:RUN"
    (random, RUN's architecture: a fused backbone needs the camera encoder and fusion of the run
    it is compared with) or a checkpoint / RUN_DIR (`from_checkpoint`).

    Raises:
        CheckpointError: RUN or the checkpoint is not a readable mf360 training checkpoint.
    """
    like = scratch_architecture(source)
    if source == SCRATCH:
        return from_scratch(preset_config(), num_classes, head, seed=seed, backbone=backbone)
    if like is not None:
        path = resolve_checkpoint(like)
        config = ModelConfig.from_dict(load_checkpoint(path)["model_config"])
        result = from_scratch(config, num_classes, head, seed=seed, backbone=backbone)
        result.source = f"scratch (the architecture of {path})"
        return result
    return from_checkpoint(source, num_classes, head, seed=seed, backbone=backbone)
