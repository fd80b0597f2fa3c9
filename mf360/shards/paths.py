"""Paths a manifest names stay inside their dataset.

A manifest is data from someone else: a shard entry's `file` is joined to the dataset folder
(or to the cache folder of a dataset URL, or to the URL itself) and then read, downloaded,
hard-linked or uploaded. A name such as ``../../.bashrc``, ``/etc/passwd``, ``..%2f..%2fx`` or
``..\\x`` would reach outside. As ``tar --no-absolute-names`` and the Hugging Face hub's
downloader do, mf360 refuses such a name before any byte is read or written, rather than
"cleaning" it: a dataset that needs one is not one mf360 wrote.

The lexical rule (`member_problem`) is an allow-list: a name is one to `MAX_DEPTH` components
separated by ``/``, each of ASCII letters, digits, ``_``, ``-`` and ``.``, not starting with a
dot (so no ``.`` or ``..``, no hidden file). That excludes absolute paths, backslashes, drive
letters and URL schemes (``:``), percent-encodings (``%``) that a URL layer could decode into a
separator, and control characters. The names mf360 writes (``train/shard-00000.parquet``) pass.
A name that passes can still lead out through a symlink inside the folder; `resolve_member`
resolves it and refuses a target outside the folder (``os.path.realpath``, as pip's wheel
unpacking does).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

MAX_DEPTH = 4  # components of a shard name: `split/shard-NNNNN.parquet` has 2
MAX_NAME_CHARS = 255
_COMPONENT = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]*")


class UnsafePathError(ValueError):
    """A path from a manifest leads outside its dataset; the message names the manifest and field."""


def member_problem(name: object) -> str | None:
    """Why `name` is not a safe relative path inside a dataset, or None when it is.

    Args:
        name: the value of a manifest's path field (any JSON value).
    """
    if not isinstance(name, str):
        return f"must be a relative path (a string), not {type(name).__name__}"
    if not name:
        return "is empty"
    if len(name) > MAX_NAME_CHARS:
        return f"is {len(name)} characters long (at most {MAX_NAME_CHARS})"
    shown = repr(name)
    if name.startswith("/"):
        return f"{shown} is an absolute path; it must be relative to the dataset folder"
    if "\\" in name:
        return f"{shown} holds a backslash; only '/' separates folders"
    if "%" in name:
        return f"{shown} holds a '%' (a URL-encoded character); write the name as it is"
    if ":" in name:
        return f"{shown} holds a ':' (a URL scheme or a drive letter)"
    parts = name.split("/")
    if any(p == ".." for p in parts):
        return f"{shown} has a '..' component, which leads out of the dataset folder"
    if len(parts) > MAX_DEPTH:
        return f"{shown} is {len(parts)} folders deep (at most {MAX_DEPTH})"
    for part in parts:
        if not _COMPONENT.fullmatch(part):
            return (
                f"{shown} has a component {part!r} that is not a plain file or folder name "
                "(letters, digits, '_', '-', '.', not starting with '.')"
            )
    return None


def check_member(name: object, where: str) -> str:
    """`name` when it is a safe relative path (`member_problem`), else UnsafePathError.

    Args:
        where: the manifest and field, e.g. "shards/manifest.json: splits.train.shards[0].file".
    """
    problem = member_problem(name)
    if problem:
        raise UnsafePathError(f"{where} {problem}")
    return name  # type: ignore[return-value]


def resolve_member(root: str | os.PathLike[str], name: str, where: str) -> Path:
    """`root / name` once it is known to lie inside `root` after every symlink is followed.

    Args:
        root: the dataset folder (or the cache folder of a dataset URL).
        name: the relative path from the manifest.
        where: the manifest and field, for the error.

    Raises:
        UnsafePathError: `name` fails `member_problem`, or a symlink leads outside `root`.
    """
    check_member(name, where)
    path = Path(root) / name
    base = Path(os.path.realpath(root))
    target = Path(os.path.realpath(path))
    if target != base and base not in target.parents:
        raise UnsafePathError(
            f"{where} {name!r} is a symlink to {target}, outside the dataset folder {base}; "
            "mf360 follows no link out of a dataset"
        )
    return path
