"""Per-epoch validation: the metrics.csv columns of the validation split."""

from __future__ import annotations

import torch
from torch.utils.data import DataLoader

from mf360.shards.dataset import ShardDataset
from mf360.shards.normalize import NormStats
from mf360.train.distributed import DistContext, all_reduce_sum
from mf360.train.eval.scores import EvalSums, evaluate_batches


def validate(
    model: torch.nn.Module,
    val_ds: ShardDataset,
    stats: NormStats,
    device: torch.device,
    ctx: DistContext,
    *,
    seed: int,
    max_batches: int | None,
    amp: bool,
) -> dict[str, float]:
    """Score the validation split with the frame's camera and without, summed over all ranks.

    Args:
        model: the unwrapped `MaskedFusion360`; val_ds: this rank's share of the split.
        seed: mask seed (masks follow from (seed, sample id)); max_batches: per rank.
        amp: bf16 autocast (CUDA only).

    Returns:
        `val_loss`, `val_loss_no_cam`, `ssim_full_input`, `ssim_no_cam` (both `ms_ssim_masked`),
        `val_range_mae_m` (`range_mae_masked_m`).
    """
    unprojection = None  # Chamfer is for `mf360 evaluate`; per-epoch validation stays fast.
    loader = DataLoader(val_ds, batch_size=None, num_workers=0)
    # The paper's two columns, now the masked metric (docs/evaluation.md): the frame's own
    # camera and zeros after normalisation, on the same masks.
    inputs = ("camera",) if model.config.fusion == "none" else ("camera", "camera_zeros")
    sums = evaluate_batches(
        model,
        loader,
        stats,
        device,
        inputs=inputs,
        seed=seed,
        max_batches=max_batches,
        unprojection=unprojection,
        amp=amp,
        authors=False,  # the authors' patch-matrix MS-SSIM is for `mf360 evaluate`
    )
    summary = EvalSums.from_values(all_reduce_sum(sums.values(), ctx, device), inputs).summary()
    full, none = summary["camera"], summary[inputs[-1]]
    return {
        "val_loss": full["loss"],
        "val_loss_no_cam": none["loss"],
        "ssim_full_input": full["ms_ssim_masked"],
        "ssim_no_cam": none["ms_ssim_masked"],
        "val_range_mae_m": full["range_mae_masked_m"],
    }
