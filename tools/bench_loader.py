"""Loader throughput on one core: mf360's shard stream vs the authors' per-sample decoding.

Baseline (the authors' approach, written here): per sample read the raw Velodyne `.bin`, project it
to a 64 x 1024 range / intensity / height image in numpy (LaserNet-style, farthest-first writes),
decode the two 1400 x 1400 fish-eye PNGs with OpenCV, crop rows 670:977 of both, put them side by
side and resize to 1024 x 64, min-max scale each sample, stack batches. Inputs: the real KITTI-360
scan and fish-eye image in ../shared/kitti360-real (copied per sample; the scan rotated by a random
yaw so no two are equal), or synthetic stand-ins when that folder is absent.

mf360: the same frames converted to shards (64 x 1024 panoramas, 64 x 1024 camera, zstd, row
groups of 16), streamed by `ShardDataset` with shuffling (buffer 64) and normalised per batch.

Verification: the same stream with every row group checked against the manifest's digests and
the Parquet page checksums (the default) and without (`verify=False`), alternated epoch by epoch
in this process; wall and CPU time per epoch, median with min / max.

Memory: peak RSS of one epoch in a fresh process over 1x, 4x and 16x the shard bytes (shards of
`--rows-per-shard` frames each, so the shard count grows too); in-process loader, shuffle buffer 64;
the loader alone, with the CPU normalisation in the loop, and with it and each way of keeping
glibc's heap flat (`RSS_VARIANTS`), with the child's CPU seconds.

    python tools/bench_loader.py [--frames 128] [--baseline-frames 24] [--batch-size 8]
                                 [--verify-repeats 5] [--rss-frames 96] [--rows-per-shard 32]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
import _bench  # noqa: E402

REAL = Path(os.environ.get("MF360_REAL_DIR", REPO.parent / "shared" / "kitti360-real"))
H, W = 64, 1024
FOV_UP_DEG, FOV_DOWN_DEG = 3.0, -25.0


def one_core() -> None:
    import cv2
    import pyarrow as pa
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    pa.set_cpu_count(1)
    pa.set_io_thread_count(1)


def source_scan_and_image(rng: np.random.Generator) -> tuple[np.ndarray, Path | None]:
    scan_path = REAL / "samples" / "velodyne_0000003000.bin"
    image_path = REAL / "samples" / "fisheye_image_02.png"
    if scan_path.is_file() and image_path.is_file():
        return np.fromfile(scan_path, dtype=np.float32).reshape(-1, 4), image_path
    print(f"note: {REAL} not found; using a synthetic scan and image", file=sys.stderr)
    n = 110_000
    az, el = rng.uniform(-np.pi, np.pi, n), np.deg2rad(rng.uniform(-24, 2, n))
    r = rng.uniform(2, 60, n)
    pts = np.stack(
        [r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el), rng.random(n)], 1
    )
    return pts.astype(np.float32), None


def rotated(scan: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(a), np.sin(a)
    out = scan.copy()
    out[:, 0], out[:, 1] = c * scan[:, 0] - s * scan[:, 1], s * scan[:, 0] + c * scan[:, 1]
    out[:, 3] = np.clip(scan[:, 3] + rng.normal(0, 0.01, len(scan)), 0, 1)
    return out


# -- the authors' approach ----------------------------------------------------------------------


def authors_sample(bin_path: Path, image_02: Path, image_03: Path) -> tuple[np.ndarray, np.ndarray]:
    """One sample as the authors' loader makes it: (3, 64, 1024) float32, (3, 64, 1024) float32."""
    import cv2

    scan = np.fromfile(bin_path, dtype=np.float32).reshape(-1, 4)
    points, remission = scan[:, :3], scan[:, 3]
    fov_up, fov_down = math.radians(FOV_UP_DEG), math.radians(FOV_DOWN_DEG)
    fov = abs(fov_down) + abs(fov_up)
    depth = np.linalg.norm(points, 2, axis=1)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    yaw = -np.arctan2(y, x)
    pitch = np.arcsin(z / depth)
    proj_x = np.clip(np.floor(0.5 * (yaw / np.pi + 1.0) * W), 0, W - 1).astype(np.int32)
    proj_y = np.clip(np.floor((1.0 - (pitch + abs(fov_down)) / fov) * H), 0, H - 1).astype(np.int32)
    order = np.argsort(depth)[::-1]
    image = np.zeros((3, H, W), dtype=np.float32)
    image[0, proj_y[order], proj_x[order]] = depth[order]
    image[1, proj_y[order], proj_x[order]] = remission[order]
    image[2, proj_y[order], proj_x[order]] = z[order]
    lo, hi = image.min(axis=(1, 2), keepdims=True), image.max(axis=(1, 2), keepdims=True)
    image = (image - lo) / np.maximum(hi - lo, 1e-6)
    left, right = cv2.imread(str(image_02)), cv2.imread(str(image_03))
    camera = cv2.resize(np.hstack([left[670:977], right[670:977]]), (W, H)).astype(np.float32)
    lo, hi = camera.min(), camera.max()
    camera = np.moveaxis((camera - lo) / max(hi - lo, 1e-6), -1, 0)
    return image, camera


