"""The evaluation report: scores per split, input and mask seed, their means, spreads and files."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np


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
