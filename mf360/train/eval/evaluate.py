"""Scoring a model on a split: the camera input, its controls and no-model baselines.

Every frame is scored, for each mask seed, with the same mask under every input (`INPUTS`):

- `camera`: the frame's own camera image.
- `camera_shuffled`: another frame's camera image of the same split (a deterministic
  derangement: frame k of the reading order gets frame (k + ceil(n / 2)) mod n's camera).
- `camera_zeros`: zeros after normalisation (the training mean; the paper's "without camera").
- `camera_black`: a black raw image (RGB 0), normalised like any image.
- `camera_tokens_zero`: the camera encoder's output replaced by zero vectors at the fusion input
  (`MaskedFusion360.forward(zero_camera_tokens=True)`).
- `lidar_only`: a LiDAR-only checkpoint (`fusion="none"`) on the same masks.
- `copy_baseline`, `interp_baseline`: no model (`mf360.train.baselines`).

Each sample's mask comes from its own seeded noise (`sample_noise` of (seed, sample id)), so
scores do not depend on batch size, worker or rank layout, and are the same for every input.

The scored panorama is the MAE reconstruction: the input's visible patches with the predicted
masked patches pasted in (`mf360.model.reconstruct`). The headline metrics (`METRICS`, see
`mf360.train.metrics` and docs/evaluation.md) use only pixels of masked patches that have a LiDAR
return in the target: `ms_ssim_masked`, `range_mae_masked_m`, `intensity_mae_masked`,
`height_mae_masked_m`, `chamfer_masked_m` (points of those pixels), `mse_masked` (normalised
units). `ms_ssim_full_image` and `ms_ssim_authors` are secondary. No empty pixel is filled in.

With `norm_pix_loss` the predictions are in per-patch normalised units; they are mapped back with
the target patch's mean and std (as MAE's demo does), which leaks those two statistics: compare
such scores only with each other.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from mf360.shards.normalize import NormStats
from mf360.train.baselines import BASELINES
from mf360.train.eval.inputs import (
    CAMERA_INPUTS,
    paired_batches,
)
from mf360.train.eval.report import EvalReport
from mf360.train.eval.scores import (
    METRICS,
    Unprojection,
    evaluate_batches,
)


def load_model(
    checkpoint: str | Path, device: torch.device
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """Rebuild the network from a checkpoint's stored config and weights (weights-only load)."""
    from mf360.model import MaskedFusion360, ModelConfig
    from mf360.train.checkpoint import load_checkpoint

    state = load_checkpoint(checkpoint)
    model = MaskedFusion360(ModelConfig.from_dict(state["model_config"]))
    model.load_state_dict(state["model"])
    return model.to(device).eval(), state


def _iter_split(
    root: Path,
    manifest: dict[str, Any],
    split: str,
    batch_size: int,
    max_frames: int | None,
    seed: int,
    allow_incomplete: bool = False,
) -> Iterator[dict[str, Any]]:
    from mf360.shards.dataset import ShardDataset

    # A frame budget draws whole row groups at random (seeded) so the subset spans the split.
    ds = ShardDataset(
        root,
        split,
        batch_size,
        seed=seed,
        shuffle=max_frames is not None,
        shuffle_buffer=0,
        drop_last=False,
        manifest=manifest,
        allow_incomplete=allow_incomplete,
    )
    seen = 0
    for batch in ds:
        if max_frames is not None:
            if seen >= max_frames:
                return
            keep = min(len(batch["sample_id"]), max_frames - seen)
            batch = {k: v[:keep] for k, v in batch.items()}
        seen += len(batch["sample_id"])
        yield batch


def evaluate_checkpoint(
    checkpoint: str | Path,
    shards_dir: str | Path,
    splits: Iterable[str] | None = None,
    *,
    batch_size: int = 8,
    max_frames: int | None = None,
    seeds: Sequence[int] = (0, 1, 2),
    lidar_only: str | Path | None = None,
    device: torch.device | None = None,
    chamfer: bool = True,
    amp: bool = True,
    on_batch: Any = None,
    allow_incomplete: bool = False,
    camera_columns_only: bool = False,
) -> EvalReport:
    """Every input of `INPUTS` (that applies) and every metric, per split and mask seed.

    The checkpoint's own normalisation statistics are used (those the model was trained with);
    the data must have the checkpoint's schema version and tensor shapes. A checkpoint with
    `fusion="none"` is itself scored as input `lidar_only` (no camera inputs).

    Args:
        splits: split names; None = every split of the manifest that has frames.
        max_frames: score at most this many frames per split (whole row groups drawn at random).
        seeds: mask seeds; every input sees the same masks for a seed.
        lidar_only: a LiDAR-only checkpoint to score as input `lidar_only` (same masks).
        chamfer: also compute the Chamfer distance (needs elevation rows and the FOV in the manifest).
        on_batch: optional callable(split, frames) for progress reporting.
        allow_incomplete: score the shards of an interrupted conversion (off: DataError).
        camera_columns_only: score only the panorama columns the cameras see (the manifest's
            `cameras.panorama_columns_seen`, e.g. a forward perspective camera's sector).
    """
    from mf360.shards.manifest import read_manifest
    from mf360.train.checkpoint import CheckpointError, check_data, resolve_checkpoint

    device = torch.device("cpu") if device is None else device
    path = resolve_checkpoint(checkpoint)
    model, state = load_model(path, device)
    manifest = read_manifest(shards_dir)
    check_data(state, manifest, path)
    stats = NormStats.from_dict(state["stats"])
    fusion = model.config.fusion
    other = other_path = None
    if lidar_only is not None:
        other_path = resolve_checkpoint(lidar_only)
        other = _load_lidar_only(other_path, model, state, manifest, path, device)
    if fusion == "none":
        if other is not None:
            raise CheckpointError(f"{path} is itself a LiDAR-only checkpoint; drop --lidar-only")
        model, other, other_path = None, model, path
    inputs = _scored_inputs(model is not None, other is not None)
    splits = _splits_with_frames(manifest) if splits is None else splits
    scoring = _Scoring(
        model,
        other,
        stats,
        device,
        Unprojection.from_manifest(manifest) if chamfer else None,
        camera_columns(manifest, shards_dir) if camera_columns_only else None,
        amp,
    )
    per_seed: dict[str, dict[str, dict[str, list[float]]]] = {}
    offsets: dict[str, int] = {}
    root = Path(shards_dir)
    for split in splits:

        def make(split: str = split) -> Iterator[dict[str, Any]]:
            # The frame subset and its order depend on the data seed 0 only, not the mask seed.
            return _iter_split(root, manifest, split, batch_size, max_frames, 0, allow_incomplete)

        n = _split_frames(root, manifest, split, max_frames, allow_incomplete)
        split_inputs = [i for i in inputs if not (i == "camera_shuffled" and n < 2)]
        per_seed[split] = {i: {m: [] for m in (*METRICS, "frames")} for i in split_inputs}
        for seed in seeds:
            batches: Iterable[dict[str, Any]] = make()
            if "camera_shuffled" in split_inputs:
                batches, offsets[split] = paired_batches(make, n)
            if on_batch is not None:
                batches = _tap(batches, lambda b, split=split: on_batch(split, len(b["sample_id"])))
            summary = scoring.summary(batches, split_inputs, seed)
            for name in split_inputs:
                for metric, values in per_seed[split][name].items():
                    values.append(summary[name][metric])
    return EvalReport(
        per_seed,
        str(path),
        str(shards_dir),
        int(state["step"]),
        int(state["epoch"]),
        str(state["preset"]),
        tuple(int(s) for s in seeds),
        fusion,
        None if other_path is None else str(other_path),
        offsets,
    )


