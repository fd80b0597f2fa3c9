"""Normalisation of shard tensors for the model, and the inverse back to physical units (torch).

LiDAR: ``(x - mean) / std`` per model-input channel (`NormStats.lidar_channels`, registry order;
by default range_m, intensity, height_m; categorical channels are never normalised) with the
manifest's statistics over the valid pixels of the train split; empty pixels (``range_m == 0``)
become 0 after normalising and are reported by a validity mask. Camera: ``(x - mean) / std`` per RGB
channel in 0..255 units; pixels no camera saw (``camera_valid == 0``) become 0. Every function works
on batches and on whatever device its inputs live on (normalise on the GPU, not in the loader).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from mf360.shards.manifest import ManifestError, as_manifest
from mf360.shards.record import LIDAR_CHANNELS

# A channel whose spread is (almost) zero is left unscaled rather than blown up.
MIN_STD = 1e-6


def _safe_std(value: float) -> float:
    return float(value) if math.isfinite(value) and value > MIN_STD else 1.0


@dataclass(frozen=True)
class NormStats:
    """Per-channel mean and standard deviation, in physical units.

    Attributes:
        lidar_mean, lidar_std: one float per model-input channel, in `lidar_channels` order
            (by default metres, as recorded, metres).
        camera_mean, camera_std: 3 floats each, R, G, B in 0..255; None for data without cameras.
        lidar_channels: the names of the LiDAR channels (the model's input channels).
    """

    lidar_mean: tuple[float, ...]
    lidar_std: tuple[float, ...]
    camera_mean: tuple[float, float, float] | None
    camera_std: tuple[float, float, float] | None
    lidar_channels: tuple[str, ...] = LIDAR_CHANNELS

    def __post_init__(self) -> None:
        if not len(self.lidar_mean) == len(self.lidar_std) == len(self.lidar_channels):
            raise ValueError(
                f"{len(self.lidar_mean)} means, {len(self.lidar_std)} stds for channels {self.lidar_channels}"
            )

    @property
    def has_camera(self) -> bool:
        return self.camera_mean is not None

    @classmethod
    def from_manifest(cls, manifest: Mapping[str, Any]) -> NormStats:
        """The `stats` block of a manifest (see mf360/shards/manifest.py).

        Raises:
            ManifestError: no `stats` block, or means that are not finite numbers (statistics of
                invalid values), or not 3 camera channels.
        """
        typed = as_manifest(manifest)
        channels = typed.lidar_channels
        camera_mean = camera_std = None
        try:
            stats = typed["stats"]
            lidar_mean = tuple(float(stats[name]["mean"]) for name in channels)
            lidar_std = tuple(_safe_std(stats[name]["std"]) for name in channels)
            if typed.has_camera:
                camera_mean = tuple(float(v) for v in stats["camera"]["mean"])
                camera_std = tuple(_safe_std(v) for v in stats["camera"]["std"])
        except (KeyError, TypeError, ValueError) as err:
            raise ManifestError(
                f"the manifest has no usable 'stats' block ({err!r}); convert again"
            ) from None
        if camera_mean is not None and (len(camera_mean) != 3 or len(camera_std or ()) != 3):
            raise ManifestError("manifest camera stats must hold 3 means and 3 stds (R, G, B)")
        if not all(math.isfinite(v) for v in (*lidar_mean, *(camera_mean or ()))):
            raise ManifestError(
                f"the manifest's statistics are not finite (means {lidar_mean}, {camera_mean}); "
                "they were computed from invalid values: convert again with this mf360"
            )
        return cls(lidar_mean, lidar_std, camera_mean, camera_std, channels)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, Any]:
        def listed(values: tuple[float, ...] | None) -> list[float] | None:
            return None if values is None else list(values)

        return {
            "lidar_mean": list(self.lidar_mean),
            "lidar_std": list(self.lidar_std),
            "camera_mean": listed(self.camera_mean),
            "camera_std": listed(self.camera_std),
            "lidar_channels": list(self.lidar_channels),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NormStats:
        def floats(key: str) -> tuple[float, ...] | None:
            return None if data.get(key) is None else tuple(float(v) for v in data[key])

        return cls(
            *(floats(k) for k in ("lidar_mean", "lidar_std", "camera_mean", "camera_std")),  # type: ignore[arg-type]
            tuple(data.get("lidar_channels", LIDAR_CHANNELS)),
        )

    def camera(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(mean, std) of R, G, B; ValueError for statistics of data without cameras."""
        if self.camera_mean is None or self.camera_std is None:
            raise ValueError(
                "these statistics are of data without cameras (converted with --cameras none)"
            )
        return self.camera_mean, self.camera_std


def _per_channel(values: tuple[float, ...], like: Tensor) -> Tensor:
    return torch.tensor(values, dtype=torch.float32, device=like.device).view(1, -1, 1, 1)


def lidar_valid(lidar: Tensor) -> Tensor:
    """(N, C, H, W) panorama in physical units (channel 0 range_m) -> (N, 1, H, W) bool, True
    where a point landed."""
    return lidar[:, :1] > 0


def normalize_lidar(lidar: Tensor, stats: NormStats) -> tuple[Tensor, Tensor]:
    """Physical panorama -> model input.

    Args:
        lidar: (N, C, H, W) float, the `stats.lidar_channels` (range_m first); range 0 marks an
            empty pixel.
        stats: the train split's statistics.

    Returns:
        (N, C, H, W) float32 normalised, 0 at empty pixels; (N, 1, H, W) bool validity mask.
    """
    valid = lidar_valid(lidar)
    # One new tensor, then in place: the input is never modified.
    x = lidar.float().sub(_per_channel(stats.lidar_mean, lidar))
    x.div_(_per_channel(stats.lidar_std, lidar)).mul_(valid)
    return x, valid


def denormalize_lidar(x: Tensor, stats: NormStats, valid: Tensor | None = None) -> Tensor:
    """Model output -> physical units (the inverse of `normalize_lidar` on valid pixels).

    Args:
        x: (N, C, H, W) normalised panorama (a prediction or a normalised input).
        stats: the statistics it was normalised with.
        valid: optional (N, 1, H, W) bool; pixels outside it become 0 (empty) in every channel.

    Returns:
        (N, C, H, W) float32 in the channels' physical units.
    """
    out = x.float() * _per_channel(stats.lidar_std, x) + _per_channel(stats.lidar_mean, x)
    return out if valid is None else out * valid


def normalize_camera(camera: Tensor, camera_valid: Tensor | None, stats: NormStats) -> Tensor:
    """Shard camera image -> model input.

    Args:
        camera: (N, Hc, Wc, 3) uint8 RGB (the shard layout).
        camera_valid: (N, Hc, Wc) uint8/bool, 0 where no camera saw the pixel; None = all seen.
        stats: the train split's statistics.

    Returns:
        (N, 3, Hc, Wc) float32, channel-first, 0 where not seen.
    """
    # Channel-last while scaling (contiguous, in place), one transposing copy at the end.
    mean, std = stats.camera()
    x = camera.to(torch.float32, copy=True)  # never scale the caller's tensor in place
    x.sub_(_per_channel(mean, x).view(1, 1, 1, 3))
    x.div_(_per_channel(std, x).view(1, 1, 1, 3))
    if camera_valid is not None:
        x.mul_((camera_valid != 0).unsqueeze(-1))
    return x.permute(0, 3, 1, 2).contiguous()  # [N, 3, Hc, Wc]


def denormalize_camera(x: Tensor, stats: NormStats) -> Tensor:
    """(N, 3, Hc, Wc) normalised camera -> (N, Hc, Wc, 3) float32 RGB in 0..255 (not clipped)."""
    mean, std = stats.camera()
    out = x.float() * _per_channel(std, x) + _per_channel(mean, x)
    return out.permute(0, 2, 3, 1)
