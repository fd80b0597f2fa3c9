"""A new run that starts from a `mf360 train` checkpoint's weights (`--init-from`).

`init_options` gives its architecture options as the new run's defaults; `load_init_weights`
loads the weights (and only them) after checking that the networks match.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mf360.train.config import ARCHITECTURE_KEYS
from mf360.train.option_layers import json_form

# ModelConfig fields a run may set differently from the weights it starts from.
LOSS_ONLY_MODEL_KEYS = ("mask_ratio", "norm_pix_loss", "loss")


def init_options(path: str | Path) -> dict[str, Any]:
    """The architecture options (`ARCHITECTURE_KEYS`) of the run that wrote checkpoint `path`.

    A new run that starts from these weights takes them as defaults, so `--init-from RUN_DIR`
    alone builds the same network. Loads (and verifies) the checkpoint.
    """
    from mf360.train.checkpoint import load_checkpoint

    stored = load_checkpoint(path)["train_config"]
    return {k: stored[k] for k in ARCHITECTURE_KEYS if k in stored}


def architecture_diff(stored: Mapping[str, Any], mine: Mapping[str, Any]) -> list[str]:
    """`key (stored vs mine)` for each ModelConfig field that differs, loss-only fields aside."""
    keys = sorted((set(stored) | set(mine)) - set(LOSS_ONLY_MODEL_KEYS))
    return [
        f"{k} ({json_form(stored.get(k))} there, {json_form(mine.get(k))} here)"
        for k in keys
        if json_form(stored.get(k)) != json_form(mine.get(k))
    ]


def load_init_weights(
    model: Any, path: str | Path, model_config: Mapping[str, Any]
) -> dict[str, Any]:
    """Load checkpoint `path`'s model weights into `model` (only the weights: no optimiser state).

    Args:
        model: a `MaskedFusion360` built from `model_config`.
        path: a `mf360 train` checkpoint or the RUN_DIR holding one.
        model_config: `model`'s `ModelConfig.to_dict()`.

    Returns:
        The loaded checkpoint state.

    Raises:
        CheckpointError: not a readable checkpoint, or its network differs from `model`'s (each
            differing field named, with both values).
    """
    from mf360.train.checkpoint import CheckpointError, load_checkpoint, resolve_checkpoint

    path = resolve_checkpoint(path)
    state = load_checkpoint(path)
    diff = architecture_diff(state["model_config"], model_config)
    if diff:
        raise CheckpointError(
            f"{path}: cannot start from these weights: the checkpoint's network differs from this "
            f"run's in {', '.join(diff)} (it was trained with preset {state['preset']!r})"
        )
    model.load_state_dict(state["model"])
    return state
