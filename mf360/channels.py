"""The panorama channels, each declared once (docs/architecture.md, "How to add a channel").

A `Channel` says what one (H, W) panorama channel is (name, unit, dtype, continuous or
categorical, what it means) and how it is gathered from the scan: every channel takes the value
of the pixel's *winning point* (the nearest point, ties to the lower index: `Panorama.index`), so
range, intensity, height, labels and the point index always describe the same point. Everything
that needs the channel list reads it from here: the `Panorama` shape checks, the shard schema
(`mf360.shards.record.tensor_specs`), the normalisation statistics (continuous channels only),
the model's input channel count (continuous channels with `model_input`), the loader, the
pictures and the CLI choices.

A conversion stores the channels named in its options (default `DEFAULT_STORED`, the three LiDAR
channels); `label` (from per-point labels of the source) and `index` (the winning point's index,
to carry predictions back to points) are optional.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np


class Panorama(Protocol):
    """What a gather rule reads of a projected scan; `mf360.projection.spherical.Panorama` is one.

    Declared here, not imported, because the projection reads the channel list from this module.

    Attributes:
        valid: (H, W) bool, pixels with a point.
        index: (H, W) int64, the winning point of each pixel (-1 where empty).
        num_points: points of the scan that was projected.
    """

    valid: np.ndarray
    index: np.ndarray
    num_points: int


ChannelKind = Literal["continuous", "categorical"]
# gather(panorama, point_attrs) -> (H, W) array of the channel's dtype, `empty` where no point
# landed. `point_attrs` holds per-point arrays of the scan (one value per input point, in scan
# order): "points" (N, 4) x, y, z, intensity as projected, and whatever the source reads
# (e.g. "label": training ids).
GatherRule = Callable[[Panorama, Mapping[str, np.ndarray]], np.ndarray]

# Names a channel cannot take: the other columns of a shard and the keys of a loader batch.
RESERVED_NAMES = frozenset(
    {"camera", "camera_valid", "lidar", "valid", "sample_id", "frame", "sequence", "points"}
)


class ChannelError(ValueError):
    """An unknown channel, a bad declaration, or point attributes a gather rule cannot use."""


@dataclass(frozen=True)
class Channel:
    """One panorama channel.

    Attributes:
        name: column name in shards and attribute name in batches; carries the unit (`range_m`).
        unit: physical unit ("m", "deg", "1" for as recorded / dimensionless, "" for ids).
        dtype: numpy dtype name of the stored (H, W) array, e.g. "float32", "uint8".
        kind: "continuous" (has mean / std statistics, may be a model input) or "categorical"
            (ids: never normalised, never interpolated, never fed to the MAE).
        doc: one line for the schema metadata and docs/format.md.
        gather: how the (H, W) array is taken from the winning point (see `GatherRule`).
        empty: value of pixels without a point.
        model_input: a continuous channel the MAE takes as input (and reconstructs).
    """

    name: str
    unit: str
    dtype: str
    kind: ChannelKind
    doc: str
    gather: GatherRule
    empty: float | int
    model_input: bool = False

    def __post_init__(self) -> None:
        if not self.name.isidentifier() or self.name in RESERVED_NAMES:
            raise ChannelError(f"channel name {self.name!r} is not an identifier or is reserved")
        if self.kind not in ("continuous", "categorical"):
            raise ChannelError(f"{self.name}: kind must be continuous or categorical")
        if self.model_input and self.kind != "continuous":
            raise ChannelError(f"{self.name}: only a continuous channel can be a model input")
        np.dtype(self.dtype)  # a TypeError for an unknown dtype name

    def describe(self) -> dict[str, Any]:
        """The declaration without the rule (JSON values), as the schema metadata and the
        manifest record it."""
        return {
            "name": self.name,
            "unit": self.unit,
            "dtype": self.dtype,
            "kind": self.kind,
            "doc": self.doc,
            "empty": self.empty,
            "model_input": self.model_input,
        }

    @property
    def quantity(self) -> str:
        """The name without its unit suffix: "range" for range_m, "intensity" for intensity."""
        suffix = f"_{self.unit}"
        return self.name[: -len(suffix)] if self.unit and self.name.endswith(suffix) else self.name

    @property
    def axis_label(self) -> str:
        """Colour-bar / axis label with the unit: "range [m]", "intensity"."""
        return f"{self.quantity} [{self.unit}]" if self.unit not in ("", "1") else self.quantity

    @property
    def description(self) -> str:
        """One line for pictures: "range: 3-D range of the nearest point in metres; ..."."""
        return f"{self.quantity}: {self.doc}"

    @property
    def masked_mae_metric(self) -> str:
        """Name of its evaluation metric, the MAE over masked valid pixels: "range_mae_masked_m"."""
        unit = f"_{self.unit}" if self.unit not in ("", "1") else ""
        return f"{self.quantity}_mae_masked{unit}"

    def gather_from(self, pano: Panorama, point_attrs: Mapping[str, np.ndarray]) -> np.ndarray:
        """The (H, W) channel of one projected scan, checked against the declaration.

        Raises:
            ChannelError: the rule failed or gave another shape / dtype (without the channel's
                name: `gather_channels` adds it).
        """
        out = np.asarray(self.gather(pano, point_attrs))
        if out.shape != pano.valid.shape or out.dtype != np.dtype(self.dtype):
            raise ChannelError(
                f"gather gave {out.dtype}{out.shape}, declared {self.dtype}{pano.valid.shape}"
            )
        return out


@dataclass(frozen=True)
class PanoramaField:
    """Gather rule of a channel the projection itself computes: the `Panorama` attribute `name`."""

    name: str

    def __call__(self, pano: Panorama, point_attrs: Mapping[str, np.ndarray]) -> np.ndarray:
        return getattr(pano, self.name)


@dataclass(frozen=True)
class WinningPoint:
    """Gather rule: the per-point attribute `attr` of each pixel's winning point, `empty` elsewhere.

    Attributes:
        attr: key of `point_attrs` holding (N,) values, one per scan point.
        dtype: dtype of the result; values must fit it exactly.
        empty: value of empty pixels.
        column: for a (N, K) attribute, the column to take (e.g. 2 for z of "points").
    """

    attr: str
    dtype: str
    empty: float | int
    column: int | None = None

    def __call__(self, pano: Panorama, point_attrs: Mapping[str, np.ndarray]) -> np.ndarray:
        if self.attr not in point_attrs:
            have = ", ".join(sorted(point_attrs)) or "none"
            raise ChannelError(
                f"needs the per-point attribute {self.attr!r} (the frame has {have})"
            )
        values = np.asarray(point_attrs[self.attr])
        if self.column is not None:
            values = values[:, self.column]
        if values.ndim != 1 or values.shape[0] != pano.num_points:
            raise ChannelError(
                f"{self.attr}: {values.shape} values for a scan of {pano.num_points} points "
                "(need one per point)"
            )
        out = np.full(pano.index.shape, self.empty, dtype=self.dtype)
        winners = values[pano.index[pano.valid]]
        cast = winners.astype(self.dtype)
        if cast.dtype.kind in "iu" and not np.array_equal(cast, winners):
            raise ChannelError(f"{self.attr}: values do not fit {self.dtype}")
        out[pano.valid] = cast
        return out


def _declare(*channels: Channel) -> dict[str, Channel]:
    return {c.name: c for c in channels}


# The registry, in the order channels appear everywhere (shards, model input, pictures).
CHANNELS: dict[str, Channel] = _declare(
    Channel(
        "range_m",
        "m",
        "float32",
        "continuous",
        "3-D range of the nearest point in metres; 0 = empty pixel",
        PanoramaField("range_m"),
        0.0,
        model_input=True,
    ),
    Channel(
        "intensity",
        "1",
        "float32",
        "continuous",
        "reflectance as recorded by the sensor (0..1); 0 where empty",
        PanoramaField("intensity"),
        0.0,
        model_input=True,
    ),
    Channel(
        "height_m",
        "m",
        "float32",
        "continuous",
        "z of the point in the Velodyne frame, metres; 0 where empty",
        PanoramaField("height_m"),
        0.0,
        model_input=True,
    ),
    Channel(
        "label",
        "",
        "uint8",
        "categorical",
        "training class id of the point (trainId + 1); 0 = unlabelled / ignore / empty",
        WinningPoint("label", "uint8", 0),
        0,
    ),
    Channel(
        "index",
        "",
        "int32",
        "categorical",
        "index of the point in the source scan; -1 = empty pixel",
        PanoramaField("index"),
        -1,
    ),
)

# The MAE's input channels (continuous, model_input), in registry order.
LIDAR_INPUT: tuple[str, ...] = tuple(
    c.name for c in CHANNELS.values() if c.kind == "continuous" and c.model_input
)
# What a conversion stores unless told otherwise.
DEFAULT_STORED: tuple[str, ...] = LIDAR_INPUT


def channel(name: str) -> Channel:
    """The declaration of `name`; ChannelError naming the known ones for an unknown name."""
    try:
        return CHANNELS[name]
    except KeyError:
        raise ChannelError(f"unknown channel {name!r}; known: {', '.join(CHANNELS)}") from None


def register_channel(declaration: Channel) -> Channel:
    """Add a channel to the registry (after the declared ones); refuses a name already taken.

    The module that calls this (a plugin module, registering its channels when imported) is
    recorded: conversion workers import it by name when they start (`plugin_modules`), so its
    channels exist there too. A channel registered from `__main__` exists in this process only.
    """
    if declaration.name in CHANNELS:
        raise ChannelError(f"channel {declaration.name!r} is already declared")
    CHANNELS[declaration.name] = declaration
    module = sys._getframe(1).f_globals.get("__name__", "__main__")
    if module != "__main__":
        _PLUGINS[declaration.name] = module
    return declaration


def unregister_channel(name: str) -> None:
    """Remove a channel added with `register_channel` (the declared ones stay)."""
    if name in _DECLARED:
        raise ChannelError(f"channel {name!r} is declared in mf360/channels.py; it cannot go")
    CHANNELS.pop(name, None)
    _PLUGINS.pop(name, None)


def plugin_modules(names: Iterable[str]) -> tuple[str, ...]:
    """The modules that registered the channels `names` (sorted, each once; none for declared ones).

    A worker process imports them by name before its first frame (`import_plugins`).
    """
    return tuple(sorted({_PLUGINS[n] for n in names if n in _PLUGINS}))


def import_plugins(modules: Iterable[str]) -> None:
    """Import the plugin modules `modules` by name (each registers its channels when imported)."""
    for module in modules:
        if module not in sys.modules:
            importlib.import_module(module)


# Channel name -> the module that registered it at run time.
_PLUGINS: dict[str, str] = {}


_DECLARED = frozenset(CHANNELS)


def ordered(names: Iterable[str]) -> tuple[str, ...]:
    """Known channel names in registry order, each once (ChannelError for an unknown one)."""
    wanted = set(names)
    for name in wanted:
        channel(name)
    return tuple(name for name in CHANNELS if name in wanted)


def continuous(names: Iterable[str]) -> tuple[str, ...]:
    """The continuous channels among `names` (the ones with statistics), in registry order."""
    return tuple(n for n in ordered(names) if CHANNELS[n].kind == "continuous")


def model_inputs(names: Iterable[str]) -> tuple[str, ...]:
    """The model-input channels among `names` (the loader's stacked `lidar`), in registry order."""
    return tuple(n for n in continuous(names) if CHANNELS[n].model_input)


def panorama_fields() -> tuple[str, ...]:
    """Channels the projection computes itself (attributes of `Panorama`)."""
    return tuple(c.name for c in CHANNELS.values() if isinstance(c.gather, PanoramaField))


def parse_channel_list(text: str) -> tuple[str, ...]:
    """Comma-separated channel names (CLI) -> registry order; ChannelError for unknown names."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ChannelError("give at least one channel")
    return ordered(names)


def gather_channels(
    pano: Panorama, point_attrs: Mapping[str, np.ndarray], names: Iterable[str]
) -> dict[str, np.ndarray]:
    """The (H, W) arrays of the channels `names` for one projected scan.

    Args:
        pano: the projection of the scan.
        point_attrs: per-point arrays of the scan (see `GatherRule`); channels the projection
            computes need none.
        names: channels to gather (any order; the result is in registry order).
    Returns:
        {name: (H, W) array of the declared dtype}, `empty` at pixels without a point.
    Raises:
        ChannelError: an unknown channel, or a rule whose per-point attribute is missing or has
            the wrong length.
    """
    out = {}
    for name in ordered(names):
        try:
            out[name] = CHANNELS[name].gather_from(pano, point_attrs)
        except ChannelError as err:
            raise ChannelError(f"channel {name}: {err}") from None
    return out
