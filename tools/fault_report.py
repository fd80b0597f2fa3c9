"""The tables of docs/reliability.md, from the same runs tests/test_faults.py asserts on.

Seeded single-byte flips in the shards of a small dataset, read through `ShardDataset` with
verification (the default) and without (`verify=False`, what readers did before digests and page
checksums); then every bad-input case of tests/helpers/faultcases.py through the CLI, in-process.

    python tools/fault_report.py [--flips 200] [--seed 0]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--flips", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    sys.path[:0] = [str(REPO), str(REPO / "tests")]
    from helpers import faultcases

    from mf360.synthetic.world import SynthConfig, generate_world

    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="mf360-faults-") as tmp:
        work = Path(tmp)
        data = faultcases.small_dataset(work / "data")
        env = {
            "data": data,
            "checkpoint": faultcases.small_checkpoint(data, work / "run"),
            "world": work / "world",
        }
        generate_world(
            env["world"], SynthConfig(sequences=2, frames=4, image_size=350, seed=0, workers=1)
        )
        size = sum(p.stat().st_size for p in data.glob("*/shard-*.parquet"))
        print(
            f"\nSingle-byte flips ({args.flips}, seed {args.seed}; position uniform over the "
            f"{size:,} bytes of 3 shards, XOR with a random non-zero byte), every row read:\n"
        )
        print(
            "| reading | caught (error names the file) | silently changed values | no value changed |"
        )
        print("|---|---:|---:|---:|")
        for label, verify in (("`verify=False` (before)", False), ("verified (default)", True)):
            c = faultcases.flip_trial(data, work / f"flips-{verify}", args.flips, args.seed, verify)
            print(f"| {label} | {c.caught} ({c.messages_name_file}) | {c.silent} | {c.unchanged} |")
        print("\nBad inputs through the CLI (in-process):\n")
        print("| case | command | exit | traceback | partial files left | message |")
        print("|---|---|---:|---|---:|---|")
        for i, case in enumerate(faultcases.CASES):
            out = faultcases.run_case(case, work / f"case-{i}", env)
            message = out.message.replace("|", "\\|")
            message = message.replace(str(work), "...")
            if len(message) > 160:
                message = message[:157] + "..."
            print(
                f"| {case.name} | `{out.command}` | {out.exit_code} | "
                f"{'yes' if out.traceback else 'no'} | {len(out.leftovers)} | {message} |"
            )
    print(f"\n({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