def authors_files(
    work: Path, scans: list[np.ndarray], image: Path | None
) -> list[tuple[Path, Path, Path]]:
    """The authors' inputs on disk: per sample a `.bin` and two fish-eye PNGs."""
    import cv2

    files = []
    for i, scan in enumerate(scans):
        b, p2, p3 = work / f"{i:010d}.bin", work / f"{i:010d}_02.png", work / f"{i:010d}_03.png"
        scan.tofile(b)
        if image is not None:
            shutil.copyfile(image, p2)
            shutil.copyfile(image, p3)
        else:
            noise = np.random.default_rng(i).integers(0, 255, (1400, 1400, 3), dtype=np.uint8)
            cv2.imwrite(str(p2), noise)
            shutil.copyfile(p2, p3)
        files.append((b, p2, p3))
    return files


def authors_epoch(files: list[tuple[Path, Path, Path]], batch_size: int) -> int:
    """One pass of the authors' loader over `files`; returns the samples delivered."""
    import torch

    for i in range(0, len(files) - batch_size + 1, batch_size):
        samples = [authors_sample(*f) for f in files[i : i + batch_size]]
        torch.stack([torch.from_numpy(s[0]) for s in samples])
        torch.stack([torch.from_numpy(s[1]) for s in samples])
    return (len(files) // batch_size) * batch_size


# -- mf360 -----------------------------------------------------------------------------------


def make_shards(
    out: Path,
    scans: list[np.ndarray],
    image: Path | None,
    rng: np.random.Generator,
    rows_per_shard: int | None = None,
) -> None:
    import cv2

    from mf360.projection.spherical import SphericalProjection
    from mf360.shards.manifest import ChannelSums, stats_from_sums, write_manifest
    from mf360.shards.record import SCHEMA_VERSION, FrameRecord, tensor_specs
    from mf360.shards.writer import ShardWriter

    proj = SphericalProjection(H, W, FOV_UP_DEG, FOV_DOWN_DEG)
    fisheye = (
        cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB)
        if image is not None
        else rng.integers(0, 255, (1400, 1400, 3), dtype=np.uint8)
    )
    specs = tensor_specs(H, W, H, W)
    per_shard = rows_per_shard or len(scans)
    infos = []
    writer = None
    lidar_sums, cam_sums = ChannelSums.zeros(3), ChannelSums.zeros(3)
    for i, scan in enumerate(scans):
        if i % per_shard == 0:
            if writer is not None:
                infos.append(writer.close(out).to_json())
            writer = ShardWriter(out / "train" / f"shard-{i // per_shard:05d}.parquet", specs, 16)
        pano = proj.project(scan)
        shift = int(rng.integers(-40, 40))
        band = fisheye[670 + shift : 977 + shift]
        camera = np.ascontiguousarray(cv2.resize(np.hstack([band, band[:, ::-1]]), (W, H)))
        valid = np.ones((H, W), np.uint8)
        lidar = np.stack([pano.range_m, pano.intensity, pano.height_m])
        lidar_sums.add(lidar, pano.valid)
        cam_sums.add(np.moveaxis(camera, -1, 0), valid > 0)
        writer.add(
            FrameRecord(
                sequence="2013_05_28_drive_0000_sync", frame=i, timestamp_ns=i, split="train",
                range_m=pano.range_m, intensity=pano.intensity, height_m=pano.height_m,
                num_valid=int(pano.valid.sum()), num_points=pano.num_points, num_dropped=pano.num_dropped,
                camera=camera, camera_valid=valid, scan_file="", image_02_file="", image_03_file="",
            )
        )  # fmt: skip
    infos.append(writer.close(out).to_json())
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "mf360_version": "bench",
        "source_root": "bench",
        "options": {
            "height": H,
            "width": W,
            "fov_up_deg": FOV_UP_DEG,
            "fov_down_deg": FOV_DOWN_DEG,
            "rows": "elevation",
        },
        "tensors": {k: {"shape": list(v.shape), "dtype": v.dtype} for k, v in specs.items()},
        "splits": {"train": {"frames": len(scans), "shards": infos}},
        "stats": stats_from_sums(lidar_sums, cam_sums),
        "skipped": [],
        "complete": True,
    }
    write_manifest(out, manifest)


