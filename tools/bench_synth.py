"""Benchmark of the synthetic world generator (`mf360 synth`).

Measures, in one run:
1. the whole world the issue sizes (default 2 sequences x 40 frames at --image-size 700) with all
   cores, wall-clock;
2. one frame's parts in this process (scan, each fish-eye, PNG encoding), CPU seconds;
3. the ray-casting choice: Embree (open3d RaycastingScene, what the generator uses) against a
   vectorised numpy slab test on the same box scene, the baseline it was chosen over.

Prints a markdown table. Example:
    python tools/bench_synth.py
    python tools/bench_synth.py --frames 8 --image-size 350   # quicker
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def _boxes(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    lo = np.c_[rng.uniform(-80, 80, n), rng.uniform(-20, 20, n), np.zeros(n)]
    hi = lo + np.c_[rng.uniform(1, 5, n), rng.uniform(1, 3, n), rng.uniform(1, 15, n)]
    return lo, hi


def bench_raycast(n_rays: int, n_boxes: int) -> tuple[float, float, float]:
    """(Embree s, numpy slab s, fraction of rays on which both agree) for the same rays and boxes."""
    from mf360.synthetic.mesh import Mesh, box
    from mf360.synthetic.raycast import cast_rays

    rng = np.random.default_rng(0)
    lo, hi = _boxes(n_boxes, rng)
    mesh = Mesh.concat([box(lo[i], hi[i], i + 2, 0) for i in range(n_boxes)])
    dirs = rng.normal(size=(n_rays, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origin = np.array([0.0, 0.0, 1.7])
    cast_rays(mesh, origin, dirs[:1000])  # warm-up (imports)
    start = time.process_time()
    hits = cast_rays(mesh, origin, dirs)
    embree_s = time.process_time() - start

    start = time.process_time()
    best = np.full(n_rays, np.inf)  # the baseline: every ray against every box
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        for k in range(n_boxes):
            t0 = (lo[k] - origin) * inv
            t1 = (hi[k] - origin) * inv
            t_in = np.minimum(t0, t1).max(axis=1)
            t_out = np.maximum(t0, t1).min(axis=1)
            closer = (t_in <= t_out) & (t_in > 0) & (t_in < best)
            best[closer] = t_in[closer]
    numpy_s = time.process_time() - start
    embree_t = np.full(n_rays, np.inf)
    embree_t[hits.ray] = hits.t_m
    both = np.isfinite(best) | np.isfinite(embree_t)
    agree = np.mean(np.isclose(best[both], embree_t[both], rtol=1e-5)) if both.any() else 1.0
    return embree_s, numpy_s, float(agree)


def bench_frame(image_size: int, repeats: int) -> dict[str, float]:
    """CPU seconds of one frame's parts, median over `repeats`."""
    from mf360.synthetic.camera import fisheye_view
    from mf360.synthetic.render import render_fisheye, render_scan
    from mf360.synthetic.world import encode_png, sequence_scene

    scene = sequence_scene(0, 0, 4)
    rng = np.random.default_rng(0)
    fisheye_view(2, image_size), fisheye_view(3, image_size)
    render_scan(scene, 0.0, rng)
    parts: dict[str, list[float]] = {
        "scan": [],
        "image_02": [],
        "image_03": [],
        "png (2 images)": [],
    }
    for i in range(repeats):
        t = 0.1 * i
        start = time.process_time()
        render_scan(scene, t, rng)
        parts["scan"].append(time.process_time() - start)
        images = []
        for k in (2, 3):
            start = time.process_time()
            images.append(render_fisheye(scene, k, image_size, t, rng))
            parts[f"image_0{k}"].append(time.process_time() - start)
        start = time.process_time()
        for image in images:
            encode_png(image.rgb)
        parts["png (2 images)"].append(time.process_time() - start)
    return {k: float(np.median(v)) for k, v in parts.items()}


def bench_world(sequences: int, frames: int, image_size: int, workers: int) -> float:
    from mf360.synthetic.world import SynthConfig, generate_world

    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        generate_world(
            Path(tmp) / "world",
            SynthConfig(sequences=sequences, frames=frames, image_size=image_size, workers=workers),
        )
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sequences", type=int, default=2)
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--image-size", type=int, default=700)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--rays", type=int, default=100_000, help="rays of the ray-casting comparison"
    )
    parser.add_argument(
        "--boxes", type=int, default=300, help="boxes of the ray-casting comparison"
    )
    args = parser.parse_args()

    embree_s, numpy_s, agree = bench_raycast(args.rays, args.boxes)
    parts = bench_frame(args.image_size, args.repeats)
    world_s = bench_world(args.sequences, args.frames, args.image_size, args.workers)
    n_frames = args.sequences * args.frames
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")

    print(f"CPU cores: {os.cpu_count()}, load average at the end: {load:.1f}\n")
    print("| what | figure |")
    print("| --- | --- |")
    print(
        f"| world {args.sequences} x {args.frames} frames at {args.image_size} px, {args.workers} workers "
        f"| {world_s:.1f} s wall ({world_s / n_frames:.2f} s per frame) |"
    )
    for name, seconds in parts.items():
        print(f"| one frame, {name} ({args.image_size} px), 1 process | {seconds:.3f} s CPU |")
    print(f"| one frame, total | {sum(parts.values()):.3f} s CPU |")
    print(
        f"| ray casting {args.rays:,} rays x {args.boxes} boxes: Embree (1 thread) vs numpy slab test "
        f"| {embree_s:.3f} s vs {numpy_s:.2f} s CPU: {numpy_s / embree_s:.0f}x faster "
        f"(same hit on {agree:.1%} of rays) |"
    )


if __name__ == "__main__":
    main()
