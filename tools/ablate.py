"""The ablation of issue 20: every lever tried, each as a variant of the street-split protocol.

    python tools/ablate.py OUT [--variants paper,interp_l1,...] [--seeds 0,1,2] [--epochs 30]

Synthesises the world and converts it by street once (`mf360.train.experiment`), then for each
variant and training seed trains a fusion model and a LiDAR-only model with the same settings,
evaluates them on val and test (mask seeds 0, 1, 2), and writes OUT/<variant>/eval.json (means
and stds over training seeds) and OUT/ablation.md (the table in docs/benchmarks.md, with the
command and its time). A variant whose eval.json exists is not trained again (delete it to rerun);
the world and the shards are kept when complete. Every step is an `mf360` command, printed before
it runs, so each figure can be reproduced by hand.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

from mf360.demo import FULL, MODEL
from mf360.train.experiment import (
    ExperimentError,
    Variant,
    ablation_table,
    goal_check,
    prepare_data,
    run_variant,
)

# Every lever of issue 20 that was tried. Both models of a variant get the same options; the
# fusion model also gets the plan's --fusion-locality (a no-op for --fusion none).
# The guided pixel head on the interpolation-correcting L1 decoder.
PIXEL = ("--decoder-base", "interp", "--loss", "l1", "--pixel-head-depth", "3", "--pixel-head-width", "16")  # fmt: skip
VARIANTS = {
    v.name: v
    for v in (
        Variant("paper", (), "the published objective: MSE on patches (normalised units)"),
        Variant("l1", ("--loss", "l1"), "L1 instead of MSE"),
        Variant("interp", ("--decoder-base", "interp"), "MSE, decoder corrects interpolation"),
        Variant(
            "interp_l1",
            ("--decoder-base", "interp", "--loss", "l1"),
            "L1, decoder corrects interpolation",
        ),
        Variant(
            "interp_huber",
            ("--decoder-base", "interp", "--loss", "huber"),
            "Huber (delta 0.1 std), decoder corrects interpolation",
        ),
        Variant(
            "interp_l1_pixel",
            PIXEL,
            "interp_l1 + guided pixel head (3 convs, 16 ch; fusion: camera guidance)",
        ),
        Variant(
            "interp_l1_pixel_k7",
            (*PIXEL, "--pixel-head-kernel", "7"),
            "interp_l1_pixel with a 3 x 7 first convolution (tolerates a camera a few px off)",
        ),
        # The demo's model (its options in one place: mf360.demo.MODEL).
        Variant(
            "interp_l1_pixel_m75",
            MODEL.train_args,
            "interp_l1_pixel with 75 % of the patches masked (MAE's ratio; scored on its masks)",
        ),
        Variant(
            "interp_l1_lr1e-3",
            ("--decoder-base", "interp", "--loss", "l1", "--lr", "1e-3"),
            "interp_l1 at lr 1e-3",
        ),
        Variant(
            "interp_l1_small",
            ("--decoder-base", "interp", "--loss", "l1", "--preset", "small"),
            "interp_l1 with the small preset (256 wide, 4 blocks)",
        ),
    )
}
DEFAULT_VARIANTS = ("paper", "interp_l1", "interp_l1_pixel", "interp_l1_pixel_m75")


def run_command(stage: str, args: list[str]) -> float:
    """Run `mf360 ARGS` in this process, echoing it; exit with one line on failure."""
    import click

    from mf360.cli import main

    print(f"\n== {stage}\n$ mf360 {' '.join(args)}", flush=True)
    start = time.perf_counter()
    try:
        main(args, standalone_mode=False)
    except click.ClickException as err:
        sys.exit(f"ablate: `mf360 {args[0]}`: {err.format_message()}")
    except SystemExit as err:
        if err.code:
            sys.exit(f"ablate: `mf360 {args[0]}` failed with exit code {err.code}")
    return time.perf_counter() - start


def seeds(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"not a comma-separated list of integers: {text!r}"
        ) from None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path, help="folder for the world, shards, runs and the table")
    parser.add_argument(
        "--variants",
        default=",".join(DEFAULT_VARIANTS),
        help=f"comma-separated, of: {', '.join(VARIANTS)}",
    )
    parser.add_argument("--seeds", type=seeds, default=(0, 1, 2), help="training seeds")
    parser.add_argument("--epochs", type=int, default=FULL.epochs)
    parser.add_argument("--frames", type=int, default=FULL.frames)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument(
        "--jobs", type=int, default=1, help="trainings at once, each its own process (same bytes)"
    )
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument(
        "--pictures",
        metavar="VARIANT",
        default=None,
        help="also draw the demo's pictures of this variant's first training seed (OUT/VARIANT/png)",
    )
    args = parser.parse_args(argv)
    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        parser.error(f"unknown variant(s) {', '.join(unknown)}; known: {', '.join(VARIANTS)}")
    if not args.seeds:
        parser.error("--seeds needs at least one seed")
    # The demo's plan (mf360/demo.py `FULL`) with the variant's options.
    plan = dataclasses.replace(
        FULL,
        frames=args.frames,
        epochs=args.epochs,
        training_seeds=args.seeds,
        threads=args.threads,
        jobs=args.jobs,
        quiet=args.quiet,
    )
    start = time.perf_counter()
    shards = prepare_data(plan, args.out, run_command, args.workers)
    reports = {}
    for name in names:
        done = args.out / name / "eval.json"
        if done.exists():
            print(f"ablate: {name}: kept {done}", flush=True)
            reports[name] = json.loads(done.read_text())
            continue
        try:
            reports[name] = run_variant(plan, VARIANTS[name], shards, args.out, run_command)
        except ExperimentError as err:
            sys.exit(f"ablate: {err}")
    elapsed = time.perf_counter() - start
    table = ablation_table(reports, {n: VARIANTS[n].note for n in names})
    goals = {n: goal_check(r) for n, r in reports.items()}
    text = [
        f"`python tools/ablate.py {' '.join(argv if argv is not None else sys.argv[1:])}`: "
        f"{elapsed:.0f} s wall in this call (variants kept from earlier calls not counted).",
        "",
        f"Streets: train {plan.train_streets}, val {plan.val_streets}, test {plan.test_streets}; "
        f"mask seeds {', '.join(map(str, plan.mask_seeds))}. Masked range MAE [m], mean ± std "
        "over each variant's training seeds (each the mean over mask seeds; ± 0.000 with one "
        "seed: no spread measured). Fusion / LiDAR-only: the ratio of the means (the per-seed "
        "difference, mean ± std).",
        "",
        table,
        "",
        "Goal of issue 20 on test (fusion <= 0.9 x LiDAR-only, gap > 2 std, both below interp):",
        "",
        *[
            f"- `{n}`: " + ", ".join(f"{k}: {'yes' if v else 'NO'}" for k, v in g.items())
            for n, g in goals.items()
        ],
    ]
    (args.out / "ablation.md").write_text("\n".join(text) + "\n", encoding="utf-8")
    if args.pictures:
        from mf360.demo import draw_pictures
        from mf360.train.experiment import seed_dirs

        if args.pictures not in reports:
            parser.error(f"--pictures {args.pictures}: not among --variants")
        fusion_dir, lidar_dir, _ = seed_dirs(
            args.out, VARIANTS[args.pictures], plan.training_seeds[0]
        )
        png = args.out / args.pictures / "png"
        report = reports[args.pictures]
        for path in draw_pictures(
            shards, png, fusion_dir, lidar_dir, report, 2, plan.val_frames_note
        ):
            print(f"ablate: wrote {path}")
    print("\n" + "\n".join(text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