def mf360_epoch(ds, stats, epoch: int) -> tuple[int, int]:
    """One shuffled, normalised epoch of `ShardDataset` `ds`: (samples, tensor bytes delivered)."""
    from mf360.shards.normalize import normalize_camera, normalize_lidar

    samples, nbytes = 0, 0
    ds.set_epoch(epoch)
    for batch in ds:
        normalize_lidar(batch["lidar"], stats)
        normalize_camera(batch["camera"], batch["camera_valid"], stats)
        samples += len(batch["sample_id"])
        nbytes += (
            batch["lidar"].numel() * 4 + batch["camera"].numel() + batch["camera_valid"].numel()
        )
    return samples, nbytes


def bench_throughput(
    files: list[tuple[Path, Path, Path]], root: Path, batch_size: int, rounds: int
) -> tuple[dict[str, _bench.Samples], dict[str, int], float]:
    """Epochs of the authors' loader and of mf360's stream, interleaved round by round.

    Returns (wall / CPU seconds per epoch of each, samples per epoch of each, mf360 MB/s of
    tensors delivered, median).
    """
    from mf360.shards.dataset import ShardDataset
    from mf360.shards.normalize import NormStats

    ds = ShardDataset(root, "train", batch_size, seed=0, shuffle_buffer=64)
    stats = NormStats.from_manifest(ds.manifest)
    counts: dict[str, int] = {}
    epochs = iter(range(10**9))

    def authors() -> None:
        counts["authors"] = authors_epoch(files, batch_size)

    def ours() -> None:
        counts["mf360"], counts["bytes"] = mf360_epoch(ds, stats, next(epochs))

    runs = _bench.interleave({"authors": authors, "mf360": ours}, rounds)
    mbps = counts["bytes"] / statistics.median(runs["mf360"].wall) / 1e6
    return runs, counts, mbps


VERIFY_MODES = {
    "off": {"verify": False},
    "digests": {"verify": True},
    "digests + page CRC": {"verify": True, "page_checksums": True},
}


# The peak-RSS children: extra arguments and environment of each.
# The loader trims glibc's heap every `mf360._malloc.TRIM_EVERY` batches; "no trim" turns it off.
RSS_VARIANTS = {
    "loader": ([], {}),
    "+ CPU normalisation": (["--rss-normalize"], {}),
    "+ CPU normalisation, no trim": (["--rss-normalize", "--rss-trim", "0"], {}),
    "+ CPU normalisation, no trim, MALLOC_MMAP_THRESHOLD_=131072": (
        ["--rss-normalize", "--rss-trim", "0"],
        {"MALLOC_MMAP_THRESHOLD_": "131072"},
    ),
    "+ CPU normalisation, trim every batch": (["--rss-normalize", "--rss-trim", "1"], {}),
}


def epoch_times(
    root: Path, batch_size: int, mode: str, epoch: int, normalize: bool = True
) -> tuple[float, float]:
    """(wall s, CPU s) of one shuffled epoch (dataset set-up included: it verifies footers)."""
    from mf360.shards.dataset import ShardDataset
    from mf360.shards.normalize import NormStats, normalize_camera, normalize_lidar

    wall, cpu = time.perf_counter(), time.process_time()
    ds = ShardDataset(root, "train", batch_size, seed=0, shuffle_buffer=64, **VERIFY_MODES[mode])
    stats = NormStats.from_manifest(ds.manifest)
    ds.set_epoch(epoch)
    for batch in ds:
        if normalize:
            normalize_lidar(batch["lidar"], stats)
            normalize_camera(batch["camera"], batch["camera_valid"], stats)
    return time.perf_counter() - wall, time.process_time() - cpu


