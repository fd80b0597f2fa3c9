"""Spherical projection of a LiDAR scan to range / intensity / height panoramas (docs/conventions.md).

Rows come from the elevation (`rows="elevation"`, the formula of record) or from the laser ring the
scan order reveals (`rows="ring"`, scan unfolding); columns always come from the azimuth. Points
outside the vertical FOV, at the origin or not finite are dropped and counted, never clamped. The
nearest point wins a pixel; among equal ranges, the lower point index.
"""

from __future__ import annotations

import functools
import math
import numbers
import os
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from types import ModuleType
from typing import Literal

import numpy as np

from mf360.channels import gather_channels, panorama_fields
from mf360.projection.pixels import (
    _LUT_BINS,
    column_of_yaw,
    compact_tables,
    pixel_ids,
    yaw_rad,
)
from mf360.projection.rings import unfold_rings

RowMode = Literal["elevation", "ring"]
_EMPTY_KEY = np.iinfo(np.uint64).max

# Which implementation `project` runs: "auto" (numba kernels when numba imports, else numpy),
# "numpy" (the reference), or "numba" (an ImportError without numba). Read at every call; the
# environment variable MF360_PROJECTION sets it for a whole run.
BACKEND: str = os.environ.get("MF360_PROJECTION", "auto")


@functools.cache
def _compiled_kernels() -> ModuleType | None:
    if sys.byteorder != "little":  # the kernel reads a point's z and intensity as one uint64
        return None
    try:
        from mf360.projection import _compiled
    except ImportError:
        return None
    return _compiled


def _kernels() -> ModuleType | None:
    """The numba kernels module for the current `BACKEND`, or None for the numpy path."""
    if BACKEND not in ("auto", "numpy", "numba"):
        raise ValueError(f"MF360_PROJECTION must be auto, numpy or numba, got {BACKEND!r}")
    if BACKEND == "numpy":
        return None
    kernels = _compiled_kernels()
    if kernels is None and BACKEND == "numba":
        raise ImportError("MF360_PROJECTION=numba, but numba cannot be imported")
    return kernels


def backend_in_use() -> str:
    """ "numba" or "numpy": what `project` runs now."""
    return "numpy" if _kernels() is None else "numba"


@dataclass(frozen=True, eq=False)
class Panorama:
    """One scan as H x W panoramas in physical units; row 0 is the highest elevation.

    The attributes below are the channels the projection computes (`PanoramaField` rules in
    mf360/channels.py); `channels()` gathers any registry channel through `index`.

    Attributes:
        range_m: (H, W) float32 3-D range of the winning point in metres, 0 where empty.
        intensity: (H, W) float32 intensity of the winning point as recorded, 0 where empty.
        height_m: (H, W) float32 z of the winning point in metres (Velodyne frame), 0 where empty.
        index: (H, W) int32 index of the winning point in the input scan, -1 where empty.
        valid: (H, W) bool, True where a point landed.
        num_points: number of input points.
        num_dropped_fov: points outside the vertical FOV (elevation rows only; 0 in ring mode).
        num_dropped_origin: points at the origin (r == 0).
        num_dropped_nonfinite: points with a NaN or infinite value (or a range beyond float32).
        row_mode: rows actually used, "elevation" or "ring".
        note: why ring rows fell back to elevation rows; empty otherwise.
    """

    range_m: np.ndarray
    intensity: np.ndarray
    height_m: np.ndarray
    index: np.ndarray
    valid: np.ndarray
    num_points: int
    num_dropped_fov: int
    num_dropped_origin: int
    num_dropped_nonfinite: int
    row_mode: RowMode
    note: str = ""

    def __post_init__(self) -> None:
        shape = self.valid.shape
        for name in panorama_fields():
            if getattr(self, name).shape != shape:
                raise ValueError(
                    f"Panorama.{name} has shape {getattr(self, name).shape}, valid has {shape}"
                )

    @classmethod
    def _filled(
        cls,
        channels: tuple[np.ndarray, ...],
        num_points: int,
        num_dropped_fov: int,
        num_dropped_origin: int,
        num_dropped_nonfinite: int,
    ) -> Panorama:
        """An elevation-row panorama of `_empty_channels` arrays, filled by the kernel: one (H, W)
        shape by construction, so it skips `__post_init__`'s check, which walks the channel
        registry. With the caches cold, as between scans, the checked keyword constructor costs
        ~55 us, this ~33 us (tests hold it to the checked panorama's fields and layout).

        Args:
            channels: range_m, intensity, height_m, index, valid (`_empty_channels`' order).
            num_points, num_dropped_fov, num_dropped_origin, num_dropped_nonfinite: the counts.
        """
        range_m, intensity, height_m, index, valid = channels
        pano = object.__new__(cls)
        fields = {
            "range_m": range_m,
            "intensity": intensity,
            "height_m": height_m,
            "index": index,
            "valid": valid,
            "num_points": num_points,
            "num_dropped_fov": num_dropped_fov,
            "num_dropped_origin": num_dropped_origin,
            "num_dropped_nonfinite": num_dropped_nonfinite,
            "row_mode": "elevation",
            "note": "",
        }
        object.__setattr__(pano, "__dict__", fields)  # frozen: the dataclass' own way in
        return pano

    def channels(
        self, names: Iterable[str], point_attrs: Mapping[str, np.ndarray] | None = None
    ) -> dict[str, np.ndarray]:
        """The registry channels `names` of this scan (`mf360.channels.gather_channels`).

        Args:
            names: channel names (mf360/channels.py).
            point_attrs: per-point arrays of the scan the rules need (e.g. "label"); the channels
                the projection computes need none.
        Returns:
            {name: (H, W) array of the channel's dtype}, in registry order.
        """
        return gather_channels(self, point_attrs or {}, names)

    @property
    def num_dropped(self) -> int:
        """Points dropped for any reason (FOV + origin + non-finite); occluded points are not dropped."""
        return self.num_dropped_fov + self.num_dropped_origin + self.num_dropped_nonfinite