def _load_lidar_only(
    other_path: Path,
    model: torch.nn.Module,
    state: dict[str, Any],
    manifest: dict[str, Any],
    path: Path,
    device: torch.device,
) -> torch.nn.Module:
    """The `--lidar-only` checkpoint, checked against the data and the scored checkpoint."""
    from mf360.train.checkpoint import CheckpointError, check_data

    other, other_state = load_model(other_path, device)
    check_data(other_state, manifest, other_path)
    if other.config.fusion != "none":
        raise CheckpointError(
            f"{other_path}: --lidar-only needs a checkpoint trained with fusion 'none', "
            f"this one has {other.config.fusion!r}"
        )
    if other.num_patches != model.num_patches:
        raise CheckpointError(f"{other_path}: another patch grid than {path}")
    if other_state["stats"] != state["stats"]:
        raise CheckpointError(
            f"{other_path}: trained with other normalisation statistics than {path}"
        )
    return other


def _scored_inputs(fusion_model: bool, lidar_only_model: bool) -> list[str]:
    """The inputs of `INPUTS` that the models at hand can score, in `INPUTS` order."""
    inputs = list(CAMERA_INPUTS) if fusion_model else []
    inputs += ["lidar_only"] if lidar_only_model else []
    return inputs + list(BASELINES)


def _splits_with_frames(manifest: dict[str, Any]) -> list[str]:
    return [
        s
        for s, entry in manifest["splits"].items()
        if entry.get("shards") and sum(e["rows"] for e in entry["shards"])
    ]


def _split_frames(
    root: Path,
    manifest: dict[str, Any],
    split: str,
    max_frames: int | None,
    allow_incomplete: bool,
) -> int:
    """How many frames of `split` are scored (at most `max_frames`)."""
    from mf360.shards.dataset import ShardDataset

    n = ShardDataset(
        root, split, 1, drop_last=False, manifest=manifest, allow_incomplete=allow_incomplete
    ).num_samples
    return n if max_frames is None else min(n, max_frames)


@dataclass(frozen=True)
class _Scoring:
    """What stays fixed while `evaluate_checkpoint` scores each split and mask seed."""

    model: torch.nn.Module | None
    lidar_only: torch.nn.Module | None
    stats: NormStats
    device: torch.device
    unprojection: Unprojection | None
    score_columns: Tensor | None
    amp: bool

    def summary(
        self, batches: Iterable[dict[str, Any]], inputs: Sequence[str], seed: int
    ) -> dict[str, dict[str, float]]:
        return evaluate_batches(
            self.model,
            batches,
            self.stats,
            self.device,
            inputs=inputs,
            seed=seed,
            unprojection=self.unprojection,
            amp=self.amp,
            lidar_only=self.lidar_only,
            score_columns=self.score_columns,
        ).summary()


def camera_columns(manifest: dict[str, Any], shards_dir: str | Path = "") -> Tensor:
    """(W,) bool panorama columns seen by the conversion's cameras (`cameras.panorama_columns_seen`)."""
    cameras = manifest.get("cameras")
    if not cameras or "panorama_columns_seen" not in cameras:
        raise ValueError(
            f"{shards_dir}: the manifest records no camera coverage (converted by an older mf360); "
            "convert again to use --camera-columns-only"
        )
    width = int(manifest["tensors"]["range_m"]["shape"][1])
    columns = torch.zeros(width, dtype=torch.bool)
    for start, stop in cameras["panorama_columns_seen"]:
        columns[start:stop] = True
    return columns


def _tap(batches: Iterable[dict[str, Any]], fn: Any) -> Iterator[dict[str, Any]]:
    for b in batches:
        fn(b)
        yield b


__all__ = [
    "camera_columns",
    "evaluate_checkpoint",
    "load_model",
]
