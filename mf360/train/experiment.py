"""The protocol that can tell whether the camera helps: split by street, several training seeds.

One experiment (`run_experiment`):

1. ``mf360 synth``: a world of whole streets (one per sequence);
2. ``mf360 convert --split sequences``: train, val and test are disjoint sets of streets
   (`ExperimentPlan.train_streets` / `val_streets` / `test_streets`), so no scored frame has a
   training frame 0.1 s away;
3. per variant (`Variant`: extra ``mf360 train`` options) and training seed: a fusion model and a
   LiDAR-only model (``--fusion none``) trained with the same settings and seed;
4. ``mf360 evaluate`` of each pair on the same masks (every mask seed), and `combine_reports`:
   the mean over training seeds of the per-run means over mask seeds, with the spread over
   training seeds, into one eval.json per variant (``results[split][input][metric]``,
   ``std``, ``training_seeds``, ``per_training_seed[split][input][metric]``, ``headline``).

The headline compares the fusion model's own camera with the LiDAR-only model (both against the
interpolation baseline); ``camera`` vs ``camera_shuffled`` is reported as ``reliance`` (how much
the model leans on its camera), not as a benefit. Settings are chosen on val; test is scored
once per setting and only read in the end.
"""

from __future__ import annotations

import json
import math
import shlex
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mf360.train.eval.report import mean_std

RunCommand = Callable[[str, list[str]], float]
"""(stage title, mf360 arguments) -> seconds; runs one mf360 command."""

HEADLINE_METRIC = "range_mae_masked_m"
# The goal of issue 20: fusion at most this fraction of the LiDAR-only error, the gap beyond
# this many standard deviations over training seeds, both models below interpolation.
GOAL_RATIO = 0.9
GOAL_SIGMAS = 2.0


@dataclass(frozen=True)
class Variant:
    """One setting of both models.

    Attributes:
        name: folder and table name.
        train_args: ``mf360 train`` options for both models (on top of the plan's).
        note: what the variant changes, for the table.
    """

    name: str
    train_args: tuple[str, ...] = ()
    note: str = ""


