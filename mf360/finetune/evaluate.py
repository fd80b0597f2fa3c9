"""Segmentation evaluation: pixel-level scores over labelled pixels, point-level scores over all points.

Pixel level: every labelled pixel (label != 0) of the panoramas, prediction = `head.predict`.
Point level: every point of each scan takes its pixel's prediction (`labels.carry_to_points`,
occluded points included); points the projection dropped are predicted 0 and so count as misses
when labelled (their number is reported), never silently left out.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np
import torch
from torch import Tensor

from mf360.finetune.head import SegmentationNet, predict
from mf360.finetune.metrics import SegScores, confusion_matrix, scores_from_confusion
from mf360.labels.gather import IGNORE, carry_to_points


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
            logits = net(batch["lidar"].to(device), batch["valid"].to(device))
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
