"""Benchmark: `SphericalProjection.project` vs a conventional numpy spherical projection.

The conventional implementation follows semantic-kitti-api's `LaserScan.do_range_projection`
(float32 norm, arctan2 / arcsin, argsort by range descending, fancy-index writes so that the
nearest point is written last), except that out-of-FOV points are dropped instead of clamped.
It is not exact: its float32 ranges decide near-ties between neighbouring points differently,
float32 angles move a few points across pixel borders, and numpy does not promise which of several
writes to the same element wins. The table counts the pixels whose winning point differs from ours.

Usage:
    python tools/bench_projection.py [--scan PATH] [--repeats 100]
"""

from __future__ import annotations

import argparse
import os
import platform
import timeit
from pathlib import Path

import numpy as np

from mf360.kitti360.scan import read_scan
from mf360.projection import SphericalProjection

REAL_DIR = Path(
    os.environ.get(
        "MF360_REAL_DIR", Path(__file__).resolve().parents[2] / "shared" / "kitti360-real"
    )
)
DEFAULT_SCAN = REAL_DIR / "samples" / "velodyne_0000003000.bin"


def conventional_projection(
    points: np.ndarray, height: int, width: int, fov_up_deg: float, fov_down_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """LaserScan.do_range_projection without clamping; returns (range (H, W), index (H, W), -1 empty)."""
    fov_up = fov_up_deg / 180.0 * np.pi
    fov_down = fov_down_deg / 180.0 * np.pi
    fov = abs(fov_down) + abs(fov_up)
    scan = points[:, :3]
    remission = points[:, 3]
    depth = np.linalg.norm(scan, 2, axis=1)
    yaw = -np.arctan2(scan[:, 1], scan[:, 0])
    pitch = np.arcsin(scan[:, 2] / depth)
    proj_x = 0.5 * (yaw / np.pi + 1.0) * width
    proj_y = (1.0 - (pitch + abs(fov_down)) / fov) * height
    proj_x = np.floor(proj_x)
    proj_x = np.minimum(width - 1, proj_x)
    proj_x = np.maximum(0, proj_x).astype(np.int32)
    proj_y = np.floor(proj_y)
    keep = (proj_y >= 0) & (proj_y < height)  # drop out-of-FOV points instead of clamping them
    indices = np.flatnonzero(keep)
    order = np.argsort(depth[indices])[::-1]
    indices = indices[order]
    proj_y = proj_y[indices].astype(np.int32)
    proj_x = proj_x[indices]
    proj_range = np.full((height, width), -1, dtype=np.float32)
    proj_range[proj_y, proj_x] = depth[indices]
    proj_xyz = np.full((height, width, 3), -1, dtype=np.float32)
    proj_xyz[proj_y, proj_x] = scan[indices]
    proj_remission = np.full((height, width), -1, dtype=np.float32)
    proj_remission[proj_y, proj_x] = remission[indices]
    proj_idx = np.full((height, width), -1, dtype=np.int32)
    proj_idx[proj_y, proj_x] = indices
    return proj_range, proj_idx


def _best_ms(fns: list, repeats: int) -> list[float]:
    """Best wall time of each function in ms; the functions take turns so that load changes hit all."""
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            best[k] = min(best[k], timeit.timeit(fn, number=1) * 1e3)
    return best


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--scan", type=Path, default=DEFAULT_SCAN)
    parser.add_argument("--repeats", type=int, default=100)
    args = parser.parse_args()

    points = read_scan(args.scan)
    print(
        f"machine: {_cpu_model()}, {os.cpu_count()} cores; numpy {np.__version__}; "
        f"scan {args.scan.name} ({points.shape[0]:,} points); best of {args.repeats}"
    )
    print()
    print(
        "| size | conventional ms | mf360 ms | speed-up | first call ms | pixels differing (of valid) |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for height, width in ((64, 1024), (64, 2048)):
        projection = SphericalProjection(height=height, width=width)
        # The first call includes building the projection's lookup tables (cached per size).
        (first_ms,) = _best_ms([lambda p=projection: p.project(points)], 1)
        conv_ms, ours_ms = _best_ms(
            [
                lambda h=height, w=width: conventional_projection(points, h, w, 3.0, -25.0),
                lambda p=projection: p.project(points),
            ],
            args.repeats,
        )
        panorama = projection.project(points)
        _, conv_index = conventional_projection(points, height, width, 3.0, -25.0)
        differing = int(np.count_nonzero(conv_index != panorama.index))
        print(
            f"| {height} x {width} | {conv_ms:.2f} | {ours_ms:.2f} | {conv_ms / ours_ms:.1f}x | {first_ms:.1f} "
            f"| {differing} ({int(panorama.valid.sum()):,}) |"
        )
    ring = SphericalProjection(rows="ring")
    (ring_ms,) = _best_ms([lambda: ring.project(points)], args.repeats)
    print()
    print(f"ring rows, 64 x 1024: {ring_ms:.2f} ms ({ring.project(points).row_mode} rows)")


if __name__ == "__main__":
    main()
