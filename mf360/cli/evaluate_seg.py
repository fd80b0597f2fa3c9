"""`mf360 evaluate-seg CKPT SHARDS_DIR --out DIR`: segmentation scores, confusion matrix, panels.

Parses the options and calls `mf360.finetune.seg_eval.run_seg_eval` (which says what is scored
and written), then prints the per-class table.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import click
import numpy as np

from mf360.cli.conventions import out_option
from mf360.cli.options import (
    ExistingPath,
    apply_threads,
    device_option,
    quiet_option,
    threads_option,
)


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

    from mf360.cli.inputs import split_frames, warn_if_incomplete
    from mf360.finetune.seg_eval import SegEvalError, SegEvalRun, run_seg_eval
    from mf360.train.distributed import DistContext, resolve_device

    say = (lambda *a, **k: None) if quiet else click.echo
    apply_threads(threads)
    try:
        torch_device = resolve_device(device, DistContext())
    except ValueError as err:
        raise click.UsageError(str(err)) from None

    def read_manifest() -> Any:
        manifest = warn_if_incomplete(shards_dir, allow_incomplete)
        split_frames(shards_dir, manifest, split, "--split")
        return manifest

    run = SegEvalRun(
        checkpoint, shards_dir, out_dir, split, root, batch_size, panels, allow_incomplete
    )
    try:
        outcome = run_seg_eval(run, torch_device, read_manifest)
    except SegEvalError as err:
        raise click.ClickException(str(err)) from None
    result, names, note = outcome.result, outcome.names, outcome.note
    if not quiet:
        point = result.point
        say(f"{'class':<16} {'pixel IoU':>9}" + (f" {'point IoU':>9}" if point else ""))
        for c in range(1, len(names)):
            if np.isnan(result.pixel.iou[c]) and (point is None or np.isnan(point.iou[c])):
                continue
            say(
                f"{names[c]:<16} {_fmt(result.pixel.iou[c]):>9}"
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
