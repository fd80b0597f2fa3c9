"""Converter cost at full KITTI-360 size against the floor of just reading the inputs.

Builds a KITTI-360 tree of N frames from the real sample (1400 x 1400 fish-eyes, a 111,883-point
scan; files hard-linked, so the page cache serves them as it would on a warm disk), then:

1. CPU per frame, in this process, interleaved round by round (every round: the floor, then each
   variant over the same N frames):
   - floor: `read_scan` + `cv2.imread` of both fish-eyes + BGR -> RGB (what any converter must do);
   - a conversion's per-frame work: what a worker does (`FrameConverter`: read, project, decode,
     match) plus the record's pickle round trip (the pool's transport) plus what the parent does
     (statistics sums, `ShardWriter.add`, closing the shard), with the image decoder forced to
     cv2, pyspng whole images, or the default (pyspng stopping after the last row the camera
     matcher reads), and the zstd level of the shards.
   CPU time counts every thread (the shard writer's too).
2. `mf360 convert` with 1 and 2 workers as subprocesses, interleaved: wall time (start-up removed
   with a 1-frame run in the same round), CPU seconds of the process tree per frame, peak RSS of
   the whole tree, scaling 1 -> 2 workers.

    python tools/bench_convert.py [--frames 24] [--rounds 3]
"""

from __future__ import annotations

import argparse
import os
import pickle
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench

from mf360 import _imageio
from mf360.kitti360.calibration import load_calibration
from mf360.kitti360.layout import open_root
from mf360.kitti360.scan import read_scan
from mf360.shards import writer as shard_writer
from mf360.shards.convert import ConvertConfig, FrameConverter, _frame_sums, make_plan
from mf360.shards.record import tensor_specs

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


def floor(root: Path, frames: int) -> None:
    for f in range(frames):
        read_scan(root / "data_3d_raw" / SEQ / "velodyne_points" / "data" / f"{f:010d}.bin")
        for cam in ("image_02", "image_03"):
            image = cv2.imread(str(root / "data_2d_raw" / SEQ / cam / "data_rgb" / f"{f:010d}.png"))
            cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def conversion(root: Path, out: Path, decoder: str, level: int):
    """A function doing the per-frame work of a conversion of every frame of `root`."""
    config = ConvertConfig(root=root, out_dir=out, workers=1)
    calib = load_calibration(root / "calibration")
    converter = FrameConverter(config, calib)
    refs = [ref for shard in make_plan(config, open_root(root)).shards for ref in shard.frames]
    cam_h, cam_w = converter.camera_shape()
    specs = tensor_specs(config.height, config.width, cam_h, cam_w)

    def run() -> int:
        _imageio.DECODER = decoder
        w = shard_writer.ShardWriter(
            out / "bench.parquet", specs, config.row_group_size, compression_level=level
        )
        for ref in refs:
            record = pickle.loads(pickle.dumps(converter(ref, "train"), protocol=5))
            _frame_sums(record)
            w.add(record)
        w.close(relative_to=out)
        _imageio.DECODER = "auto"
        return (out / "bench.parquet").stat().st_size

    run()  # warm: compiled kernels, page cache
    return run


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--rounds", type=int, default=3)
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
            for dec, level in (("cv2", 3), ("spng", 3), ("auto", 3), ("auto", 1))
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

        one = tmp_path / "one"
        build_tree(one, 1)
        results: dict[int, list] = {1: [], 2: []}
        for r in range(args.rounds):
            for workers in (1, 2):

                def convert(root: Path, out: str, w: int = workers) -> _bench.RunResult:
                    cmd = [sys.executable, "-m", "mf360", "convert", str(root), str(tmp_path / out)]
                    return _bench.run_tree([*cmd, "--workers", str(w), "--overwrite"])

                startup = convert(one, f"one-{workers}-{r}")
                full = convert(tree, f"full-{workers}-{r}")
                results[workers].append((startup, full))
    print(
        f"\n`mf360 convert`, {args.rounds} interleaved rounds (1 worker, 2 workers); "
        f"{_bench.load()} at the end\n"
    )
    print(
        "| workers | wall s | start-up s | steady frames / s | CPU ms / frame (tree) "
        "| peak tree RSS MB |"
    )
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    steady: dict[int, list[float]] = {}
    for workers, pairs in results.items():
        steady[workers] = [(n - 1) / (f.wall_s - s.wall_s) for s, f in pairs]
        print(
            f"| {workers} | {_bench.spread([f.wall_s for _, f in pairs], fmt='.1f')} "
            f"| {_bench.spread([s.wall_s for s, _ in pairs], fmt='.1f')} "
            f"| {_bench.spread(steady[workers], fmt='.1f')} "
            f"| {_bench.spread([(f.cpu_s - s.cpu_s) / (n - 1) for s, f in pairs], 1e3, '.0f')} "
            f"| {_bench.spread([f.peak_tree_rss_mb for _, f in pairs], fmt='.0f')} |"
        )
    scaling = _bench.ratios(steady[2], steady[1])
    print(
        f"\nscaling 1 -> 2 workers (steady frames/s, per round): {_bench.spread(scaling)}x "
        f"(median of per-round ratios {statistics.median(scaling):.2f}x)"
    )

    print(f"\n{_bench.footer()}")


if __name__ == "__main__":
    main()
