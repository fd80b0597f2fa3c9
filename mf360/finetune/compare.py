"""What the pre-training is worth: linear probe and fine-tuning over label fractions, seeds and inits.

The MAE literature's protocol (docs/finetune.md, "Judging the pre-training"):

- **linear**: the encoder frozen, its tokens computed once per encoder (`probe.encode_frames`),
  standardised, and a per-token linear layer trained on them (`probe.train_probe`). The scratch
  init is a randomly initialised encoder: the floor a pre-training must clear.
- **finetune**: the whole network (encoder + the light conv head) trained with layer-wise lr
  decay (`FinetuneConfig.layer_decay`, BEiT / MAE fine-tuning).

The backbone (`CompareConfig.backbone`) is the LiDAR encoder ("encoder") or the whole pre-trained
network up to its decoder norm, camera and fusion included ("fused", `encoder.FusedBackbone`). A
scratch init is random weights of the `preset`, or, as `scratch:RUN`, of RUN's architecture (what
a fused backbone needs: the camera encoder and fusion of the run it is compared with).

Every (protocol, label fraction, init) gets the same budget (`ProtocolBudget`: steps, batch,
warm-up, weight decay), and its base lr is chosen from the protocol's grid by the pixel mIoU on
the validation split (never the test split): by default with the first seed, the other seeds then
running at the chosen lr and the chosen lr's first-seed run reused; or (`lr_selection="mean"`) by
the mean over every seed, each seed running the whole grid, which costs len(grid) times the
runs but does not let one seed's luck on val pick the lr. Label fractions are drawn by frame with
one label seed (`subset.choose_frames`), so every init and seed trains on the same frames. The
test split (whole streets the pre-training never saw, when the shards were converted with a
street-wise split) is scored at pixel level and, with the source root and the `index` column, at
point level.

Each run writes `OUT/runs/<protocol>/<fraction>/<init>/seed<S>-lr<LR>.json` when it ends; a run
whose file exists with the same settings is read instead of run again, so an interrupted
comparison resumes where it stopped. Results are the same to every digit for the same command
and thread count (`CompareConfig.threads`; another thread count sums floats in another order).
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from mf360._io import write_text_atomic
from mf360._lock import exclusive_folder
from mf360.finetune.data import LabelledSplit, ShardBatches
from mf360.finetune.encoder import BACKBONES
from mf360.finetune.evaluate import PointScorer, check_index, predict_batches
from mf360.finetune.init import (
    SCRATCH,
    InitResult,
    from_source,
    is_scratch,
    scratch_architecture,
)
from mf360.finetune.loop import FinetuneConfig, finetune
from mf360.finetune.metrics import SegScores, confusion_matrix, scores_from_confusion
from mf360.finetune.probe import ProbeConfig, encode_frames, predict_tokens, train_probe
from mf360.finetune.subset import FrameSubset, choose_frames
from mf360.labels.gather import point_pixels
from mf360.shards.normalize import NormStats

PROTOCOLS = ("linear", "finetune")
# How the lr of a cell is chosen on val: the first seed's score, or the mean over every seed.
LR_SELECTIONS = {
    "first-seed": "pixel mIoU on the val split with the first seed",
    "mean": "pixel mIoU on the val split, the mean over every seed",
}
JSON_NAME = "finetune_compare.json"
TABLE_NAME = "finetune_compare.md"
PLOT_NAME = "label_efficiency.png"
_EVAL_BATCH = 8
BACKBONE_TEXT = {
    "encoder": "the LiDAR encoder (`encoder`)",
    "fused": "the whole network up to the decoder norm, camera and fusion included (`fused`)",
}


class CompareError(ValueError):
    """A comparison that cannot run as asked; names the init, file or split."""


@dataclass(frozen=True)
class InitSpec:
    """A backbone to judge: a display name and "scratch", "scratch:RUN" (random weights of RUN's
    architecture) or a `mf360 train` checkpoint / RUN_DIR."""

    name: str
    source: str


@dataclass(frozen=True)
class ProtocolBudget:
    """The budget every run of one protocol gets, whatever its init and label fraction.

    Attributes:
        steps: optimiser steps per run.
        batch_size: frames per step (capped at the number of labelled frames of a fraction).
        lr_grid: base learning rates tried on val (the first seed), the best one is kept.
        warmup_steps: linear warm-up before the cosine.
        weight_decay: AdamW weight decay.
        layer_decay: layer-wise lr decay (fine-tuning; 1 = off).
        head_steps: fine-tuning: the first steps train the head only (LP-FT; 0 = off).
    """

    steps: int
    batch_size: int
    lr_grid: tuple[float, ...]
    warmup_steps: int = 0
    weight_decay: float = 0.05
    layer_decay: float = 1.0
    head_steps: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "lr_grid", tuple(sorted(float(lr) for lr in self.lr_grid)))
        if not 0 <= self.head_steps < self.steps:
            raise ValueError(f"head_steps ({self.head_steps}) must be in [0, steps={self.steps})")
        if self.steps < 1 or self.batch_size < 1 or not self.lr_grid or min(self.lr_grid) <= 0:
            raise ValueError(f"invalid ProtocolBudget: {self}")
        if not 0 < self.layer_decay <= 1 or self.warmup_steps < 0 or self.weight_decay < 0:
            raise ValueError(f"invalid ProtocolBudget: {self}")


# The default budgets (docs/finetune.md gives the measured cost): the probe trains one linear
# layer on stored tokens, so its grid is wide; fine-tuning trains everything, 0.75 per block.
LINEAR = ProtocolBudget(steps=300, batch_size=8, lr_grid=(1e-3, 1e-2, 1e-1), weight_decay=0.0)
FINETUNE = ProtocolBudget(
    steps=300, batch_size=4, lr_grid=(1e-3, 3e-3), warmup_steps=10, layer_decay=0.75
)


@dataclass(frozen=True)
class CompareConfig:
    """One comparison.

    Attributes:
        shards_dir: labelled shards (a `label` column) with train, val and test splits.
        out_dir: folder for the runs, the JSON, the table and the plot.
        inits: the encoders (names unique).
        protocols: any of "linear", "finetune".
        label_fractions: fractions of the labelled train frames, each in (0, 1].
        seeds: run seeds (head init, scratch encoder init, frame order).
        label_seed: the seed of the label-fraction subsets (the same frames for every run).
        linear, finetune: the protocols' budgets.
        lr_selection: "first-seed" (the first seed's val score picks the lr; the other seeds run
            at it only) or "mean" (every seed runs the grid; the mean val score picks).
        preset: the encoder size of the scratch init.
        backbone: "encoder" (the LiDAR encoder) or "fused" (the whole MAE up to the decoder norm,
            fed the camera image; `mf360.finetune.encoder`).
        train_split, val_split, test_split: where to train, to choose the lr, to score; without a
            val split (None) every lr grid must hold one lr.
        root: the source root the shards were converted from (point-level scores), or None.
        threads: torch threads during the comparison (fixed, so results repeat to every digit).
        device: torch device.
        allow_incomplete: read the shards of an interrupted conversion.
        jobs: runs at once, each in its own process with `threads` torch threads (1 = in this
            process); the results do not depend on it.
    """

    shards_dir: Path
    out_dir: Path
    inits: tuple[InitSpec, ...]
    protocols: tuple[str, ...] = PROTOCOLS
    label_fractions: tuple[float, ...] = (0.01, 0.1, 1.0)
    seeds: tuple[int, ...] = (0, 1, 2)
    label_seed: int = 0
    linear: ProtocolBudget = LINEAR
    finetune: ProtocolBudget = FINETUNE
    lr_selection: str = "first-seed"
    preset: str = "tiny"
    backbone: str = "encoder"
    train_split: str = "train"
    val_split: str | None = "val"
    test_split: str = "test"
    root: Path | None = None
    threads: int = 1
    device: str = "cpu"
    allow_incomplete: bool = False
    jobs: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "shards_dir", Path(self.shards_dir))
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        problems = []
        names = [i.name for i in self.inits]
        if (
            not names
            or len(set(names)) != len(names)
            or len({init_slug(n) for n in names}) != len(names)
        ):
            problems.append(f"inits need distinct names, got {names}")
        if not self.protocols or any(p not in PROTOCOLS for p in self.protocols):
            problems.append(f"protocols must be among {', '.join(PROTOCOLS)}, got {self.protocols}")
        if not self.label_fractions or any(not 0 < f <= 1 for f in self.label_fractions):
            problems.append(f"label fractions must be in (0, 1], got {self.label_fractions}")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            problems.append(f"seeds must be distinct, got {self.seeds}")
        if self.val_split is None and any(len(self.budget(p).lr_grid) > 1 for p in self.protocols):
            problems.append("choosing the lr from a grid needs a val split")
        if self.lr_selection not in LR_SELECTIONS:
            problems.append(
                f"lr_selection must be one of {', '.join(LR_SELECTIONS)}, got {self.lr_selection!r}"
            )
        if self.threads < 1 or self.jobs < 1:
            problems.append(f"threads and jobs must be >= 1, got {self.threads}, {self.jobs}")
        if self.backbone not in BACKBONES:
            problems.append(
                f"backbone must be one of {', '.join(BACKBONES)}, got {self.backbone!r}"
            )
        if problems:
            raise CompareError("; ".join(problems))

    def budget(self, protocol: str) -> ProtocolBudget:
        return self.linear if protocol == "linear" else self.finetune


@dataclass(frozen=True)
class ComparePlan:
    """The settings of a comparison that name no file or encoder (a preset, e.g. the demo's).

    Attributes: as `CompareConfig`'s.
    """

    protocols: tuple[str, ...] = PROTOCOLS
    label_fractions: tuple[float, ...] = (0.01, 0.1, 1.0)
    seeds: tuple[int, ...] = (0, 1, 2)
    label_seed: int = 0
    linear: ProtocolBudget = LINEAR
    finetune: ProtocolBudget = FINETUNE
    lr_selection: str = "first-seed"
    preset: str = "tiny"
    backbone: str = "encoder"
    train_split: str = "train"
    val_split: str | None = "val"
    test_split: str = "test"
    threads: int = 1

    def config(
        self,
        shards_dir: Path,
        out_dir: Path,
        inits: tuple[InitSpec, ...],
        root: Path | None = None,
        device: str = "cpu",
    ) -> CompareConfig:
        """This plan on these shards and encoders."""
        fields = {f: getattr(self, f) for f in self.__dataclass_fields__}
        return CompareConfig(shards_dir, out_dir, inits, root=root, device=device, **fields)


@dataclass(frozen=True)
class RunResult:
    """One run: val pixel mIoU (lr selection) and test scores.

    Attributes:
        key: the settings the run was made with (a result file is reused only for the same key).
        val_pixel_miou: pixel mIoU on the val split (None without one).
        test: `SegScores.to_dict()` of the test split's pixels ("pixel") and points ("point",
            None when not scored).
        seconds, cpu_seconds: wall and CPU time of the run (not part of the comparison's numbers;
            on a loaded machine the CPU time is the better guess of an idle run's wall time).
    """

    key: dict[str, Any]
    val_pixel_miou: float | None
    test: dict[str, Any]
    seconds: float
    cpu_seconds: float | None = None


@dataclass
class CompareResult:
    """What `run_comparison` wrote: the report (the JSON's contents), the table, the three paths."""

    report: dict[str, Any]
    table: str
    json_path: Path
    table_path: Path
    plot_path: Path
    runs_done: int = 0
    runs_reused: int = 0
    files: list[Path] = field(default_factory=list)


def name_inits(pairs: Sequence[tuple[str | None, str]]) -> tuple[InitSpec, ...]:
    """`InitSpec`s from (name or None, source) pairs; a missing name comes from the source.

    "scratch" and "scratch:RUN" are named "scratch"; a checkpoint by what it pre-trained:
    "LiDAR-only MAE" (`fusion="none"`) or "MaskedFusion360"; a name taken twice gets its
    folder in brackets.

    Raises:
        CheckpointError: a source that is no readable `mf360 train` checkpoint.
        CompareError: two inits with one name.
    """
    from mf360.train.checkpoint import load_checkpoint, resolve_checkpoint

    named = []
    for name, source in pairs:
        like = scratch_architecture(source)
        if name is None and like is not None:
            named.append((SCRATCH, resolve_checkpoint(like).parent.name, source))
        elif name is None and source != SCRATCH:
            path = resolve_checkpoint(source)
            fusion = load_checkpoint(path)["model_config"].get("fusion")
            base = "LiDAR-only MAE" if fusion == "none" else "MaskedFusion360"
            folder = path.parent.name
            named.append((base, folder, source))
        else:
            named.append((name or SCRATCH, None, source))
    bases = [b for b, _, _ in named]
    names = [f"{b} ({f})" if f is not None and bases.count(b) > 1 else b for b, f, _ in named]
    if len(set(names)) != len(names):
        raise CompareError(f"two inits share a name: {names}")
    return tuple(InitSpec(n, s) for n, (_, _, s) in zip(names, named, strict=True))


def fraction_key(fraction: float) -> str:
    """The JSON key and folder name of a label fraction: 0.01 -> "0.01", 1.0 -> "1"."""
    return format(float(fraction), "g")


def init_slug(name: str) -> str:
    """The folder of an init's runs under DIR/runs/<protocol>/<fraction>/: "scratch-LiDAR-arch"
    -> "scratch-lidar-arch"."""
    return "-".join("".join(c if c.isalnum() else " " for c in name.lower()).split()) or "init"


def lr_key(lr: float) -> str:
    """The lr as a run file's name writes it (seed<S>-lr<KEY>.json): 0.01 -> "0.01"."""
    return format(float(lr), "g")


def _nan_to_none(value: float) -> float | None:
    return None if value is None or math.isnan(value) else float(value)


def summarize(per_seed: dict[int, float | None]) -> dict[str, Any]:
    """{"mean", "std" (sample std, None under 2 values), "per_seed"} of one cell (None = not scored)."""
    values = np.array([v for v in per_seed.values() if v is not None], dtype=np.float64)
    mean = float(values.mean()) if values.size else None
    std = float(values.std(ddof=1)) if values.size > 1 else None
    return {"mean": mean, "std": std, "per_seed": {str(s): v for s, v in per_seed.items()}}


class _Splits:
    """The three splits, the class table, the label subsets and the test points (read once)."""

    def __init__(self, config: CompareConfig) -> None:
        from mf360.labels.classes import class_table
        from mf360.shards.manifest import manifest_projection

        self.config = config
        root, opts = config.shards_dir, config.allow_incomplete
        self.train = LabelledSplit(root, config.train_split, allow_incomplete=opts)
        self.test = LabelledSplit(root, config.test_split, allow_incomplete=opts)
        self.val = (
            None
            if config.val_split is None
            else LabelledSplit(root, config.val_split, allow_incomplete=opts)
        )
        for split in (self.train, self.val, self.test):
            if split is None:
                continue
            if not len(split):
                raise CompareError(f"{root}: split {split.split!r} has no frames")
        self.classes = class_table(self.train.manifest, [r.scan_file for r in self.train.rows])
        self.num_classes = self.classes.num_classes
        self.subsets: dict[float, FrameSubset] = {}
        for fraction in config.label_fractions:
            subset = choose_frames(self.train, self.num_classes, fraction, config.label_seed)
            if not subset.rows:
                raise CompareError(f"{root}: split {config.train_split!r} has no labelled pixel")
            self.subsets[fraction] = subset
        self.projection = manifest_projection(self.train.manifest)
        self.point_note = ""
        if not self.test.has_index:
            self.point_note = "the shards hold no `index` column (convert with --store-index)"
        elif config.root is None:
            self.point_note = "no source root given (the root the shards were converted from)"
        elif self.projection is None:
            self.point_note = "the shards were projected with ring rows"
        self._points: dict[int, tuple[np.ndarray, np.ndarray]] | None = None

    def present(self) -> dict[str, LabelledSplit]:
        """The splits in use by role: train, val (if any), test (two roles may share a split)."""
        roles = {"train": self.train, "val": self.val, "test": self.test}
        return {role: s for role, s in roles.items() if s is not None}

    def test_points(self) -> dict[int, tuple[np.ndarray, np.ndarray]] | None:
        """Test row -> ((N,) pixel of each point, (N,) point labels), read and checked once."""
        if self.point_note:
            return None
        if self._points is None:
            from mf360.labels.points import PointReader

            assert self.config.root is not None and self.projection is not None
            reader = PointReader(self.config.root)
            points: dict[int, tuple[np.ndarray, np.ndarray]] = {}
            for row, info in enumerate(self.test.rows):
                xyz, labels = reader.read(info.sequence, info.scan_file)
                pixels = point_pixels(self.projection, xyz)
                index = self.test.load([row])["index"][0]
                check_index(index, pixels, str(self.config.root / info.scan_file))
                points[row] = (pixels, labels)
            self._points = points
        return self._points


def _build(
    config: CompareConfig, splits: _Splits, init: InitSpec, head: str, seed: int
) -> tuple[InitResult, NormStats]:
    """The network of one run (head and scratch backbone seeded by `seed`) and its input statistics."""
    from mf360.model import get_config

    train, backbone = splits.train, config.backbone
    built = from_source(
        init.source, splits.num_classes,
        lambda: get_config(config.preset, lidar_size=train.shape, lidar_channels=len(train.lidar_channels)),
        head=head, seed=seed, backbone=backbone,  # type: ignore[arg-type]
    )  # fmt: skip
    size = tuple(built.net.config.encoder.lidar_size)
    if is_scratch(init.source):
        if built.net.needs_camera and init.source == SCRATCH:
            raise CompareError(
                "a fused backbone with a camera needs its architecture from a run: "
                "pass --init scratch:RUN (RUN: the fusion run it is compared with)"
            )
        _check_size(config, train, init, size, train.lidar_channels)
        return built, NormStats.from_manifest(train.manifest)
    if built.stats is None:
        raise CompareError(f"{init.source}: the checkpoint holds no normalisation statistics")
    stats = NormStats.from_dict(built.stats)
    _check_size(config, train, init, size, stats.lidar_channels)
    if built.net.needs_camera and not stats.has_camera:
        raise CompareError(f"{init.source}: the checkpoint holds no camera statistics")
    return built, stats


def _check_size(
    config: CompareConfig,
    train: LabelledSplit,
    init: InitSpec,
    size: tuple[int, ...],
    channels: Sequence[str],
) -> None:
    if size != train.shape or tuple(channels) != tuple(train.lidar_channels):
        raise CompareError(
            f"{init.source}: built for {size[0]} x {size[1]} panoramas of "
            f"{', '.join(channels)}; {config.shards_dir} holds {train.shape[0]} x "
            f"{train.shape[1]} of {', '.join(train.lidar_channels)}"
        )


def _loader(
    data: LabelledSplit, stats: NormStats, camera: bool
) -> Callable[[Sequence[int]], dict[str, Tensor]]:
    def load(rows: Sequence[int]) -> dict[str, Tensor]:
        return data.inputs(list(rows), stats, camera)

    return load


def _labels(data: LabelledSplit, rows: Sequence[int]) -> Tensor:
    return torch.from_numpy(data.load(list(rows))["label"].astype(np.int64))


def _score(
    data: LabelledSplit,
    preds: Tensor,
    num_classes: int,
    points: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> tuple[SegScores, SegScores | None]:
    """Pixel (and point) scores of (N, H, W) predictions of every frame of `data`, in row order."""
    conf = torch.zeros(num_classes, num_classes, dtype=torch.int64)
    scorer = PointScorer(num_classes) if points is not None else None
    for s in range(0, len(data), _EVAL_BATCH):
        rows = list(range(s, min(s + _EVAL_BATCH, len(data))))
        conf += confusion_matrix(_labels(data, rows), preds[s : s + len(rows)], num_classes)
        if scorer is not None and points is not None:
            for r in rows:
                scorer.add(preds[r].numpy(), *points[r])
    return scores_from_confusion(conf), scorer.scores() if scorer is not None else None


def _file_sha256(source: str) -> str | None:
    """SHA-256 of a checkpoint's bytes (None for scratch; scratch:RUN: RUN's, its architecture)."""
    if source == SCRATCH:
        return None
    from mf360.train.checkpoint import resolve_checkpoint

    digest = hashlib.sha256()
    with open(resolve_checkpoint(scratch_architecture(source) or source), "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _budget_key(budget: ProtocolBudget) -> dict[str, Any]:
    """The budget as a run key holds it; `head_steps` only when used, so the result files of runs
    made before the option existed stay valid."""
    out = asdict(budget)
    if not out["head_steps"]:
        del out["head_steps"]
    return out


def _digest(keys: Sequence[str]) -> str:
    return hashlib.sha256("\n".join(keys).encode()).hexdigest()


class _Comparison:
    def __init__(self, config: CompareConfig, say: Callable[[str], None]) -> None:
        self.config, self.say = config, say
        self.splits = _Splits(config)
        self.device = torch.device(config.device)
        self._ran: set[Path] = set()  # run files written by this comparison (here or in a worker)
        self._read: set[Path] = set()  # run files read
        self._features: dict[tuple[str, int], dict[str, Any]] = {}
        self._encoders: dict[tuple[str, int], Any] = {}
        # A result file is reused only for the same checkpoint bytes (a retrained RUN_DIR is not
        # the same init).
        self._source_sha = {i.name: _file_sha256(i.source) for i in config.inits}

    # -- one run ---------------------------------------------------------------------------

    def run_key(
        self, protocol: str, fraction: float, init: InitSpec, seed: int, lr: float
    ) -> dict[str, Any]:
        cfg = self.config
        key = {
            "protocol": protocol,
            "label_fraction": fraction,
            "init": init.name,
            "source": init.source,
            "source_sha256": self._source_sha[init.name],
            "preset": cfg.preset if init.source == SCRATCH else None,
            # Only when not the default, so result files made before the option stay valid.
            **({"backbone": cfg.backbone} if cfg.backbone != "encoder" else {}),
            "seed": seed,
            "lr": lr,
            "budget": _budget_key(cfg.budget(protocol)),
            "label_seed": cfg.label_seed,
            "train_frames_sha256": _digest(self.splits.subsets[fraction].keys),
            "threads": cfg.threads,
        }
        return json.loads(json.dumps(key))  # as a result file stores it (tuples as lists)

    def run_path(
        self, protocol: str, fraction: float, init: InitSpec, seed: int, lr: float
    ) -> Path:
        return (
            self.config.out_dir / "runs" / protocol / fraction_key(fraction) / init_slug(init.name)
            / f"seed{seed}-lr{lr_key(lr)}.json"
        )  # fmt: skip

    def run(
        self, protocol: str, fraction: float, init: InitSpec, seed: int, lr: float
    ) -> RunResult:
        key = self.run_key(protocol, fraction, init, seed, lr)
        path = self.run_path(protocol, fraction, init, seed, lr)
        stored = self._stored(path, key)
        if stored is not None:
            self._read.add(path)
            return stored
        if path.is_file():
            self.say(f"{path}: not a result of these settings, run again")
        start, cpu_start = time.perf_counter(), time.process_time()
        if protocol == "linear":
            val, test, test_points = self._linear(fraction, init, seed, lr)
        else:
            val, test, test_points = self._finetune(fraction, init, seed, lr, path.with_suffix(""))
        names = self.splits.classes.names
        result = RunResult(
            key,
            None if val is None else _nan_to_none(val.miou),
            {
                "pixel": test.to_dict(names),
                "point": test_points.to_dict(names) if test_points is not None else None,
            },
            time.perf_counter() - start,
            time.process_time() - cpu_start,
        )
        write_text_atomic(path, json.dumps(asdict(result), indent=1) + "\n")
        self._ran.add(path)
        return result

    @staticmethod
    def _stored(path: Path, key: dict[str, Any]) -> RunResult | None:
        """The result in `path` if it was made with the settings `key` (a file that is not
        such a result, e.g. truncated or edited by hand, is not: the run is made again)."""
        if not path.is_file():
            return None
        try:
            stored = json.loads(path.read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(stored, dict) or stored.get("key") != key:
            return None
        return RunResult(
            stored["key"],
            stored["val_pixel_miou"],
            stored["test"],
            stored["seconds"],
            stored.get("cpu_seconds"),
        )

    @property
    def done(self) -> int:
        """Runs this comparison ran."""
        return len(self._ran)

    @property
    def reused(self) -> int:
        """Runs read from the result files of an earlier comparison."""
        return len(self._read - self._ran)

    def _features_of(self, init: InitSpec, seed: int) -> dict[str, Tensor]:
        """Tokens of the frozen encoder for the train rows in use, all val and all test frames."""
        encoder_seed = seed if is_scratch(init.source) else 0  # a checkpoint's is seedless
        cache_key = (init.name, encoder_seed)
        if cache_key not in self._features:
            if not any(k[0] == init.name for k in self._features):
                self._features.clear()  # one init's tokens in memory at a time
                self._encoders.clear()
            built, stats = _build(self.config, self.splits, init, "linear", encoder_seed)
            encoder = built.net.encoder.to(self.device)
            sp, cam = self.splits, built.net.needs_camera
            train_rows = sorted({r for s in sp.subsets.values() for r in s.rows})
            self._encoders[cache_key] = encoder
            self._features[cache_key] = {
                "encoder_seed": encoder_seed,
                "train_rows": torch.tensor(train_rows),
                "train": encode_frames(encoder, _loader(sp.train, stats, cam), train_rows),
                "val": None
                if sp.val is None
                else encode_frames(encoder, _loader(sp.val, stats, cam), range(len(sp.val))),
                "test": encode_frames(encoder, _loader(sp.test, stats, cam), range(len(sp.test))),
            }
        return self._features[cache_key]

    def _linear(
        self, fraction: float, init: InitSpec, seed: int, lr: float
    ) -> tuple[SegScores | None, SegScores, SegScores | None]:
        sp, budget = self.splits, self.config.linear
        features = self._features_of(init, seed)
        position = {int(r): i for i, r in enumerate(features["train_rows"].tolist())}
        rows = sp.subsets[fraction].rows
        tokens = features["train"][[position[r] for r in rows]]
        probe = ProbeConfig(
            budget.steps, budget.batch_size, lr, min_lr=min(1e-6, lr),
            warmup_steps=budget.warmup_steps, weight_decay=budget.weight_decay, seed=seed,
        )  # fmt: skip
        encoder = self._encoders[(init.name, features["encoder_seed"])]
        head = train_probe(
            tokens, _labels(sp.train, rows), probe, sp.num_classes, encoder.config.patch_size,
            encoder.grid_size,
        )  # fmt: skip
        val = None
        if sp.val is not None:
            val, _ = _score(sp.val, predict_tokens(head, features["val"]), sp.num_classes)
        test, points = _score(
            sp.test, predict_tokens(head, features["test"]), sp.num_classes, sp.test_points()
        )
        return val, test, points

    def _finetune(
        self, fraction: float, init: InitSpec, seed: int, lr: float, run_dir: Path
    ) -> tuple[SegScores | None, SegScores, SegScores | None]:
        sp, budget = self.splits, self.config.finetune
        built, stats = _build(self.config, sp, init, "conv", seed)
        net = built.net.to(self.device)
        rows, cam = sp.subsets[fraction].rows, net.needs_camera
        batch = min(budget.batch_size, len(rows))
        batches = ShardBatches(sp.train, rows, batch, stats, seed=seed, camera=cam)
        config = FinetuneConfig(
            str(run_dir), total_steps=budget.steps, lr=lr, min_lr=min(1e-6, lr),
            weight_decay=budget.weight_decay, warmup_steps=budget.warmup_steps,
            layer_decay=budget.layer_decay, head_steps=budget.head_steps, log_every=budget.steps,
            overwrite=True,
        )  # fmt: skip
        extra = {
            "stats": stats.to_dict(),
            "stats_from": built.source,
            "classes": sp.classes.to_dict(),
            "label_fraction": fraction,
            "label_seed": self.config.label_seed,
            "seed": seed,
        }
        net = finetune(net, batches, config, built.source, extra).net

        def preds(data: LabelledSplit) -> Tensor:
            ordered = ShardBatches(
                data, range(len(data)), _EVAL_BATCH, stats, shuffle=False, drop_last=False,
                camera=cam,
            )  # fmt: skip
            return torch.cat([p for _, p in predict_batches(net, ordered(0))])

        val = None if sp.val is None else _score(sp.val, preds(sp.val), sp.num_classes)[0]
        test, points = _score(sp.test, preds(sp.test), sp.num_classes, sp.test_points())
        return val, test, points

    # -- the whole comparison ----------------------------------------------------------------

    def _pickers(self) -> tuple[int, ...]:
        """The seeds whose val scores pick the lr."""
        cfg = self.config
        return cfg.seeds if cfg.lr_selection == "mean" else cfg.seeds[:1]

    def _choose(
        self, protocol: str, fraction: float, init: InitSpec
    ) -> tuple[dict[str, Any], dict[tuple[int, float], RunResult]]:
        """The lr choice of a cell on val (the first seed's score, or the mean over seeds), and
        the runs it was made from."""
        cfg = self.config
        grid = cfg.budget(protocol).lr_grid
        pickers = self._pickers()
        trials = {
            (s, lr): self.run(protocol, fraction, init, s, lr) for s in pickers for lr in grid
        }
        per_seed = {lr: [trials[(s, lr)].val_pixel_miou for s in pickers] for lr in grid}
        # A missing val score (no val frame of a class, or no val split) makes its lr's mean None.
        scores = [
            None if any(v is None for v in per_seed[lr]) else float(np.mean(per_seed[lr]))
            for lr in grid
        ]
        # The best val pixel mIoU; ties (and NaN) go to the smaller lr.
        ranked = [(-(s if s is not None else -math.inf), i) for i, s in enumerate(scores)]
        chosen = grid[min(ranked)[1]]
        selection: dict[str, Any] = {"grid": list(grid), "val_pixel_miou": scores, "chosen": chosen}
        if cfg.lr_selection == "mean":
            selection["seeds"] = list(pickers)
            selection["val_pixel_miou_per_seed"] = [per_seed[lr] for lr in grid]
        else:
            selection["seed"] = pickers[0]
        return selection, trials

    def cell(
        self, protocol: str, fraction: float, init: InitSpec
    ) -> tuple[dict[str, Any], dict[int, RunResult]]:
        """Pick the lr on val, run the seeds at it."""
        selection, trials = self._choose(protocol, fraction, init)
        chosen = selection["chosen"]
        runs = {
            seed: trials.get((seed, chosen)) or self.run(protocol, fraction, init, seed, chosen)
            for seed in self.config.seeds
        }
        return selection, runs

    def _cells(self) -> list[tuple[str, float, InitSpec]]:
        cfg = self.config
        # Grouped by init: a worker that runs one init after another keeps its probe tokens.
        return [(p, f, i) for p in cfg.protocols for i in cfg.inits for f in cfg.label_fractions]

    def run_in_workers(self) -> None:
        """Run every run the report needs in `jobs` processes, so that `report` only reads them.

        Two rounds: first the runs that pick the lrs (every cell's grid with the picking seeds),
        then, with the lrs chosen, the other seeds at them. The work of a run does not depend on
        the process it runs in, so the results are those of `jobs=1`.
        """
        cfg = self.config
        grid = {p: cfg.budget(p).lr_grid for p in cfg.protocols}
        picking = [
            (p, f, i, s, lr) for p, f, i in self._cells() for s in self._pickers() for lr in grid[p]
        ]
        self._in_workers(picking)
        rest = []
        for p, f, i in self._cells():
            chosen = self._choose(p, f, i)[0]["chosen"]
            rest += [(p, f, i, s, chosen) for s in cfg.seeds if s not in self._pickers()]
        self._in_workers(rest)

    def _in_workers(self, specs: list[tuple[str, float, InitSpec, int, float]]) -> None:
        todo = [s for s in specs if self._stored(self.run_path(*s), self.run_key(*s)) is None]
        if not todo:
            return
        # spawn, not fork: a forked child would inherit torch's thread pool and this process's locks.
        pool = ProcessPoolExecutor(
            min(self.config.jobs, len(todo)),
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_start,
            initargs=(self.config,),
        )
        try:
            futures = {pool.submit(_worker_run, spec): spec for spec in todo}
            for count, future in enumerate(as_completed(futures), 1):
                result, (protocol, fraction, init, seed, lr) = future.result(), futures[future]
                self._ran.add(self.run_path(protocol, fraction, init, seed, lr))
                val = "n/a" if result.val_pixel_miou is None else f"{result.val_pixel_miou:.3f}"
                self.say(
                    f"  run {count}/{len(todo)}: {protocol}, {fraction_key(fraction)} of the "
                    f"labels, {init.name}, seed {seed}, lr {lr:g}: val pixel mIoU {val}"
                )
        finally:
            # On an error: the runs not started are dropped, the running ones finish (their
            # files stay valid for a rerun).
            pool.shutdown(wait=True, cancel_futures=True)

    def report(self, started: float) -> dict[str, Any]:
        cfg, sp = self.config, self.splits
        results: dict[str, Any] = {}
        selection: dict[str, Any] = {}
        total = len(cfg.protocols) * len(cfg.label_fractions) * len(cfg.inits)
        count = 0
        for protocol in cfg.protocols:
            results[protocol], selection[protocol] = {}, {}
            for fraction in cfg.label_fractions:
                fk = fraction_key(fraction)
                results[protocol][fk], selection[protocol][fk] = {}, {}
                for init in cfg.inits:
                    count += 1
                    chosen, runs = self.cell(protocol, fraction, init)
                    selection[protocol][fk][init.name] = chosen
                    pixel = {s: r.test["pixel"]["miou"] for s, r in runs.items()}
                    cell = summarize(pixel)
                    point = None
                    if all(r.test["point"] is not None for r in runs.values()):
                        point = summarize({s: r.test["point"]["miou"] for s, r in runs.items()})
                    cell["point"] = point
                    results[protocol][fk][init.name] = cell
                    self.say(
                        f"[{count}/{total}] {protocol}, {fk} of the labels, {init.name}: lr "
                        f"{chosen['chosen']:g}, test pixel mIoU {_fmt(cell['mean'], cell['std'])}"
                    )
        return {
            "meta": {
                "shards_dir": str(cfg.shards_dir),
                "splits": {
                    "train": cfg.train_split,
                    "val": cfg.val_split,
                    "test": cfg.test_split,
                    "frames": {role: len(s) for role, s in sp.present().items()},
                    "sequences": {
                        role: sorted({r.sequence for r in s.rows})
                        for role, s in sp.present().items()
                    },
                },
                "inits": {i.name: i.source for i in cfg.inits},
                "preset_scratch": cfg.preset,
                "backbone": cfg.backbone,
                "protocols": list(cfg.protocols),
                "budgets": {p: asdict(cfg.budget(p)) for p in cfg.protocols},
                "heads": {"linear": "linear (per token, frozen backbone)", "finetune": "conv"},
                "label_fractions": [fraction_key(f) for f in cfg.label_fractions],
                "label_seed": cfg.label_seed,
                "labelled_frames": {fraction_key(f): len(s.rows) for f, s in sp.subsets.items()},
                "labelled_train_frames": len(next(iter(sp.subsets.values())).labelled),
                "seeds": list(cfg.seeds),
                "lr_selection": LR_SELECTIONS[cfg.lr_selection],
                "score": "mean / std (sample) / per_seed: test pixel mIoU; point: the same for points",
                "point_level": "computed" if not sp.point_note else f"skipped: {sp.point_note}",
                "classes": list(sp.classes.names),
                "threads": cfg.threads,
                "device": cfg.device,
                "torch": torch.__version__,
                "seconds": round(time.perf_counter() - started, 1),
            },
            "lr_selection": selection,
            "results": results,
        }


def _fmt(mean: float | None, std: float | None) -> str:
    if mean is None:
        return "n/a"
    return f"{mean:.3f}" + ("" if std is None else f" ± {std:.3f}")


def comparison_markdown(report: dict[str, Any]) -> str:
    """Markdown: per protocol, one row per init, one column per label fraction (test mIoU, mean ± std).

    The best mean of each column is bold; the chosen lr of each cell follows in a second table.
    """
    meta = report["meta"]
    backbone = meta.get("backbone", "encoder")
    lines = [
        f"Backbone: {BACKBONE_TEXT.get(backbone, backbone)}. "
        f"Test split `{meta['splits']['test']}` ({meta['splits']['frames']['test']} frames, "
        f"sequences {', '.join(meta['splits']['sequences']['test'])}); "
        + (
            f"lr chosen on `{meta['splits']['val']}`"
            if meta["splits"]["val"]
            else "one lr, no val split"
        )
        + f"; seeds {', '.join(map(str, meta['seeds']))} (mean ± sample "
        f"std); label seed {meta['label_seed']}; labelled train frames per fraction: "
        + ", ".join(f"{f}: {n}" for f, n in meta["labelled_frames"].items())
        + "."
    ]
    for protocol, by_fraction in report["results"].items():
        budget = meta["budgets"][protocol]
        fractions = list(by_fraction)
        inits = list(next(iter(by_fraction.values())))
        for level in ("pixel", "point"):
            cells = {
                (f, i): by_fraction[f][i] if level == "pixel" else by_fraction[f][i]["point"]
                for f in fractions
                for i in inits
            }
            if any(c is None for c in cells.values()):
                continue
            lines += [
                "",
                f"**{protocol}** ({budget['steps']} steps of {budget['batch_size']} frames, "
                f"layer decay {budget['layer_decay']}"
                + (
                    f", head only for the first {budget['head_steps']}"
                    if budget.get("head_steps")
                    else ""
                )
                + f"), test {level} mIoU:",
                "",
                "| init | " + " | ".join(f"{float(f):.0%} labels" for f in fractions) + " |",
                "|---|" + "---:|" * len(fractions),
            ]
            best = {
                f: max(
                    (cells[(f, i)]["mean"] for i in inits if cells[(f, i)]["mean"] is not None),
                    default=None,
                )
                for f in fractions
            }
            for init in inits:
                row = []
                for f in fractions:
                    text = _fmt(cells[(f, init)]["mean"], cells[(f, init)]["std"])
                    row.append(f"**{text}**" if cells[(f, init)]["mean"] == best[f] else text)
                lines.append(f"| {init} | " + " | ".join(row) + " |")
        chosen = report["lr_selection"][protocol]
        lines += [
            "",
            (
                f"{protocol}: base lr chosen on val ({meta['lr_selection']}) from "
                f"{budget['lr_grid']}: "
                if meta["splits"]["val"]
                else f"{protocol}: one lr, no val split: "
            )
            + "; ".join(
                f"{float(f):.0%}: " + ", ".join(f"{i} {chosen[f][i]['chosen']:g}" for i in inits)
                for f in fractions
            ),
        ]
    return "\n".join(lines)


_WORKER: _Comparison | None = None  # a worker process's comparison (`CompareConfig.jobs`)


def _worker_start(config: CompareConfig) -> None:
    global _WORKER
    torch.set_num_threads(config.threads)
    _WORKER = _Comparison(config, lambda line: None)


def _worker_run(spec: tuple[str, float, InitSpec, int, float]) -> RunResult:
    assert _WORKER is not None
    return _WORKER.run(*spec)


def run_comparison(
    config: CompareConfig, say: Callable[[str], None] | None = None
) -> CompareResult:
    """Run (or resume) every (protocol, fraction, init, seed) and write the JSON, table and plot.

    Args:
        config: the comparison.
        say: progress lines (one per finished cell, and with `jobs` one per finished run);
            None = silent.
    Returns:
        The report and where it went: OUT/finetune_compare.json, OUT/finetune_compare.md and
        OUT/label_efficiency.png.
    Raises:
        CompareError, LabelledDataError, CheckpointError: unusable shards, splits or inits
            (names the file).
        FolderInUseError: another process writes OUT.
    """
    from mf360._io import write_png
    from mf360.viz.label_efficiency import label_efficiency_figure

    say = say or (lambda line: None)
    out = config.out_dir
    # One writer per OUT (mf360._lock): two comparisons into one folder would run the same runs
    # twice and overwrite each other's report; for more cores, `jobs`.
    with exclusive_folder(out, "finetune-compare"):
        threads = torch.get_num_threads()
        torch.set_num_threads(config.threads)
        started = time.perf_counter()
        try:
            comparison = _Comparison(config, say)
            if config.jobs > 1:
                comparison.run_in_workers()
            report = json.loads(json.dumps(comparison.report(started)))  # as the JSON file reads
        finally:
            torch.set_num_threads(threads)
        table = comparison_markdown(report)
        json_path, table_path, plot_path = out / JSON_NAME, out / TABLE_NAME, out / PLOT_NAME
        write_text_atomic(json_path, json.dumps(report, indent=1) + "\n")
        write_text_atomic(table_path, table + "\n")
        write_png(plot_path, label_efficiency_figure(report))
    return CompareResult(
        report, table, json_path, table_path, plot_path, comparison.done, comparison.reused
    )
