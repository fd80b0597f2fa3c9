"""Scoring a fine-tuned segmentation network on a split: pixel and point IoU, confusion, panels.

`mf360 evaluate-seg` (mf360/cli/evaluate_seg.py) parses the options and calls `run_seg_eval`,
which writes OUT/seg_eval.json, seg_eval.csv, seg_confusion.png (and seg_confusion_points.png)
and seg_panel_<sequence>_<frame>.png for a few frames. Point level: over every point of the scans
(occluded ones included, nearest-pixel rule) when the shards hold the `index` column and the
source root is given.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


class SegEvalError(ValueError):
    """The checkpoint and the shards cannot be scored together; names the file."""


@dataclass(frozen=True)
class SegEvalRun:
    """The options of one scoring (`mf360 evaluate-seg`).

    Attributes:
        checkpoint: finetune.pt or its RUN_DIR.
        root: the source root the shards were converted from (None: pixel level only).
        panels: frames drawn as panel PNGs.
    """

    checkpoint: Path
    shards_dir: Path
    out_dir: Path
    split: str = "val"
    root: Path | None = None
    batch_size: int = 8
    panels: int = 2
    allow_incomplete: bool = False


@dataclass(frozen=True)
class SegEvalOutcome:
    """What was scored: the scores (`mf360.finetune.evaluate`), the class names, and why point
    level was skipped ("" when it was computed)."""

    result: Any
    names: tuple[str, ...]
    note: str


def panel_rows(count: int, frames: int) -> list[int]:
    """`count` frame positions spread evenly over `frames` (first and last included)."""
    if count <= 0 or frames == 0:
        return []
    if count == 1:
        return [0]
    return sorted({round(i * (frames - 1) / (count - 1)) for i in range(min(count, frames))})


def run_seg_eval(
    run: SegEvalRun, torch_device: Any, read_manifest: Callable[[], Any]
) -> SegEvalOutcome:
    """Score `run.checkpoint` on `run.split` of `run.shards_dir` and write OUT's files.

    Args:
        torch_device: where the network runs.
        read_manifest: reads and checks the shards' manifest (the CLI's, with its warnings),
            called once the checkpoint is known to be a fine-tuned one.
    Raises:
        SegEvalError: not a fine-tuned checkpoint, no frames or labels, other classes or panorama
            size than the checkpoint's.
    """
    from mf360._io import write_png
    from mf360.finetune.data import LabelledSplit, ShardBatches
    from mf360.finetune.evaluate import evaluate_shards
    from mf360.finetune.loop import load_segmentation_net
    from mf360.finetune.report import write_seg_eval
    from mf360.labels.classes import LabelClasses, class_table
    from mf360.labels.points import PointReader
    from mf360.shards.manifest import manifest_projection
    from mf360.shards.normalize import NormStats
    from mf360.viz.figures import Elevation
    from mf360.viz.segmentation import confusion_image, segmentation_figure

    checkpoint, shards_dir, out_dir, split = run.checkpoint, run.shards_dir, run.out_dir, run.split
    root, batch_size, panels, allow_incomplete = (
        run.root,
        run.batch_size,
        run.panels,
        run.allow_incomplete,
    )
    net, extra = load_segmentation_net(checkpoint)
    if "stats" not in extra or "classes" not in extra:
        raise SegEvalError(
            f"{checkpoint}: not written by `mf360 finetune` (no statistics / class table)"
        )
    stats = NormStats.from_dict(extra["stats"])
    classes = LabelClasses.from_dict(extra["classes"])
    manifest = read_manifest()
    data = LabelledSplit(shards_dir, split, manifest, allow_incomplete)
    if not len(data):
        raise SegEvalError(f"{shards_dir}: split {split!r} has no frames")
    shard_classes = class_table(data.manifest, [r.scan_file for r in data.rows])
    if shard_classes.names != classes.names:
        raise SegEvalError(
            f"{shards_dir}: its classes ({', '.join(shard_classes.names[1:4])}, ...) are not the "
            f"ones {checkpoint} was trained on ({', '.join(classes.names[1:4])}, ...)"
        )
    size = tuple(net.config.encoder.lidar_size)
    if size != data.shape or stats.lidar_channels != data.lidar_channels:
        raise SegEvalError(
            f"{checkpoint}: trained on {size[0]} x {size[1]} panoramas of "
            f"{', '.join(stats.lidar_channels)}, {shards_dir} holds {data.shape[0]} x "
            f"{data.shape[1]} of {', '.join(data.lidar_channels)}"
        )
    projection = manifest_projection(data.manifest)
    note = ""
    if not data.has_index:
        note = "the shards hold no `index` column (convert with --store-index)"
    elif root is None:
        note = "no --root given (the source root the shards were converted from)"
    elif projection is None:
        note = "the shards were projected with ring rows, which point_pixels cannot redo"

    reader = PointReader(root) if not note else None

    def point_source(row: int) -> tuple[np.ndarray, np.ndarray, str]:
        info = data.rows[row]
        points, labels = reader.read(info.sequence, info.scan_file)  # type: ignore[union-attr]
        return points, labels, str(root / info.scan_file)  # type: ignore[operator]

    wanted = {data.rows[i].key: i for i in panel_rows(panels, len(data))}
    drawn: dict[int, np.ndarray] = {}

    def on_frame(row: int, pred: np.ndarray) -> None:
        if data.rows[row].key in wanted:
            drawn[row] = pred

    net = net.to(torch_device)
    batches = ShardBatches(
        data, range(len(data)), batch_size, stats, shuffle=False, drop_last=False,
        camera=net.needs_camera,
    )  # fmt: skip
    result = evaluate_shards(
        net,
        batches(0),
        classes.num_classes,
        point_source if not note else None,
        projection,
        on_frame,
    )
    if result.pixel.labelled == 0:
        raise SegEvalError(f"{shards_dir}: split {split!r} has no labelled pixel")
    meta: dict[str, Any] = {
        "checkpoint": str(checkpoint),
        "init": extra.get("stats_from", ""),
        "shards_dir": str(shards_dir),
        "split": split,
        "frames": result.frames,
        "label_fraction": extra.get("label_fraction"),
        "point_level": "computed" if result.point is not None else f"skipped: {note}",
        "dropped_labelled_points": result.dropped_labelled,
    }
    write_seg_eval(out_dir, classes.names, result.pixel, result.point, meta)
    write_png(
        out_dir / "seg_confusion.png",
        confusion_image(result.pixel.confusion, classes.names, f"{split}: pixels"),
    )
    if result.point is not None:
        write_png(
            out_dir / "seg_confusion_points.png",
            confusion_image(result.point.confusion, classes.names, f"{split}: points"),
        )
    options = data.manifest.get("options", {})
    elevation = (
        Elevation(float(options["fov_up_deg"]), float(options["fov_down_deg"]))
        if projection is not None
        else None
    )
    for row, pred in sorted(drawn.items()):
        info = data.rows[row]
        frame = data.load([row])
        valid = frame["lidar"][0, 0] > 0
        label = frame["label"][0]
        labelled = (label != 0) & valid
        hits = (pred == label) & labelled
        caption = (
            f"{info.sequence}:{info.frame} ({split}), {checkpoint}: pixel accuracy "
            f"{hits.sum() / max(labelled.sum(), 1):.3f}; split pixel mIoU {result.pixel.miou:.3f}"
        )
        figure = segmentation_figure(
            frame["lidar"][0, 0],
            valid,
            pred,
            label,
            classes.names,
            classes.colors_rgb,
            elevation=elevation,
            caption=caption,
        )
        write_png(out_dir / f"seg_panel_{info.sequence}_{info.frame}.png", figure.image)

    return SegEvalOutcome(result, tuple(classes.names), note)