def bench_verify(root: Path, batch_size: int, repeats: int) -> dict[str, dict[str, list[float]]]:
    """Epochs of every verification mode, interleaved (the order rotates every repeat)."""
    modes = list(VERIFY_MODES)
    out: dict[str, dict[str, list[float]]] = {m: {"wall": [], "cpu": []} for m in modes}
    epoch_times(root, batch_size, "off", 0)  # warm the page cache
    for r in range(repeats):
        for mode in modes[r % len(modes) :] + modes[: r % len(modes)]:
            wall, cpu = epoch_times(root, batch_size, mode, r)
            out[mode]["wall"].append(wall)
            out[mode]["cpu"].append(cpu)
    return out


def _status_mb(key: str) -> float:
    # /proc/self/status, not getrusage: ru_maxrss survives exec, so a child would report the
    # parent's peak; VmHWM belongs to this process's own address space.
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no {key} in /proc/self/status")


def rss_child(root: Path, batch_size: int, normalize: bool, trim_every: int | None) -> None:
    """One epoch in this (fresh) process; prints its RSS after imports and its peak as JSON."""
    import torch  # noqa: F401  (imported before the baseline: its pages are not the loader's)

    from mf360.shards.dataset import ShardDataset  # noqa: F401

    one_core()
    start = _status_mb("VmRSS")
    if trim_every is not None:  # the loader trims glibc's heap every TRIM_EVERY batches
        from mf360 import _malloc

        _malloc.TRIM_EVERY = trim_every
    wall, cpu = epoch_times(root, batch_size, "digests", 0, normalize)
    peak = _status_mb("VmHWM")
    print(json.dumps({"peak_rss_mb": peak, "start_rss_mb": start, "wall_s": wall, "cpu_s": cpu}))


def subset(src: Path, dst: Path, shards: int) -> int:
    """A dataset folder with the first `shards` shards of `src` (hard links); returns its bytes."""
    manifest = json.loads((src / "manifest.json").read_text())
    entries = manifest["splits"]["train"]["shards"][:shards]
    (dst / "train").mkdir(parents=True)
    for e in entries:
        os.link(src / e["file"], dst / e["file"])
    manifest["splits"]["train"] = {"frames": sum(e["rows"] for e in entries), "shards": entries}
    (dst / "manifest.json").write_text(json.dumps(manifest))
    return sum(e["bytes"] for e in entries)


