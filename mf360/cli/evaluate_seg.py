"""`mf360 evaluate-seg CKPT SHARDS_DIR --out DIR`: segmentation scores, confusion matrix, panels.

Pixel level over the labelled pixels of the split; point level over every point of the scans
(occluded ones included, nearest-pixel rule) when the shards hold the `index` column and
`--root` names the source root. Writes DIR/seg_eval.json, seg_eval.csv, seg_confusion.png
(and seg_confusion_points.png), and seg_panel_<sequence>_<frame>.png for a few frames.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import click
import numpy as np

from mf360.cli.options import (
    ExistingPath,
    apply_threads,
    device_option,
    out_option,
    quiet_option,
    threads_option,
)


def panel_rows(count: int, frames: int) -> list[int]:
    """`count` frame positions spread evenly over `frames` (first and last included)."""
    if count <= 0 or frames == 0:
        return []
    if count == 1:
        return [0]
    return sorted({round(i * (frames - 1) / (count - 1)) for i in range(min(count, frames))})


def _fmt(value: float) -> str:
    return "  n/a" if math.isnan(value) else f"{value:.3f}"


@click.command(context_settings={"show_default": True})
@click.argument("checkpoint", type=ExistingPath())
@click.argument("shards_dir", type=ExistingPath(file_okay=False))
@out_option("Folder for seg_eval.json / .csv and the PNGs.", required=True)
@click.option("--split", default="val", help="Split to score.")
@click.option(
    "--root",
    type=click.Path(path_type=Path, file_okay=False, exists=True),
    default=None,
    help="Source root the shards were converted from: enables point-level scores.",
)
@click.option("--batch-size", type=click.IntRange(min=1), default=8, help="Frames per batch.")
@click.option(
    "--panels", type=click.IntRange(min=0), default=2, help="Frames to draw as panel PNGs."
)
@device_option()
@threads_option()
@click.option("--allow-incomplete", is_flag=True, help="Score an interrupted conversion.")
@quiet_option()
def command(
    checkpoint: Path,
    shards_dir: Path,
    out_dir: Path,
    split: str,
    root: Path | None,
    batch_size: int,
    panels: int,
    device: str,
    threads: int | None,
    allow_incomplete: bool,
    quiet: bool,
) -> None:
    """Score the fine-tuned network CHECKPOINT (finetune.pt or its RUN_DIR) on SHARDS_DIR.

    \b
    Examples:
      mf360 evaluate-seg ft/ sk_shards/ --out ft/eval_val --split val
      mf360 evaluate-seg ft/ sk_shards/ --out ft/eval_val --root /data/SemanticKITTI
    """

    from mf360.cli.project import write_png
    from mf360.finetune.data import LabelledSplit, ShardBatches
    from mf360.finetune.evaluate import evaluate_shards
    from mf360.finetune.loop import load_segmentation_net
    from mf360.finetune.report import write_seg_eval
    from mf360.labels.classes import LabelClasses, class_table
    from mf360.labels.points import PointReader
    from mf360.shards.manifest import manifest_projection
    from mf360.shards.normalize import NormStats
    from mf360.train.distributed import DistContext, resolve_device
    from mf360.viz.figures import Elevation
    from mf360.viz.segmentation import confusion_image, segmentation_figure

    say = (lambda *a, **k: None) if quiet else click.echo
    apply_threads(threads)
    try:
        torch_device = resolve_device(device, DistContext())
    except ValueError as err:
        raise click.UsageError(str(err)) from None
    net, extra = load_segmentation_net(checkpoint)
    if "stats" not in extra or "classes" not in extra:
        raise click.ClickException(
            f"{checkpoint}: not written by `mf360 finetune` (no statistics / class table)"
        )
    stats = NormStats.from_dict(extra["stats"])
    classes = LabelClasses.from_dict(extra["classes"])
    from mf360.cli.inputs import split_frames, warn_if_incomplete

    manifest = warn_if_incomplete(shards_dir, allow_incomplete)
    split_frames(shards_dir, manifest, split, "--split")
    data = LabelledSplit(shards_dir, split, manifest, allow_incomplete)
    if not len(data):
        raise click.ClickException(f"{shards_dir}: split {split!r} has no frames")
    shard_classes = class_table(data.manifest, [r.scan_file for r in data.rows])
    if shard_classes.names != classes.names:
        raise click.ClickException(
            f"{shards_dir}: its classes ({', '.join(shard_classes.names[1:4])}, ...) are not the "
            f"ones {checkpoint} was trained on ({', '.join(classes.names[1:4])}, ...)"
        )
    size = tuple(net.config.encoder.lidar_size)
    if size != data.shape or stats.lidar_channels != data.lidar_channels:
        raise click.ClickException(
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
        data, range(len(data)), batch_size, stats, shuffle=False, drop_last=False
    )
    result = evaluate_shards(
        net,
        batches(0),
        classes.num_classes,
        point_source if not note else None,
        projection,
        on_frame,
    )
    if result.pixel.labelled == 0:
        raise click.ClickException(f"{shards_dir}: split {split!r} has no labelled pixel")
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

    if not quiet:
        point = result.point
        say(f"{'class':<16} {'pixel IoU':>9}" + (f" {'point IoU':>9}" if point else ""))
        for c in range(1, classes.num_classes):
            if np.isnan(result.pixel.iou[c]) and (point is None or np.isnan(point.iou[c])):
                continue
            say(
                f"{classes.names[c]:<16} {_fmt(result.pixel.iou[c]):>9}"
                + (f" {_fmt(point.iou[c]):>9}" if point else "")
            )
        if point is None:
            say(f"point-level scores skipped: {note}")
    line = f"{split}: {result.frames} frames, pixel mIoU {_fmt(result.pixel.miou)}"
    if result.point is not None:
        line += f", point mIoU {_fmt(result.point.miou)}"
    elif quiet:
        line += f" (point level skipped: {note})"
    click.echo(line + f"; wrote {out_dir / 'seg_eval.json'}")
