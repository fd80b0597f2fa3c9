"""The pre-training comparison of `mf360 demo`: fine-tune from several inits on one budget, score each.

`compare_inits` runs `mf360 finetune` and `mf360 evaluate-seg` for every (init, seed) of a
`ComparisonPlan`; `comparison_report` prints the mIoU tables with the budget beside them.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class ComparisonPlan:
    """One budget for every init: the same label subset, steps, batch, lr; seeds vary the rest.

    Attributes:
        label_fraction, label_seed: the labelled training frames (one subset for all runs).
        seeds: `--seed` of the runs (head init, scratch encoder init, data order).
        max_steps, batch_size, lr, warmup_steps: the schedule, for every init.
        preset: the encoder size of the scratch runs (the pre-trained runs' preset).
        eval_split: the split scored.
        extra: further `mf360 finetune` arguments.
    """

    label_fraction: float = 0.1
    label_seed: int = 0
    seeds: tuple[int, ...] = (0, 1, 2)
    max_steps: int = 200
    batch_size: int = 4
    lr: float = 3e-3
    warmup_steps: int = 10
    preset: str = "tiny"
    eval_split: str = "test"
    extra: tuple[str, ...] = ()


def compare_inits(
    shards_dir: Path,
    inits: dict[str, str],
    out_dir: Path,
    plan: ComparisonPlan,
    run: Callable[[str, list[str]], Any],
    root: Path | None = None,
) -> dict[str, dict[int, dict[str, Any]]]:
    """Fine-tune from every init with every seed and score each run on `plan.eval_split`.

    Args:
        shards_dir: labelled shards.
        inits: {name: `--init` value} (a checkpoint / RUN_DIR or "scratch").
        out_dir: runs go to OUT/<name>-seed<S>/ (the name in lower case, spaces as dashes, so
            the printed commands can be pasted), their scores to .../eval_<split>/.
        plan: the shared budget.
        run: `run(title, argv)` runs one mf360 command (e.g. the demo's in-process runner).
        root: source root for point-level scores (None: pixel level only).
    Returns:
        {name: {seed: seg_eval.json contents}}.
    """
    from mf360.finetune.run import SCRATCH

    results: dict[str, dict[int, dict[str, Any]]] = {}
    total = len(inits) * len(plan.seeds)
    done = 0
    for name, init in inits.items():
        results[name] = {}
        for seed in plan.seeds:
            done += 1
            run_dir = out_dir / f"{_slug(name)}-seed{seed}"
            args = ["finetune", str(shards_dir), "--out", str(run_dir), "--init", init,
                    "--label-fraction", str(plan.label_fraction), "--label-seed", str(plan.label_seed),
                    "--seed", str(seed), "--max-steps", str(plan.max_steps), "--epochs", "1000000",
                    "--batch-size", str(plan.batch_size), "--lr", str(plan.lr),
                    "--warmup-steps", str(plan.warmup_steps), "--overwrite", "--quiet", *plan.extra]  # fmt: skip
            if init == SCRATCH:
                args += ["--preset", plan.preset]
            run(f"fine-tune {done}/{total}: {name}, seed {seed}", args)
            eval_dir = run_dir / f"eval_{plan.eval_split}"
            eval_args = ["evaluate-seg", str(run_dir), str(shards_dir), "--out", str(eval_dir),
                         "--split", plan.eval_split, "--panels", "1" if seed == plan.seeds[0] else "0",
                         "--quiet"]  # fmt: skip
            if root is not None:
                eval_args += ["--root", str(root)]
            run(f"score {done}/{total}: {name}, seed {seed}", eval_args)
            results[name][seed] = json.loads((eval_dir / "seg_eval.json").read_text())
    return results


def _slug(name: str) -> str:
    return "-".join(name.lower().split())


def comparison_report(results: dict[str, dict[int, dict[str, Any]]], plan: ComparisonPlan) -> str:
    """The mIoU tables (pixel, and point when scored) of `compare_inits`, with the budget."""
    from mf360.finetune.report import comparison_table

    def scores(level: str) -> dict[str, dict[int, float]]:
        return {
            name: {
                s: float("nan") if r[level]["miou"] is None else float(r[level]["miou"])
                for s, r in per_seed.items()
            }
            for name, per_seed in results.items()
        }

    head = (
        f"fine-tuned on {plan.label_fraction:.0%} of the labelled train frames (label seed "
        f"{plan.label_seed}), {plan.max_steps} steps of {plan.batch_size} frames, lr {plan.lr}, "
        f"same budget for every init; {plan.eval_split} split, seeds {', '.join(map(str, plan.seeds))} "
        "(mean ± sample std)"
    )
    parts = [head, "", comparison_table(scores("pixel"), "pixel mIoU")]
    if all("point" in r for per_seed in results.values() for r in per_seed.values()):
        parts += ["", comparison_table(scores("point"), "point mIoU")]
    return "\n".join(parts)
