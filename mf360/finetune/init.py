"""Where a segmentation network starts: a MaskedFusion360 checkpoint's encoder, or scratch."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from mf360.finetune.head import HeadKind, SegmentationNet, SegNetConfig
from mf360.model.mae import ModelConfig
from mf360.train.checkpoint import load_checkpoint, resolve_checkpoint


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
) -> InitResult:
    """A network with MAE-initialised encoder weights (the no-pre-training baseline)."""
    torch.manual_seed(seed)
    return InitResult(
        SegmentationNet(SegNetConfig(encoder, num_classes, head, head_width)), "scratch", None
    )


def from_checkpoint(
    path: str | Path,
    num_classes: int,
    head: HeadKind = "conv",
    head_width: int = 64,
    seed: int = 0,
) -> InitResult:
    """A network whose encoder is the LiDAR encoder of a `mf360 train` checkpoint.

    Works for fusion and LiDAR-only (`fusion="none"`) checkpoints alike: only the encoder's
    weights are read; the camera encoder, fusion and decoder are dropped.

    Raises:
        CheckpointError: not a readable mf360 training checkpoint (names the file).
    """
    path = resolve_checkpoint(path)
    state = load_checkpoint(path)
    config = ModelConfig.from_dict(state["model_config"])
    result = from_scratch(config, num_classes, head, head_width, seed)
    result.net.encoder.load_mae_state(state["model"])
    result.source = f"{path} (fusion={config.fusion}, step {state['step']})"
    result.stats = state.get("stats")
    return result
