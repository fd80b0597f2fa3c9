"""Training and evaluation of MaskedFusion360 on converted shards (torch).

`config.TrainConfig` describes a run, `loop.train` runs it (DDP under torchrun, exact resume;
`assemble` builds its datasets, optimiser and DDP wrapper, `resume` its checkpoint and RUN_DIR
files, `validation` the per-epoch scores, `hooks` what it reports), `checkpoint` saves and
checks weights-only checkpoints, `evaluate` scores a checkpoint with its camera beside camera
controls (`eval_inputs`), a LiDAR-only model and no-model `baselines` on fixed masks
(`eval_passes`), summed by `eval_scores` into an `eval_report`; `metrics` holds the masked
MS-SSIM, physical errors and metrics.csv.
"""

from mf360.train.config import TrainConfig
from mf360.train.distributed import DistContext
from mf360.train.evaluate import EvalReport, evaluate_checkpoint
from mf360.train.loop import StepLog, TrainError, TrainHooks, TrainResult, train

__all__ = [
    "DistContext",
    "EvalReport",
    "StepLog",
    "TrainConfig",
    "TrainError",
    "TrainHooks",
    "TrainResult",
    "evaluate_checkpoint",
    "train",
]
