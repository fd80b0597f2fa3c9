"""Train and evaluate on real paired frames: KITTI-360 scans with the `image_00` image of the same moment.

    python tools/real_pairs.py ROOT OUT [--sequence 0000] [--test-frames 50] [--epochs 20]

ROOT is a KITTI-360 root with `calibration/`, `data_3d_raw/<seq>/velodyne_points/` and
`data_2d_raw/<seq>/image_00/data_rect/`. The tool

1. pairs the scans of the sequence with their `image_00` frames and holds out the last
   `--test-frames` of them (with a single paired frame it trains and tests on that frame: a smoke
   check of the path, not a measurement; it says so);
2. links the two parts into OUT/trees/{train,test} (hard links, or copies across file systems) and
   converts each with `mf360 convert --cameras image_00` (OUT/shards-{train,test});
3. trains a fusion model and a LiDAR-only model (`--fusion none`) with the same settings and seed
   (OUT/run-fusion, OUT/run-lidar);
4. evaluates both on the held-out frames on the same masks, once over the whole panorama and once
   restricted to the panorama columns the camera sees (`mf360 evaluate --camera-columns-only`),
   and writes OUT/report.md.

Every step is an `mf360` command (run in this process), printed before it runs, so the report can
be reproduced by hand.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from mf360.datasets.base import FrameRef
from mf360.datasets.kitti360.layout import IMAGE_FOLDERS, open_root, sequence_name

CAMERA = "image_00"


def link(src: Path, dst: Path) -> None:
    """Hard-link `src` to `dst` (a copy when the file systems differ)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        dst.unlink()
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def link_tree(root: Path, out: Path, frames: list[FrameRef]) -> None:
    """A KITTI-360 root at `out` holding `frames` (scan, image_00, timestamps) and the calibration."""
    if out.exists():
        shutil.rmtree(out)
    for path in sorted((root / "calibration").iterdir()):
        if path.is_file():
            link(path, out / "calibration" / path.name)
    for ref in frames:
        rel_scan = ref.scan_path.relative_to(root)
        link(ref.scan_path, out / rel_scan)
        link(ref.images[CAMERA], out / ref.images[CAMERA].relative_to(root))
        stamps = ref.scan_path.parent.parent / "timestamps.txt"
        if not (out / stamps.relative_to(root)).exists():
            link(stamps, out / stamps.relative_to(root))


