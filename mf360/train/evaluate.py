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

import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mf360.shards.normalize import NormStats, denormalize_lidar, normalize_camera, normalize_lidar
from mf360.train.baselines import BASELINES
from mf360.train.metrics import (
    abs_error_sums,
    chamfer_m,
    mask_to_pixels,
    masked_ms_ssim,
    ms_ssim_authors,
)

CAMERA_INPUTS = (
    "camera",
    "camera_shuffled",
    "camera_zeros",
    "camera_black",
    "camera_tokens_zero",
)
INPUTS = (*CAMERA_INPUTS, "lidar_only", *BASELINES)
INPUT_LABELS = {
    "camera": "the frame's own camera",
    "camera_shuffled": "another frame's camera (same split)",
    "camera_zeros": "zeros after normalisation",
    "camera_black": "a black raw image",
    "camera_tokens_zero": "camera tokens zeroed at the fusion",
    "lidar_only": "LiDAR-only model (fusion none)",
    "copy_baseline": "no model: nearest visible pixel of the row",
    "interp_baseline": "no model: linear between visible columns",
}
METRICS = (
    "ms_ssim_masked",
    "range_mae_masked_m",
    "intensity_mae_masked",
    "height_mae_masked_m",
    "chamfer_masked_m",
    "mse_masked",
    "ms_ssim_full_image",
    "ms_ssim_authors",
    "loss",
)
_FIELDS = (
    "loss",
    "loss_frames",
    "ssim_masked",
    "ssim_masked_frames",
    "ssim_full",
    "ssim_full_frames",
    "ssim_authors",
    "ssim_authors_frames",
    "sq_err",
    "sq_count",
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


def camera_input(
    name: str, batch: dict[str, Any], stats: NormStats, device: torch.device
) -> Tensor | None:
    """The normalised (N, 3, Hc, Wc) camera tensor of a camera input (see `CAMERA_INPUTS`).

    `camera_shuffled` needs the batch's `camera_other` / `camera_other_valid` (the cameras of the
    frames the derangement assigns, `paired_batches`). None for batches of shards without
    cameras (only a LiDAR-only model takes them).
    """
    if "camera" not in batch:
        return None
    valid = batch["camera_valid"].to(device)
    if name in ("camera", "camera_tokens_zero"):
        return normalize_camera(batch["camera"].to(device), valid, stats)
    if name == "camera_shuffled":
        if "camera_other" not in batch:
            raise ValueError("camera_shuffled needs batches from paired_batches (camera_other)")
        return normalize_camera(
            batch["camera_other"].to(device), batch["camera_other_valid"].to(device), stats
        )
    if name == "camera_zeros":
        cam = batch["camera"]
        return torch.zeros(cam.shape[0], cam.shape[3], cam.shape[1], cam.shape[2], device=device)
    if name == "camera_black":
        return normalize_camera(torch.zeros_like(batch["camera"]).to(device), valid, stats)
    raise ValueError(f"unknown camera input {name!r}; known: {CAMERA_INPUTS}")


def model_reconstruction(
    model: Any,
    lidar: Tensor,
    valid: Tensor,
    camera: Tensor | None,
    noise: Tensor,
    *,
    zero_camera_tokens: bool = False,
    amp: bool = False,
) -> tuple[Any, Tensor]:
    """One model pass on a fixed mask and its reconstruction.

    Args:
        model: a `MaskedFusion360`; lidar (N, C, H, W) and camera (N, 3, Hc, Wc) normalised;
            valid (N, 1, H, W) bool; noise (N, L) the masking noise.
        zero_camera_tokens: replace the camera tokens by zeros at the fusion input.
        amp: bf16 autocast (CUDA only).

    Returns:
        (MAEOutput with float32 `pred` in normalised-input units, (N, C, H, W) float32
        reconstruction: visible patches from the input, masked ones predicted).
    """
    from mf360.model import MAEOutput, reconstruct

    cfg = model.config
    with torch.autocast(
        lidar.device.type, dtype=torch.bfloat16, enabled=amp and lidar.device.type == "cuda"
    ):
        out = model(
            lidar,
            valid,
            camera,
            mask_ratio=cfg.mask_ratio,
            noise=noise,
            zero_camera_tokens=zero_camera_tokens,
        )
    pred = out.pred.float()
    if cfg.norm_pix_loss:
        pred = unnormalise_patches(pred, lidar, valid, model)
    out = MAEOutput(out.loss, pred, out.mask, out.noise)
    return out, reconstruct(out, lidar).float()


def reconstruct_passes(
    model: Any, lidar: Tensor, valid: Tensor, camera: Tensor, noise: Tensor, *, amp: bool = False
) -> dict[str, tuple[Any, Tensor]]:
    """The with-camera pass and the paper's no-camera pass (camera zeroed, the same mask).

    For pictures (`mf360.viz.recon`); `evaluate_batches` scores every input of `INPUTS`.

    Returns:
        {"with_camera" | "without_camera": (MAEOutput, (N, C, H, W) float32 reconstruction)}.
    """
    with_cam = model_reconstruction(model, lidar, valid, camera, noise, amp=amp)
    if model.config.fusion == "none":
        return {"with_camera": with_cam, "without_camera": with_cam}
    zeros = torch.zeros_like(camera)
    return {
        "with_camera": with_cam,
        "without_camera": model_reconstruction(model, lidar, valid, zeros, noise, amp=amp),
    }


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
    """Sums over frames per input; all-reduce `values()` across ranks, then `summary()`.

    Args:
        inputs: the input names scored (keys of `sums`).
    """

    def __init__(self, inputs: Sequence[str]) -> None:
        self.inputs = tuple(inputs)
        self.frames = 0.0
        self.sums = {p: dict.fromkeys(_FIELDS, 0.0) for p in self.inputs}

    def values(self) -> list[float]:
        return [self.frames] + [self.sums[p][f] for p in self.inputs for f in _FIELDS]

    @classmethod
    def from_values(cls, values: list[float], inputs: Sequence[str]) -> EvalSums:
        out = cls(inputs)
        out.frames = values[0]
        it = iter(values[1:])
        for p in out.inputs:
            for f in _FIELDS:
                out.sums[p][f] = next(it)
        return out

    def summary(self) -> dict[str, dict[str, float]]:
        """Per input: frames and every metric of `METRICS` (NaN where nothing was scored).

        MS-SSIMs and the Chamfer distance are means over frames (frames without a masked valid
        pixel are skipped); errors are means over all masked valid pixels of the split.
        """

        def ratio(a: float, b: float) -> float:
            return a / b if b > 0 else math.nan

        out = {}
        for p in self.inputs:
            s = self.sums[p]
            out[p] = {
                "frames": self.frames,
                "ms_ssim_masked": ratio(s["ssim_masked"], s["ssim_masked_frames"]),
                "range_mae_masked_m": ratio(s["abs_range"], s["pixels"]),
                "intensity_mae_masked": ratio(s["abs_intensity"], s["pixels"]),
                "height_mae_masked_m": ratio(s["abs_height"], s["pixels"]),
                "chamfer_masked_m": ratio(s["chamfer"], s["chamfer_frames"]),
                "mse_masked": ratio(s["sq_err"], s["sq_count"]),
                "ms_ssim_full_image": ratio(s["ssim_full"], s["ssim_full_frames"]),
                "ms_ssim_authors": ratio(s["ssim_authors"], s["ssim_authors_frames"]),
                "loss": ratio(s["loss"], s["loss_frames"]),
            }
        return out


def _add_finite(s: dict[str, float], key: str, values: Tensor) -> None:
    v = values.double()
    ok = torch.isfinite(v)
    s[key] += float(v[ok].sum())
    s[key + "_frames"] += float(ok.sum())


def mask_from_noise(noise: Tensor, mask_ratio: float) -> Tensor:
    """(N, L) noise -> (N, L) float32 mask, 1 = masked: MAE's rule, as
    `MaskedFusion360.random_masking` (the round(L * (1 - ratio)) lowest-noise patches stay
    visible)."""
    keep = round(noise.shape[1] * (1.0 - mask_ratio))
    mask = torch.ones_like(noise, dtype=torch.float32)
    mask.scatter_(1, torch.argsort(noise, dim=1, stable=True)[:, :keep], 0.0)
    return mask


def masked_patch_matrix(patches: Tensor, noise: Tensor, mask: Tensor) -> Tensor:
    """(N, L, P) patches -> (N, L_masked, P), the masked ones in masking order (ascending noise),
    as the authors' `patches[batch_range, masked_indices]`."""
    keep = patches.shape[1] - int(mask[0].sum())
    order = torch.argsort(noise, dim=1, stable=True)[:, keep:]
    return patches.gather(1, order[..., None].expand(-1, -1, patches.shape[-1]))


def score_reconstruction(
    s: dict[str, float],
    recon: Tensor,
    lidar: Tensor,
    lidar_phys: Tensor,
    valid: Tensor,
    masked: Tensor,
    mask: Tensor,
    noise: Tensor,
    stats: NormStats,
    patch_size: int,
    unprojection: Unprojection | None,
    authors: bool = True,
) -> None:
    """Add one batch's scores of `recon` to the sums `s` of one input.

    Args:
        recon, lidar: (N, C, H, W) reconstruction and target, normalised; lidar_phys the target
            in physical units; valid, masked: (N, 1, H, W) bool; mask, noise: (N, L) the mask.
        authors: also compute `ms_ssim_authors` (else it stays NaN).
    """
    from mf360.model import patchify

    pixels = masked & valid
    ssim_masked, ssim_full = masked_ms_ssim(recon, lidar, valid, masked, valid)
    _add_finite(s, "ssim_masked", ssim_masked)
    _add_finite(s, "ssim_full", ssim_full)
    if authors:
        _add_finite(
            s,
            "ssim_authors",
            ms_ssim_authors(
                masked_patch_matrix(patchify(recon, patch_size), noise, mask),
                masked_patch_matrix(patchify(lidar.float(), patch_size), noise, mask),
            ),
        )
    sq = ((recon.double() - lidar.double()) ** 2) * pixels
    s["sq_err"] += float(sq.sum())
    s["sq_count"] += float(pixels.sum()) * lidar.shape[1]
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
        for k in range(recon.shape[0]):
            d = chamfer_m(
                unprojection.points(rec_r[k], px[k]), unprojection.points(tgt_r[k], px[k])
            )
            if not math.isnan(d):
                s["chamfer"] += d
                s["chamfer_frames"] += 1


@torch.no_grad()
def evaluate_batches(
    model: torch.nn.Module | None,
    batches: Iterable[dict[str, Any]],
    stats: NormStats,
    device: torch.device,
    *,
    inputs: Sequence[str] = ("camera", "camera_zeros"),
    seed: int = 0,
    max_batches: int | None = None,
    unprojection: Unprojection | None = None,
    amp: bool = False,
    sums: EvalSums | None = None,
    lidar_only: torch.nn.Module | None = None,
    authors: bool = True,
    score_columns: Tensor | None = None,
) -> EvalSums:
    """Score `inputs` (names of `INPUTS`) on `batches` from a `ShardDataset`, all on the same masks.

    Args:
        model: a `MaskedFusion360` (not a DDP wrapper); for the camera inputs. A model with
            `fusion="none"` ignores its camera: score it as `camera` (or pass it as `lidar_only`).
        inputs: what to score; `camera_shuffled` needs `paired_batches`; `lidar_only` needs
            `lidar_only`; baselines need no model.
        seed: masks follow from (seed, sample id).
        max_batches: stop after this many batches.
        unprojection: also compute the Chamfer distance (slow: open3d per frame).
        amp: bf16 autocast (CUDA only).
        sums: accumulate into these (e.g. over several loaders).
        lidar_only: the LiDAR-only model for input `lidar_only`.
        authors: also compute `ms_ssim_authors` (per-epoch validation skips it).
        score_columns: (W,) bool; score only pixels of these panorama columns (the model still
            sees the whole panorama). The authors' patch-matrix MS-SSIM stays on whole patches.
    """
    inputs = tuple(inputs)
    unknown = [n for n in inputs if n not in INPUTS]
    if unknown:
        raise ValueError(f"unknown evaluation inputs {unknown}; known: {INPUTS}")
    ref = model if model is not None else lidar_only
    if ref is None:
        raise ValueError("give a model or a lidar_only model (its patch grid defines the masks)")
    if "lidar_only" in inputs and lidar_only is None:
        raise ValueError("input lidar_only needs a lidar_only model")
    if any(n in CAMERA_INPUTS for n in inputs) and model is None:
        raise ValueError("camera inputs need a model")
    cfg = ref.config
    if model is not None and lidar_only is not None and lidar_only.num_patches != model.num_patches:
        raise ValueError("the LiDAR-only model has another patch grid than the fusion model")
    sums = EvalSums(inputs) if sums is None else sums
    models = [m for m in (model, lidar_only) if m is not None]
    was_training = [m.training for m in models]
    for m in models:
        m.eval()
    try:
        for i, batch in enumerate(batches):
            if max_batches is not None and i >= max_batches:
                break
            lidar_phys = batch["lidar"].to(device)
            lidar, valid = normalize_lidar(lidar_phys, stats)
            noise = sample_noise(batch["sample_id"], ref.num_patches, seed).to(device)
            sums.frames += lidar.shape[0]
            mask = mask_from_noise(noise, cfg.mask_ratio)
            masked = mask_to_pixels(mask, ref.grid_size, cfg.patch_size)
            for name in inputs:
                if name in BASELINES:
                    recon, out = BASELINES[name](lidar, masked, valid), None
                else:
                    net = lidar_only if name == "lidar_only" else model
                    camera = None
                    if net.config.fusion != "none" and name != "camera_tokens_zero":
                        camera = camera_input(name, batch, stats, device)
                    out, recon = model_reconstruction(
                        net,
                        lidar,
                        valid,
                        camera,
                        noise,
                        zero_camera_tokens=name == "camera_tokens_zero",
                        amp=amp,
                    )
                    if not torch.equal(out.mask, mask):
                        raise RuntimeError(f"input {name} got another mask")  # cannot happen
                s = sums.sums[name]
                scored_valid, scored_masked = valid, masked
                if score_columns is not None:
                    cols = score_columns.to(device)[None, None, None, :]
                    scored_valid, scored_masked = valid & cols, masked & cols
                if out is not None:
                    s["loss"] += float(out.loss) * lidar.shape[0]
                    s["loss_frames"] += lidar.shape[0]
                score_reconstruction(
                    s, recon, lidar, lidar_phys, scored_valid, scored_masked, mask, noise, stats,
                    cfg.patch_size, unprojection, authors,
                )  # fmt: skip
    finally:
        for m, t in zip(models, was_training, strict=True):
            m.train(t)
    return sums


def _clean(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    return value


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; 0 for one value) of the finite values."""
    v = np.array([x for x in values if not math.isnan(x)], dtype=np.float64)
    if len(v) == 0:
        return math.nan, math.nan
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0


BENEFIT_METRICS = ("range_mae_masked_m", "ms_ssim_masked")
BENEFIT_PAIRS = (("camera", "camera_shuffled"), ("camera", "lidar_only"))


@dataclass(frozen=True)
class EvalReport:
    """Scores per split, input and mask seed, and what was evaluated.

    Attributes:
        per_seed: per_seed[split][input][metric] -> one value per seed of `seeds`.
        fusion: the checkpoint's fusion variant (`ModelConfig.fusion`).
        lidar_only_checkpoint: the checkpoint scored as input `lidar_only`, if any.
    """

    per_seed: dict[str, dict[str, dict[str, list[float]]]]
    checkpoint: str
    shards_dir: str
    step: int
    epoch: int
    preset: str
    seeds: tuple[int, ...]
    fusion: str
    lidar_only_checkpoint: str | None = None
    derangement: dict[str, int] = field(default_factory=dict)

    @property
    def results(self) -> dict[str, dict[str, dict[str, float]]]:
        """results[split][input][metric]: the mean over mask seeds."""
        return self._reduce(0)

    @property
    def std(self) -> dict[str, dict[str, dict[str, float]]]:
        """std[split][input][metric]: the sample standard deviation over mask seeds."""
        return self._reduce(1)

    def _reduce(self, k: int) -> dict[str, dict[str, dict[str, float]]]:
        return {
            split: {
                name: {m: mean_std(v)[k] for m, v in metrics.items()}
                for name, metrics in inputs.items()
            }
            for split, inputs in self.per_seed.items()
        }

    def camera_benefit(self) -> list[dict[str, Any]]:
        """`camera` vs `camera_shuffled` and vs `lidar_only`, per split and benefit metric.

        Each row: split, metric, input, other, and the per-seed difference (camera - other) as
        mean and std, plus the relative change of the mean (for the error metrics, negative =
        the camera helps).
        """
        rows = []
        for split, inputs in self.per_seed.items():
            for a, b in BENEFIT_PAIRS:
                if a not in inputs or b not in inputs:
                    continue
                for metric in BENEFIT_METRICS:
                    va, vb = inputs[a][metric], inputs[b][metric]
                    diff = mean_std([x - y for x, y in zip(va, vb, strict=True)])
                    mb = mean_std(vb)[0]
                    rows.append(
                        {
                            "split": split,
                            "metric": metric,
                            "input": a,
                            "other": b,
                            "input_mean": mean_std(va)[0],
                            "other_mean": mb,
                            "diff_mean": diff[0],
                            "diff_std": diff[1],
                            "relative": diff[0] / mb if mb else math.nan,
                        }
                    )
        return rows

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> EvalReport:
        """Inverse of :meth:`to_json` (None back to NaN)."""

        def nan(v: Any) -> Any:
            return [math.nan if x is None else x for x in v]

        per_seed = {
            split: {
                name: {m: nan(v) for m, v in metrics.items()} for name, metrics in inputs.items()
            }
            for split, inputs in data["per_seed"].items()
        }
        return cls(
            per_seed,
            data["checkpoint"],
            data["shards_dir"],
            data["step"],
            data["epoch"],
            data["preset"],
            tuple(data["mask_seeds"]),
            data["fusion"],
            data.get("lidar_only_checkpoint"),
            data.get("camera_shuffled_offset", {}),
        )

    def to_json(self) -> dict[str, Any]:
        return _clean(
            {
                "checkpoint": self.checkpoint,
                "shards_dir": self.shards_dir,
                "step": self.step,
                "epoch": self.epoch,
                "preset": self.preset,
                "fusion": self.fusion,
                "lidar_only_checkpoint": self.lidar_only_checkpoint,
                "mask_seeds": list(self.seeds),
                "camera_shuffled_offset": self.derangement,
                "results": self.results,
                "std": self.std,
                "per_seed": self.per_seed,
                "camera_benefit": self.camera_benefit(),
            }
        )

    def csv_rows(self) -> list[dict[str, Any]]:
        """eval.csv rows `metric,input,split,value` (mean over seeds), then `std` and `seeds`."""
        rows = []
        std = self.std
        for split, inputs in self.results.items():
            for name, metrics in inputs.items():
                for metric, value in metrics.items():
                    rows.append(
                        {
                            "metric": metric,
                            "input": name,
                            "split": split,
                            "value": value,
                            "std": std[split][name][metric],
                            "seeds": len(self.seeds),
                        }
                    )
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


def _frames(batches: Iterable[dict[str, Any]]) -> Iterator[tuple[int, Tensor, Tensor]]:
    for batch in batches:
        for k in range(len(batch["sample_id"])):
            yield int(batch["sample_id"][k]), batch["camera"][k], batch["camera_valid"][k]


def paired_batches(make_batches: Any, frames: int) -> tuple[Iterator[dict[str, Any]], int]:
    """Batches with `camera_other` / `camera_other_valid`: the derangement of `camera_shuffled`.

    Frame k of the reading order gets the camera of frame (k + offset) mod n, offset = ceil(n / 2)
    (n >= 2), read by a second pass over the split that starts `offset` frames in: no frame gets
    its own camera, nearby frames of a sequence (near-identical views) are not paired, and memory
    stays one batch.

    Args:
        make_batches: () -> a fresh iterator over the split's batches, the same order every call.
        frames: n, the number of frames it yields.

    Returns:
        (batches with the extra keys and `camera_other_id`, offset).
    """
    if frames < 2:
        raise ValueError("camera_shuffled needs at least 2 frames in a split")
    offset = (frames + 1) // 2

    def others() -> Iterator[tuple[int, Tensor, Tensor]]:
        it = _frames(make_batches())
        for _ in range(offset):
            next(it)
        yield from it
        yield from _frames(make_batches())

    def gen() -> Iterator[dict[str, Any]]:
        other = others()
        for batch in make_batches():
            picked = [next(other) for _ in range(len(batch["sample_id"]))]
            ids = torch.tensor([p[0] for p in picked])
            if bool((ids == batch["sample_id"]).any()):
                raise RuntimeError("camera_shuffled paired a frame with itself")  # cannot happen
            yield {
                **batch,
                "camera_other": torch.stack([p[1] for p in picked]),
                "camera_other_valid": torch.stack([p[2] for p in picked]),
                "camera_other_id": ids,
            }

    return gen(), offset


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
    from mf360.shards.dataset import ShardDataset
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
    if fusion == "none":
        if other is not None:
            raise CheckpointError(f"{path} is itself a LiDAR-only checkpoint; drop --lidar-only")
        model, other, other_path = None, model, path
    inputs = [n for n in CAMERA_INPUTS if model is not None]
    inputs += ["lidar_only"] if other is not None else []
    inputs += list(BASELINES)
    if splits is None:
        splits = [
            s
            for s, entry in manifest["splits"].items()
            if entry.get("shards") and sum(e["rows"] for e in entry["shards"])
        ]
    unprojection = Unprojection.from_manifest(manifest) if chamfer else None
    score_columns = camera_columns(manifest, shards_dir) if camera_columns_only else None
    per_seed: dict[str, dict[str, dict[str, list[float]]]] = {}
    offsets = {}
    root = Path(shards_dir)
    for split in splits:
        n = ShardDataset(
            root, split, 1, drop_last=False, manifest=manifest, allow_incomplete=allow_incomplete
        ).num_samples
        n = n if max_frames is None else min(n, max_frames)
        split_inputs = [i for i in inputs if not (i == "camera_shuffled" and n < 2)]
        per_seed[split] = {i: {m: [] for m in (*METRICS, "frames")} for i in split_inputs}
        for seed in seeds:

            def make(split: str = split) -> Iterator[dict[str, Any]]:
                # The frame subset and its order depend on the data seed 0 only, not the mask seed.
                return _iter_split(
                    root, manifest, split, batch_size, max_frames, 0, allow_incomplete
                )

            batches: Iterable[dict[str, Any]] = make()
            if "camera_shuffled" in split_inputs:
                batches, offsets[split] = paired_batches(make, n)
            if on_batch is not None:
                batches = _tap(batches, lambda b, split=split: on_batch(split, len(b["sample_id"])))
            summary = evaluate_batches(
                model,
                batches,
                stats,
                device,
                inputs=split_inputs,
                seed=seed,
                unprojection=unprojection,
                amp=amp,
                lidar_only=other,
                score_columns=score_columns,
            ).summary()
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
