"""Train and evaluate on real paired frames: KITTI-360 scans with the `image_00` image of the same moment.

    python tools/real_pairs.py ROOT OUT [--sequence 0000] [--test-frames 50] [--steps 300]

ROOT is a KITTI-360 root with `calibration/`, `data_3d_raw/<seq>/velodyne_points/` and
`data_2d_raw/<seq>/image_00/data_rect/`. The tool

1. pairs the scans of the sequence with their `image_00` frames and holds out one contiguous
   block, the last `--test-frames` of them, after a gap of `--gap-frames` frames that neither
   split uses (neighbouring scans at 10 Hz are near-copies). With too few frames for that it
   stops, unless `--smoke` (then it trains and tests on the same frames: a check of the path,
   not a measurement; the report says so);
2. links the two parts into OUT/trees/{train,test} (hard links, or copies across file systems) and
   converts each with `mf360 convert --cameras image_00` (OUT/shards-{train,test}; `crop` camera
   mode by default, the perspective camera's own image);
3. for each training seed trains a fusion model and a LiDAR-only model (`--fusion none`) with the
   same settings (OUT/seed-S/run-fusion, OUT/seed-S/run-lidar; by default 300 steps, lr 2e-3,
   the decoder that corrects interpolation, L1; docs/benchmarks.md);
4. evaluates each pair on the held-out frames on the same masks, once over the whole panorama and
   once restricted to the panorama columns the camera sees (`mf360 evaluate
   --camera-columns-only`), combines the seeds (mean ± std over training seeds,
   `mf360.train.experiment.combine_reports`) into OUT/eval-<scope>.json and writes OUT/report.md.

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
    parser.add_argument(
        "--gap-frames", type=int, default=10, help="frames between train and test, used by neither"
    )
    parser.add_argument(
        "--smoke",
        action="store_true",
        help="with too few frames for a held-out block, train and test on the same frames",
    )
    parser.add_argument("--camera-mode", choices=["panorama", "crop"], default="crop")
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=1024)
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--steps", type=int, default=300, help="optimiser steps per model")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=2e-3)
    parser.add_argument("--warmup-steps", type=int, default=20)
    parser.add_argument(
        "--model-args",
        default="--decoder-base=interp --loss=l1",
        help="further `mf360 train` options of both models (space-separated)",
    )
    parser.add_argument("--seeds", default="0,1,2", help="training seeds")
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
    if args.test_frames < 1 or args.gap_frames < 0 or args.steps < 1:
        sys.exit("real_pairs: --test-frames and --steps must be >= 1, --gap-frames >= 0")
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        sys.exit(f"real_pairs: --seeds {args.seeds!r} is not a comma-separated list of integers")
    if not seeds:
        sys.exit("real_pairs: --seeds needs at least one seed")
    n_train = len(frames) - args.test_frames - args.gap_frames
    if n_train < 1 and not args.smoke:
        sys.exit(
            f"real_pairs: {seq} has {len(frames)} paired frame(s), too few for {args.test_frames} "
            f"held-out frames after a gap of {args.gap_frames}; lower --test-frames / "
            "--gap-frames, or pass --smoke to train and test on the same frames (a check of the "
            "path, not a measurement)"
        )
    if n_train < 1:
        train, test = frames, frames
        note = (
            f"SMOKE CHECK (--smoke): {len(frames)} paired frame(s): training and testing on the "
            "same frame(s); the numbers prove the path, they measure nothing"
        )
    else:
        train, test = frames[:n_train], frames[-args.test_frames :]
        note = (
            f"{len(train)} training frames ({train[0].frame}..{train[-1].frame}), {len(test)} "
            f"held-out frames ({test[0].frame}..{test[-1].frame}) of {seq}, {args.gap_frames} "
            "frames between them unused"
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

    from mf360.train.experiment import combine_reports

    steps_per_epoch = max(1, len(train) // args.batch_size)
    epochs = -(-args.steps // steps_per_epoch)  # the cosine anneals over --steps
    runs = {"fusion": "token", "lidar": "none"}
    per_seed: dict[str, list[dict]] = {"panorama": [], "camera_columns": []}
    for seed in seeds:
        base = out / f"seed-{seed}"
        for name, fusion in runs.items():
            train_args = [
                "train",
                str(out / "shards-train"),
                f"--out={base / f'run-{name}'}",
                f"--preset={args.preset}",
                f"--fusion={fusion}",
                f"--epochs={epochs}",
                f"--max-steps={args.steps}",
                f"--batch-size={args.batch_size}",
                f"--lr={args.lr}",
                f"--warmup-steps={args.warmup_steps}",
                f"--seed={seed}",
                f"--device={args.device}",
                "--val-split=",
                "--num-workers=0",
                "--no-tensorboard",
                "--overwrite",
                *args.model_args.split(),
            ]
            if args.threads:
                train_args.append(f"--threads={args.threads}")
            run(train_args)
        for scope, extra in (("panorama", []), ("camera_columns", ["--camera-columns-only"])):
            eval_dir = base / f"eval-{scope}"
            run(
                [
                    "evaluate",
                    str(base / "run-fusion"),
                    str(out / "shards-test"),
                    "--split=test",
                    f"--lidar-only={base / 'run-lidar'}",
                    f"--mask-seeds={args.mask_seeds}",
                    f"--batch-size={args.batch_size}",
                    f"--device={args.device}",
                    "--no-chamfer",
                    f"--out={eval_dir}",
                    *extra,
                ]
            )
            per_seed[scope].append(json.loads((eval_dir / "eval.json").read_text()))
    results = {}
    for scope, reports in per_seed.items():
        results[scope] = combine_reports(reports, seeds)
        (out / f"eval-{scope}.json").write_text(json.dumps(results[scope], indent=1) + "\n")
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
        seeds = ", ".join(map(str, report["training_seeds"]))
        lines += [
            "",
            f"## scored on: {scope}",
            "",
            f"mean ± std over training seeds {seeds} (each the mean over the mask seeds)",
            "",
            "| input | " + " | ".join(metrics) + " |",
        ]
        lines.append("|---" * (len(metrics) + 1) + "|")
        for name in ("camera", "camera_shuffled", "lidar_only", "copy_baseline", "interp_baseline"):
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
