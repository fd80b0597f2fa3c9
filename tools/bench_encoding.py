"""Loader cost of the tensor encodings, and of this code against a baseline checkout.

One synthetic world (`mf360 synth`) converted twice, with `--tensor-encoding array` (the default)
and `--tensor-encoding binary`. Each measurement is a fresh `python` process that streams the
train split through `ShardDataset` (shuffling, verified reading, batch 8) for `--epochs` epochs
and prints its CPU seconds per sample; the processes run one after another, their order
rotating each round, so load changes hit every variant alike:

- `baseline binary`: the code at `--baseline` (a checkout of 89dfde2, before the encodings,
  binary only) reading the binary shards;
- `before array` (with `--before`): the code at `--before` (e.g. a checkout of 178a335, where
  Arrow decoded the lists) reading array shards it converted itself;
- `this binary` / `this array`: this checkout reading its binary / array shards.

    python tools/bench_encoding.py --baseline BASE [--before BEFORE] [--frames 32] [--epochs 4] [--rounds 5]
    python tools/bench_encoding.py --real-size   # bytes per frame of the real sample

It prints, per tensor column, the CPU of Arrow's reading and of mf360's page decoder (in this
process), the shard bytes per frame, the load average before and after, CPU ms per sample
(median, min - max over rounds) and the per-round ratios against `baseline binary`.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
sys.path.insert(0, str(REPO))

from _bench import load, machine, ratios, spread  # noqa: E402

_EPOCHS = """
import sys, time
from mf360.shards.dataset import ShardDataset
root, epochs = sys.argv[1], int(sys.argv[2])
ds = ShardDataset(root, "train", 8, drop_last=False)
n = 0
start = time.process_time()
for epoch in range(epochs):
    for batch in ds:
        n += len(batch["frame"])
