"""Benchmark: `SphericalProjection.project` vs a conventional numpy spherical projection.

The conventional implementation follows semantic-kitti-api's `LaserScan.do_range_projection`
(float32 norm, arctan2 / arcsin, argsort by range descending, fancy-index writes so that the
nearest point is written last), except that out-of-FOV points are dropped instead of clamped.
It is not exact: its float32 ranges decide near-ties between neighbouring points differently,
float32 angles move a few points across pixel borders, and numpy does not promise which of several
writes to the same element wins. The table counts the pixels whose winning point differs from ours.

mf360 runs twice: the numba kernels and the numpy reference path (MF360_PROJECTION); the table
counts the pixels where the two differ (must be 0). Scans: the real KITTI-360 sample and synthetic
HDL-64E scans (mf360.synthetic), each timed in interleaved rounds.

`--stages` adds the numba kernel's stages on the real scan (64 x 1024 and 64 x 2048), each timed
alone and interleaved with the whole kernel: the vectorised bins loop over all points, the pixel
passes (the kernel on a one-point scan: fill the keys, unpack them, gather intensity and z) and, by
difference, the scalar loop (table look-ups, nearest-wins, the rare points).

Usage:
    python tools/bench_projection.py [--synthetic 15] [--rounds 5] [--stages]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench

from mf360.datasets.scan import read_scan
from mf360.projection import SphericalProjection, spherical

REAL_DIR = Path(
    os.environ.get(
        "MF360_REAL_DIR", Path(__file__).resolve().parents[2] / "shared" / "kitti360-real"
    )
)
DEFAULT_SCAN = REAL_DIR / "samples" / "velodyne_0000003000.bin"
REPO = Path(__file__).resolve().parents[1]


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


def scans(num_synthetic: int) -> list[tuple[str, np.ndarray]]:
    """The real scan plus `num_synthetic` synthetic HDL-64E scans of a street (real-sized)."""
    from mf360.synthetic.render import render_scan
    from mf360.synthetic.scene import build_scene

    out = [(DEFAULT_SCAN.name, read_scan(DEFAULT_SCAN))] if DEFAULT_SCAN.is_file() else []
    scene = build_scene(seed=0, sequence=0, duration_s=float(num_synthetic))
    rng = np.random.default_rng(0)
    for k in range(num_synthetic):
        out.append((f"synthetic t={k} s", render_scan(scene, float(k), rng).points))
    return out


def stages(points: np.ndarray, rounds: int) -> None:
    """Per-stage CPU time of the numba kernel on one scan (see the module docstring)."""
    from mf360.projection import _compiled
    from mf360.projection.pixels import _LUT_BINS

    n = points.shape[0]
    flat = np.ascontiguousarray(points).reshape(-1)
    bits, row_bin, col_bin = (np.empty(n, t) for t in (np.uint32, np.int32, np.int32))
    print(
        "\n| size | whole kernel CPU ms | bins loop | pixel passes "
        "| look-ups + nearest-wins + rare (rest) |"
    )
    print("| --- | ---: | ---: | ---: | ---: |")
    for height, width in ((64, 1024), (64, 2048)):
        proj = SphericalProjection(height=height, width=width)
        spherical.BACKEND = "numba"
        one = points[:1].copy()
        fns = {
            "whole": lambda p=proj: p.project(points),
            "bins": lambda: _compiled._block_bins(flat, _LUT_BINS, bits, row_bin, col_bin),
            "pixels": lambda p=proj, o=one: p.project(o),
        }
        for fn in fns.values():
            fn()
        runs = _bench.interleave(fns, rounds)
        med = {k: float(np.median(v.cpu)) * 1e3 for k, v in runs.items()}
        rest = med["whole"] - med["bins"] - med["pixels"]
        cells = " | ".join(
            _bench.spread(runs[k].cpu, 1e3, ".3f") for k in ("whole", "bins", "pixels")
        )
        print(f"| {height} x {width} | {cells} | {rest:.3f} |")
    spherical.BACKEND = "auto"


def rss_cost() -> str:
    """Peak RSS (VmHWM) of a fresh process that projects the real scan: numpy vs numba path."""
    code = (
        "import sys; from mf360.datasets.scan import read_scan; "
        "from mf360.projection import SphericalProjection; "
        "SphericalProjection().project(read_scan(sys.argv[1])); "
        # VmHWM, not getrusage: ru_maxrss keeps the forking parent's RSS across exec
        "print([ln.split()[1] for ln in open('/proc/self/status') if ln.startswith('VmHWM')][0])"
    )
    out = []
    for backend in ("numpy", "numba"):
        env = {**os.environ, "MF360_PROJECTION": backend, "PYTHONPATH": str(REPO)}
        run = subprocess.run(
            [sys.executable, "-c", code, str(DEFAULT_SCAN)],
            env=env, capture_output=True, text=True, check=True,
        )  # fmt: skip
        out.append(f"{backend} {int(run.stdout.split()[-1]) / 1024:.0f} MB")
    return "peak RSS of a fresh process projecting the real scan: " + ", ".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--synthetic", type=int, default=15, help="synthetic scans besides the real one"
    )
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds per scan")
    parser.add_argument(
        "--stages", action="store_true", help="also the numba kernel's stages on the first scan"
    )
    args = parser.parse_args()

    data = scans(args.synthetic)
    sizes = ", ".join(f"{p.shape[0]:,}" for _, p in data[:3])
    print(f"machine: {_bench.machine()}; {_bench.load()} at start")
    print(
        f"{len(data)} scans ({sizes}, ... points); per scan {args.rounds} rounds of conventional, "
        "numba and numpy paths in turn; figures: median (min - max) over all scans and rounds\n"
    )
    print(
        "| size | conventional ms | mf360 numba ms | mf360 numpy ms | numba speed-up | numpy speed-up "
        "| conventional CPU ms | mf360 numba CPU ms | numba CPU speed-up | pixels numba != numpy "
        "| conventional not nearest-wins |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for height, width in ((64, 1024), (64, 2048)):
        projection = SphericalProjection(height=height, width=width)
        for name in ("numba", "numpy"):
            spherical.BACKEND = name
            projection.project(data[0][1])  # tables and compiled code loaded before timing
        conv, fast, ref = _bench.Samples(), _bench.Samples(), _bench.Samples()
        differing = conventional_off = 0
        for _, points in data:

            def numba_path(p=points, proj=projection):
                spherical.BACKEND = "numba"
                return proj.project(p)

            def numpy_path(p=points, proj=projection):
                spherical.BACKEND = "numpy"
                return proj.project(p)

            def conventional(p=points, h=height, w=width):
                return conventional_projection(p, h, w, 3.0, -25.0)

            runs = _bench.interleave(
                {
                    "conv": conventional,
                    "numba": numba_path,
                    "numpy": numpy_path,
                },
                args.rounds,
            )
            for samples, key in ((conv, "conv"), (fast, "numba"), (ref, "numpy")):
                samples.wall += runs[key].wall
                samples.cpu += runs[key].cpu
            a, b = numba_path(), numpy_path()
            differing += int(np.count_nonzero(a.index != b.index))
            _, conv_index = conventional_projection(points, height, width, 3.0, -25.0)
            conventional_off += int(np.count_nonzero(conv_index != b.index))
        print(
            f"| {height} x {width} | {_bench.spread(conv.wall, 1e3)} | {_bench.spread(fast.wall, 1e3)} "
            f"| {_bench.spread(ref.wall, 1e3)} | **{_bench.spread(_bench.ratios(conv.wall, fast.wall), fmt='.1f')}x** "
            f"| {_bench.spread(_bench.ratios(conv.wall, ref.wall), fmt='.1f')}x "
            f"| {_bench.spread(conv.cpu, 1e3)} | {_bench.spread(fast.cpu, 1e3)} "
            f"| **{_bench.spread(_bench.ratios(conv.cpu, fast.cpu), fmt='.1f')}x** | {differing} "
            f"| {conventional_off / len(data):.0f} per scan |"
        )
    ring = SphericalProjection(rows="ring")
    ring_runs = {"numba": _bench.Samples(), "numpy": _bench.Samples()}
    for _, points in data:

        def ring_path(name: str, p=points):
            spherical.BACKEND = name
            return ring.project(p)

        runs = _bench.interleave({k: lambda k=k: ring_path(k) for k in ring_runs}, args.rounds)
        for k, samples in ring_runs.items():
            samples.wall += runs[k].wall
            samples.cpu += runs[k].cpu
    spherical.BACKEND = "auto"
    if args.stages:
        stages(data[0][1], 20 * args.rounds)
    print(
        f"\nring rows, 64 x 1024, ms: numba {_bench.spread(ring_runs['numba'].wall, 1e3)} "
        f"(CPU {_bench.spread(ring_runs['numba'].cpu, 1e3)}), numpy "
        f"{_bench.spread(ring_runs['numpy'].wall, 1e3)} (CPU {_bench.spread(ring_runs['numpy'].cpu, 1e3)}); "
        f"{_bench.load()} at the end"
    )
    if DEFAULT_SCAN.is_file():
        print(f"\n{rss_cost()}")
    print(f"\n{_bench.footer()}")


if __name__ == "__main__":
    main()
