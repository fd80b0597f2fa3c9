"""Issue 21's fourth round: the fused comparison over three *pre-training* seeds, lr on the mean.

    python tools/pretraining_seeds.py OUT [--seeds 0,1,2] [--at-once 2]

A comparison's spread is over fine-tuning seeds; whether a pre-training helps also depends on the
pre-training seed (docs/finetune.md, third round: +8.8 points with one, +0.4 with another). This
runs the third round's "more unlabelled data" setting once per pre-training seed, with the lr
chosen on the mean val score over the fine-tuning seeds (`--lr-selection mean`, decided before
any of these runs was scored):

1. issue 20's street-split world (`mf360.demo.FULL`: train streets 0, 2-5, val 6, 7, test 8, 9,
   10, 18) for the fine-tuning, and a second world (`synth --seed 1`, 9 streets x 60 frames)
   for the pre-training;
2. per pre-training seed, MaskedFusion360 and its LiDAR-only twin, 32 epochs on the second world;
3. the two scratch inits (random fusion and LiDAR-only architectures) compared once, in
   OUT/cmp-scratch-{linear,finetune}: they do not depend on the pre-training seed;
4. per pre-training seed S, OUT/cmp-sS-linear (1 %, 10 %, 100 % of the labels) and
   OUT/cmp-sS-finetune (1 %, 10 %), all four inits; the scratch runs are hard-linked in from step
   3 and reused by `finetune-compare` (same settings, same checkpoint hash);
5. per seed, the two protocols' reports merged into OUT/cmp-sS.json, and `tools/compare_seeds.py`
   over them: OUT/summary.md (pixel and point mIoU, gains over scratch) and
   OUT/label_efficiency.png (error bars over the pre-training seeds).

Every step is an `mf360` command, printed before it runs and logged to OUT/logs/; steps run
`--at-once` at a time (one torch thread each). A step whose output is complete is kept
(`finetune-compare` reuses its run files; a finished training is skipped), so the script can be
rerun after an interruption.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from mf360.demo import FULL
from mf360.finetune.compare import init_slug
from mf360.train.experiment import ExperimentError, run_parallel

# Fine-tuning first: its runs are the long ones, so they start first.
PROTOCOLS = {"finetune": "0.01,0.1", "linear": "0.01,0.1,1.0"}
# The third round's pre-training (docs/finetune.md, "More unlabelled data").
PRETRAIN = [
    "--preset", "tiny", "--epochs", "32", "--batch-size", "8", "--lr", "2e-3",
    "--warmup-steps", "20", "--fusion-locality", "1.0", "--val-split", "",
    "--decoder-base", "interp", "--loss", "l1", "--pixel-head-depth", "3",
    "--pixel-head-width", "16", "--mask-ratio", "0.75", "--device", "cpu", "--threads", "1",
    "--quiet",
]  # fmt: skip
# The third round's kept budget (budget E), chosen on val with seed 0 before this round.
BUDGET = [
    "--backbone", "fused", "--seeds", "0,1,2", "--lr-selection", "mean",
    "--linear-steps", "200", "--linear-lrs", "1e-2,3e-2,1e-1",
    "--finetune-steps", "300", "--finetune-lrs", "3e-3,1e-2,3e-2", "--finetune-head-steps", "100",
    "--threads", "1", "--quiet",
]  # fmt: skip
SCRATCH = ("scratch", "scratch-LiDAR-arch")


def _seeds(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a list of integers: {text!r}") from None


def _scratch_inits(pre: Path) -> list[str]:
    # Always the first seed's runs: a scratch init takes only the architecture, and the same
    # source file keeps the runs' settings (its SHA-256) equal across the seeds' reports.
    return [
        "--init", f"scratch=scratch:{pre / 'fusion'}",
        "--init", f"scratch-LiDAR-arch=scratch:{pre / 'lidar-only'}",
    ]  # fmt: skip


def _complete_world(world: Path) -> bool:
    try:
        return bool(json.loads((world / "synthetic.json").read_text()).get("complete"))
    except (OSError, ValueError):
        return False


def _trained(run: Path, epochs: int) -> bool:
    """A finished training: metrics.csv holds a row per epoch (header + `epochs` rows)."""
    try:
        return len((run / "metrics.csv").read_text().splitlines()) > epochs
    except OSError:
        return False


def _resume(run: Path) -> list[str]:
    # An interrupted training goes on from its checkpoint (mf360 train refuses a used RUN_DIR).
    return ["--resume"] if (run / "checkpoint.pt").exists() else []


def _link_scratch_runs(source: Path, target: Path) -> int:
    """Hard-link the scratch inits' run files of `source` into `target`; returns how many."""
    count = 0
    for init_dir in sorted((source / "runs").glob("*/*/*")):
        if init_dir.name not in {init_slug(name) for name in SCRATCH}:  # the folder names of runs/
            continue
        for file in init_dir.rglob("*"):
            if not file.is_file():
                continue
            dest = target / file.relative_to(source)
            if dest.exists():
                continue
            dest.parent.mkdir(parents=True, exist_ok=True)
            os.link(file, dest)
            count += 1
    return count


