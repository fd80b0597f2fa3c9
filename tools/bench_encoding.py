"""Loader cost of the tensor encodings, and of this code against a baseline checkout.

One synthetic world (`mf360 synth`) converted twice, with `--tensor-encoding binary` (default)
and `--tensor-encoding array`. Each measurement is a fresh `python` process that streams the
train split through `ShardDataset` (shuffling, verified reading, batch 8) for `--epochs` epochs
and prints its CPU seconds per sample; the processes run one after another, their order
rotating each round, so load changes hit every variant alike:

- `baseline binary`: the code at `--baseline` (e.g. /work/main) reading the binary shards;
- `this binary`: this checkout reading the same shards;
- `this array`: this checkout reading the array shards.

    python tools/bench_encoding.py --baseline /work/main [--frames 32] [--epochs 4] [--rounds 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, required=True, help="checkout to compare with")
    parser.add_argument("--frames", type=int, default=32, help="frames per sequence")
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    with tempfile.TemporaryDirectory() as tmp:
        world, shards = Path(tmp) / "world", {e: Path(tmp) / e for e in ("binary", "array")}
        mf360 = [sys.executable, "-m", "mf360"]
        subprocess.run(
            [
                *mf360,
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
            env=env,
            check=True,
            capture_output=True,
        )
        for encoding, out in shards.items():
            subprocess.run(
                [
                    *mf360,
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
                env=env,
                check=True,
                capture_output=True,
            )
        variants = {
            "baseline binary": (args.baseline, shards["binary"]),
            "this binary": (REPO, shards["binary"]),
            "this array": (REPO, shards["array"]),
        }
        names = list(variants)
        times: dict[str, list[float]] = {n: [] for n in names}
        print(f"{machine()}; load at start: {load()}")
        for r in range(args.rounds):
            for name in names[r % len(names) :] + names[: r % len(names)]:
                times[name].append(_run(*variants[name], args.epochs))
        print(f"load at end: {load()}")
        base = times["baseline binary"]
        print("| reading | CPU ms / sample | vs baseline binary (per round) |")
        print("|---|---:|---:|")
        for name in names:
            print(
                f"| {name} | {spread(times[name], 1e3)} | {spread(ratios(times[name], base), 1, '.3f')} |"
            )
        print(
            f"median ratios: {[round(statistics.median(ratios(times[n], base)), 3) for n in names]}"
        )


if __name__ == "__main__":
    main()
