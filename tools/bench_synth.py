"""Benchmark of the synthetic world generator (`mf360 synth`).

Measures, in one run:
1. the ray-casting choice: Embree (open3d RaycastingScene, what the generator uses) against a
   vectorised numpy slab test on the same box scene (the baseline it was chosen over),
   interleaved round by round, wall and CPU time;
2. one frame's parts in this process (scan, each fish-eye, PNG encoding), wall and CPU time,
   median (min - max) over `--repeats` frames;
3. the whole world the issue sizes (default 2 sequences x 40 frames at --image-size 700) as
   `python -m mf360 synth` subprocesses (`--world-rounds` of them): wall time, CPU time and peak
   RSS of the whole process tree (parent and workers, sampled from /proc).

Prints the machine and the load average at the start and at the end. Example:
    python tools/bench_synth.py
    python tools/bench_synth.py --frames 8 --image-size 350   # quicker
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench

REPO = Path(__file__).resolve().parents[1]


def _boxes(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    lo = np.c_[rng.uniform(-80, 80, n), rng.uniform(-20, 20, n), np.zeros(n)]
    hi = lo + np.c_[rng.uniform(1, 5, n), rng.uniform(1, 3, n), rng.uniform(1, 15, n)]
    return lo, hi


def bench_raycast(n_rays: int, n_boxes: int, rounds: int) -> tuple[dict, float]:
    """({"embree": Samples, "numpy": Samples}, fraction of rays on which both agree)."""
    from mf360.synthetic.mesh import Mesh, box
    from mf360.synthetic.raycast import cast_rays

    rng = np.random.default_rng(0)
    lo, hi = _boxes(n_boxes, rng)
    mesh = Mesh.concat([box(lo[i], hi[i], i + 2, 0) for i in range(n_boxes)])
    dirs = rng.normal(size=(n_rays, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origin = np.array([0.0, 0.0, 1.7])
    cast_rays(mesh, origin, dirs[:1000])  # warm-up (imports)

    def embree() -> np.ndarray:
        hits = cast_rays(mesh, origin, dirs)
        t = np.full(n_rays, np.inf)
        t[hits.ray] = hits.t_m
        return t

    def slabs() -> np.ndarray:  # the baseline: every ray against every box
        best = np.full(n_rays, np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dirs
            for k in range(n_boxes):
                t0 = (lo[k] - origin) * inv
                t1 = (hi[k] - origin) * inv
                t_in = np.minimum(t0, t1).max(axis=1)
                t_out = np.maximum(t0, t1).min(axis=1)
                closer = (t_in <= t_out) & (t_in > 0) & (t_in < best)
                best[closer] = t_in[closer]
        return best

    runs = _bench.interleave({"embree": embree, "numpy": slabs}, rounds)
    a, b = embree(), slabs()
    both = np.isfinite(a) | np.isfinite(b)
    agree = np.mean(np.isclose(a[both], b[both], rtol=1e-5)) if both.any() else 1.0
    return runs, float(agree)


def bench_frame(image_size: int, repeats: int) -> dict[str, _bench.Samples]:
    """Wall and CPU seconds of one frame's parts, `repeats` frames."""
    from mf360.synthetic.camera import fisheye_view
    from mf360.synthetic.render import render_fisheye, render_scan
    from mf360.synthetic.world import encode_png, sequence_scene

    scene = sequence_scene(0, 0, 4)
    rng = np.random.default_rng(0)
    fisheye_view(2, image_size), fisheye_view(3, image_size)
    render_scan(scene, 0.0, rng)
    parts = {k: _bench.Samples() for k in ("scan", "image_02", "image_03", "png (2 images)")}

    def timed(name: str, fn):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        parts[name].wall.append(time.perf_counter() - t0)
        parts[name].cpu.append(time.process_time() - c0)
        return out

    for i in range(repeats):
        t = 0.1 * i
        timed("scan", lambda t=t: render_scan(scene, t, rng))
        images = [
            timed(f"image_0{k}", lambda k=k, t=t: render_fisheye(scene, k, image_size, t, rng))
            for k in (2, 3)
        ]
        timed("png (2 images)", lambda images=images: [encode_png(im.rgb) for im in images])
    return parts


def bench_world(
    sequences: int, frames: int, image_size: int, workers: int, rounds: int
) -> list[_bench.RunResult]:
    """`python -m mf360 synth` as a subprocess, `rounds` times: wall, tree CPU, peak tree RSS."""
    out = []
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(rounds):
            cmd = [sys.executable, "-m", "mf360", "synth", str(Path(tmp) / f"world{k}")]
            cmd += ["--sequences", str(sequences), "--frames", str(frames)]
            cmd += ["--image-size", str(image_size), "--workers", str(workers)]
            out.append(_bench.run_tree(cmd, env=env))
    return out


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
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the ray-casting pair")
    parser.add_argument("--world-rounds", type=int, default=1, help="runs of the whole world")
    args = parser.parse_args()

    print(f"machine: {_bench.machine()}; {_bench.load()} at start\n")
    rays, agree = bench_raycast(args.rays, args.boxes, args.rounds)
    parts = bench_frame(args.image_size, args.repeats)
    worlds = bench_world(
        args.sequences, args.frames, args.image_size, args.workers, args.world_rounds
    )
    n_frames = args.sequences * args.frames
    print("| what | wall s | CPU s | notes |")
    print("| --- | ---: | ---: | --- |")
    e, n = rays["embree"], rays["numpy"]
    print(
        f"| ray casting {args.rays:,} rays x {args.boxes} boxes, Embree (1 thread) "
        f"| {_bench.spread(e.wall, fmt='.3f')} | {_bench.spread(e.cpu, fmt='.3f')} "
        f"| {_bench.spread(_bench.ratios(n.cpu, e.cpu), fmt='.0f')}x less CPU than the numpy slab "
        f"test (per round); same hit on {agree:.1%} of rays |"
    )
    print(
        f"| ray casting, numpy slab test (baseline) | {_bench.spread(n.wall)} "
        f"| {_bench.spread(n.cpu)} | {args.rounds} rounds, interleaved with Embree |"
    )
    for name, p in parts.items():
        print(
            f"| one frame, {name} ({args.image_size} px), 1 process | "
            f"{_bench.spread(p.wall, fmt='.3f')} | {_bench.spread(p.cpu, fmt='.3f')} "
            f"| {args.repeats} frames |"
        )
    print(
        f"| world {args.sequences} x {args.frames} frames at {args.image_size} px, "
        f"{args.workers} workers (`python -m mf360 synth`) "
        f"| {_bench.spread([w.wall_s for w in worlds], fmt='.1f')} "
        f"| {_bench.spread([w.cpu_s for w in worlds], fmt='.1f')} "
        f"| {_bench.spread([w.wall_s / n_frames for w in worlds])} s wall per frame; peak tree RSS "
        f"{_bench.spread([w.peak_tree_rss_mb for w in worlds], fmt='.0f')} MB; "
        f"{args.world_rounds} run(s) |"
    )
    print(f"\n{_bench.footer()}")


if __name__ == "__main__":
    main()
