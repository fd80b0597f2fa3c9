"""Segmentation fine-tuning of a MaskedFusion360 backbone (its LiDAR encoder or all of it): network, loss, loop, scores."""

from mf360.finetune.data import (
    EpochBatches,
    LabelledDataError,
    LabelledSplit,
    ShardBatches,
)
from mf360.finetune.encoder import FusedBackbone, LidarEncoder, encoder_state
from mf360.finetune.evaluate import (
    PointScorer,
    evaluate_pixels,
    evaluate_shards,
    predict_batches,
)
from mf360.finetune.fraction import select_label_fraction
from mf360.finetune.head import (
    SegmentationNet,
    SegNetConfig,
    parameter_count,
    predict,
)
from mf360.finetune.init import SCRATCH, InitResult, from_checkpoint, from_scratch, from_source
from mf360.finetune.loop import (
    FinetuneConfig,
    FinetuneError,
    FinetuneHooks,
    FinetuneResult,
    finetune,
    load_finetune_checkpoint,
    load_segmentation_net,
    segmentation_loss,
)
from mf360.finetune.metrics import SegScores, confusion_matrix, scores_from_confusion
from mf360.finetune.optim import layer_id, param_groups
from mf360.finetune.report import seg_report, seg_table, write_seg_eval
from mf360.finetune.subset import FrameSubset, choose_frames, class_counts

__all__ = [
    "SCRATCH",
    "EpochBatches",
    "FinetuneConfig",
    "FinetuneError",
    "FinetuneHooks",
    "FinetuneResult",
    "FrameSubset",
    "FusedBackbone",
    "InitResult",
    "LabelledDataError",
    "LabelledSplit",
    "LidarEncoder",
    "PointScorer",
    "SegNetConfig",
    "SegScores",
    "SegmentationNet",
    "ShardBatches",
    "choose_frames",
    "class_counts",
    "confusion_matrix",
    "encoder_state",
    "evaluate_pixels",
    "evaluate_shards",
    "finetune",
    "from_checkpoint",
    "from_scratch",
    "from_source",
    "layer_id",
    "load_finetune_checkpoint",
    "load_segmentation_net",
    "param_groups",
    "parameter_count",
    "predict",
    "predict_batches",
    "scores_from_confusion",
    "seg_report",
    "seg_table",
    "segmentation_loss",
    "select_label_fraction",
    "write_seg_eval",
]
