"""`seg_eval.json` and `seg_eval.csv`: the scores of a segmentation evaluation, written atomically."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mf360._io import write_text_atomic
from mf360.finetune.metrics import SegScores


def seg_report(
    names: Sequence[str],
    pixel: SegScores,
    point: SegScores | None = None,
    meta: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """JSON-able report: meta (checkpoint, split, frames, ...), then pixel and point scores."""
    out: dict[str, Any] = {"meta": dict(meta or {}), "classes": list(names)}
    out["pixel"] = pixel.to_dict(tuple(names))
    if point is not None:
        out["point"] = point.to_dict(tuple(names))
    return out


def seg_table(names: Sequence[str], pixel: SegScores, point: SegScores | None = None) -> str:
    """CSV: one row per class 1..K-1 and a last row `mIoU`; columns class, pixel_iou[, point_iou]."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["class", "pixel_iou"] + (["point_iou"] if point is not None else []))

    def fmt(value: float) -> str:
        return "" if np.isnan(value) else f"{value:.6f}"

    for c in range(1, len(names)):
        writer.writerow([names[c], fmt(pixel.iou[c])] + ([fmt(point.iou[c])] if point else []))
    writer.writerow(["mIoU", fmt(pixel.miou)] + ([fmt(point.miou)] if point else []))
    return buffer.getvalue()


def write_seg_eval(
    out_dir: str | Path,
    names: Sequence[str],
    pixel: SegScores,
    point: SegScores | None = None,
    meta: Mapping[str, Any] | None = None,
) -> tuple[Path, Path]:
    """Write OUT/seg_eval.json and OUT/seg_eval.csv (atomic); returns both paths."""
    out_dir = Path(out_dir)
    json_path, csv_path = out_dir / "seg_eval.json", out_dir / "seg_eval.csv"
    report = seg_report(names, pixel, point, meta)
    write_text_atomic(json_path, json.dumps(report, indent=2) + "\n")
    write_text_atomic(csv_path, seg_table(names, pixel, point))
    return json_path, csv_path


def comparison_table(results: Mapping[str, Mapping[int, float]], column: str = "mIoU") -> str:
    """Markdown table of one score per (init, seed): mean ± std (sample std) and every seed.

    Args:
        results: {init name: {seed: score}}; NaN scores are shown as n/a and left out of the mean.
        column: the score's name for the header.
    """
    seeds = sorted({s for per_seed in results.values() for s in per_seed})
    head = f"| init | {column} mean ± std | " + " | ".join(f"seed {s}" for s in seeds) + " |"
    lines = [head, "|" + "---|" * (2 + len(seeds))]
    for name, per_seed in results.items():
        values = np.array([v for v in per_seed.values() if not np.isnan(v)], dtype=np.float64)
        if values.size:
            std = values.std(ddof=1) if values.size > 1 else float("nan")
            mean = f"{values.mean():.3f}" + ("" if np.isnan(std) else f" ± {std:.3f}")
        else:
            mean = "n/a"
        cells = [
            "n/a" if s not in per_seed or np.isnan(per_seed[s]) else f"{per_seed[s]:.3f}"
            for s in seeds
        ]
        lines.append(f"| {name} | {mean} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
