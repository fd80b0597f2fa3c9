"""Converter throughput at full KITTI-360 size vs. the floor of just reading the inputs.

Builds a KITTI-360 tree of N frames from the real sample (1400 x 1400 fish-eyes, a 111,883-point
scan; files hard-linked, so the page cache serves them as it would on a warm disk), then measures:

- floor: per frame, `read_scan` + decoding the two PNGs with cv2 (what any converter must do);
- `mf360 convert` with 1 and 2 workers, as subprocesses (frames/s, end to end incl. start-up);
- peak resident memory of the converter process tree for N and 2N frames (bounded: it must not grow).

    python tools/bench_convert.py [--frames 48]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

from mf360.kitti360.scan import read_scan

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "kitti360-real"
SEQ = "2013_05_28_drive_0000_sync"


def build_tree(root: Path, frames: int) -> None:
    shutil.copytree(REAL / "calibration", root / "calibration")
    velo = root / "data_3d_raw" / SEQ / "velodyne_points"
    (velo / "data").mkdir(parents=True)
    for f in range(frames):
        os.link(REAL / "samples" / "velodyne_0000003000.bin", velo / "data" / f"{f:010d}.bin")
    (velo / "timestamps.txt").write_text(
        "".join(f"2013-05-28 10:00:00.{f:09d}\n" for f in range(frames))
    )
    for cam in ("image_02", "image_03"):
        d = root / "data_2d_raw" / SEQ / cam / "data_rgb"
        d.mkdir(parents=True)
        for f in range(frames):
            os.link(REAL / "samples" / "fisheye_image_02.png", d / f"{f:010d}.png")


def floor_per_frame(root: Path, frames: int) -> float:
    start = time.perf_counter()
    for f in range(frames):
        read_scan(root / "data_3d_raw" / SEQ / "velodyne_points" / "data" / f"{f:010d}.bin")
        for cam in ("image_02", "image_03"):
            image = cv2.imread(str(root / "data_2d_raw" / SEQ / cam / "data_rgb" / f"{f:010d}.png"))
            cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return (time.perf_counter() - start) / frames


def run_convert(root: Path, out: Path, workers: int) -> tuple[float, float]:
    """Wall seconds and peak RSS (MB, largest single process of the tree) of one conversion."""
    cmd = [
        sys.executable,
        "-m",
        "mf360",
        "convert",
        str(root),
        str(out),
        "--workers",
        str(workers),
        "--overwrite",
    ]
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    start = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    wall = time.perf_counter() - start
    peak_kb = max(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, before)
    return wall, peak_kb / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=48)
    args = parser.parse_args()
    n = args.frames
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        small, big = tmp_path / "small", tmp_path / "big"
        build_tree(small, n)
        build_tree(big, 2 * n)
        floor = min(floor_per_frame(small, n) for _ in range(2))
        # Start-up (imports, camera matcher) measured on a 1-frame tree, then subtracted.
        one = tmp_path / "one"
        build_tree(one, 1)
        startup = {w: run_convert(one, tmp_path / f"o1-{w}", w)[0] for w in (1, 2)}
        rows = []
        for workers in (1, 2):
            wall, _ = run_convert(small, tmp_path / f"out-{workers}", workers)
            steady = (wall - startup[workers]) / (n - 1)
            rows.append((workers, wall, steady))
        _, rss_small = run_convert(small, tmp_path / "rss-small", 2)
        _, rss_big = run_convert(big, tmp_path / "rss-big", 2)
    cpu = next(
        (
            ln.split(":", 1)[1].strip()
            for ln in open("/proc/cpuinfo")
            if ln.startswith("model name")
        ),
        platform.machine(),
    )
    print(
        f"machine: {cpu}, {os.cpu_count()} cores; {n} frames of 1400 x 1400 fish-eyes, 64 x 1024 crop\n"
    )
    print(
        f"floor (read scan + decode 2 PNGs): {1e3 * floor:.1f} ms/frame = {1 / floor:.1f} frames/s\n"
    )
    print(
        "| workers | wall s | start-up s | steady ms/frame/worker | frames/s | vs floor (per worker) |"
    )
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    for workers, wall, steady in rows:
        per_worker = steady * workers
        print(
            f"| {workers} | {wall:.1f} | {startup[workers]:.1f} | {1e3 * per_worker:.1f} | {1 / steady:.1f} | {per_worker / floor:.2f}x |"
        )
    print(f"\nscaling 1 -> 2 workers: {rows[0][2] / rows[1][2]:.2f}x")
    print(
        f"peak RSS of one process: {rss_small:.0f} MB for {n} frames, {rss_big:.0f} MB for {2 * n} frames"
    )


if __name__ == "__main__":
    main()
