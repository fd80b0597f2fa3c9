"""Scoring reconstructions: per-input sums over frames and the masked metrics they give.

`evaluate_batches` scores every input of `mf360.train.eval.inputs.INPUTS` on the same masks;
`EvalSums` holds the sums (all-reduce its `values()` across ranks) and turns them into the
metrics of `METRICS` (see `mf360.train.metrics` and docs/evaluation.md).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mf360.channels import CHANNELS, LIDAR_INPUT
from mf360.shards.normalize import NormStats, denormalize_lidar, normalize_lidar
from mf360.train.baselines import BASELINES
from mf360.train.eval.inputs import CAMERA_INPUTS, INPUTS, camera_input
from mf360.train.eval.passes import (
    mask_from_noise,
    masked_patch_matrix,
    model_reconstruction,
    sample_noise,
)
from mf360.train.metrics import (
    abs_error_sums,
    chamfer_m,
    mask_to_pixels,
    masked_ms_ssim,
    ms_ssim_authors,
)

# Per-channel errors of the default model inputs, named from the registry (mf360/channels.py):
# sums "abs_range", ... and metrics "range_mae_masked_m", "intensity_mae_masked", ...
_ABS_FIELDS = {name: f"abs_{CHANNELS[name].quantity}" for name in LIDAR_INPUT}
MAE_METRICS = {name: CHANNELS[name].masked_mae_metric for name in LIDAR_INPUT}
METRICS = (
    "ms_ssim_masked",
    *MAE_METRICS.values(),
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
    *_ABS_FIELDS.values(),
    "pixels",
    "chamfer",
    "chamfer_frames",
)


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
                **{MAE_METRICS[n]: ratio(s[_ABS_FIELDS[n]], s["pixels"]) for n in LIDAR_INPUT},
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
    for name, field in _ABS_FIELDS.items():
        if name in stats.lidar_channels:  # a model without that input leaves it NaN
            s[field] += float(total[stats.lidar_channels.index(name)])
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
    ref = _reference_model(inputs, model, lidar_only)
    cfg = ref.config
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
                    out, recon = _model_input(name, net, batch, lidar, valid, noise, stats, amp)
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


def _reference_model(
    inputs: tuple[str, ...], model: torch.nn.Module | None, lidar_only: torch.nn.Module | None
) -> torch.nn.Module:
    """The model whose patch grid and mask ratio define the masks; checks `inputs` fit the models."""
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
    if model is not None and lidar_only is not None and lidar_only.num_patches != model.num_patches:
        raise ValueError("the LiDAR-only model has another patch grid than the fusion model")
    return ref


def _model_input(
    name: str,
    net: Any,
    batch: dict[str, Any],
    lidar: Tensor,
    valid: Tensor,
    noise: Tensor,
    stats: NormStats,
    amp: bool,
) -> tuple[Any, Tensor]:
    """The model pass of input `name` (a camera input or `lidar_only`) on the given mask noise."""
    camera = None
    if net.config.fusion != "none" and name != "camera_tokens_zero":
        camera = camera_input(name, batch, stats, lidar.device)
    return model_reconstruction(
        net,
        lidar,
        valid,
        camera,
        noise,
        zero_camera_tokens=name == "camera_tokens_zero",
        amp=amp,
    )
