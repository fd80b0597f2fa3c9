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
content_digest               xxh3-128 of everything above (`state_digest`), checked on load
```

`save_checkpoint` keeps the checkpoint it replaces as `checkpoint.prev.pt` (a hard link, no copy),
so a run always has its last two checkpoints; temp files of interrupted writes are removed by
`remove_stale_temps` when a run starts. `load_checkpoint` refuses anything that is not exactly what
was saved: unsafe pickles, a changed byte (digest), missing keys, or a `model_config` outside sane
sizes (before any network is allocated).
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import pickle
import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
import xxhash

from mf360._io import atomic_path, stale_temps
from mf360.shards.manifest import as_manifest, raw_manifest
from mf360.shards.record import (
    CAMERA_COLUMNS,
    LIDAR_CHANNELS,
    SCHEMA_VERSION,
    schema_version_message,
)

CHECKPOINT_NAME = "checkpoint.pt"
PREVIOUS_NAME = "checkpoint.prev.pt"
CHECKPOINT_FORMAT = "mf360.train"
CHECKPOINT_VERSION = 1
DIGEST_KEY = "content_digest"
REQUIRED_KEYS = (
    "format", "checkpoint_version", "schema_version", "preset", "model_config", "train_config",
    "model", "optimizer", "scheduler", "step", "epoch", "batches_in_epoch", "epoch_loss",
    "rng_torch", "rng_cuda", "data_seed", "world_size", "stats", "tensors", "manifest_sha256",
    "history",
)  # fmt: skip
# Sane bounds of a stored model_config: refuse before allocating (the paper preset: 937 M).
MAX_PARAMETERS = 20_000_000_000
MAX_INT_FIELD = 65_536


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or does not fit the run or data; names the file."""


def manifest_digest(manifest: Mapping[str, Any]) -> str:
    """sha256 of the manifest's canonical JSON."""
    text = json.dumps(raw_manifest(manifest), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint file, or a RUN_DIR holding `checkpoint.pt`."""
    path = Path(path)
    return path / CHECKPOINT_NAME if path.is_dir() else path


def state_digest(state: dict[str, Any]) -> str:
    """xxh3-128 of a checkpoint's content: every tensor's dtype, shape and bytes and every plain value.

    The `content_digest` key itself is left out. Dict keys are taken in sorted order.
    """
    h = xxhash.xxh3_128()

    def feed(value: Any) -> None:
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        elif isinstance(value, dict):
            keys = sorted((k for k in value if k != DIGEST_KEY), key=repr)
            h.update(b"D%d" % len(keys))
            for key in keys:
                feed(key)
                feed(value[key])
        elif isinstance(value, (list, tuple)):
            h.update(b"L%d" % len(value) if isinstance(value, list) else b"U%d" % len(value))
            for item in value:
                feed(item)
        else:
            h.update(f"{type(value).__name__}:{value!r};".encode())

    feed(state)
    return h.hexdigest()


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write `state` with its content digest atomically; the file it replaces becomes `checkpoint.prev.pt`.

    A crash at any moment leaves `path` holding a complete checkpoint (the old or the new one).
    """
    path = Path(path)
    state = {**state, DIGEST_KEY: state_digest(state)}
    with atomic_path(path) as tmp:
        _save(state, tmp, path)
        if path.is_file():
            previous = path.with_name(PREVIOUS_NAME)
            with atomic_path(previous) as keep:
                keep.unlink()
                try:
                    os.link(path, keep)
                except OSError:  # no hard links on this file system
                    shutil.copyfile(path, keep)
    return path


def _save(state: dict[str, Any], tmp: Path, path: Path) -> None:
    """`torch.save` to `tmp`; a failed write becomes one line naming `path` (OSError: the CLI
    adds what to do for a full disk) instead of torch's RuntimeError and its traceback."""
    try:
        torch.save(state, tmp)
    except OSError as err:
        raise OSError(err.errno, err.strerror or str(err), str(path)) from None
    except RuntimeError as err:  # torch reports a failed write (a full disk) as RuntimeError
        text = " ".join(str(err).split())[-200:]
        if "write" not in text.lower():
            raise
        try:
            free = shutil.disk_usage(path.parent).free
        except OSError:
            free = None
        written = tmp.stat().st_size if tmp.exists() else 0
        if free is not None and free <= max(written, 1 << 20):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path)) from None
        raise CheckpointError(f"{path}: cannot write the checkpoint ({text})") from None


def remove_stale_temps(run_dir: str | Path) -> list[Path]:
    """Delete temp files that interrupted atomic writes left in RUN_DIR; returns them."""
    removed = []
    for name in (CHECKPOINT_NAME, PREVIOUS_NAME, "metrics.csv", "config.json"):
        for tmp in stale_temps(Path(run_dir) / name):
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def check_model_config(config: Any, path: str | Path) -> Any:
    """A stored `model_config` as a validated `ModelConfig`, refused if its sizes are not sane.

    Runs before any allocation: every integer within `MAX_INT_FIELD`, every float finite, and
    the estimated parameter count within `MAX_PARAMETERS`; then `ModelConfig`'s own validation.
    """
    from mf360.model import ModelConfig

    if not isinstance(config, dict):
        raise CheckpointError(f"{path}: model_config is not a dict of sizes")
    for key, value in config.items():
        values = value if isinstance(value, (list, tuple)) else [value]
        for v in values:
            if isinstance(v, bool) or isinstance(v, str):
                continue
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise CheckpointError(
                    f"{path}: model_config {key}={value!r} is not a finite number"
                )
            if isinstance(v, int) and not 0 <= v <= MAX_INT_FIELD:
                raise CheckpointError(
                    f"{path}: model_config {key}={value!r} is outside 0..{MAX_INT_FIELD}: not a sane model"
                )
    params = 0.0
    width = (
        float(config.get("mlp_ratio", 4.0))
        if isinstance(config.get("mlp_ratio"), (int, float))
        else 4.0
    )
    for stage in ("encoder", "camera", "fusion", "decoder"):
        dim, depth = config.get(f"{stage}_dim", 0), config.get(f"{stage}_depth", 0)
        if isinstance(dim, int) and isinstance(depth, int):
            params += depth * (4 + 2 * width) * dim * dim  # attention + MLP weights per block
    if params > MAX_PARAMETERS:
        raise CheckpointError(
            f"{path}: model_config describes ~{params:.2g} parameters (limit {MAX_PARAMETERS:.0e}): not a sane model"
        )
    try:
        return ModelConfig.from_dict(config)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: invalid model_config: {err}") from None


def _unsafe_global(message: str) -> str:
    match = re.search(r"GLOBAL ([\w.]+)", message)
    return f" such as {match.group(1)}" if match else ""


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load and check a checkpoint (weights-only unpickling: no arbitrary code runs).

    Raises:
        CheckpointError: missing file, not an mf360 checkpoint (unsafe pickle, missing keys),
            another checkpoint / schema version, a content digest that does not match (a changed
            byte), or an insane `model_config`; one line naming the file.
    """
    path = resolve_checkpoint(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no checkpoint")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        # Not torch's advice (which suggests weights_only=False): this file is not ours.
        raise CheckpointError(
            f"{path}: not an mf360 checkpoint: it holds pickled Python objects{_unsafe_global(str(err))} "
            "that a weights-only load refuses; not loaded, for safety"
        ) from None
    except (OSError, RuntimeError, EOFError, ValueError, KeyError, IndexError, TypeError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"{path}: unreadable checkpoint (damaged or truncated): {first}"
        ) from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not an mf360 training checkpoint")
    if state.get("checkpoint_version") != CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {state.get('checkpoint_version')}, this mf360 reads version {CHECKPOINT_VERSION}"
        )
    if state.get("schema_version") != SCHEMA_VERSION:
        raise CheckpointError(
            f"{schema_version_message(path, state.get('schema_version'))}, then retrain"
        )
    missing = [k for k in REQUIRED_KEYS if k not in state]
    if missing:
        raise CheckpointError(
            f"{path}: not a complete mf360 checkpoint: missing {', '.join(missing)}"
        )
    stored = state.get(DIGEST_KEY)
    if stored is None:
        raise CheckpointError(
            f"{path}: no content digest (written by an older mf360?); retrain or resave it"
        )
    if state_digest(state) != stored:
        previous = path.with_name(PREVIOUS_NAME)
        also = (
            f"; the previous checkpoint is {previous}"
            if previous.is_file() and previous != path
            else ""
        )
        raise CheckpointError(
            f"{path}: content differs from its digest: the file was damaged after it was written{also}"
        )
    check_model_config(state["model_config"], path)
    return state


def check_data(state: dict[str, Any], manifest: Mapping[str, Any], path: str | Path) -> None:
    """The data's schema version, model-input channels and tensor shapes must be the ones the
    checkpoint was trained on."""
    if manifest.get("schema_version") != state["schema_version"]:
        raise CheckpointError(
            f"{path}: trained on schema version {state['schema_version']}, the data is version {manifest.get('schema_version')}"
        )
    # The model's inputs must be there with the same shapes: its LiDAR channels and, when it was
    # trained with cameras, the camera columns; other columns (label, index) do not matter.
    channels = tuple(state["stats"].get("lidar_channels", LIDAR_CHANNELS))
    inputs = as_manifest(manifest).lidar_channels
    if inputs != channels:
        raise CheckpointError(
            f"{path}: trained on LiDAR channels {', '.join(channels)}, the data's model inputs are "
            f"{', '.join(inputs)}"
        )
    for name in (*channels, *(c for c in CAMERA_COLUMNS if c in state["tensors"])):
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