print((time.process_time() - start) / n)
"""


def _run(code_root: Path, shards: Path, epochs: int) -> float:
    env = {**os.environ, "PYTHONPATH": str(code_root)}
    out = subprocess.run(
        [sys.executable, "-c", _EPOCHS, str(shards), str(epochs)],
        env=env,
        check=True,
        capture_output=True,
        text=True,
        cwd=code_root,
    )
    return float(out.stdout.strip().splitlines()[-1])


_MF360 = [sys.executable, "-m", "mf360"]


def _convert(code_root: Path, world: Path, out: Path, encoding: str) -> Path:
    """`world` converted by the code at `code_root` with `--tensor-encoding encoding`."""
    subprocess.run(
        [
            *_MF360,
            "convert",
            world,
            "--out",
            out,
            "--workers",
            "1",
            "-q",
            "--tensor-encoding",
            encoding,
            "--rows-per-shard",
            "16",
        ],
        env={**os.environ, "PYTHONPATH": str(code_root)},
        cwd=code_root,
        check=True,
        capture_output=True,
    )
    return out


def real_frame_bytes(tmp: Path) -> None:
    """Compressed bytes per frame of each tensor column: the real scan and fish-eye (one frame,
    its own row group, so nothing is shared between frames), converted in both encodings."""
    import pyarrow.parquet as pq

    real = REPO.parent / "shared" / "kitti360-real"
    root, seq = tmp / "real", "2013_05_28_drive_0000_sync"
    shutil.copytree(real / "calibration", root / "calibration")
    velo = root / "data_3d_raw" / seq / "velodyne_points"
    (velo / "data").mkdir(parents=True)
    shutil.copy(real / "samples" / "velodyne_0000003000.bin", velo / "data" / "0000000000.bin")
    (velo / "timestamps.txt").write_text("2013-05-28 10:00:00.000000000\n")
    for cam in ("image_02", "image_03"):  # the one real fish-eye as both
        (root / "data_2d_raw" / seq / cam / "data_rgb").mkdir(parents=True)
        shutil.copy(
            real / "samples" / "fisheye_image_02.png",
            root / "data_2d_raw" / seq / cam / "data_rgb" / "0000000000.png",
        )
    sizes = {}
    for encoding in ("array", "binary"):
        out = _convert(REPO, root, tmp / f"real-{encoding}", encoding)
        (path,) = sorted(out.glob("*/shard-*.parquet"))
        meta = pq.read_metadata(path)
        group = meta.row_group(0)
        by_column: dict[str, int] = {}
        for c in range(group.num_columns):
            column = group.column(c)
            name = column.path_in_schema.split(".")[0]
            by_column[name] = by_column.get(name, 0) + column.total_compressed_size
        sizes[encoding] = (by_column, path.stat().st_size)
    names = [n for n in sizes["array"][0] if sizes["array"][0][n] > 1000]  # the tensors
    print("real sample, kB per frame (compressed column chunks):")
    print("| column | array | binary |\n|---|---:|---:|")
    for name in [*names, "other columns"]:
        got = [
            sum(v for n, v in by_column.items() if n not in names)
            if name == "other columns"
            else by_column[name]
            for by_column, _ in sizes.values()
        ]
        print(f"| {name} | {got[0] / 1e3:.1f} | {got[1] / 1e3:.1f} |")
    for encoding, (by_column, file_bytes) in sizes.items():
        print(
            f"{encoding}: {sum(by_column.values()) / 1e3:.1f} kB of columns, "
            f"{file_bytes / 1e3:.1f} kB file (with the footer)"
        )


def column_costs(shards: dict[str, Path], repeats: int = 5, rounds: int = 7) -> None:
    """CPU ms to decode each tensor column of the first row group (16 frames): Arrow's
    `read_row_group` and mf360's page decoder, per set of shards, median over `rounds`."""
    import pyarrow.parquet as pq

    from mf360.shards.pages import decode_tensor_chunk
    from mf360.shards.record import read_specs

    files = {k: sorted(v.glob("train/shard-*.parquet"))[0] for k, v in shards.items()}
    specs = read_specs(pq.read_schema(files["binary"]))
    times: dict[tuple[str, str], list[float]] = {}
    for _ in range(rounds):
        for kind, path in files.items():
            parquet, data = pq.ParquetFile(path), memoryview(path.read_bytes())
            group = parquet.metadata.row_group(0)
            leaves = {
                parquet.schema.column(i).path.split(".")[0]: i for i in range(group.num_columns)
            }
            for name, spec in specs.items():
                leaf = parquet.schema.column(leaves[name])
                levels = leaf.max_repetition_level, leaf.max_definition_level
                start = time.process_time()
                for _ in range(repeats):
                    parquet.read_row_group(0, columns=[name], use_threads=False)
                times.setdefault((f"Arrow, {kind}", name), []).append(
                    (time.process_time() - start) / repeats
                )
                start = time.process_time()
                for _ in range(repeats):
                    value = decode_tensor_chunk(
                        data, group.column(leaves[name]), *levels, spec, group.num_rows
                    )
                    assert value is not None, f"{kind} {name}: not decoded from the pages"
                times.setdefault((f"pages, {kind}", name), []).append(
                    (time.process_time() - start) / repeats
                )
    readers = list(dict.fromkeys(k for k, _ in times))
    print(f"CPU ms per column of one {group.num_rows}-frame row group, median of {rounds}:")
    print(f"| column | {' | '.join(readers)} |\n|---|{'---:|' * len(readers)}")
    for name in [*specs, "all"]:
        cells = [
            sum(statistics.median(times[(r, n)]) for n in specs)
            if name == "all"
            else statistics.median(times[(r, name)])
            for r in readers
        ]
        print(f"| {name} | {' | '.join(f'{c * 1e3:.2f}' for c in cells)} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, help="checkout to compare with (required)")
    parser.add_argument(
        "--before",
        type=Path,
        help="checkout whose own array shards (converted by it) it reads too, e.g. 178a335",
    )
    parser.add_argument(
        "--real-size", action="store_true", help="only print the real sample's bytes per frame"
    )
    parser.add_argument("--frames", type=int, default=32, help="frames per sequence")
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    if args.real_size:
        with tempfile.TemporaryDirectory() as tmp:
            real_frame_bytes(Path(tmp))
        return
    if args.baseline is None:
        parser.error("--baseline is required")
    with tempfile.TemporaryDirectory() as tmp:
        world = Path(tmp) / "world"
        subprocess.run(
            [
                *_MF360,
                "synth",
                "--out",
                world,
                "--num-sequences",
                "1",
                "--frames",
                str(args.frames),
                "--image-size",
                "350",
                "-q",
            ],
            env={**os.environ, "PYTHONPATH": str(REPO)},
            check=True,
            capture_output=True,
        )
        shards = {e: _convert(REPO, world, Path(tmp) / e, e) for e in ("binary", "array")}
        variants = {"baseline binary": (args.baseline, shards["binary"])}
        if args.before is not None:
            before = _convert(args.before, world, Path(tmp) / "before-array", "array")
            variants["before array"] = (args.before, before)
            shards["before array"] = before
        variants |= {"this binary": (REPO, shards["binary"]), "this array": (REPO, shards["array"])}
        column_costs(shards)
        for encoding, out in shards.items():
            manifest = json.loads((out / "manifest.json").read_text())
            splits = manifest["splits"].values()
            size = sum(e["bytes"] for s in splits for e in s["shards"])
            frames = sum(s["frames"] for s in splits)
            print(f"{encoding} shards: {size / frames / 1e6:.3f} MB per frame ({frames} frames)")
        names = list(variants)
        times: dict[str, list[float]] = {n: [] for n in names}
        print(f"{machine()}; load at start: {load()}")
        for r in range(args.rounds):
            for name in names[r % len(names) :] + names[: r % len(names)]:
                times[name].append(_run(*variants[name], args.epochs))
        print(f"load at end: {load()}")
        base = times["baseline binary"]
        print(f"CPU ms per sample, {args.rounds} rounds of {args.epochs} epochs")
        print("| reading | CPU ms / sample | vs baseline binary (per round) |")
        print("|---|---:|---:|")
        for name in names:
            print(
                f"| {name} | {spread(times[name], 1e3)} | {spread(ratios(times[name], base), 1, '.3f')} |"
            )
        print(
            f"median ratios: {[round(statistics.median(ratios(times[n], base)), 3) for n in names]}"
        )
        own = ratios(times["this array"], times["this binary"])
        print(f"this array / this binary per round: {spread(own, 1, '.3f')}")


if __name__ == "__main__":
    main()
