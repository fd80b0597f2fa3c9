"""Segmentation evaluation: pixel-level scores over labelled pixels, point-level scores over all points.

Pixel level: every labelled pixel (label != 0) of the panoramas, prediction = `head.predict`.
Point level: every point of each scan takes its pixel's prediction (`labels.carry_to_points`,
occluded points included); points the projection dropped are predicted 0 and so count as misses
when labelled (their number is reported), never silently left out.

`evaluate_shards` scores a split of labelled shards: pixel level from the stored `label` column;
point level from the scans read again, each checked against the stored winning-point `index`
(every filled pixel's point must project to that pixel), so a root that is not the one the
shards came from is refused rather than scored.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from mf360.finetune.head import SegmentationNet, batch_camera, predict
from mf360.finetune.metrics import SegScores, confusion_matrix, scores_from_confusion
from mf360.labels.gather import IGNORE, carry_to_points, point_pixels
from mf360.projection.spherical import SphericalProjection


@torch.no_grad()
def predict_batches(
    net: SegmentationNet, batches: Iterable[Mapping[str, Tensor]]
) -> Iterable[tuple[Mapping[str, Tensor], Tensor]]:
    """(batch, (N, H, W) int64 predictions on CPU) for each batch, the network in eval mode."""
    device = next(net.parameters()).device
    was_training = net.training
    net.eval()
    try:
        for batch in batches:
            camera = batch_camera(batch, net, device)
            logits = net(batch["lidar"].to(device), batch["valid"].to(device), camera)
            yield batch, predict(logits).cpu()
    finally:
        net.train(was_training)


def evaluate_pixels(
    net: SegmentationNet, batches: Iterable[Mapping[str, Tensor]], num_classes: int
) -> SegScores:
    """Scores over every labelled pixel of `batches` ({"lidar", "valid", "label"})."""
    conf = torch.zeros(num_classes, num_classes, dtype=torch.int64)
    for batch, pred in predict_batches(net, batches):
        conf += confusion_matrix(batch["label"].cpu(), pred, num_classes)
    return scores_from_confusion(conf)


class PointScorer:
    """Accumulates the point-level confusion matrix, one scan at a time."""

    def __init__(self, num_classes: int):
        self.num_classes = num_classes
        self.confusion = torch.zeros(num_classes, num_classes, dtype=torch.int64)
        self.dropped_labelled = 0  # labelled points without a pixel (scored as misses)

    def add(
        self, pixel_pred: np.ndarray, point_pixels: np.ndarray, point_labels: np.ndarray
    ) -> None:
        """One scan.

        Args:
            pixel_pred: (H, W) predicted class per pixel.
            point_pixels: (N,) int32 pixel of each point (`labels.point_pixels`), -1 = dropped.
            point_labels: (N,) true class per point (0 = ignore).
        """
        pred = carry_to_points(pixel_pred, point_pixels, fill=IGNORE)
        labels = np.asarray(point_labels)
        if labels.shape != pred.shape:
            raise ValueError(f"{labels.shape} labels for {pred.shape} points")
        self.dropped_labelled += int(np.count_nonzero((point_pixels < 0) & (labels != IGNORE)))
        self.confusion += confusion_matrix(
            torch.from_numpy(labels.astype(np.int64)),
            torch.from_numpy(pred.astype(np.int64)),
            self.num_classes,
        )

    def scores(self) -> SegScores:
        return scores_from_confusion(self.confusion)


class ScanMismatchError(ValueError):
    """A scan read again does not give the panorama stored in the shard; names the scan."""


@dataclass
class ShardEvaluation:
    """Scores of a split of labelled shards.

    Attributes:
        pixel: scores over the labelled pixels.
        point: scores over every point of the scans (None when not computed, see `point_note`).
        point_note: why point-level scores are missing ("" when present).
        frames: frames scored.
        dropped_labelled: labelled points outside the projection (scored as misses).
    """

    pixel: SegScores
    point: SegScores | None
    point_note: str
    frames: int
    dropped_labelled: int = 0


def check_index(index: np.ndarray, pixels: np.ndarray, where: str) -> None:
    """The stored winning-point index must name, for every filled pixel, a point of that pixel.

    Args:
        index: (H, W) int32 winning point per pixel (-1 empty), from the shard.
        pixels: (N,) int32 pixel of every point of the scan read again (`point_pixels`).
        where: the scan, for the message.
    Raises:
        ScanMismatchError: the scan is not the one the shard was converted from.
    """
    flat = index.reshape(-1)
    filled = np.flatnonzero(flat >= 0)
    points = flat[filled]
    if points.size and (
        points.max() >= pixels.size or not np.array_equal(pixels[points], filled.astype(np.int32))
    ):
        raise ScanMismatchError(
            f"{where}: this scan does not give the panorama stored in the shard (its points do not "
            "fall into the pixels they won); is --root the root the shards were converted from?"
        )


def evaluate_shards(
    net: SegmentationNet,
    batches: Iterable[Mapping[str, Tensor]],
    num_classes: int,
    point_source: Callable[[int], tuple[np.ndarray, np.ndarray, str]] | None = None,
    projection: SphericalProjection | None = None,
    on_frame: Callable[[int, np.ndarray], None] | None = None,
) -> ShardEvaluation:
    """Pixel-level and, with `point_source`, point-level scores of `batches` (`ShardBatches`).

    Args:
        net: the trained network.
        batches: evaluation batches, each with "rows" (and "index" for point level).
        num_classes: K.
        point_source: row -> ((N, 4) points, (N,) training ids, scan path for messages) of that
            frame's scan; None = pixel level only.
        projection: the projection the shards were made with (needed with `point_source`).
        on_frame: called with (row, (H, W) prediction) for every frame (pictures).
    """
    conf = torch.zeros(num_classes, num_classes, dtype=torch.int64)
    scorer = PointScorer(num_classes) if point_source is not None else None
    if scorer is not None and projection is None:
        raise ValueError("point-level scores need the shards' projection")
    frames = 0
    for batch, pred in predict_batches(net, batches):
        conf += confusion_matrix(batch["label"].cpu(), pred, num_classes)
        rows = batch["rows"].tolist()
        frames += len(rows)
        for j, row in enumerate(rows):
            frame_pred = pred[j].numpy()
            if scorer is not None:
                points, labels, where = point_source(row)
                pixels = point_pixels(projection, points)
                check_index(batch["index"][j].numpy(), pixels, where)
                scorer.add(frame_pred, pixels, labels)
            if on_frame is not None:
                on_frame(row, frame_pred)
    return ShardEvaluation(
        scores_from_confusion(conf),
        scorer.scores() if scorer else None,
        "",
        frames,
        scorer.dropped_labelled if scorer else 0,
    )
