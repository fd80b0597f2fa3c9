"""Sensor timestamps of a synthetic sequence: 10 Hz scans with jitter, cameras a few ms later."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mf360.datasets.kitti360.layout import format_timestamp_ns, parse_timestamp_ns

FRAME_PERIOD_NS = 100_000_000  # 10 Hz
# Camera trigger delay after the Velodyne's timestamp (the real rig triggers the cameras from the
# scanner), plus a small jitter per frame.
CAMERA_DELAY_NS = {2: 3_100_000, 3: 3_350_000}


@dataclass(frozen=True)
class SequenceTiming:
    """Sensor timestamps of one sequence (ns since the Unix epoch) and the scene's time origin."""

    velodyne_ns: np.ndarray  # (F,) int64
    camera_ns: dict[int, np.ndarray]  # camera 2 / 3 -> (F,) int64
    start_ns: int

    def scene_time_s(self, ns: int) -> float:
        """Seconds since the sequence's first scan."""
        return (int(ns) - self.start_ns) * 1e-9


def sequence_timing(seed: int, sequence: int, frames: int) -> SequenceTiming:
    """Timestamps of a sequence: 10 Hz scans with jitter, cameras a few ms after each scan."""
    rng = np.random.default_rng([seed, sequence, 2])
    day = parse_timestamp_ns("2013-05-28 08:30:00")
    start = (
        day + int(rng.integers(0, 4 * 3600)) * 1_000_000_000 + int(rng.integers(0, 1_000_000_000))
    )
    jitter = np.rint(rng.normal(0.0, 150_000.0, frames)).astype(np.int64)
    velodyne = start + np.arange(frames, dtype=np.int64) * FRAME_PERIOD_NS + jitter
    velodyne[0] = start
    cameras = {
        k: velodyne + delay + np.rint(rng.normal(0.0, 40_000.0, frames)).astype(np.int64)
        for k, delay in CAMERA_DELAY_NS.items()
    }
    return SequenceTiming(velodyne_ns=velodyne, camera_ns=cameras, start_ns=int(start))


def timestamps_text(ns: np.ndarray) -> str:
    """A `timestamps.txt`: one `YYYY-MM-DD HH:MM:SS.fffffffff` line per frame."""
    return "".join(f"{format_timestamp_ns(int(t))}\n" for t in ns)
