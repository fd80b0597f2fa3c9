"""Several `mf360 finetune-compare` reports, one per pre-training seed, in one table.

A comparison's spread is over *fine-tuning* seeds: the pre-trained checkpoint is fixed. Whether a
pre-training helps also depends on the pre-training seed, so the same comparison is run once per
pre-training seed (each into its own OUT, the scratch inits the same in all) and this tool puts
them side by side:

    python tools/compare_seeds.py cmp-s0 cmp-s1 cmp-s2 --baseline scratch

prints, per protocol, test pixel mIoU as the mean ± sample std over the reports of each report's
mean (each report's own mean over fine-tuning seeds), followed by the reports' means in order,
and the gain of every init over `--baseline` in points, per report and its mean ± std. The
reports must hold the same protocols, label fractions and inits (names); `--level point` reads
the point mIoU instead; `--plot PNG` draws the label-efficiency plot of the means, error bars one
std over the reports (`mf360.viz.label_efficiency`). A report may hold several protocols, each
with its own label fractions.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def _load(path: Path) -> dict:
    file = path / "finetune_compare.json" if path.is_dir() else path
    try:
        return json.loads(file.read_text())
    except (OSError, ValueError) as err:
        sys.exit(f"error: {file}: {err}")


def _mean(report: dict, protocol: str, fraction: str, init: str, level: str) -> float:
    cell = report["results"][protocol][fraction][init]
    cell = cell if level == "pixel" else cell["point"]
    return float("nan") if cell is None or cell["mean"] is None else float(cell["mean"])


def _spread(values: list[float], scale: float = 1.0, digits: int = 3) -> str:
    v = np.array(values) * scale

    def fmt(x: float) -> str:
        return f"{round(float(x), digits) + 0.0:.{digits}f}"  # + 0.0: no "-0.0"

    text = fmt(v.mean()) + (f" ± {fmt(v.std(ddof=1))}" if len(v) > 1 else "")
    return text + " (" + " / ".join(fmt(x) for x in v) + ")"


def tables(reports: list[dict], baseline: str | None, level: str) -> str:
    first = reports[0]["results"]
    for report in reports[1:]:
        got = report["results"]
        same = list(got) == list(first) and all(
            list(got[p]) == list(first[p])
            and all(list(got[p][f]) == list(first[p][f]) for f in first[p])
            for p in first
        )
        if not same:
            sys.exit("error: the reports differ in protocols, label fractions or inits")
    lines = []
    for protocol, by_fraction in first.items():
        fractions = list(by_fraction)
        inits = list(by_fraction[fractions[0]])
        if baseline is not None and baseline not in inits:
            sys.exit(f"error: no init named {baseline!r} (inits: {', '.join(inits)})")
        header = "| init | " + " | ".join(f"{float(f):.0%} labels" for f in fractions) + " |"
        rule = "|---|" + "---:|" * len(fractions)
        lines += [f"**{protocol}**, test {level} mIoU, mean ± std over the reports:", "", header]
        lines.append(rule)
        for init in inits:
            row = [
                _spread([_mean(r, protocol, f, init, level) for r in reports]) for f in fractions
            ]
            lines.append(f"| {init} | " + " | ".join(row) + " |")
        if baseline is not None:
            lines += ["", f"**{protocol}**, gain over {baseline} in points:", "", header, rule]
            for init in inits:
                if init == baseline:
                    continue
                row = []
                for f in fractions:
                    gains = [
                        _mean(r, protocol, f, init, level) - _mean(r, protocol, f, baseline, level)
                        for r in reports
                    ]
                    row.append(_spread(gains, scale=100.0, digits=1))
                lines.append(f"| {init} | " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


def summary_report(reports: list[dict], level: str) -> dict:
    """A report of the same shape whose cells are the mean and std over `reports` of their means."""
    results: dict = {}
    for protocol, by_fraction in reports[0]["results"].items():
        results[protocol] = {}
        for fraction, by_init in by_fraction.items():
            results[protocol][fraction] = {}
            for init in by_init:
                v = np.array([_mean(r, protocol, fraction, init, level) for r in reports])
                std = float(v.std(ddof=1)) if len(v) > 1 else None
                results[protocol][fraction][init] = {"mean": float(v.mean()), "std": std}
    return {"meta": reports[0]["meta"], "results": results}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("reports", nargs="+", type=Path, help="OUT folders or their JSON files")
    parser.add_argument("--baseline", default=None, help="init to subtract (e.g. scratch)")
    parser.add_argument("--level", choices=("pixel", "point"), default="pixel")
    parser.add_argument("--plot", type=Path, default=None, help="write the label-efficiency PNG")
    parser.add_argument(
        "--spread", default=None, help="what the reports differ in, for the plot's title"
    )
    args = parser.parse_args()
    if args.plot is not None and args.level != "pixel":
        parser.error("--plot draws pixel mIoU; leave out --level point")
    reports = [_load(p) for p in args.reports]
    print(tables(reports, args.baseline, args.level))
    if args.plot is not None:
        from mf360._io import write_png
        from mf360.viz.label_efficiency import label_efficiency_figure

        spread = args.spread or f"{len(reports)} reports"
        write_png(args.plot, label_efficiency_figure(summary_report(reports, args.level), spread))


if __name__ == "__main__":
    main()
