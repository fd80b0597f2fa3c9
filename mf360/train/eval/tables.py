"""An `EvalReport` as text and files: one table per metric, the camera-benefit lines, eval.csv and
eval.json (what `mf360 evaluate` prints and writes; docs/evaluation.md)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

TABLE_METRICS = (
    ("ms_ssim_masked", "MS-SSIM over masked valid pixels (higher is better)"),
    ("range_mae_masked_m", "range MAE over masked valid pixels [m]"),
    ("intensity_mae_masked", "intensity MAE over masked valid pixels"),
    ("height_mae_masked_m", "height MAE over masked valid pixels [m]"),
    ("chamfer_masked_m", "Chamfer distance of the masked points [m]"),
    ("ms_ssim_full_image", "MS-SSIM over all valid pixels, visible patches copied from the input"),
    ("ms_ssim_authors", "MS-SSIM on the masked-patch matrix (the authors' protocol)"),
)


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return "n/a" if math.isnan(value) else f"{value:.4f}"
    return str(value)


def mean_pm(mean: float, std: float, digits: int = 4) -> str:
    """'0.8123 ± 0.0040', or 'n/a'."""
    if math.isnan(mean):
        return "n/a"
    return f"{mean:.{digits}f} ± {std:.{digits}f}" if not math.isnan(std) else f"{mean:.{digits}f}"


def markdown_table(rows: list[dict[str, Any]], columns: list[str]) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    lines += ["| " + " | ".join(_cell(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def summary_table(
    report: Any, metrics: tuple[str, ...] = ("ms_ssim_masked", "range_mae_masked_m")
) -> str:
    """One table: a row per (metric, input), a column per split, cells mean ± std over seeds."""
    from mf360.train.eval.inputs import INPUTS

    results, std = report.results, report.std
    splits = list(results)
    names = [n for n in INPUTS if any(n in results[s] for s in splits)]
    rows = []
    for metric in metrics:
        for name in names:
            row = {"metric": metric, "input": name}
            for s in splits:
                r = results[s].get(name)
                row[s] = "" if r is None else mean_pm(r[metric], std[s][name][metric])
            rows.append(row)
    return markdown_table(rows, ["metric", "input", *splits])


def benefit_lines(report: Any) -> list[str]:
    """The camera-benefit lines: camera - other per split and metric, mean ± std over seeds."""
    lines = []
    for r in report.camera_benefit():
        better = r["diff_mean"] < 0 if "mae" in r["metric"] else r["diff_mean"] > 0
        lines.append(
            f"{r['split']:>5}  {r['metric']:<19} camera {r['input_mean']:.4f} vs {r['other']:<15} "
            f"{r['other_mean']:.4f}: difference {mean_pm(r['diff_mean'], r['diff_std'])}"
            f" ({100 * r['relative']:+.1f} %, {'camera better' if better else 'camera NOT better'})"
        )
    return lines


def report_text(report: Any) -> str:
    """The whole printed report: header, one table per metric, camera benefit."""
    out = [
        f"{report.checkpoint} (preset {report.preset}, fusion {report.fusion!r}, step {report.step})"
        f" on {report.shards_dir}",
        f"mask seeds {', '.join(map(str, report.seeds))}: mean ± sample std over seeds; every input "
        "and baseline is scored on the same masks",
    ]
    if report.lidar_only_checkpoint:
        out.append(f"lidar_only: {report.lidar_only_checkpoint}")
    for metric, label in TABLE_METRICS:
        out += ["", f"{metric}: {label}", "", summary_table(report, (metric,))]
    lines = benefit_lines(report)
    out += ["", "camera benefit (camera minus the other input, per mask seed)", ""]
    out += lines or ["(needs inputs camera and camera_shuffled / lidar_only)"]
    return "\n".join(out)


def write_eval_files(report: Any, out_dir: Path) -> None:
    """OUT/eval.csv (metric, input, split, value, std, seeds) and OUT/eval.json, atomically."""
    from mf360._io import atomic_path, write_text_atomic

    columns = ["metric", "input", "split", "value", "std", "seeds"]
    with (
        atomic_path(out_dir / "eval.csv") as tmp,
        open(tmp, "w", newline="", encoding="utf-8") as fh,
    ):
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for r in report.csv_rows():
            writer.writerow(
                {k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()}
            )
    write_text_atomic(out_dir / "eval.json", json.dumps(report.to_json(), indent=2) + "\n")
