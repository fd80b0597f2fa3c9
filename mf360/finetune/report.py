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