@dataclass(frozen=True)
class SphericalProjection:
    """Projection of a scan to an H x W panorama.

    Attributes:
        height: panorama rows H.
        width: panorama columns W; column W / 2 looks forward (+x), column 0 straight back.
        fov_up_deg: elevation of the top edge of row 0, in degrees.
        fov_down_deg: elevation of the bottom edge of row H - 1, in degrees.
        rows: "elevation" (row from pitch) or "ring" (row from the laser ring in scan order, falling
            back to elevation rows when the scan does not show exactly `height` rings).
    """

    height: int = 64
    width: int = 1024
    fov_up_deg: float = 3.0
    fov_down_deg: float = -25.0
    rows: RowMode = "elevation"

    def __post_init__(self) -> None:
        for name in ("height", "width"):
            value = getattr(self, name)
            if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.height * self.width > np.iinfo(np.int32).max:
            raise ValueError(f"{self.height} x {self.width} pixels do not fit int32 pixel ids")
        up, down = self.fov_up_deg, self.fov_down_deg
        if not (math.isfinite(up) and math.isfinite(down) and -90.0 <= down < up <= 90.0):
            raise ValueError(
                f"need -90 <= fov_down_deg < fov_up_deg <= 90, got fov_up_deg={up!r}, fov_down_deg={down!r}"
            )
        if self.rows not in ("elevation", "ring"):
            raise ValueError(f"rows must be 'elevation' or 'ring', got {self.rows!r}")

    @property
    def fov_up_rad(self) -> float:
        return math.radians(self.fov_up_deg)

    @property
    def fov_down_rad(self) -> float:
        return math.radians(self.fov_down_deg)

    def project(self, points: np.ndarray) -> Panorama:
        """Project a scan; the result equals the float64 formula exactly (see `pixels.pixel_ids`).

        Runs the numba kernels of `_compiled` when numba is installed, else numpy (see `BACKEND`);
        both give the same panorama.

        Args:
            points: (N, 4) float32 x, y, z, intensity in the Velodyne frame (other real dtypes are
                cast to float32 first), in the order the scan stores them (ring mode needs it).
        Returns:
            The panorama; `index` maps each pixel back to its point.
        """
        points = _as_points(points)
        kernels = _kernels()
        if kernels is not None and self.rows == "elevation":
            return self._project_compiled(points, kernels)
        n, h, w = points.shape[0], self.height, self.width
        x, y, z, intensity = points.T  # (N,) strided views
        if kernels is not None:  # the same float64 operations, one compiled loop
            range_m = np.empty(n, np.float32)
            kernels.range_m(points, range_m)
        else:
            range_m = _range_m(x, y, z)
        if n and range_m.min() > 0 and range_m.max() < np.inf and np.isfinite(intensity).all():
            num_nonfinite = num_origin = 0  # the common case: no copies
            point_index = np.arange(n, dtype=np.uint64)
            kept = None
        else:  # min() / max() are NaN if any value is
            finite = np.isfinite(range_m) & np.isfinite(intensity)
            num_nonfinite = n - int(np.count_nonzero(finite))
            num_origin = int(np.count_nonzero(finite & (range_m == 0)))  # not counted twice
            kept = np.flatnonzero(finite & (range_m != 0))
            x, y, z, range_m = (np.take(a, kept) for a in (x, y, z, range_m))
            point_index = kept.astype(np.uint64)

        pix, row_mode, note = None, "elevation", ""
        if self.rows == "ring":
            pix, note = self._ring_pixels(x, y, z, range_m)
            row_mode = "ring" if pix is not None else "elevation"
        if pix is None:
            pix = pixel_ids(x, y, z, range_m, h, w, self.fov_up_rad, self.fov_down_rad)
        counts = {
            "num_points": n,
            "num_dropped_origin": num_origin,
            "num_dropped_nonfinite": num_nonfinite,
            "row_mode": row_mode,
            "note": note,
        }
        if kernels is not None:  # ring rows: the compiled nearest-wins and tail
            pano = _empty_channels(h, w)
            points = np.ascontiguousarray(points)
            keys = np.empty(h * w, np.uint64)
            num_fov = kernels.scatter(points, pix, range_m, point_index, keys, pano)
            return Panorama(*pano, num_dropped_fov=num_fov, **counts)

        num_fov = int(np.count_nonzero(pix < 0))
        # Nearest wins, ties to the lower index: minimise (float32 range bits, index) packed in a
        # uint64 (bits of a positive float32 sort like the value). The last slot collects pix == -1.
        key = range_m.view(np.uint32).astype(np.uint64)
        key <<= 32
        key |= point_index
        best = np.full(h * w + 1, _EMPTY_KEY, dtype=np.uint64)
        np.minimum.at(best, pix, key)
        index = (best[:-1] & 0xFFFFFFFF).astype(np.uint32).view(np.int32)  # empty -> -1
        # Gathers from arrays with a 0 appended: index -1 reads that 0, so empty pixels need no
        # masking afterwards (np.take: fast 1-D gathers).
        zero = np.float32(0)
        if kept is None:
            range_pad = np.append(range_m, zero)
        else:
            range_pad = np.zeros(n + 1, np.float32)
            range_pad[kept] = range_m
        channels = [
            np.take(a, index)
            for a in (range_pad, np.append(intensity, zero), np.append(points[:, 2], zero))
        ]
        return Panorama(
            range_m=channels[0].reshape(h, w),
            intensity=channels[1].reshape(h, w),
            height_m=channels[2].reshape(h, w),
            index=index.reshape(h, w),
            valid=(index >= 0).reshape(h, w),
            num_dropped_fov=num_fov,
            **counts,
        )

    @functools.cached_property
    def _tables(self) -> tuple[np.ndarray, np.ndarray]:
        """The compiled kernel's lookup tables (`pixels.compact_tables`), looked up once."""
        return compact_tables(self.height, self.width, self.fov_up_rad, self.fov_down_rad)

    @functools.cached_property
    def _kernel_args(self) -> tuple:
        """`_compiled.project_points`' `setup` tuple, worked out once."""
        h, w = self.height, self.width
        return (*self._tables, _LUT_BINS, h, w, self.fov_up_rad, self.fov_down_rad)

    def _project_compiled(self, points: np.ndarray, kernels: ModuleType) -> Panorama:
        """Elevation rows with the numba kernel: one pass over the points, two over the pixels.

        As little Python as possible: between the scans of a conversion or a benchmark other
        work evicts the interpreter's data from the caches, and each Python step then costs
        microseconds (tens of them in all, against ~1 ms of kernel).
        """
        points = np.ascontiguousarray(points)
        h, w = self.height, self.width
        pano = _empty_channels(h, w)
        keys = np.empty(h * w + 1, np.uint64)  # + the slot for dropped points
        num_fov, num_origin, num_nonfinite = kernels.project_points(
            points, self._kernel_args, keys, pano
        )
        return Panorama._filled(pano, points.shape[0], num_fov, num_origin, num_nonfinite)

    def _ring_pixels(
        self, x: np.ndarray, y: np.ndarray, z: np.ndarray, range_m: np.ndarray
    ) -> tuple[np.ndarray | None, str]:
        """Pixel ids with row = laser ring (row 0 the highest), or (None, why not)."""
        yaw = yaw_rad(x, y)
        sin_pitch = z.astype(np.float64) / range_m
        ring, reason = unfold_rings(yaw, sin_pitch, self.height, _kernels())
        if ring is not None and ring[-1] + 1 != self.height:
            ring, reason = None, f"found {ring[-1] + 1} rings, expected {self.height}"
        if ring is None:
            return None, f"ring rows unavailable: {reason}; rows from elevation"
        kernels = _kernels()
        if kernels is not None:  # the same sums in the same order
            first, last = kernels.end_ring_means(ring, sin_pitch)
        else:
            mean_sin_pitch = np.bincount(ring, weights=sin_pitch) / np.bincount(ring)
            first, last = mean_sin_pitch[0], mean_sin_pitch[-1]
        if first < last:  # scan stored bottom laser first
            ring = self.height - 1 - ring
        if kernels is not None:  # the same float64 operations, one compiled loop
            pix = np.empty(ring.shape[0], np.int32)
            kernels.ring_pixels(ring, yaw, self.width, pix)
            return pix, ""
        return (ring * self.width + column_of_yaw(yaw, self.width)).astype(np.int32), ""

    def unproject(self, panorama: Panorama) -> np.ndarray:
        """Points back from an elevation-row panorama: stored range along each pixel centre's direction.

        This is what a reconstructed panorama (no point indices) allows. The pixel centre is
        yaw = pi * (2 (col + 0.5) / W - 1), pitch = fov_up - (row + 0.5) * fov / H, so a point is
        recovered within range * (pi / W + fov / (2 H)) of where it was; `height_m` is not used.

        Args:
            panorama: a panorama of this projection's size with `row_mode == "elevation"`.
        Returns:
            (M, 4) float32 x, y, z, intensity in the Velodyne frame, valid pixels in row-major order.
        """
        if panorama.row_mode != "elevation":
            raise ValueError(
                "unproject needs elevation rows; a ring-row panorama has no fixed pitch per row"
            )
        xyz = self.unproject_pixels(panorama.range_m, panorama.valid)
        out = np.empty((xyz.shape[0], 4), dtype=np.float32)
        out[:, :3] = xyz
        out[:, 3] = panorama.intensity[panorama.valid]
        return out

    def unproject_pixels(self, range_m: np.ndarray, pixels: np.ndarray) -> np.ndarray:
        """(H, W) range in metres, (H, W) bool -> (M, 3) float64 x, y, z of those pixels (row-major).

        Each point lies at `range_m` along its pixel centre's direction (see `unproject`); this is
        the form a reconstruction, which has no `Panorama`, needs.
        """
        if pixels.shape != (self.height, self.width) or range_m.shape != pixels.shape:
            raise ValueError(
                f"arrays are {range_m.shape} / {pixels.shape}, this projection is {(self.height, self.width)}"
            )
        row, col = np.nonzero(pixels)
        r = range_m[row, col].astype(np.float64)
        yaw = np.pi * (2.0 * (col + 0.5) / self.width - 1.0)
        fov = self.fov_up_rad - self.fov_down_rad
        pitch = self.fov_up_rad - (row + 0.5) * fov / self.height
        return np.stack(
            [
                r * np.cos(pitch) * np.cos(yaw),
                -r * np.cos(pitch) * np.sin(yaw),  # yaw = -atan2(y, x)
                r * np.sin(pitch),
            ],
            axis=1,
        )


