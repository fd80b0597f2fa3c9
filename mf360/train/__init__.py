"""Training and evaluation of MaskedFusion360 on converted shards (torch).

`config.TrainConfig` describes a run, `loop.train` runs it (DDP under torchrun, exact resume;
`assemble` builds its datasets, optimiser and DDP wrapper, `resume` its checkpoint and RUN_DIR
files, `validation` the per-epoch scores, `hooks` what it reports), `checkpoint` saves and
checks weights-only checkpoints, `eval/` scores a checkpoint with its camera beside camera
controls, a LiDAR-only model and no-model `baselines` on fixed masks (`eval/evaluate.py`);
`metrics` holds the masked MS-SSIM, physical errors and metrics.csv.
"""

from mf360.train.config import TrainConfig
from mf360.train.distributed import DistContext
from mf360.train.eval.evaluate import evaluate_checkpoint
from mf360.train.eval.report import EvalReport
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
