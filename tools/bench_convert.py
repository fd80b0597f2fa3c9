"""Converter cost at full KITTI-360 size against the floor of just reading the inputs, and its scaling.

Builds a KITTI-360 tree of N frames from the real sample: the 1400 x 1400 fish-eyes hard-linked (the
page cache serves them as it would on a warm disk), and N distinct scans, the real 111,883-point
scan turned by a different yaw per frame with 1 cm of noise (identical frames would let zstd
compress a row group's LiDAR columns to one frame's worth, far below the real cost). Then:

1. CPU per frame, in this process, interleaved round by round (every round: the floor, then each
   variant over the same N frames):
   - floor: `read_scan` + `cv2.imread` of both fish-eyes + BGR -> RGB (what any converter must do);
   - a conversion's per-frame work, as one worker of a shard-parallel conversion does it
     (`FrameConverter`: read, project, decode, match; statistics sums; `ShardWriter.add` and
     closing the shard), with the image decoder forced to cv2, pyspng whole images, pyspng
     stopping after the last row the camera matcher reads (the previous default), mf360's own
     decoder inflating with Python's zlib, or the default (mf360's decoder with ISA-L, stopping
     after that row; `tools/bench_decode.py` times the decoders alone), and the zstd level.
   CPU time counts every thread (the shard writer's too).
2. The same `FrameConverter` work in this process and in a forkserver pool worker (set up as the
   converter sets its workers up, and without its malloc setting), interleaved: CPU and minor
   page faults per frame.
3. `mf360 convert` as subprocesses, interleaved: 1 worker, 2 workers shard-parallel (shards of
   `--rows-per-shard` frames, at least 2 per worker), 2 workers frame-parallel (one shard).
   Each is run on N frames and on a short tree of N / 4 frames that starts every worker too; the
   difference is the cost of the extra frames without start-up (imports, the converter sent to
   every worker, compiled kernels loaded). Printed: wall time, steady frames / s, CPU ms per frame
   of the whole process tree (parent, fork server, workers; sampled from /proc) and of the parent
   alone, peak RSS of the tree; the 1 -> 2 worker wall scaling and its load-independent bound,
   2 x CPU per frame (1 worker) / CPU per frame (2 workers), per round. The control: two
   1-worker conversions at the same time (what two independent processes give on this machine
   at this load; frames / s counts both).

    python tools/bench_convert.py [--frames 64] [--rounds 3] [--rows-per-shard 8]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import shutil
import sys
import tempfile
import time
import zlib
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench

from mf360 import _imageio, _png
from mf360.datasets.kitti360.calibration import load_calibration
from mf360.datasets.kitti360.source import Kitti360Source
from mf360.datasets.scan import read_scan
from mf360.shards import writer as shard_writer
from mf360.shards.convert import ConvertConfig, FrameConverter, frame, make_plan
from mf360.shards.convert.frame import convert_frame
from mf360.shards.record import tensor_specs

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "kitti360-real"
SEQ = "2013_05_28_drive_0000_sync"


def build_tree(root: Path, frames: int) -> None:
    """A KITTI-360 tree of `frames` frames: the real fish-eyes hard-linked, distinct turned scans."""
    shutil.copytree(REAL / "calibration", root / "calibration")
    velo = root / "data_3d_raw" / SEQ / "velodyne_points"
    (velo / "data").mkdir(parents=True)
    scan = read_scan(REAL / "samples" / "velodyne_0000003000.bin")
    rng = np.random.default_rng(0)
    for f in range(frames):
        yaw = 2 * np.pi * f / frames
        c, s = np.cos(yaw), np.sin(yaw)
        turned = scan.copy()
        turned[:, 0], turned[:, 1] = (
            c * scan[:, 0] - s * scan[:, 1],
            s * scan[:, 0] + c * scan[:, 1],
        )
        turned[:, :3] += rng.normal(0.0, 0.01, (len(scan), 3)).astype(np.float32)
        turned.astype("<f4").tofile(velo / "data" / f"{f:010d}.bin")
    (velo / "timestamps.txt").write_text(
        "".join(f"2013-05-28 10:00:00.{f:09d}\n" for f in range(frames))
    )
    for cam in ("image_02", "image_03"):
        d = root / "data_2d_raw" / SEQ / cam / "data_rgb"
        d.mkdir(parents=True)
        for f in range(frames):
            os.link(REAL / "samples" / "fisheye_image_02.png", d / f"{f:010d}.png")


def floor(root: Path, frames: int) -> None:
    for f in range(frames):
        read_scan(root / "data_3d_raw" / SEQ / "velodyne_points" / "data" / f"{f:010d}.bin")
        for cam in ("image_02", "image_03"):
            image = cv2.imread(str(root / "data_2d_raw" / SEQ / cam / "data_rgb" / f"{f:010d}.png"))
            cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _spng_top_rows(path, rows=None):
    """The previous default: pyspng told the image has only `rows` rows (IHDR height), so it
    stops there (`tools/bench_decode.py`'s variant)."""
    import pyspng
    from bench_decode import _with_height

    data = Path(path).read_bytes()
    size = _png.rgb8_size(data)
    if rows is None or size is None or rows >= size[1]:
        return pyspng.load(data, format="RGB")
    image = np.zeros((size[1], size[0], 3), np.uint8)
    image[:rows] = pyspng.load(_with_height(data, rows), format="RGB")
    return image


DECODERS = {  # variant -> (MF360_IMAGE_DECODER, read_rgb replacement, inflate module)
    "cv2": ("cv2", None, None),
    "spng": ("spng", None, None),
    "spng top rows": ("spng", _spng_top_rows, None),
    "mf360 zlib": ("mf360", None, zlib),
    "auto": ("auto", None, None),
}


def conversion(root: Path, out: Path, decoder: str, level: int):
    """A function doing the per-frame work of a conversion of every frame of `root`."""
    config = ConvertConfig(root=root, out_dir=out, workers=1)
    converter = FrameConverter(config, Kitti360Source(root, load_calibration(root / "calibration")))
    refs = [ref for shard in make_plan(config, converter.source).shards for ref in shard.frames]
    cam_h, cam_w = converter.camera_shape()
    specs = tensor_specs(config.height, config.width, cam_h, cam_w)

    name, replacement, inflate = DECODERS[decoder]
    read_rgb, inflate_module = _imageio.read_rgb, _png._inflate_module

    def run() -> int:
        _imageio.DECODER = name
        if replacement is not None:
            _imageio.read_rgb = replacement
        if inflate is not None:
            _png._inflate_module = lambda: inflate
        w = shard_writer.ShardWriter(
            out / "bench.parquet", specs, config.row_group_size, compression_level=level
        )
        for ref in refs:
            w.add(convert_frame(converter, ref, "train").record)  # with its statistics sums
        w.close(relative_to=out)
        _imageio.DECODER = "auto"
        _imageio.read_rgb, _png._inflate_module = read_rgb, inflate_module
        return (out / "bench.parquet").stat().st_size

    run()  # warm: compiled kernels, page cache
    return run


def _side_by_side(commands: list[list[str]]) -> _bench.RunResult:
    """Run commands at the same time: the longest wall time, summed CPU, RSS and root CPU."""
    with ThreadPoolExecutor(len(commands)) as threads:
        results = list(threads.map(_bench.run_tree, commands))
    return _bench.RunResult(
        max(r.wall_s for r in results),
        sum(r.cpu_s for r in results),
        sum(r.peak_tree_rss_mb for r in results),
        sum(r.root_cpu_s for r in results),
    )


_REFS: list = []


def _init_control(converter: FrameConverter, refs: list, tuned: bool) -> None:
    """A pool worker as the converter sets one up (`tuned`), or without its malloc setting."""
    global _REFS
    if tuned:
        frame._init_worker(converter)
    else:
        cv2.setNumThreads(1)
        frame._WORKER = converter
    _REFS = refs


def _convert_refs() -> tuple[float, int]:
    """CPU seconds and minor page faults of converting every frame of `_REFS` in this process."""
    assert frame._WORKER is not None
    before, cpu = resource.getrusage(resource.RUSAGE_SELF), time.process_time()
    for ref in _REFS:
        frame._WORKER(ref, "train")
    after = resource.getrusage(resource.RUSAGE_SELF)
    return time.process_time() - cpu, after.ru_minflt - before.ru_minflt


def worker_control(root: Path, rounds: int) -> None:
    """Per-frame CPU of `FrameConverter` in this process vs in a forkserver pool worker, interleaved."""
    config = ConvertConfig(root=root, out_dir=root.parent / "unused", workers=1)
    converter = FrameConverter(config, Kitti360Source(root, load_calibration(root / "calibration")))
    refs = [ref for shard in make_plan(config, converter.source).shards for ref in shard.frames]
    _init_control(converter, refs, tuned=False)
    ctx = mp.get_context("forkserver")
    pools = {
        name: ProcessPoolExecutor(1, ctx, _init_control, (converter, refs, tuned))
        for name, tuned in (("pool worker, malloc as glibc left it", False), ("pool worker", True))
    }
    samples: dict[str, list[tuple[float, int]]] = {"this process": [], **{n: [] for n in pools}}
    for pool in pools.values():
        pool.submit(_convert_refs).result()  # warm: compiled kernels loaded, page cache
    _convert_refs()
    for _ in range(rounds):
        samples["this process"].append(_convert_refs())
        for name, pool in pools.items():
            samples[name].append(pool.submit(_convert_refs).result())
    for pool in pools.values():
        pool.shutdown()
    n = len(refs)
    print(f"\n`FrameConverter` per frame, this process vs a pool worker; {_bench.load()}\n")
    print("| where | CPU ms / frame | minor page faults / frame |")
    print("| --- | ---: | ---: |")
    for name, runs in samples.items():
        print(
            f"| {name} | {_bench.spread([c for c, _ in runs], 1e3 / n, '.1f')} "
            f"| {_bench.spread([f for _, f in runs], 1 / n, '.0f')} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=64)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--rows-per-shard", type=int, default=8)
    args = parser.parse_args()
    n = args.frames
    cv2.setNumThreads(1)  # as in the converter's workers
    print(f"machine: {_bench.machine()}; {_bench.load()} at start")
    print(f"{n} frames of 1400 x 1400 fish-eyes + 111,883-point scans, 64 x 1024, crop camera\n")
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        tree = tmp_path / "tree"
        build_tree(tree, n)
        variants = {
            f"{dec} decoder, zstd-{level}": (dec, level)
            for dec, level in (
                ("cv2", 3),
                ("spng", 3),
                ("spng top rows", 3),
                ("mf360 zlib", 3),
                ("auto", 3),
                ("auto", 1),
            )
        }
        fns = {"floor": lambda: floor(tree, n)}
        sizes: dict[str, int] = {}
        for name, (dec, level) in variants.items():
            run = conversion(tree, tmp_path / name.replace(" ", "_").replace(",", ""), dec, level)

            def timed(run=run, name=name) -> None:
                sizes[name] = run()

            fns[name] = timed
        runs = _bench.interleave(fns, args.rounds)
        base = runs["floor"]
        print(
            f"CPU per frame, {args.rounds} interleaved rounds; median (min - max) over rounds; "
            f"{_bench.load()}\n"
        )
        print("| what | CPU ms / frame | wall ms / frame | CPU vs floor | shard kB / frame |")
        print("| --- | ---: | ---: | ---: | ---: |")
        print(
            f"| floor: read scan + cv2.imread x 2 | {_bench.spread(base.cpu, 1e3 / n, '.1f')} "
            f"| {_bench.spread(base.wall, 1e3 / n, '.1f')} | 1 | |"
        )
        for name in variants:
            r = runs[name]
            print(
                f"| conversion, {name} | {_bench.spread(r.cpu, 1e3 / n, '.1f')} "
                f"| {_bench.spread(r.wall, 1e3 / n, '.1f')} "
                f"| **{_bench.spread(_bench.ratios(r.cpu, base.cpu))}x** | {sizes[name] / n / 1e3:.0f} |"
            )

        worker_control(tree, args.rounds)

        short = tmp_path / "short"
        n_short = max(2 * args.rows_per_shard, n // 4)
        build_tree(short, n_short)
        modes = {
            "1 worker": (1, args.rows_per_shard),
            "2 workers, shard-parallel": (2, args.rows_per_shard),
            "2 workers, frame-parallel (1 shard)": (2, n),
            "control: two 1-worker conversions at once": (0, args.rows_per_shard),
        }
        runs2: dict[str, list[tuple[_bench.RunResult, _bench.RunResult]]] = {m: [] for m in modes}
        for r in range(args.rounds):
            for mode, (workers, rows) in modes.items():

                def convert(root: Path, out: str, w: int = workers, k: int = rows):
                    def command(out: str, w: int) -> list[str]:
                        cmd = [sys.executable, "-m", "mf360", "convert", str(root), "--out"]
                        cmd += [str(tmp_path / out), "--workers", str(w), "--rows-per-shard"]
                        return [*cmd, str(k), "--overwrite"]

                    if w == 0:  # the control: two independent 1-worker conversions side by side
                        return _side_by_side([command(f"{out}-a", 1), command(f"{out}-b", 1)])
                    return _bench.run_tree(command(out, w))

                tag = f"{workers}-{rows}-{r}"
                runs2[mode].append((convert(short, f"short-{tag}"), convert(tree, f"full-{tag}")))
    extra = n - n_short
    print(
        f"\n`mf360 convert`, {args.rounds} interleaved rounds, {n} frames minus {n_short} "
        f"(start-up); --rows-per-shard {args.rows_per_shard}; {_bench.load()} at the end\n"
    )
    print(
        "| what | wall s | steady frames / s | CPU ms / frame (tree) | of which parent "
        "| peak tree RSS MB |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    steady: dict[str, list[float]] = {}
    cpu: dict[str, list[float]] = {}
    for mode, pairs in runs2.items():
        frames = extra * (2 if modes[mode][0] == 0 else 1)  # the control converts twice
        steady[mode] = [frames / (f.wall_s - s.wall_s) for s, f in pairs]
        cpu[mode] = [(f.cpu_s - s.cpu_s) / frames for s, f in pairs]
        parent = [(f.root_cpu_s - s.root_cpu_s) / frames for s, f in pairs]
        print(
            f"| {mode} | {_bench.spread([f.wall_s for _, f in pairs], fmt='.1f')} "
            f"| {_bench.spread(steady[mode], fmt='.1f')} "
            f"| {_bench.spread(cpu[mode], 1e3, '.0f')} | {_bench.spread(parent, 1e3, '.0f')} "
            f"| {_bench.spread([f.peak_tree_rss_mb for _, f in pairs], fmt='.0f')} |"
        )
    print()
    for mode in list(modes)[1:]:  # the 2-worker modes and the control
        # On 2 free cores, 2 workers cannot beat 2 / (tree CPU per frame): the bound below is
        # what idle cores would give; the wall scaling is what this machine's load gave.
        bound = [2.0 * a / b for a, b in zip(cpu["1 worker"], cpu[mode], strict=True)]
        scaling = _bench.ratios(steady[mode], steady["1 worker"])
        print(
            f"{mode}: CPU bound on the 1 -> 2 worker scaling (2 idle cores), 2 x CPU per frame "
            f"(1 worker) / CPU per frame (2 workers): {_bench.spread(bound)}x; wall scaling "
            f"(steady frames / s): {_bench.spread(scaling)}x"
        )

    print(f"\n{_bench.footer()}")


if __name__ == "__main__":
    main()