@dataclass(frozen=True)
class ExperimentPlan:
    """Every setting of an experiment except the variants.

    Attributes:
        sequences, test_sequences, frames, image_size, world_seed: ``mf360 synth``.
        width, camera_mode: ``mf360 convert``.
        train_streets, val_streets, test_streets: KITTI-360 sequence numbers of each split.
        preset, epochs, max_steps, batch_size, lr, warmup_steps, mask_ratio, train_extra:
            ``mf360 train``, both models.
        training_seeds: one fusion and one LiDAR-only run per seed.
        mask_seeds: ``mf360 evaluate --mask-seeds``.
        eval_splits: the splits scored.
        chamfer: also the Chamfer distance (costly on CPU).
        threads: torch threads per run (None: torch's default, or 1 when ``jobs`` > 1).
        jobs: commands (trainings, evaluations) at once, each in its own process (`run_variant`).
            Every run has a fixed
            thread count, so its bytes do not depend on ``jobs``; on 2 cores, 2 jobs of 1 thread
            take about half the wall time of one job.
    """

    sequences: int = 11
    test_sequences: int = 2
    frames: int = 22
    image_size: int = 400
    world_seed: int = 0
    width: int = 256
    camera_mode: str = "panorama"
    train_streets: tuple[int, ...] = (0, 2, 3, 4, 5)
    val_streets: tuple[int, ...] = (6, 7)
    test_streets: tuple[int, ...] = (8, 9, 10, 18)
    preset: str = "tiny"
    epochs: int = 30
    max_steps: int | None = None
    batch_size: int = 8
    lr: float = 2e-3
    warmup_steps: int = 20
    mask_ratio: float = 0.5
    train_extra: tuple[str, ...] = ()
    training_seeds: tuple[int, ...] = (0, 1, 2)
    mask_seeds: tuple[int, ...] = (0, 1, 2)
    eval_splits: tuple[str, ...] = ("val", "test")
    chamfer: bool = False
    threads: int | None = None
    jobs: int = 1
    quiet: bool = False
    extra_eval: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        sets = [set(self.train_streets), set(self.val_streets), set(self.test_streets)]
        if (sets[0] & sets[1]) or (sets[0] & sets[2]) or (sets[1] & sets[2]):
            raise ValueError(
                "train, val and test streets must be disjoint, got "
                f"{self.train_streets} / {self.val_streets} / {self.test_streets}"
            )
        if not self.training_seeds:
            raise ValueError("an experiment needs at least one training seed")
        if self.jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {self.jobs}")

    @property
    def val_frames_note(self) -> str:
        """How much of val the per-epoch validation of the training curves scores."""
        extra = list(self.train_extra)
        if "--val-max-batches" in extra:
            batches = int(extra[extra.index("--val-max-batches") + 1])
            return f"at most {batches * self.batch_size} frames per epoch"
        return "every val frame"

    def _common(self) -> list[str]:
        threads = self.threads or (1 if self.jobs > 1 else None)
        out = ["--threads", str(threads)] if threads else []
        return out + (["--quiet"] if self.quiet else [])

    def synth_args(self, world: Path, workers: int) -> list[str]:
        args = ["synth", "--out", str(world), "--num-sequences", str(self.sequences), "--test-sequences", str(self.test_sequences), "--frames", str(self.frames), "--image-size", str(self.image_size), "--seed", str(self.world_seed), "--workers", str(workers)]  # fmt: skip
        if (world / "synthetic.json").exists():
            args.append("--resume")
        return args + (["--quiet"] if self.quiet else [])

    def convert_args(self, world: Path, shards: Path, workers: int) -> list[str]:
        def streets(s: tuple[int, ...]) -> str:
            return ",".join(str(v) for v in s)

        return ["convert", str(world), "--out", str(shards), "--width", str(self.width), "--camera-mode", self.camera_mode, "--workers", str(workers), "--split", "sequences", "--train", streets(self.train_streets), "--val", streets(self.val_streets), "--test", streets(self.test_streets), "--store-index", *(["--quiet"] if self.quiet else [])]  # fmt: skip

    def train_args(
        self, shards: Path, run: Path, fusion: str, seed: int, variant: Variant
    ) -> list[str]:
        steps = [] if self.max_steps is None else ["--max-steps", str(self.max_steps)]
        plan = ["--preset", self.preset, "--mask-ratio", str(self.mask_ratio), "--epochs", str(self.epochs), *steps, "--batch-size", str(self.batch_size), "--lr", str(self.lr), "--warmup-steps", str(self.warmup_steps), *self.train_extra]  # fmt: skip
        # A variant's option replaces the plan's (click would take the last one anyway; the
        # printed command then shows each option once).
        given = {a for a in variant.train_args if a.startswith("--")}
        kept, i = [], 0
        while i < len(plan):  # an option and its values up to the next option
            j = i + 1
            while j < len(plan) and not plan[j].startswith("--"):
                j += 1
            if plan[i] not in given:
                kept += plan[i:j]
            i = j
        return ["train", str(shards), "--out", str(run), "--fusion", fusion, *kept, "--seed", str(seed), "--overwrite", "--device", "cpu", "--no-tensorboard", *variant.train_args, *self._common()]  # fmt: skip

    def evaluate_args(self, run: Path, lidar_run: Path, shards: Path, out: Path) -> list[str]:
        seeds = ",".join(str(s) for s in self.mask_seeds)
        splits = [a for s in self.eval_splits for a in ("--split", s)]
        chamfer = "--chamfer" if self.chamfer else "--no-chamfer"
        return ["evaluate", str(run / "checkpoint.pt"), str(shards), "--lidar-only", str(lidar_run / "checkpoint.pt"), "--mask-seeds", seeds, "--device", "cpu", chamfer, "--out", str(out), *splits, *self.extra_eval, *self._common()]  # fmt: skip


def seed_dirs(out: Path, variant: Variant, seed: int) -> tuple[Path, Path, Path]:
    """(fusion RUN_DIR, LiDAR-only RUN_DIR, evaluation folder) of one variant and seed."""
    base = out / variant.name / f"seed-{seed}"
    return base / "fusion", base / "lidar-only", base / "eval"