def run(args: list[str]) -> None:
    """Run `mf360 ARGS` in this process (torch is imported once), echoing it; exit on failure."""
    import click

    from mf360.cli import main

    print("$ mf360 " + " ".join(args), flush=True)
    try:
        main(args, standalone_mode=False)
    except click.ClickException as err:
        sys.exit(f"real_pairs: `mf360 {args[0]}`: {err.format_message()}")
    except SystemExit as err:
        if err.code:
            sys.exit(f"real_pairs: `mf360 {args[0]}` failed with exit code {err.code}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path, help="KITTI-360 root with image_00 frames")
    parser.add_argument("out", type=Path, help="output folder (trees, shards, runs, report.md)")
    parser.add_argument("--sequence", default=None, help="sequence (default: the first one)")
    parser.add_argument("--test-frames", type=int, default=50, help="last frames held out")
    parser.add_argument("--camera-mode", choices=["panorama", "crop"], default="panorama")
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=1024)
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--max-steps", type=int, default=None, help="cap on training steps")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mask-seeds", default="0,1,2")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = parser.parse_args(argv)

    try:
        dataset = open_root(args.root)
    except ValueError as err:
        sys.exit(f"real_pairs: {err}")
    sequences = dataset.sequences()
    seq = args.sequence
    if seq is not None and seq.isdigit():
        seq = sequence_name(int(seq))
    seq = seq or sequences[0]
    if seq not in sequences:
        sys.exit(f"real_pairs: {args.root}: no sequence {seq} (have {', '.join(sequences)})")
    frames = list(dataset.pair_frames(seq, {CAMERA: IMAGE_FOLDERS[CAMERA]}).frames)
    if not frames:
        sys.exit(f"real_pairs: {args.root}: no frame of {seq} has both a scan and {CAMERA}")
    if args.test_frames < 1:
        sys.exit("real_pairs: --test-frames must be >= 1")
    smoke = len(frames) <= args.test_frames
    if smoke:
        train, test = frames, frames
        note = (
            f"SMOKE CHECK: {len(frames)} paired frame(s), not more than --test-frames "
            f"{args.test_frames}: training and testing on the same frame(s); the numbers prove the "
            "path, they measure nothing"
        )
    else:
        train, test = frames[: -args.test_frames], frames[-args.test_frames :]
        note = (
            f"{len(train)} training frames ({train[0].frame}..{train[-1].frame}), {len(test)} "
            f"held-out frames ({test[0].frame}..{test[-1].frame}) of {seq}"
        )
    print(f"real_pairs: {note}", flush=True)
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    common = [
        f"--cameras={CAMERA}",
        f"--camera-mode={args.camera_mode}",
        f"--height={args.height}",
        f"--width={args.width}",
        "--split=sequences",
        f"--workers={args.workers}",
        "--overwrite",
    ]
    for part, refs, flag in (("train", train, "--train"), ("test", test, "--test")):
        link_tree(args.root, out / "trees" / part, refs)
        run(
            [
                "convert",
                str(out / "trees" / part),
                "--out",
                str(out / f"shards-{part}"),
                *common,
                flag,
                seq,
            ]
        )

    runs = {"fusion": "token", "lidar": "none"}
    for name, fusion in runs.items():
        train_args = [
            "train",
            str(out / "shards-train"),
            f"--out={out / f'run-{name}'}",
            f"--preset={args.preset}",
            f"--fusion={fusion}",
            f"--epochs={args.epochs}",
            f"--batch-size={args.batch_size}",
            f"--lr={args.lr}",
            f"--seed={args.seed}",
            f"--device={args.device}",
            "--val-split=",
            "--num-workers=0",
            "--no-tensorboard",
            "--overwrite",
        ]
        if args.max_steps is not None:
            train_args.append(f"--max-steps={args.max_steps}")
        if args.threads:
            train_args.append(f"--threads={args.threads}")
        run(train_args)

    results = {}
    for scope, extra in (("panorama", []), ("camera_columns", ["--camera-columns-only"])):
        eval_dir = out / f"eval-{scope}"
        run(
            [
                "evaluate",
                str(out / "run-fusion"),
                str(out / "shards-test"),
                "--split=test",
                f"--lidar-only={out / 'run-lidar'}",
                f"--mask-seeds={args.mask_seeds}",
                f"--batch-size={args.batch_size}",
                f"--device={args.device}",
                "--no-chamfer",
                f"--out={eval_dir}",
                *extra,
            ]
        )
        results[scope] = json.loads((eval_dir / "eval.json").read_text())
    manifest = json.loads((out / "shards-test" / "manifest.json").read_text())
    write_report(out / "report.md", note, manifest["cameras"], results)
    print(f"real_pairs: wrote {out / 'report.md'}")
    return 0


def write_report(path: Path, note: str, cameras: dict, results: dict) -> None:
    """A short Markdown table per scope: the fusion model (camera) beside the LiDAR-only model."""
    metrics = (
        "ms_ssim_masked",
        "range_mae_masked_m",
        "intensity_mae_masked",
        "height_mae_masked_m",
    )
    lines = [
        "# Real paired frames: fusion vs LiDAR-only",
        "",
        note,
        "",
        f"camera {', '.join(cameras['names'])}, mode {cameras['mode']}; panorama columns seen "
        f"{cameras['panorama_columns_seen']} "
        f"({100 * cameras['panorama_column_fraction_seen']:.1f} % of the columns)",
    ]
    for scope, report in results.items():
        test = report["results"]["test"]
        std = report.get("std", {}).get("test", {})
        lines += ["", f"## scored on: {scope}", "", "| input | " + " | ".join(metrics) + " |"]
        lines.append("|---" * (len(metrics) + 1) + "|")
        for name in ("camera", "camera_zeros", "lidar_only", "copy_baseline", "interp_baseline"):
            if name not in test:
                continue
            cells = []
            for m in metrics:
                value = test[name].get(m)
                spread = std.get(name, {}).get(m)
                cells.append(
                    "n/a"
                    if value is None
                    else f"{value:.4f}" + (f" ± {spread:.4f}" if spread is not None else "")
                )
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


if __name__ == "__main__":
    raise SystemExit(main())
