"""Reading shards from object storage: a streamed epoch against the same epoch from local files.

The shards of `tools/bench_loader.py` (the real scan rotated per frame, the real fish-eye band,
64 x 1024, zstd, row groups of 16) are uploaded to a local S3 server (moto, in its own process on
127.0.0.1, so that its CPU is not this process's). Then, interleaved round by round, one shuffled
epoch of `ShardDataset` from the local folder, and one with ``remote="stream"`` from the server
(each row group one byte-range request, checked against its digest): wall and CPU time of this
process per epoch. The loopback has no network latency or bandwidth limit: this measures what
streaming costs the reader's CPU and what a local server adds in wall time, not a real link.
Staging is timed once at the end (copying every shard into an empty cache, 8 at a time).

    python tools/bench_remote.py [--frames 128] [--rounds 5]
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _bench
import numpy as np
from bench_loader import make_shards, rotated, source_scan_and_image


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _epoch(ds, epoch: int) -> int:
    ds.set_epoch(epoch)
    return sum(len(batch["sample_id"]) for batch in ds)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=128)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=8)
    args = parser.parse_args()
    import boto3

    from mf360.shards import fs as shard_fs
    from mf360.shards.dataset import ShardDataset

    print(f"machine: {_bench.machine()}; {_bench.load()} at start")
    port = _free_port()
    endpoint = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    env = {
        "AWS_ENDPOINT_URL": endpoint,
        "AWS_ACCESS_KEY_ID": "bench",
        "AWS_SECRET_ACCESS_KEY": "bench",
        "AWS_DEFAULT_REGION": "us-east-1",
    }
    os.environ.update(env)
    try:
        for _ in range(100):  # the server's start-up
            try:
                boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket="mf360-bench")
                break
            except Exception:
                time.sleep(0.1)
        with tempfile.TemporaryDirectory(prefix="mf360-bench-remote-") as tmp:
            work = Path(tmp)
            os.environ["MF360_CACHE_DIR"] = str(work / "cache")
            rng = np.random.default_rng(0)
            scan, image = source_scan_and_image(rng)
            local = work / "shards"
            make_shards(local, [rotated(scan, rng) for _ in range(args.frames)], image, rng, 32)
            url = "s3://mf360-bench/shards"
            shard_fs.upload(local, url)
            size_mb = sum(p.stat().st_size for p in local.rglob("*.parquet")) / 1e6
            options = {"seed": 0, "shuffle_buffer": 64}
            datasets = {
                "local files": ShardDataset(local, "train", args.batch_size, **options),
                "streamed from S3 (loopback)": ShardDataset(
                    url, "train", args.batch_size, remote="stream", **options
                ),
            }
            counter = iter(range(10**6))
            fns = {name: (lambda ds=ds: _epoch(ds, next(counter))) for name, ds in datasets.items()}
            for fn in fns.values():
                fn()  # warm: page cache, connections
            runs = _bench.interleave(fns, args.rounds)
            wall, cpu = time.perf_counter(), time.process_time()
            staged = ShardDataset(url, "train", args.batch_size, remote="stage", **options)
            stage_wall, stage_cpu = time.perf_counter() - wall, time.process_time() - cpu
            assert staged.num_samples == args.frames
    finally:
        server.terminate()
        server.wait()
    base = runs["local files"]
    print(
        f"\n{args.frames} frames, {size_mb:.1f} MB of shards (4 shards, row groups of 16), batch "
        f"{args.batch_size}; {args.rounds} interleaved rounds, median (min - max); {_bench.load()}\n"
    )
    print("| epoch | wall s | CPU s (this process) | CPU vs local | wall vs local |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for name, r in runs.items():
        print(
            f"| {name} | {_bench.spread(r.wall)} | {_bench.spread(r.cpu)} "
            f"| {_bench.spread(_bench.ratios(r.cpu, base.cpu))}x "
            f"| {_bench.spread(_bench.ratios(r.wall, base.wall))}x |"
        )
    print(
        f"\nstaging into an empty cache (8 shards at a time): {stage_wall:.2f} s wall, "
        f"{stage_cpu:.2f} s CPU, {size_mb / stage_wall:.0f} MB/s"
    )
    print(f"\n{_bench.footer()}")


if __name__ == "__main__":
    main()