def _range_m(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N,) float32 3-D range: float32(sqrt(x^2 + y^2 + z^2)) evaluated in float64.

    Squares of float32 values are exact in float64 and cannot overflow; a range beyond float32
    becomes inf and the point counts as non-finite.
    """
    acc = x.astype(np.float64)
    acc *= acc
    for c in (y, z):
        c64 = c.astype(np.float64)
        c64 *= c64
        acc += c64
    np.sqrt(acc, out=acc)
    with np.errstate(over="ignore"):
        return acc.astype(np.float32)


def _empty_channels(height: int, width: int) -> tuple[np.ndarray, ...]:
    """(H, W) range_m, intensity, height_m (float32), index (int32), valid (bool), to be filled
    (`Panorama`'s field order)."""
    shape = (height, width)
    f32 = np.float32
    return (
        np.empty(shape, f32),
        np.empty(shape, f32),
        np.empty(shape, f32),
        np.empty(shape, np.int32),
        np.empty(shape, np.bool_),
    )


_FLOAT32 = np.dtype(np.float32)
_MAX_POINTS = np.iinfo(np.int32).max


def _as_points(points: np.ndarray) -> np.ndarray:
    """Check a scan's shape and dtype; returns (N, 4) float32."""
    if (  # the usual scan, checked with few steps (see `_project_compiled`)
        type(points) is np.ndarray
        and points.dtype is _FLOAT32
        and points.ndim == 2
        and points.shape[1] == 4
        and points.shape[0] <= _MAX_POINTS
    ):
        return points
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points must be (N, 4) x, y, z, intensity, got shape {points.shape}")
    if points.dtype.kind not in "fiu":
        raise ValueError(f"points must be real numbers, got dtype {points.dtype}")
    if points.shape[0] > _MAX_POINTS:
        raise ValueError(f"{points.shape[0]} points exceed int32 point indices")
    return points.astype(np.float32, copy=False)
