"""`mf360 convert`: a dataset root (KITTI-360, SemanticKITTI, ...) -> Parquet shards + manifest.json (parallel, resumable, deterministic).

`config` holds the options and errors, `plan` the frame -> split -> shard plan, `frame` the
per-frame work of the workers (`cameras`: the camera matcher of one calibration), `shard` the
writing of one shard (in the parent or in a worker), `pool` the worker pool, `outdir` the output
folder and resume, `driver` the conversion itself. The dataset
is read through a `mf360.datasets.base.FrameSource`.
"""

from mf360.shards.convert.cameras import FrameError, load_ego_masks
from mf360.shards.convert.config import (
    FIELD_NAMES,
    SPLIT_LISTS,
    ConvertConfig,
    ConvertError,
    ConvertOptionError,
    Skip,
    check_split_options,
)
from mf360.shards.convert.driver import ConvertResult, check_skips, run_conversion
from mf360.shards.convert.frame import FrameConverter
from mf360.shards.convert.outdir import check_out_dir
from mf360.shards.convert.plan import Plan, PlannedShard, assign_split, make_plan, val_draw
from mf360.shards.convert.pool import WorkerDied

__all__ = [
    "FIELD_NAMES",
    "SPLIT_LISTS",
    "ConvertConfig",
    "ConvertError",
    "ConvertOptionError",
    "ConvertResult",
    "FrameConverter",
    "FrameError",
    "Plan",
    "PlannedShard",
    "Skip",
    "WorkerDied",
    "assign_split",
    "check_out_dir",
    "check_skips",
    "check_split_options",
    "load_ego_masks",
    "make_plan",
    "run_conversion",
    "val_draw",
]
