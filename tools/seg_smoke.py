"""Smoke check of the segmentation path on the one real SemanticKITTI frame (not a benchmark).

Projects `000000.bin`, gathers the learning-mapped labels of `000000.label` through the winning
points, fine-tunes a network from scratch on that single frame and scores it on the same frame,
pixel level and point level (every point, occluded ones included, takes its pixel's prediction).
Training and testing on one frame only shows that the path works and can fit real labels; it
says nothing about generalisation or about pre-training.

    python tools/seg_smoke.py [--dir ../shared/semantickitti-real] [--steps 200] [--seeds 0 1 2]
        [--out DIR]   # panel + confusion PNGs and seg_eval.json / .csv of the last seed
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from mf360.datasets.scan import read_scan
from mf360.datasets.semantickitti.labels import load_class_map, read_training_labels
from mf360.finetune import (
    FinetuneConfig,
    PointScorer,
    evaluate_pixels,
    finetune,
    from_scratch,
    predict,
)
from mf360.labels import gather_labels, point_pixels
from mf360.model import get_config
from mf360.projection import SphericalProjection


def frame_batch(directory: Path, projection: SphericalProjection):
    """The frame as a batch (per-frame standardisation of the valid pixels), its points and labels."""
    points = read_scan(directory / "000000.bin")
    train = read_training_labels(directory / "000000.label", len(points))
    pano = projection.project(points)
    labels = gather_labels(pano, train)
    lidar = np.stack([pano.range_m, pano.intensity, pano.height_m])
    valid = pano.valid
    for c in range(3):
        values = lidar[c][valid]
        lidar[c] = np.where(valid, (lidar[c] - values.mean()) / values.std(), 0.0)
    batch = {
        "lidar": torch.from_numpy(lidar)[None].float(),
        "valid": torch.from_numpy(valid)[None],
        "label": torch.from_numpy(labels.label.astype(np.int64))[None],
    }
    return batch, points, train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", type=Path, default=Path("../shared/semantickitti-real"))
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--head", choices=("conv", "linear"), default="conv")
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--out", type=Path, help="write pictures and seg_eval files of the last seed"
    )
    args = parser.parse_args()
    if not (args.dir / "000000.bin").is_file():
        sys.exit(f"{args.dir}: no 000000.bin (pass --dir)")
    torch.set_num_threads(args.threads)
    class_map = load_class_map()
    k = class_map.num_classes
    projection = SphericalProjection(64, 1024, 3.0, -25.0)
    batch, points, train = frame_batch(args.dir, projection)
    pixels = point_pixels(projection, points)
    print(
        f"frame: {len(points)} points, {int(batch['valid'].sum())} valid pixels, "
        f"{int((batch['label'] > 0).sum())} labelled pixels, {int((train > 0).sum())} labelled points"
    )
    print(f"loadavg {os.getloadavg()}, torch threads {args.threads}")
    print("seed  pixel_mIoU_before  pixel_mIoU  point_mIoU  pixel_acc  point_acc  wall_s  cpu_s")
    for seed in args.seeds:
        init = from_scratch(get_config(args.preset), k, head=args.head, seed=seed)
        before = evaluate_pixels(init.net, [batch], k)
        cpu0, wall0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        with tempfile.TemporaryDirectory() as out:
            cfg = FinetuneConfig(out, total_steps=args.steps, lr=args.lr, log_every=args.steps)
            result = finetune(init.net, lambda epoch: [batch], cfg)
        wall = time.perf_counter() - wall0
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        cpu = cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime
        pixel = evaluate_pixels(result.net, [batch], k)
        with torch.no_grad():
            pred = predict(result.net.eval()(batch["lidar"], batch["valid"]))[0].numpy()
        scorer = PointScorer(k)
        scorer.add(pred, pixels, train)
        point = scorer.scores()
        print(
            f"{seed:4d}  {before.miou:17.3f}  {pixel.miou:10.3f}  {point.miou:10.3f}  "
            f"{pixel.accuracy:9.3f}  {point.accuracy:9.3f}  {wall:6.1f}  {cpu:5.1f}"
        )
        names = class_map.names
        per_class = "  ".join(
            f"{names[c]} {pixel.iou[c]:.2f}/{point.iou[c]:.2f}"
            for c in range(1, k)
            if not np.isnan(pixel.iou[c])
        )
        print(f"      IoU pixel/point: {per_class}")
    if args.out is not None:
        write_outputs(args.out, batch, pred, pixel, point, class_map, seed, args)


def write_outputs(out: Path, batch, pred, pixel, point, class_map, seed, args) -> None:
    from mf360._io import write_png
    from mf360.finetune import write_seg_eval
    from mf360.viz.figures import Elevation
    from mf360.viz.segmentation import confusion_image, segmentation_figure

    # Range in metres for the picture: undo the per-frame standardisation is not needed, read it again.
    pano = SphericalProjection(64, 1024, 3.0, -25.0).project(read_scan(args.dir / "000000.bin"))
    label = batch["label"][0].numpy()
    caption = (
        f"SemanticKITTI 00:000000, trained and scored on this one frame ({args.steps} steps, "
        f"{args.preset}, {args.head} head, seed {seed}): pixel mIoU {pixel.miou:.3f}, "
        f"point mIoU {point.miou:.3f}"
    )
    fig = segmentation_figure(
        pano.range_m,
        pano.valid,
        pred,
        label,
        class_map.names,
        class_map.colors_rgb,
        elevation=Elevation(3.0, -25.0),
        caption=caption,
    )
    write_png(out / "seg_panel.png", fig.image)
    write_png(
        out / "seg_confusion.png", confusion_image(pixel.confusion, class_map.names, "pixels")
    )
    meta = {"frame": "00:000000", "steps": args.steps, "seed": seed, "preset": args.preset}
    write_seg_eval(out, class_map.names, pixel, point, meta)
    print(f"wrote {out}/seg_panel.png, seg_confusion.png, seg_eval.json, seg_eval.csv")


if __name__ == "__main__":
    main()
