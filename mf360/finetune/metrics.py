"""Segmentation scores from a confusion matrix: IoU per class, mIoU, accuracy.

`confusion[t, p]` counts the pixels (or points) of true class t predicted as p. Elements whose
truth is class 0 (unlabelled / ignore) are not counted, so row 0 stays empty; a prediction of
class 0 (never made by `head.predict`) would count as a miss. For class c >= 1:

    IoU_c = TP / (TP + FP + FN),  TP = C[c, c],  FP = sum_t C[t, c] - TP,  FN = sum_p C[c, p] - TP

A class with TP + FP + FN = 0 (absent from truth and predictions) has IoU NaN and is left out of
the mean: mIoU is the mean over the classes that occur. (semantic-kitti-api averages over all 19
classes and scores an absent one 0; on the full SemanticKITTI splits every class occurs, so the two
agree there.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mf360.labels.gather import IGNORE


def confusion_matrix(target: Tensor, pred: Tensor, num_classes: int) -> Tensor:
    """(K, K) int64 counts over the elements whose target is not the ignore class.

    Args:
        target, pred: integer tensors of one shape (any), class ids in 0..K-1.
        num_classes: K.
    """
    if target.shape != pred.shape:
        raise ValueError(f"target {tuple(target.shape)} and pred {tuple(pred.shape)} differ")
    t = target.reshape(-1).long()
    p = pred.reshape(-1).long()
    keep = t != IGNORE
    t, p = t[keep], p[keep]
    if t.numel() and (min(t.min(), p.min()) < 0 or max(t.max(), p.max()) >= num_classes):
        raise ValueError(f"class ids must be in 0..{num_classes - 1}")
    counts = torch.bincount(t * num_classes + p, minlength=num_classes * num_classes)
    return counts.reshape(num_classes, num_classes)


@dataclass(frozen=True, eq=False)
class SegScores:
    """Scores of one confusion matrix.

    Attributes:
        confusion: (K, K) int64, rows truth, columns prediction.
        iou: (K,) float64 IoU per class; NaN for class 0 and for classes that never occur.
        miou: mean IoU over the classes that occur (NaN when none does).
        accuracy: correct / labelled elements (NaN when none is labelled).
        labelled: number of elements scored.
    """

    confusion: np.ndarray
    iou: np.ndarray
    miou: float
    accuracy: float
    labelled: int

    def to_dict(self, names: tuple[str, ...] | None = None) -> dict[str, Any]:
        """JSON-able: miou, accuracy, labelled, per-class IoU (by name if given; NaN -> None)."""
        names = names or tuple(str(i) for i in range(self.iou.size))
        return {
            "miou": _json_float(self.miou),
            "accuracy": _json_float(self.accuracy),
            "labelled": self.labelled,
            "iou": {names[c]: _json_float(self.iou[c]) for c in range(1, self.iou.size)},
            "confusion": self.confusion.tolist(),
        }


def _json_float(value: float) -> float | None:
    return None if np.isnan(value) else float(value)


def scores_from_confusion(confusion: np.ndarray | Tensor) -> SegScores:
    """IoU per class, mIoU and accuracy of a (K, K) confusion matrix (see the module docstring)."""
    conf = np.asarray(confusion.cpu() if isinstance(confusion, Tensor) else confusion)
    conf = conf.astype(np.int64)
    if conf.ndim != 2 or conf.shape[0] != conf.shape[1]:
        raise ValueError(f"confusion must be (K, K), got {conf.shape}")
    tp = np.diag(conf).astype(np.float64)
    fp = conf.sum(axis=0) - tp
    fn = conf.sum(axis=1) - tp
    union = tp + fp + fn
    iou = np.full(conf.shape[0], np.nan)
    occurs = union > 0
    occurs[IGNORE] = False
    iou[occurs] = tp[occurs] / union[occurs]
    labelled = int(conf[1:].sum())
    miou = float(iou[occurs].mean()) if occurs.any() else float("nan")
    accuracy = float(tp[1:].sum() / labelled) if labelled else float("nan")
    return SegScores(conf, iou, miou, accuracy, labelled)
