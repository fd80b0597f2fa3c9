"""Normalisation statistics of a conversion: running sums per channel, mergeable across shards.

Each shard's manifest entry records the sums of its frames (`lidar_sums` over the stored
continuous channels, `camera_sums` over R, G, B); the manifest's `stats` block is made from the
train split's sums (`stats_from_sums`), so partitioned conversions and `mf360 merge` recombine
them exactly. Over valid pixels only (LiDAR: `range_m > 0`; camera: `camera_valid`), in
physical units.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from mf360.channels import LIDAR_INPUT, continuous


@dataclass
class ChannelSums:
    """Running count / sum / sum of squares per channel (float64), mergeable across shards and jobs."""

    count: np.ndarray
    total: np.ndarray
    total_sq: np.ndarray

    @classmethod
    def zeros(cls, channels: int) -> ChannelSums:
        return cls(np.zeros(channels), np.zeros(channels), np.zeros(channels))

    def add(self, values: np.ndarray, mask: np.ndarray) -> None:
        """Accumulate `values` (C, ...) at pixels where `mask` (...) is True and the value is finite."""
        for c in range(values.shape[0]):
            v = values[c][mask].astype(np.float64)
            v = v[np.isfinite(v)]
            self.count[c] += v.size
            self.total[c] += v.sum()
            self.total_sq[c] += np.square(v).sum()

    def merge(self, other: ChannelSums) -> ChannelSums:
        return ChannelSums(
            self.count + other.count, self.total + other.total, self.total_sq + other.total_sq
        )

    def to_json(self) -> dict[str, list[float]]:
        return {
            "count": self.count.tolist(),
            "sum": self.total.tolist(),
            "sum_sq": self.total_sq.tolist(),
        }

    @classmethod
    def from_json(cls, data: dict[str, list[float]]) -> ChannelSums:
        return cls(
            np.array(data["count"], float),
            np.array(data["sum"], float),
            np.array(data["sum_sq"], float),
        )

    def mean_std(self) -> tuple[np.ndarray, np.ndarray]:
        count = np.maximum(self.count, 1)
        mean = self.total / count
        var = np.maximum(self.total_sq / count - mean**2, 0.0)
        return mean, np.sqrt(var)


def stats_from_sums(
    lidar: ChannelSums, camera: ChannelSums | None, channels: Sequence[str] = LIDAR_INPUT
) -> dict[str, Any]:
    """The manifest's `stats` block from the train split's sums.

    Args:
        lidar: sums of the stored continuous `channels`, in that order.
        camera: sums of R, G, B; None for shards without cameras (no `camera` entry).
        channels: names of the `lidar` sums' channels.
    """
    mean, std = lidar.mean_std()
    out: dict[str, Any] = {
        name: {"mean": float(mean[i]), "std": float(std[i]), "count": int(lidar.count[i])}
        for i, name in enumerate(channels)
    }
    if camera is None:
        return out
    cam_mean, cam_std = camera.mean_std()
    out["camera"] = {
        "mean": cam_mean.tolist(),
        "std": cam_std.tolist(),
        "count": int(camera.count[0]),
    }
    return out


def frame_sums(
    tensors: Mapping[str, np.ndarray], channels: Sequence[str]
) -> tuple[ChannelSums, ChannelSums | None]:
    """One frame's statistics sums: its continuous `channels` over the pixels with a point
    (`range_m > 0`), and R, G, B over `camera_valid` (None without a camera)."""
    names = continuous(channels)
    lidar = ChannelSums.zeros(len(names))
    lidar.add(np.stack([tensors[c] for c in names]), tensors["range_m"] > 0)
    if "camera" not in tensors:
        return lidar, None
    camera = ChannelSums.zeros(3)
    camera.add(np.moveaxis(tensors["camera"], -1, 0), tensors["camera_valid"].astype(bool))
    return lidar, camera