def prepare_data(plan: ExperimentPlan, out: Path, run: RunCommand, workers: int) -> Path:
    """Synthesise the world (unless a complete one is there) and convert it by street (intact
    shards of the same plan are kept); returns the shards folder."""
    world, shards = out / "world", out / "shards"
    if _complete_world(world):
        # Kept as it is (also one written by another generator version, on purpose).
        print(f"experiment: keeping the complete synthetic world in {world}", flush=True)
    else:
        run("synthetic world (one street per sequence)", plan.synth_args(world, workers))
    run("convert, split by street", plan.convert_args(world, shards, workers))
    return shards


def _complete_world(world: Path) -> bool:
    try:
        return bool(json.loads((world / "synthetic.json").read_text()).get("complete"))
    except (OSError, ValueError):
        return False


def run_variant(
    plan: ExperimentPlan,
    variant: Variant,
    shards: Path,
    out: Path,
    run: RunCommand,
    label: Callable[[str, list[str]], str] | None = None,
) -> dict[str, Any]:
    """Train and evaluate both models of `variant` for every training seed; write and return
    the combined eval.json (`combine_reports`) in ``out / variant.name``.

    With ``plan.jobs`` > 1 the commands run `plan.jobs` at a time as ``python -m mf360``
    processes (`run_parallel`, each logging to ``seed-S/fusion.log``, ``lidar-only.log``,
    ``eval.log``), each evaluation as soon as its two trainings end; otherwise one after another
    through `run`, in this process. `label(title, args)`: the title shown for a command (the
    demo numbers its stages).

    Raises:
        ExperimentError: a command's process failed (`plan.jobs` > 1).
    """
    from mf360._io import write_text_atomic

    times = {"train_fusion_s": 0.0, "train_lidar_only_s": 0.0, "evaluate_s": 0.0}
    trainings = []
    for seed in plan.training_seeds:
        fusion_dir, lidar_dir, _ = seed_dirs(out, variant, seed)
        tag = f"{variant.name}, training seed {seed}"
        trainings += [
            ("train_fusion_s", f"train the fusion model ({tag})",
             plan.train_args(shards, fusion_dir, "token", seed, variant), fusion_dir),
            ("train_lidar_only_s", f"train the LiDAR-only model ({tag}, same settings)",
             plan.train_args(shards, lidar_dir, "none", seed, variant), lidar_dir),
        ]  # fmt: skip
    evaluations = []
    for seed in plan.training_seeds:
        fusion_dir, lidar_dir, eval_dir = seed_dirs(out, variant, seed)
        evaluations.append((
            "evaluate_s",
            f"evaluate ({variant.name}, training seed {seed}): camera, controls, LiDAR-only, "
            "baselines",
            plan.evaluate_args(fusion_dir, lidar_dir, shards, eval_dir),
            eval_dir,
        ))  # fmt: skip
    if label is not None:
        trainings = [(k, label(t, a), a, f) for k, t, a, f in trainings]
        evaluations = [(k, label(t, a), a, f) for k, t, a, f in evaluations]
    if plan.jobs > 1:
        # Each seed's evaluation right after its two trainings: it starts as soon as they end.
        order = [
            job for i, e in enumerate(evaluations) for job in (*trainings[2 * i : 2 * i + 2], e)
        ]
        after = [[3 * (i // 3), 3 * (i // 3) + 1] if i % 3 == 2 else [] for i in range(len(order))]
        jobs = [(title, args, folder.with_name(folder.name + ".log")) for _, title, args, folder in order]  # fmt: skip
        for (key, *_), seconds in zip(order, run_parallel(jobs, plan.jobs, after), strict=True):
            times[key] += seconds
    else:
        for i, (key, title, args, _) in enumerate(evaluations):
            for train_key, train_title, train_args, _ in trainings[2 * i : 2 * i + 2]:
                times[train_key] += run(train_title, train_args)
            times[key] += run(title, args)
    reports = [json.loads((folder / "eval.json").read_text()) for *_, folder in evaluations]
    combined = combine_reports(reports, plan.training_seeds)
    combined["variant"] = {"name": variant.name, "train_args": list(variant.train_args)}
    combined["times_s"] = times
    target = out / variant.name / "eval.json"
    write_text_atomic(target, json.dumps(combined, indent=1, allow_nan=False) + "\n")
    return combined


class ExperimentError(RuntimeError):
    """A command of the experiment failed; the message names it and its log."""


def run_parallel(
    jobs: Sequence[tuple[str, list[str], Path]],
    at_once: int,
    after: Sequence[Sequence[int]] | None = None,
) -> list[float]:
    """Run ``python -m mf360 ARGS`` for every (title, args, log) job, `at_once` at a time, each
    writing its output to its log file; returns the seconds of each job, in order.

    `after[i]`: the jobs that must have finished before job i starts. A free slot takes the
    first job in list order whose jobs before it are done, so an evaluation listed right after
    its trainings starts as soon as they end, ahead of later trainings. A job after a failed one
    is not run.

    Raises:
        ExperimentError: a job exited non-zero (the running ones finish first); the message names
            its log and quotes its last line.
    """
    import subprocess
    import sys
    import threading
    import time

    needs = [set(a) for a in after] if after is not None else [set() for _ in jobs]
    seconds: list[float] = [0.0] * len(jobs)
    codes: list[int | None] = [None] * len(jobs)
    started = [False] * len(jobs)
    changed = threading.Condition()
    stopped = False  # Ctrl-C (or any error) in this thread: start nothing more

    def next_job() -> int | None:
        """The first job whose jobs before it ended well; None when none is left to start."""
        with changed:
            while not stopped:
                waiting = False
                for i, done_first in enumerate(needs):
                    if started[i]:
                        continue
                    if any(codes[j] for j in done_first):  # after a failure: never runs
                        started[i] = True
                        continue
                    if all(codes[j] == 0 for j in done_first):
                        started[i] = True
                        return i
                    waiting = True
                if not waiting:
                    return None
                changed.wait()
            return None

    def worker() -> None:
        while (i := next_job()) is not None:
            title, args, log = jobs[i]
            log.parent.mkdir(parents=True, exist_ok=True)
            # Quoted, so the line can be pasted into a shell (init names hold spaces).
            print(f"\n== {title} (output: {log})\n$ mf360 {shlex.join(args)}", flush=True)
            start = time.perf_counter()
            with open(log, "w", encoding="utf-8") as out:
                code = subprocess.call([sys.executable, "-m", "mf360", *args], stdout=out, stderr=out)  # fmt: skip
            seconds[i] = time.perf_counter() - start
            print(f"-- done in {seconds[i]:.0f} s: {title}" + (f" (exit {code})" if code else ""), flush=True)  # fmt: skip
            with changed:
                codes[i] = code
                changed.notify_all()

    threads = [threading.Thread(target=worker) for _ in range(max(1, at_once))]
    for thread in threads:
        thread.start()
    try:
        for thread in threads:
            thread.join()
    except BaseException:
        # The running commands got the terminal's SIGINT too and end; none may start after them.
        with changed:
            stopped = True
            changed.notify_all()
        for thread in threads:
            thread.join()
        raise
    for (title, args, log), code in zip(jobs, codes, strict=True):
        if code:
            lines = log.read_text(encoding="utf-8", errors="replace").strip().splitlines()
            raise ExperimentError(
                f"`mf360 {args[0]}` failed (exit {code}): {title}; log {log}"
                + (f": {lines[-1]}" if lines else "")
            )
    return seconds


def combine_reports(reports: Sequence[dict[str, Any]], training_seeds: Sequence[int]) -> dict:
    """One report over training seeds from one `mf360 evaluate` eval.json per seed.

    Args:
        reports: eval.json contents, one per training seed, in `training_seeds` order; each holds
            ``results[split][input][metric]`` (its mean over mask seeds).
        training_seeds: the seeds.

    Returns:
        ``results[split][input][metric]``: mean over training seeds; ``std``: sample std over
        training seeds; ``per_training_seed[split][input][metric]``: one value per seed;
        ``mask_seed_std``: the mean over training seeds of each run's std over mask seeds;
        ``training_seeds``, ``mask_seeds``; ``headline`` and ``reliance`` (`compare`).
    """
    if len(reports) != len(training_seeds):
        raise ValueError(f"{len(reports)} reports for {len(training_seeds)} training seeds")
    per: dict[str, dict[str, dict[str, list[float]]]] = {}
    mask_std: dict[str, dict[str, dict[str, list[float]]]] = {}
    for rep in reports:
        for split, inputs in rep["results"].items():
            for name, metrics in inputs.items():
                for metric, value in metrics.items():
                    cell = per.setdefault(split, {}).setdefault(name, {})
                    cell.setdefault(metric, []).append(math.nan if value is None else value)
                    sd = rep.get("std", {}).get(split, {}).get(name, {}).get(metric)
                    cell2 = mask_std.setdefault(split, {}).setdefault(name, {})
                    cell2.setdefault(metric, []).append(math.nan if sd is None else sd)

    def reduce(tree: dict, k: int | None) -> dict:
        return {
            s: {
                i: {m: (mean_std(v)[0] if k is None else mean_std(v)[k]) for m, v in ms.items()}
                for i, ms in inputs.items()
            }
            for s, inputs in tree.items()
        }

    out = {
        "training_seeds": list(training_seeds),
        "mask_seeds": reports[0].get("mask_seeds", []),
        "results": reduce(per, 0),
        "std": reduce(per, 1),
        "mask_seed_std": reduce(mask_std, None),
        "per_training_seed": per,
        "headline": compare(per, "camera", "lidar_only"),
        "against_interp": compare(per, "camera", "interp_baseline")
        + compare(per, "lidar_only", "interp_baseline"),
        "reliance": compare(per, "camera", "camera_shuffled"),
    }
    return _clean(out)


def compare(
    per: dict[str, dict[str, dict[str, list[float]]]],
    a: str,
    b: str,
    metric: str = HEADLINE_METRIC,
) -> list[dict[str, Any]]:
    """Per split: input `a` vs `b` on `metric`, the per-training-seed difference a - b as mean ±
    std, the ratio of the means, and whether the gap exceeds `GOAL_SIGMAS` stds."""
    rows = []
    for split, inputs in per.items():
        if a not in inputs or b not in inputs:
            continue
        va, vb = inputs[a][metric], inputs[b][metric]
        diff_mean, diff_std = mean_std([x - y for x, y in zip(va, vb, strict=True)])
        ma, mb = mean_std(va)[0], mean_std(vb)[0]
        rows.append(
            {
                "split": split,
                "metric": metric,
                "input": a,
                "other": b,
                "input_mean": ma,
                "other_mean": mb,
                "ratio": ma / mb if mb else math.nan,
                "diff_mean": diff_mean,
                "diff_std": diff_std,
                # One training seed has no spread: nothing is beyond it.
                "beyond_2_std": len(va) > 1 and abs(diff_mean) > GOAL_SIGMAS * diff_std,
            }
        )
    return rows


def goal_check(report: dict[str, Any], split: str = "test") -> dict[str, bool]:
    """The Done-when of issue 20 on `split` of a combined report."""
    res = report["results"].get(split, {})
    head = next((r for r in report["headline"] if r["split"] == split), None)
    ok = {"3+ training seeds": len(report["training_seeds"]) >= 3}
    ok["fusion <= 0.9 x LiDAR-only"] = False
    ok["gap > 2 std"] = False
    ok["fusion below interp"] = False
    ok["LiDAR-only below interp"] = False
    if head is None or "interp_baseline" not in res:
        return ok
    interp = res["interp_baseline"][HEADLINE_METRIC]
    ok["fusion <= 0.9 x LiDAR-only"] = head["ratio"] <= GOAL_RATIO
    ok["gap > 2 std"] = head["diff_mean"] < 0 and head["beyond_2_std"] and ok["3+ training seeds"]
    ok["fusion below interp"] = res["camera"][HEADLINE_METRIC] < interp
    ok["LiDAR-only below interp"] = res["lidar_only"][HEADLINE_METRIC] < interp
    return ok


def pm(mean: float, std: float, digits: int = 3) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def ablation_table(reports: dict[str, dict[str, Any]], notes: dict[str, str]) -> str:
    """Markdown: one row per variant, masked range MAE in metres on val and test (mean ± std over
    training seeds) of the fusion model, the LiDAR-only model and interpolation, the fusion /
    LiDAR-only ratio and the reliance (another frame's camera)."""
    m = HEADLINE_METRIC
    head = ["variant", "what it changes", "training seeds"]
    for split in ("val", "test"):
        head += [f"{split}: fusion", f"{split}: LiDAR-only", f"{split}: interp", f"{split}: fusion / LiDAR-only", f"{split}: shuffled camera"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|---|---|---|" + "---:|" * (len(head) - 3)]
    for name, rep in reports.items():
        cells = [f"`{name}`", notes.get(name, ""), ", ".join(map(str, rep["training_seeds"]))]
        for split in ("val", "test"):
            res, std = rep["results"].get(split), rep["std"].get(split)
            if res is None:
                cells += ["n/a"] * 5
                continue
            row = next((r for r in rep["headline"] if r["split"] == split), None)
            for inp in ("camera", "lidar_only", "interp_baseline"):
                cells.append(pm(res[inp][m], std[inp][m]) if inp in res else "n/a")
            cells.append(
                "n/a"
                if row is None
                else f"{row['ratio']:.3f} ({pm(row['diff_mean'], row['diff_std'])} m)"
            )
            cells.append(pm(res["camera_shuffled"][m], std["camera_shuffled"][m]) if "camera_shuffled" in res else "n/a")  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _clean(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    return value


def result_table(report: dict[str, Any]) -> str:
    """The experiment's printed result: every input and baseline per split (masked range MAE and
    MS-SSIM, mean ± std over training seeds), then the headline, interpolation and reliance."""
    from mf360.train.eval.inputs import INPUTS

    seeds = ", ".join(map(str, report["training_seeds"]))
    lines = [
        f"mean ± std over training seeds {seeds} (each the mean over mask seeds "
        f"{', '.join(map(str, report['mask_seeds']))}); metrics over masked valid pixels",
        "",
    ]
    splits = list(report["results"])
    metrics = (("range_mae_masked_m", "range MAE [m]"), ("ms_ssim_masked", "MS-SSIM"))
    lines.append("| input | " + " | ".join(f"{s}: {label}" for s in splits for _, label in metrics) + " |")  # fmt: skip
    lines.append("|---" + "|---:" * (len(splits) * len(metrics)) + "|")
    for name in INPUTS:
        if not any(name in report["results"][s] for s in splits):
            continue
        cells = []
        for s in splits:
            for m, _ in metrics:
                r, sd = report["results"][s].get(name), report["std"][s].get(name)
                cells.append("" if r is None or r.get(m) is None else pm(r[m], sd[m] or 0.0))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "headline, fusion model (own camera) vs LiDAR-only model, range MAE:"]
    for r in report["headline"]:
        lines.append(
            f"  {r['split']:>5}: {r['input_mean']:.3f} vs {r['other_mean']:.3f} m, ratio "
            f"{r['ratio']:.3f}, difference {pm(r['diff_mean'], r['diff_std'])} m over training "
            f"seeds ({'beyond' if r['beyond_2_std'] else 'not beyond'} 2 std)"
        )
    lines += ["", "against interpolation (interp_baseline), range MAE:"]
    for r in report["against_interp"]:
        lines.append(
            f"  {r['split']:>5}: {r['input']:<10} {r['input_mean']:.3f} vs {r['other_mean']:.3f} m "
            f"(ratio {r['ratio']:.3f})"
        )
    lines += ["", "reliance (own camera vs another frame's; how much the model leans on it):"]
    for r in report["reliance"]:
        lines.append(
            f"  {r['split']:>5}: {r['input_mean']:.3f} vs {r['other_mean']:.3f} m (ratio {r['ratio']:.3f})"
        )
    if "test" in report["results"]:
        goals = goal_check(report)
        lines += ["", "goal on test: " + ", ".join(f"{k}: {'yes' if v else 'NO'}" for k, v in goals.items())]  # fmt: skip
    return "\n".join(lines)