def _spread(values: list[float]) -> str:
    return f"{statistics.median(values):.3f} ({min(values):.3f} .. {max(values):.3f})"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=128, help="frames in the benchmark shards")
    parser.add_argument(
        "--baseline-frames", type=int, default=24, help="samples the baseline decodes"
    )
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument(
        "--epochs", type=int, default=3, help="interleaved rounds (an epoch of each loader)"
    )
    parser.add_argument("--verify-repeats", type=int, default=5, help="epochs per verify setting")
    parser.add_argument(
        "--rss-frames",
        type=int,
        default=96,
        help="frames of the 1x memory dataset (> shuffle buffer)",
    )
    parser.add_argument("--rows-per-shard", type=int, default=32, help="frames per shard (memory)")
    parser.add_argument("--rss-child", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--rss-normalize", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--rss-trim", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    if args.rss_child is not None:
        rss_child(args.rss_child, args.batch_size, args.rss_normalize, args.rss_trim)
        return
    one_core()
    print(f"machine: {_bench.machine()}; {_bench.load()} at start")
    load_before, cpu_before, wall_before = os.getloadavg(), time.process_time(), time.perf_counter()
    rng = np.random.default_rng(0)
    scan, image = source_scan_and_image(rng)
    with tempfile.TemporaryDirectory(prefix="mf360-bench-loader-") as tmp:
        work = Path(tmp)
        (work / "raw").mkdir()
        files = authors_files(
            work / "raw", [rotated(scan, rng) for _ in range(args.baseline_frames)], image
        )
        make_shards(work / "shards", [rotated(scan, rng) for _ in range(args.frames)], image, rng)
        size_mb = sum(p.stat().st_size for p in (work / "shards").rglob("*.parquet")) / 1e6
        runs, counts, mbps = bench_throughput(files, work / "shards", args.batch_size, args.epochs)
        verify = bench_verify(work / "shards", args.batch_size, args.verify_repeats)
        big = 16 * args.rss_frames
        make_shards(
            work / "rss", [rotated(scan, rng) for _ in range(big)], image, rng, args.rows_per_shard
        )
        rss = []
        for factor in (1, 4, 16):
            frames = factor * args.rss_frames
            folder = work / f"rss-{factor}x"
            nbytes = subset(work / "rss", folder, -(-frames // args.rows_per_shard))
            row = []
            # Loader alone; with CPU normalisation in the loop (by default glibc's mmap threshold
            # adapts upwards and large temporaries fragment the heap, which the loader's trim
            # undoes); without the trim; with glibc's threshold fixed instead; trimmed every batch.
            for extra, malloc in RSS_VARIANTS.values():
                child = subprocess.run(
                    [sys.executable, __file__, "--rss-child", str(folder), "--batch-size", str(args.batch_size), *extra],
                    capture_output=True, text=True, check=True,
                    env={**os.environ, "PYTHONPATH": str(REPO), **malloc},
                )  # fmt: skip
                row.append(json.loads(child.stdout.strip().splitlines()[-1]))
            rss.append((factor, frames, nbytes, row))
    print(
        f"\nLoader, one core, batch {args.batch_size}, 64 x 1024 panorama + 64 x 1024 camera ({'real' if image else 'synthetic'} KITTI-360 inputs)\n"
    )
    print(
        f"Epochs interleaved ({args.epochs} rounds: one epoch of each in turn; authors "
        f"{counts['authors']} samples, mf360 {counts['mf360']} per epoch); median (min - max)\n"
    )
    print(
        "| loader | samples/s (wall) | CPU ms / sample | vs authors, wall (per round) | vs authors, CPU |"
    )
    print("|---|---:|---:|---:|---:|")
    rate = {k: [counts[k] / t for t in runs[k].wall] for k in ("authors", "mf360")}
    cpu = {k: [t / counts[k] for t in runs[k].cpu] for k in ("authors", "mf360")}
    for key, label in (
        ("authors", "authors: .bin + 2 PNG decode + numpy projection per sample"),
        ("mf360", "mf360 ShardDataset (zstd Parquet, shuffle buffer 64, normalised)"),
    ):
        print(
            f"| {label} | {_bench.spread(rate[key], fmt='.1f')} | {_bench.spread(cpu[key], 1e3, '.1f')} "
            f"| {_bench.spread(_bench.ratios(rate[key], rate['authors']), fmt='.1f')}x "
            f"| {_bench.spread(_bench.ratios(cpu['authors'], cpu[key]), fmt='.1f')}x |"
        )
    print(
        f"\nmf360 delivers {mbps:.0f} MB/s of tensors; shards hold {size_mb / args.frames:.2f} MB per frame on disk."
    )
    print(
        f"\nVerified reading, {args.frames} frames per epoch, {args.verify_repeats} epochs per mode, "
        "interleaved (median, min .. max; CPU of this process)\n"
    )
    print("| reading | wall s / epoch | CPU s / epoch | CPU vs off (median of per-repeat ratios) |")
    print("|---|---:|---:|---:|")
    for mode, times in verify.items():
        ratios = [a / b for a, b in zip(times["cpu"], verify["off"]["cpu"], strict=True)]
        print(
            f"| {mode} | {_spread(times['wall'])} | {_spread(times['cpu'])} | "
            f"{statistics.median(ratios):.3f} ({min(ratios):.3f} .. {max(ratios):.3f}) |"
        )
    print(
        f"\nPeak RSS of one epoch in a fresh process ({args.rows_per_shard} frames per shard, "
        "shuffle buffer 64, batch 8, verified reading)\n"
    )
    print(
        "| shard bytes | frames | shards | MB on disk | RSS after imports MB | "
        + " | ".join(f"peak RSS MB (CPU s): {name}" for name in RSS_VARIANTS)
        + " |"
    )
    print("|---|---:|---:|---:|---:|" + "---:|" * len(RSS_VARIANTS))
    base = [r["peak_rss_mb"] for r in rss[0][3]]
    for factor, frames, nbytes, runs in rss:
        cells = " | ".join(
            f"{r['peak_rss_mb']:.0f} ({r['peak_rss_mb'] / b:.3f}x; {r['cpu_s']:.2f} s)"
            for r, b in zip(runs, base, strict=True)
        )
        print(
            f"| {factor}x | {frames} | {-(-frames // args.rows_per_shard)} | {nbytes / 1e6:.0f} | "
            f"{runs[0]['start_rss_mb']:.0f} | {cells} |"
        )
    load_after = os.getloadavg()
    print(
        f"\nload average {load_before[0]:.2f} -> {load_after[0]:.2f} (1 min); this process: "
        f"{time.process_time() - cpu_before:.1f} s CPU in {time.perf_counter() - wall_before:.1f} s wall; "
        f"{os.cpu_count()} cores; {_bench.peak_rss()}"
    )


if __name__ == "__main__":
    main()
