"""Checkpoints: one dict of tensors and plain Python values, loadable with `weights_only=True`.

```
format, checkpoint_version   "mf360.train", 1
schema_version               shard schema the model was trained on (mf360.shards.record)
preset, model_config         preset name and the full ModelConfig dict (rebuilds the network)
train_config                 TrainConfig dict
model, optimizer, scheduler  state dicts
step                         optimiser steps done
epoch, batches_in_epoch      data position: next epoch to stream and batches of it consumed
epoch_loss                   per rank [sum, count] of the train losses of the current epoch
rng_torch, rng_cuda          torch CPU RNG state (uint8 tensor), CUDA states (list of uint8 tensors)
data_seed, world_size        the data stream is a pure function of (data_seed, epoch, layout)
stats, tensors               normalisation statistics and tensor shapes of the training data
manifest_sha256              digest of the training data's manifest
history                      one metrics row per finished epoch
```
"""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path
from typing import Any

import torch

from mf360._io import atomic_path
from mf360.shards.record import SCHEMA_VERSION

CHECKPOINT_NAME = "checkpoint.pt"
CHECKPOINT_FORMAT = "mf360.train"
CHECKPOINT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or does not fit the run or data; names the file."""


def manifest_digest(manifest: dict[str, Any]) -> str:
    """sha256 of the manifest's canonical JSON."""
    text = json.dumps(manifest, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint file, or a RUN_DIR holding `checkpoint.pt`."""
    path = Path(path)
    return path / CHECKPOINT_NAME if path.is_dir() else path


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write `state` atomically (a crash leaves the previous checkpoint intact)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load and check a checkpoint (weights-only unpickling: no arbitrary code runs).

    Raises:
        CheckpointError: missing file, not an mf360 checkpoint, or another checkpoint / schema version.
    """
    path = resolve_checkpoint(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        raise CheckpointError(
            f"{path}: not a weights-only checkpoint (refusing to unpickle arbitrary objects): {err}"
        ) from None
    except (OSError, RuntimeError, EOFError) as err:
        raise CheckpointError(f"{path}: unreadable checkpoint: {err}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not an mf360 training checkpoint")
    if state.get("checkpoint_version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {state.get('checkpoint_version')}, this mf360 reads version {CHECKPOINT_VERSION}"
        )
    if state.get("schema_version") != SCHEMA_VERSION:
        raise CheckpointError(
            f"{path}: trained on shard schema version {state.get('schema_version')}, this mf360 reads version {SCHEMA_VERSION}; "
            "convert the data again and retrain"
        )
    return state


def check_data(state: dict[str, Any], manifest: dict[str, Any], path: str | Path) -> None:
    """The data's schema version and tensor shapes must be the ones the checkpoint was trained on."""
    if manifest.get("schema_version") != state["schema_version"]:
        raise CheckpointError(
            f"{path}: trained on schema version {state['schema_version']}, the data is version {manifest.get('schema_version')}"
        )
    for name in ("range_m", "intensity", "height_m", "camera", "camera_valid"):
        want, have = state["tensors"].get(name), manifest["tensors"].get(name)
        if want != have:
            raise CheckpointError(f"{path}: trained on {name} {want}, the data holds {have}")


def check_resume(
    state: dict[str, Any],
    preset: str,
    model_config: dict[str, Any],
    stream: dict[str, Any],
    world_size: int,
    manifest: dict[str, Any],
    path: str | Path,
) -> None:
    """A resumed run must be the same run: preset, network, data stream, world size and data.

    Args:
        stream: this run's values of `mf360.train.config.RESUME_KEYS` (data stream and schedule).
    """
    if state["preset"] != preset:
        raise CheckpointError(
            f"{path}: checkpoint of preset {state['preset']!r}, this run asks for {preset!r}"
        )
    if state["model_config"] != model_config:
        diff = sorted(
            k
            for k in set(model_config) | set(state["model_config"])
            if state["model_config"].get(k) != model_config.get(k)
        )
        raise CheckpointError(
            f"{path}: checkpoint's model differs from this run's in {', '.join(diff)}"
        )
    stored = state["train_config"]
    diff = [f"{k}: {stored.get(k)!r} -> {v!r}" for k, v in stream.items() if stored.get(k) != v]
    if diff:
        raise CheckpointError(
            f"{path}: resuming exactly needs the same data stream and schedule; changed {'; '.join(diff)}"
            " (start a new run with another --out to change them)"
        )
    if state["world_size"] != world_size:
        raise CheckpointError(
            f"{path}: saved by {state['world_size']} process(es), resumed with {world_size}; use the same number"
        )
    check_data(state, manifest, path)
    if state["manifest_sha256"] != manifest_digest(manifest):
        raise CheckpointError(
            f"{path}: the dataset's manifest changed since this checkpoint; resuming would not continue the same data stream"
        )
