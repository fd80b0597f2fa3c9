"""A manifest's fields checked on load: types, bounds, safe paths, no shard listed twice.

A manifest is read from a folder or a URL that may come from someone else, so every field a
reader uses is checked before any reader uses it (`check_manifest`). The first problem found
is raised as one line naming the file and the field, in the manifest's own spelling
(``splits.train.shards[2].rows``), e.g.
``shards/manifest.json: splits.train.shards[2].rows is 'four', expected an integer``.

Bounds keep absurd values out of allocations: a tensor has at most `MAX_TENSOR_DIMS` axes of
1..`MAX_DIM` each and at most `MAX_TENSOR_ELEMENTS` elements (a 64 x 4096 panorama has 2^18;
`shape: [2**20, 2**20]` would have asked `train` for a 137 GB batch), a shard at most
`MAX_SHARD_ROWS` rows. Fields a reader does not use are left alone (a later mf360 may add some).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import numpy as np

from mf360.shards.paths import member_problem

MAX_DIM = 1 << 16
MAX_TENSOR_DIMS = 4
MAX_TENSOR_ELEMENTS = 1 << 26  # 256 MB of float32 for one tensor of one frame
MAX_SHARD_ROWS = 1 << 24
MAX_COUNT = 1 << 40  # frames, bytes, sums' counts
MAX_SPLITS = 64
DTYPES = ("float16", "float32", "float64", "uint8", "int8", "uint16", "int16", "int32", "int64")


class ManifestError(ValueError):
    """A manifest is missing, unreadable, or from an incompatible schema version; names the file.

    (Defined here, below `mf360.shards.manifest` and `mf360.shards.fs`, so that both raise it;
    `mf360.shards.manifest.ManifestError` is this class.)
    """


class ManifestFieldError(ValueError):
    """A manifest field has the wrong type or an absurd value; the text names the field."""


def _fail(field: str, what: str) -> ManifestFieldError:
    return ManifestFieldError(f"{field} {what}")


def _shown(value: Any) -> str:
    """`value` as the JSON spells it (null, true, "four"), cut to 40 characters."""
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _int(value: Any, field: str, low: int = 0, high: int = MAX_COUNT) -> int:
    # bool is an int in Python and a different type in JSON: `true` is no count.
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(field, f"is {_shown(value)}, expected an integer")
    if not low <= value <= high:
        raise _fail(field, f"is {value}, outside {low}..{high}")
    return value


def _type(value: Any, kind: type | tuple[type, ...], field: str, name: str) -> Any:
    if not isinstance(value, kind):
        raise _fail(field, f"is {_shown(value)}, expected {name}")
    return value


def _optional(raw: dict[str, Any], key: str, check: Callable[[Any, str], Any], field: str) -> None:
    if key in raw:
        check(raw[key], f"{field}.{key}" if field else key)


def _str(value: Any, field: str) -> str:
    return _type(value, str, field, "a string")


def _dict(value: Any, field: str) -> dict[str, Any]:
    return _type(value, dict, field, "an object")


def _list(value: Any, field: str) -> list[Any]:
    return _type(value, list, field, "a list")


def _tensor(value: Any, field: str) -> None:
    _dict(value, field)
    if "shape" not in value:
        raise _fail(f"{field}.shape", "is missing")
    shape = _list(value["shape"], f"{field}.shape")
    if not 1 <= len(shape) <= MAX_TENSOR_DIMS:
        raise _fail(f"{field}.shape", f"has {len(shape)} axes (1..{MAX_TENSOR_DIMS})")
    dims = [_int(d, f"{field}.shape[{i}]", 1, MAX_DIM) for i, d in enumerate(shape)]
    elements = int(np.prod(dims, dtype=np.int64))
    if elements > MAX_TENSOR_ELEMENTS:
        raise _fail(
            f"{field}.shape",
            f"is {dims}: {elements:,} elements per frame (at most {MAX_TENSOR_ELEMENTS:,})",
        )
    dtype = _str(value.get("dtype"), f"{field}.dtype")
    if dtype not in DTYPES:
        raise _fail(f"{field}.dtype", f"is {dtype!r}, expected one of {', '.join(DTYPES)}")


def _digests(value: Any, field: str) -> None:
    if value is None:
        return
    _dict(value, field)
    _optional(value, "algorithm", _str, field)
    _optional(value, "footer", _str, field)
    for key, each in (("row_group_ends", _int), ("row_groups", _str)):
        if key in value:
            items = _list(value[key], f"{field}.{key}")
            for i, item in enumerate(items):
                each(item, f"{field}.{key}[{i}]")


def _sums(value: Any, field: str) -> None:
    if value is not None:
        _dict(value, field)


def _dropped(value: Any, field: str) -> None:
    for reason, count in _dict(value, field).items():
        _int(count, f"{field}.{reason}")


def _entry(value: Any, field: str) -> str:
    _dict(value, field)
    if "file" not in value:
        raise _fail(f"{field}.file", "is missing")
    problem = member_problem(value["file"])
    if problem:
        raise _fail(f"{field}.file", problem)
    if "rows" not in value:
        raise _fail(f"{field}.rows", "is missing")
    _int(value["rows"], f"{field}.rows", 0, MAX_SHARD_ROWS)
    for key in ("row_groups", "bytes"):
        if key not in value:
            raise _fail(f"{field}.{key}", "is missing")
    _int(value["row_groups"], f"{field}.row_groups", 0, MAX_SHARD_ROWS)
    _int(value["bytes"], f"{field}.bytes")
    _optional(value, "sha256", _str, field)
    _optional(value, "frames_digest", _str, field)
    _optional(value, "digests", _digests, field)
    _optional(value, "skipped", _skipped, field)
    _optional(value, "lidar_sums", _sums, field)
    _optional(value, "camera_sums", _sums, field)
    _optional(value, "dropped_points", _dropped, field)
    return value["file"]


def _splits(value: Any, field: str) -> None:
    _dict(value, field)
    if len(value) > MAX_SPLITS:
        raise _fail(field, f"has {len(value)} splits (at most {MAX_SPLITS})")
    seen: dict[str, str] = {}
    for name, split in value.items():
        where = f"{field}.{name}"
        _dict(split, where)
        if "shards" not in split:
            raise _fail(f"{where}.shards", "is missing")
        shards = _list(split["shards"], f"{where}.shards")
        if "frames" not in split:
            raise _fail(f"{where}.frames", "is missing")
        _int(split["frames"], f"{where}.frames")
        for i, entry in enumerate(shards):
            at = f"{where}.shards[{i}]"
            file = _entry(entry, at)
            if file in seen:
                # The same file twice would train on it twice (and count its frames twice).
                raise _fail(f"{at}.file", f"{file!r} is listed twice (also as {seen[file]}.file)")
            seen[file] = at


def _skipped(value: Any, field: str) -> None:
    for i, item in enumerate(_list(value, field)):
        at = f"{field}[{i}]"
        _dict(item, at)
        for key, check in (("sequence", _str), ("frame", _int), ("reason", _str)):
            if key not in item:
                raise _fail(f"{at}.{key}", "is missing")
            check(item[key], f"{at}.{key}")


def _cameras(value: Any, field: str) -> None:
    _dict(value, field)
    if "names" in value:
        for i, name in enumerate(_list(value["names"], f"{field}.names")):
            _str(name, f"{field}.names[{i}]")


def _planned(value: Any, field: str) -> None:
    _dict(value, field)
    for key in ("shards", "frames"):
        _optional(value, key, _int, field)


def _number(value: Any, field: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise _fail(field, f"is {_shown(value)}, expected a finite number")


def _options(value: Any, field: str) -> None:
    _dict(value, field)
    for key in ("height", "width"):
        _optional(value, key, lambda v, f: _int(v, f, 1, MAX_DIM), field)
    for key in ("fov_up_deg", "fov_down_deg", "max_range_m"):
        if value.get(key) is not None:
            _number(value[key], f"{field}.{key}")
    for key in ("rows", "camera_mode"):
        _optional(value, key, _str, field)


def _bool(value: Any, field: str) -> None:
    if not isinstance(value, bool):
        raise _fail(field, f"is {_shown(value)}, expected true or false")


def check_manifest(raw: dict[str, Any]) -> None:
    """Check every field readers use (module docstring).

    Raises:
        ManifestFieldError: the first field that is wrong, named as in the JSON.
    """
    for key in ("mf360_version", "source_root", "options", "tensors", "splits", "skipped"):
        if key not in raw:
            raise _fail(key, "is missing")
    tensors = _dict(raw["tensors"], "tensors")
    if "range_m" not in tensors:
        raise _fail("tensors.range_m", "is missing (every dataset stores the range panorama)")
    for name, spec in tensors.items():
        _tensor(spec, f"tensors.{name}")
    if len(tensors["range_m"]["shape"]) != 2:
        raise _fail("tensors.range_m.shape", f"is {tensors['range_m']['shape']}, expected [H, W]")
    _splits(raw["splits"], "splits")
    _options(raw["options"], "options")
    _optional(raw, "stats", _dict, "")
    _optional(raw, "skipped", _skipped, "")
    _optional(raw, "cameras", _cameras, "")
    _optional(raw, "planned", _planned, "")
    _optional(raw, "complete", _bool, "")
    _optional(raw, "dropped_points", _dropped, "")
    _optional(raw, "source_root", _str, "")
    _optional(raw, "mf360_version", _str, "")