def _merge(reports: list[Path], dest: Path) -> Path:
    """Write the reports' protocols into one finetune_compare.json-shaped file `dest`."""
    merged: dict = {}
    for path in reports:
        report = json.loads((path / "finetune_compare.json").read_text())
        if not merged:
            merged = {**report, "meta": {**report["meta"], "merged_from": []}}
        else:
            merged["results"].update(report["results"])
            merged["lr_selection"].update(report["lr_selection"])
        merged["meta"]["merged_from"].append(str(path))
    dest.write_text(json.dumps(merged, indent=1), encoding="utf-8")
    return dest


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--seeds", type=_seeds, default=(0, 1, 2), help="pre-training seeds")
    parser.add_argument("--at-once", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args(argv)
    out: Path = args.out
    logs = out / "logs"
    world, shards = out / "world", out / "shards"
    world1, shards1 = out / "world1", out / "shards1"
    pre = {s: out / f"pre-s{s}" for s in args.seeds}
    first = pre[args.seeds[0]]
    start = time.perf_counter()

    # Phase 1: data, pre-trainings, the scratch comparisons (as soon as the first seed's runs
    # exist: they need its architecture only).
    jobs: list[tuple[str, list[str], Path]] = []
    after: list[list[int]] = []
    epochs = int(PRETRAIN[PRETRAIN.index("--epochs") + 1])

    def add(title: str, cmd: list[str], needs: list[int | None], done: bool = False) -> int | None:
        """Queue an mf360 command after `needs`; a step already `done` is not queued (None)."""
        if done:
            print(f"kept: {title}", flush=True)
            return None
        jobs.append((title, cmd, logs / f"{title.replace(' ', '-')}.log"))
        after.append([n for n in needs if n is not None])
        return len(jobs) - 1

    synth = add("synth fine-tuning world", FULL.synth_args(world, 1), [], _complete_world(world))
    conv = add(
        "convert fine-tuning world", FULL.convert_args(world, shards, 1), [synth],
        (shards / "manifest.json").exists(),
    )  # fmt: skip
    synth1 = add(
        "synth pre-training world",
        ["synth", "--out", str(world1), "--num-sequences", "9", "--test-sequences", "0",
         "--frames", "60", "--image-size", "400", "--seed", "1"],
        [], _complete_world(world1),
    )  # fmt: skip
    conv1 = add(
        "convert pre-training world",
        ["convert", str(world1), "--out", str(shards1), "--width", "256", "--camera-mode",
         "panorama", "--split", "sequences", "--train", "0,2,3,4,5,6,7,9,10"],
        [synth1], (shards1 / "manifest.json").exists(),
    )  # fmt: skip
    trained: dict[int, list[int]] = {}
    for s in args.seeds:
        trained[s] = []
        for name, fusion in (("fusion", "token"), ("lidar-only", "none")):
            run = pre[s] / name
            cmd = ["train", str(shards1), "--out", str(run), "--fusion", fusion, "--seed", str(s)]
            cmd += [*PRETRAIN, *_resume(run)]
            trained[s].append(
                add(f"pre-train seed {s} {name}", cmd, [conv1], _trained(run, epochs))
            )
        if s == args.seeds[0]:
            for protocol, fractions in PROTOCOLS.items():
                add(
                    f"compare scratch {protocol}",
                    ["finetune-compare", str(shards), *_scratch_inits(first),
                     "--protocols", protocol, "--label-fractions", fractions, *BUDGET,
                     "--root", str(world), "--out", str(out / f"cmp-scratch-{protocol}")],
                    [conv, *trained[s]],
                )  # fmt: skip
    try:
        run_parallel(jobs, args.at_once, after)
    except ExperimentError as err:
        sys.exit(f"pretraining_seeds: {err}")

    # Phase 2: per pre-training seed and protocol, all four inits (scratch runs reused).
    jobs, after = [], []
    for s in args.seeds:
        for protocol, fractions in PROTOCOLS.items():
            cmp = out / f"cmp-s{s}-{protocol}"
            linked = _link_scratch_runs(out / f"cmp-scratch-{protocol}", cmp)
            print(f"{cmp}: {linked} scratch run files linked", flush=True)
            add(
                f"compare seed {s} {protocol}",
                ["finetune-compare", str(shards), *_scratch_inits(first),
                 "--init", f"LiDAR-only={pre[s] / 'lidar-only'}", "--init", f"MF360={pre[s] / 'fusion'}",
                 "--protocols", protocol, "--label-fractions", fractions, *BUDGET,
                 "--root", str(world), "--out", str(cmp)],
                [],
            )  # fmt: skip
    try:
        run_parallel(jobs, args.at_once, after)
    except ExperimentError as err:
        sys.exit(f"pretraining_seeds: {err}")

    # One report per pre-training seed with both protocols, for the tables and the plot.
    merged = [_merge([out / f"cmp-s{s}-{p}" for p in PROTOCOLS], out / f"cmp-s{s}.json") for s in args.seeds]  # fmt: skip
    tool = [sys.executable, str(Path(__file__).with_name("compare_seeds.py")), *map(str, merged)]
    spread = f"pre-training seeds {', '.join(map(str, args.seeds))}"
    parts = [
        f"`python tools/pretraining_seeds.py {' '.join(argv if argv is not None else sys.argv[1:])}`"
        f": {time.perf_counter() - start:.0f} s wall in this call.",
        "",
        f"Each cell: the mean ± std over {spread} of each report's mean over fine-tuning seeds "
        "0, 1, 2, then the reports' means in seed order. Plot: OUT/label_efficiency.png.",
        "",
    ]
    for level in ("pixel", "point"):
        extra = ["--plot", str(out / "label_efficiency.png"), "--spread", spread] if level == "pixel" else []  # fmt: skip
        done = subprocess.run(
            [*tool, "--baseline", "scratch", "--level", level, *extra],
            capture_output=True,
            text=True,
        )
        if done.returncode:
            sys.exit(f"pretraining_seeds: compare_seeds.py: {done.stderr.strip()}")
        parts += [f"## Test {level} mIoU", "", done.stdout]
    (out / "summary.md").write_text("\n".join(parts), encoding="utf-8")
    print("\n".join(parts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
