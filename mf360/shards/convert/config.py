"""The options of a conversion, its errors, and the checks of the split options."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mf360.channels import DEFAULT_STORED
from mf360.datasets.base import FrameSource
from mf360.shards.record import DEFAULT_TENSOR_ENCODING, TENSOR_ENCODINGS, check_stored_channels

# Options that change no byte of the output, so a resumed job may use other values.
_RUNTIME_OPTIONS = ("workers", "strict", "overwrite", "force", "max_skip_fraction")


class ConvertError(RuntimeError):
    """The conversion cannot start or continue (bad root, changed options, ...); names the path."""


class ConvertOptionError(ConvertError, ValueError):
    """The split options contradict each other or the dataset (a usage error, not a data error)."""


# paper: the dataset's test sequences as test, val drawn per frame from the others (KITTI-360's
# default); official: the dataset's own split of its sequences (SemanticKITTI's default);
# sequences: explicit lists.
SPLIT_RULES = ("paper", "official", "sequences")
SPLIT_LISTS = {"train": "train_sequences", "val": "val_sequences", "test": "test_sequences"}
# How `check_split_options` names things; the CLI passes its own option names instead.
FIELD_NAMES = {"split": "split=", **{f: f for f in SPLIT_LISTS.values()}, "sequences": "sequences"}


def check_split_options(
    split: str,
    split_lists: Mapping[str, Sequence[str]],
    sequences: Sequence[str] = (),
    available: Sequence[str] | None = None,
    names: Mapping[str, str] = FIELD_NAMES,
) -> None:
    """Refuse split options that would be ignored, overlap, or name no sequence of the root.

    Args:
        split: one of `SPLIT_RULES`.
        split_lists: each `SPLIT_LISTS` field -> its sequences (`ConvertConfig.train_sequences`, ...).
        sequences: `ConvertConfig.sequences` (the partition to convert; empty = all).
        available: the root's sequences (`Kitti360Root.sequences()`); None skips that check.
        names: display name of `split`, `sequences` and each `SPLIT_LISTS` field (for `split` a
            prefix of the value, e.g. "--split ").

    Raises:
        ConvertOptionError: naming the option and the sequences concerned.
    """
    shown = names["split"]
    if split not in SPLIT_RULES:
        raise ConvertOptionError(f"{shown}{split} is not one of: {', '.join(SPLIT_RULES)}")
    if split != "sequences":
        for name, members in split_lists.items():
            if members:
                raise ConvertOptionError(
                    f"{names[name]} applies only to {shown}sequences "
                    f"(with {shown}{split} it would be ignored)"
                )
    elif not any(split_lists.values()):
        raise ConvertOptionError(
            f"{shown}sequences needs at least one of " + ", ".join(names[n] for n in split_lists)
        )
    seen: dict[str, str] = {}
    for name, members in split_lists.items():
        for sequence in members:
            if sequence in seen:
                raise ConvertOptionError(
                    f"sequence {sequence} is in both {names[seen[sequence]]} and {names[name]}; "
                    "a sequence belongs to one split"
                )
            seen[sequence] = name
    if available is None:
        return
    for name, members in (*split_lists.items(), ("sequences", sequences)):
        unknown = sorted(set(members) - set(available))
        if unknown:
            raise ConvertOptionError(
                f"{names[name]}: no sequence {', '.join(unknown)} in the root; "
                f"it has {', '.join(available) or 'none'}"
            )


@dataclass(frozen=True)
class ConvertConfig:
    """Every option of a conversion. All but the `_RUNTIME_OPTIONS` are recorded and checked on resume.

    `max_skip_fraction`: the conversion fails (after writing everything) when more than this share
    of the planned frames was skipped for one and the same reason, or when no frame was converted.
    `force`: allow OUT inside the source root.
    """

    root: Path
    out_dir: Path
    dataset: str = "auto"  # a name of `mf360.datasets.SOURCES`, or auto: detected from the layout
    height: int = 64
    width: int = 1024
    fov_up_deg: float = 3.0
    fov_down_deg: float = -25.0
    rows: str = "elevation"
    camera_mode: str = "crop"
    cameras: tuple[str, ...] | None = None  # None: the source's default (KITTI-360 the fish-eyes)
    # Registry channels stored (mf360/channels.py); None: range_m, intensity, height_m, plus
    # `label` when the source has labels (`for_source`). `store_index` adds `index` to either.
    channels: tuple[str, ...] | None = None
    camera_scale: int = 1
    assumed_depth_m: float = 10.0
    ego_mask_dir: Path | None = None
    split: str | None = None  # one of SPLIT_RULES; None: the source's default (`for_source`)
    val_fraction: float = 6 / 76
    train_sequences: tuple[str, ...] = ()
    val_sequences: tuple[str, ...] = ()
    test_sequences: tuple[str, ...] = ()
    sequences: tuple[str, ...] = ()  # convert only these (a partition of a bigger job); empty = all
    seed: int = 0
    rows_per_shard: int = 256
    row_group_size: int = 16
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)
    strict: bool = False
    overwrite: bool = False
    force: bool = False
    max_skip_fraction: float = 0.5
    store_index: bool = False  # also store the `index` channel (the winning point of each pixel)
    # How tensor columns are stored (mf360.shards.record.TENSOR_ENCODINGS): array (nested
    # fixed-size lists other tools read as arrays; the default) or binary (fixed_size_binary).
    tensor_encoding: str = DEFAULT_TENSOR_ENCODING

    def recorded_options(self) -> dict[str, Any]:
        """The options that define the output, as JSON-able values."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name in _RUNTIME_OPTIONS or f.name in ("root", "out_dir"):
                continue
            if f.name == "tensor_encoding" and self.tensor_encoding == "binary":
                continue  # unrecorded: outputs of versions where binary was the default resume
            value = getattr(self, f.name)
            out[f.name] = (
                list(value)
                if isinstance(value, tuple)
                else (str(value) if isinstance(value, Path) else value)
            )
        return out

    def split_lists(self) -> dict[str, tuple[str, ...]]:
        """Each `SPLIT_LISTS` field -> its sequences."""
        return {name: getattr(self, name) for name in SPLIT_LISTS.values()}

    def __post_init__(self) -> None:
        if self.tensor_encoding not in TENSOR_ENCODINGS:
            raise ConvertOptionError(
                f"tensor encoding {self.tensor_encoding!r} is not one of: {', '.join(TENSOR_ENCODINGS)}"
            )
        if self.split is not None or any(self.split_lists().values()):
            check_split_options(self.split or "paper", self.split_lists())
        if self.channels is not None:
            channels = (*self.channels, "index") if self.store_index else self.channels
            try:
                object.__setattr__(self, "channels", check_stored_channels(channels))
            except ValueError as err:
                raise ConvertOptionError(str(err)) from None

    def for_source(self, source: FrameSource) -> ConvertConfig:
        """This config with the defaults that depend on the dataset filled in from `source`.

        The `label` channel is stored by default when any sequence of the root has label files
        (all of the root's, not only the converted ones: partitions of one root agree).
        """
        channels = self.channels
        if channels is None:
            labelled = source.class_map is not None and source.has_labels(source.sequences())
            channels = (*DEFAULT_STORED, *(("label",) if labelled else ()))
        return dataclasses.replace(
            self,
            dataset=source.name,
            split=source.default_split if self.split is None else self.split,
            cameras=source.default_cameras if self.cameras is None else self.cameras,
            channels=channels,
        )


@dataclass(frozen=True)
class Skip:
    """A frame that was not converted, and why."""

    sequence: str
    frame: int
    reason: str

    def to_json(self) -> dict[str, Any]:
        return {"sequence": self.sequence, "frame": self.frame, "reason": self.reason}
