"""Scoring a model on a split: with camera features and without (the paper's ablation).

For every batch the model runs twice with the same mask: once with the camera image and once with
the camera input replaced by zeros (the paper's "without camera features"). Each sample's mask
comes from its own seeded noise (`sample_noise`), so scores do not depend on batch size, worker
or rank layout.

The scored panorama is the MAE reconstruction: the input's visible patches with the predicted
masked patches pasted in (`mf360.model.reconstruct`), as MAE papers show it; the visible half is
identical in both passes, so the with / without difference comes from the masked half alone.
Errors in physical units (range MAE in metres, intensity MAE, height MAE in metres, Chamfer
distance in metres) are computed on masked valid pixels only, where the model had to predict.
See `mf360.train.metrics` for the MS-SSIM configuration.

With `norm_pix_loss` the predictions are in per-patch normalised units; they are mapped back with
the target patch's mean and std (as MAE's demo does), which leaks those two statistics: compare
such scores only with each other.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mf360.shards.normalize import NormStats, denormalize_lidar, normalize_camera, normalize_lidar
from mf360.train.metrics import abs_error_sums, chamfer_m, mask_to_pixels, ms_ssim

PASSES = ("with_camera", "without_camera")
PASS_LABELS = {"with_camera": "with camera features", "without_camera": "without camera features"}
_FIELDS = (
    "loss",
    "ssim",
    "abs_range",
    "abs_intensity",
    "abs_height",
    "pixels",
    "chamfer",
    "chamfer_frames",
)


def sample_noise(sample_ids: Tensor, length: int, seed: int) -> Tensor:
    """(N,) sample ids -> (N, L) float32 masking noise, a pure function of (seed, id)."""
    rows = []
    for sid in sample_ids.tolist():
        state = np.random.SeedSequence([seed, int(sid)]).generate_state(1)[0]
        gen = torch.Generator().manual_seed(int(state))
        rows.append(torch.rand(length, generator=gen))
    return torch.stack(rows)


def unnormalise_patches(pred: Tensor, lidar: Tensor, valid: Tensor, model: Any) -> Tensor:
    """norm_pix_loss predictions -> normalised-input units with the target patches' statistics.

    Args:
        pred: (N, L, p*p*C) predictions in per-patch normalised units.
        lidar: (N, C, H, W) normalised panorama (the target); valid: (N, 1, H, W) bool.
        model: the model (for `patchify`).

    Returns:
        (N, L, p*p*C) float32: pred * sqrt(var + 1e-6) + mean over each patch's valid pixels.
    """
    from mf360.model.mae import patch_stats

    c = lidar.shape[1]
    target = model.patchify(lidar)
    weight = model.patchify(valid.float().expand(-1, c, -1, -1))
    mean, std = patch_stats(target, weight, c)
    return (pred.float().reshape(*pred.shape[:2], -1, c) * std + mean).reshape(pred.shape)


def reconstruct_passes(
    model: Any, lidar: Tensor, valid: Tensor, camera: Tensor, noise: Tensor, *, amp: bool = False
) -> dict[str, tuple[Any, Tensor]]:
    """The with-camera pass and the paper's no-camera pass (camera zeroed, the same mask).

    Args:
        model: a `MaskedFusion360`; lidar (N, C, H, W) and camera (N, 3, Hc, Wc) normalised;
            valid (N, 1, H, W) bool; noise (N, L) the masking noise of both passes.
        amp: bf16 autocast (CUDA only).

    Returns:
        {"with_camera" | "without_camera": (MAEOutput, (N, C, H, W) float32 reconstruction in
        normalised units: visible patches from the input, masked ones predicted)}.
    """
    from mf360.model import MAEOutput, reconstruct

    cfg = model.config
    outputs = {}
    with torch.autocast(
        lidar.device.type, dtype=torch.bfloat16, enabled=amp and lidar.device.type == "cuda"
    ):
        outputs["with_camera"] = model(lidar, valid, camera, mask_ratio=cfg.mask_ratio, noise=noise)
        if cfg.fusion == "none":
            outputs["without_camera"] = outputs["with_camera"]
        else:
            outputs["without_camera"] = model(
                lidar,
                valid,
                torch.zeros_like(camera),
                mask_ratio=cfg.mask_ratio,
                noise=outputs["with_camera"].noise,
            )
    result = {}
    for name, out in outputs.items():
        pred = out.pred.float()
        if cfg.norm_pix_loss:
            pred = unnormalise_patches(pred, lidar, valid, model)
        result[name] = (out, reconstruct(MAEOutput(out.loss, pred, out.mask, out.noise), lidar))
    return result


@dataclass(frozen=True)
class Unprojection:
    """Panorama pixels back to points along their pixel-centre rays, for the Chamfer distance.

    Attributes:
        projection: the dataset's projection (`mf360.projection.spherical.SphericalProjection`).
    """

    projection: Any

    @classmethod
    def from_manifest(cls, manifest: dict[str, Any]) -> Unprojection | None:
        """None where rows are not elevation bins (`rows: ring`) or the FOV is not recorded."""
        from mf360.shards.manifest import manifest_projection

        projection = manifest_projection(manifest)
        return None if projection is None else cls(projection)

    def points(self, range_m: np.ndarray, pixels: np.ndarray) -> np.ndarray:
        """(H, W) range in metres (negative clipped to 0), (H, W) bool -> (K, 3) float64 points of those pixels."""
        return self.projection.unproject_pixels(np.clip(range_m, 0.0, None), pixels)


class EvalSums:
    """Sums over frames for both passes; all-reduce `values()` across ranks, then `summary()`."""

    def __init__(self) -> None:
        self.frames = 0.0
        self.sums = {p: dict.fromkeys(_FIELDS, 0.0) for p in PASSES}

    def values(self) -> list[float]:
        return [self.frames] + [self.sums[p][f] for p in PASSES for f in _FIELDS]

    @classmethod
    def from_values(cls, values: list[float]) -> EvalSums:
        out = cls()
        out.frames = values[0]
        it = iter(values[1:])
        for p in PASSES:
            for f in _FIELDS:
                out.sums[p][f] = next(it)
        return out

    def summary(self) -> dict[str, dict[str, float]]:
        """Per pass: frames, loss, ms_ssim, range_mae_m, intensity_mae, height_mae_m, chamfer_m (NaN if unscored)."""

        def ratio(a: float, b: float) -> float:
            return a / b if b > 0 else math.nan

        out = {}
        for p in PASSES:
            s = self.sums[p]
            out[p] = {
                "frames": self.frames,
                "loss": ratio(s["loss"], self.frames),
                "ms_ssim": ratio(s["ssim"], self.frames),
                "range_mae_m": ratio(s["abs_range"], s["pixels"]),
                "intensity_mae": ratio(s["abs_intensity"], s["pixels"]),
                "height_mae_m": ratio(s["abs_height"], s["pixels"]),
                "chamfer_m": ratio(s["chamfer"], s["chamfer_frames"]),
            }
        return out


@torch.no_grad()
def evaluate_batches(
    model: torch.nn.Module,
    batches: Iterable[dict[str, Any]],
    stats: NormStats,
    device: torch.device,
    *,
    seed: int = 0,
    max_batches: int | None = None,
    unprojection: Unprojection | None = None,
    amp: bool = False,
    sums: EvalSums | None = None,
) -> EvalSums:
    """Score `model` (a `MaskedFusion360`, not a DDP wrapper) on `batches` from a `ShardDataset`.

    Args:
        seed: masks follow from (seed, sample id).
        max_batches: stop after this many batches.
        unprojection: also compute the Chamfer distance (slow: open3d per frame).
        amp: bf16 autocast (CUDA only).
        sums: accumulate into these (e.g. over several loaders).
    """
    sums = EvalSums() if sums is None else sums
    was_training = model.training
    model.eval()
    cfg = model.config
    try:
        for i, batch in enumerate(batches):
            if max_batches is not None and i >= max_batches:
                break
            lidar_phys = batch["lidar"].to(device)
            lidar, valid = normalize_lidar(lidar_phys, stats)
            camera = normalize_camera(
                batch["camera"].to(device), batch["camera_valid"].to(device), stats
            )
            noise = sample_noise(batch["sample_id"], model.num_patches, seed).to(device)
            n = lidar.shape[0]
            sums.frames += n
            for name, (out, recon) in reconstruct_passes(
                model, lidar, valid, camera, noise, amp=amp
            ).items():
                s = sums.sums[name]
                s["loss"] += float(out.loss) * n
                s["ssim"] += float(ms_ssim(recon, lidar, valid).double().sum())
                pixels = mask_to_pixels(out.mask, model.grid_size, cfg.patch_size) & valid
                recon_phys = denormalize_lidar(recon, stats, valid)
                err, count = abs_error_sums(recon_phys, lidar_phys, pixels)
                total = err.sum(dim=0)
                s["abs_range"] += float(total[0])
                s["abs_intensity"] += float(total[1])
                s["abs_height"] += float(total[2])
                s["pixels"] += float(count.sum())
                if unprojection is not None:
                    rec_r = recon_phys[:, 0].cpu().numpy()
                    tgt_r = lidar_phys[:, 0].float().cpu().numpy()
                    px = pixels[:, 0].cpu().numpy()
                    for k in range(n):
                        d = chamfer_m(
                            unprojection.points(rec_r[k], px[k]),
                            unprojection.points(tgt_r[k], px[k]),
                        )
                        if not math.isnan(d):
                            s["chamfer"] += d
                            s["chamfer_frames"] += 1
    finally:
        model.train(was_training)
    return sums


@dataclass(frozen=True)
class EvalReport:
    """Scores per split and pass: results[split][pass][metric]; plus what was evaluated."""

    results: dict[str, dict[str, dict[str, float]]]
    checkpoint: str
    shards_dir: str
    step: int
    epoch: int
    preset: str
    seed: int

    def to_json(self) -> dict[str, Any]:
        return {
            "checkpoint": self.checkpoint,
            "shards_dir": self.shards_dir,
            "step": self.step,
            "epoch": self.epoch,
            "preset": self.preset,
            "seed": self.seed,
            "results": {
                split: {
                    p: {
                        k: (None if isinstance(v, float) and math.isnan(v) else v)
                        for k, v in r.items()
                    }
                    for p, r in passes.items()
                }
                for split, passes in self.results.items()
            },
        }

    def table_rows(self, metric: str = "ms_ssim") -> list[dict[str, Any]]:
        """The paper's table for one metric: a row per pass, a column per split."""
        rows = []
        for p in PASSES:
            row: dict[str, Any] = {"metric": metric, "input": PASS_LABELS[p]}
            for split, passes in self.results.items():
                row[split] = passes[p][metric]
            rows.append(row)
        return rows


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
    seed: int = 0,
    device: torch.device | None = None,
    chamfer: bool = True,
    amp: bool = True,
    on_batch: Any = None,
    allow_incomplete: bool = False,
) -> EvalReport:
    """MS-SSIM with / without camera features and physical errors, per split.

    The checkpoint's own normalisation statistics are used (those the model was trained with);
    the data must have the checkpoint's schema version and tensor shapes.

    Args:
        splits: split names; None = every split of the manifest that has frames.
        max_frames: score at most this many frames per split (whole row groups drawn at random).
        chamfer: also compute the Chamfer distance (needs elevation rows and the FOV in the manifest).
        on_batch: optional callable(split, frames) for progress reporting.
        allow_incomplete: score the shards of an interrupted conversion (off: DataError).
    """
    from mf360.shards.manifest import read_manifest
    from mf360.train.checkpoint import check_data, resolve_checkpoint

    device = torch.device("cpu") if device is None else device
    path = resolve_checkpoint(checkpoint)
    model, state = load_model(path, device)
    manifest = read_manifest(shards_dir)
    check_data(state, manifest, path)
    stats = NormStats.from_dict(state["stats"])
    if splits is None:
        splits = [
            s
            for s, entry in manifest["splits"].items()
            if entry.get("shards") and sum(e["rows"] for e in entry["shards"])
        ]
    unprojection = Unprojection.from_manifest(manifest) if chamfer else None
    results = {}
    for split in splits:
        sums = EvalSums()
        batches = _iter_split(
            Path(shards_dir), manifest, split, batch_size, max_frames, seed, allow_incomplete
        )
        if on_batch is not None:
            batches = _tap(batches, lambda b, split=split: on_batch(split, len(b["sample_id"])))
        evaluate_batches(
            model, batches, stats, device, seed=seed, unprojection=unprojection, amp=amp, sums=sums
        )
        results[split] = sums.summary()
    return EvalReport(
        results,
        str(path),
        str(shards_dir),
        int(state["step"]),
        int(state["epoch"]),
        str(state["preset"]),
        seed,
    )


def _tap(batches: Iterable[dict[str, Any]], fn: Any) -> Iterator[dict[str, Any]]:
    for b in batches:
        fn(b)
        yield b
