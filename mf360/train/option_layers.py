"""A run's options from layers: defaults < a resumed run < `--config FILE` < the command line.

`mf360 train` and `mf360 finetune` both take their options this way (the click side, which
options the user gave and the messages in option names, is mf360/cli/option_layers.py):

1. the defaults (`TrainConfig`'s fields; `mf360 finetune`'s click defaults);
2. on resume, the stored run: a section of RUN_DIR/config.json (`train` for `mf360 train`,
   `options` for `mf360 finetune`);
3. a config file (`--config FILE`): a run's config.json or a flat JSON object of the same keys;
4. the options given on the command line.

Each later layer wins where it sets a key. On resume, layers 3 and 4 are checked against layer 2
with `ResumeRules`: a key that fixes what the run computes (model, data stream, optimiser,
schedule shape) may not change; a key that sets how long it goes (`epochs`, `max_steps`) may, and
is reported; everything else (device, validation, logging, where the data lives) changes freely.
The library works in the keys of the stored sections; the CLI maps them to option names in its
messages.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

RUN_CONFIG_NAME = "config.json"


class RunConfigError(ValueError):
    """A config file or a stored run config cannot be used; names the file and the key."""


@dataclass(frozen=True)
class Conflict:
    """A field whose given value differs from the stored run's.

    Attributes:
        key: the config dataclass's field name.
        stored: the stored run's value (JSON form); given: the value asked for now.
    """

    key: str
    stored: Any
    given: Any


class ResumeConflictError(RunConfigError):
    """A resumed run was asked to change fields that fix what the run computes."""

    def __init__(
        self, run_config: Path, conflicts: Sequence[Conflict], sources: Mapping[str, str]
    ) -> None:
        self.run_config = run_config
        self.conflicts = list(conflicts)
        self.sources = dict(sources)  # field -> "file" | "option": where the new value came from
        changed = "; ".join(f"{c.key}: {c.stored!r} -> {c.given!r}" for c in self.conflicts)
        super().__init__(
            f"{run_config}: a resumed run keeps the options that fix what it computes; changed "
            f"{changed} (start a new run in another RUN_DIR to change them)"
        )


@dataclass(frozen=True)
class ResumeRules:
    """What a resumed run may change, by key of its stored options.

    Attributes:
        fixed: keys that fix what the run computes; changing one is a `ResumeConflictError`.
        length: keys that set how long the run goes; they may change (the schedule is
            re-planned over the new length), and `MergedConfig.length_changes` lists them.
        actions: keys that say what to do with RUN_DIR (resume, overwrite); never taken from
            the stored run or from a config file.
        paths: keys that hold a path: a relative one given now is the stored absolute one
            when it resolves to it (stored runs hold absolute paths).
        Every other key may change freely on resume.
    """

    fixed: tuple[str, ...]
    length: tuple[str, ...] = ()
    actions: tuple[str, ...] = ("resume", "overwrite")
    paths: tuple[str, ...] = ()


@dataclass(frozen=True)
class MergedConfig:
    """The fields of a run after merging its layers.

    Attributes:
        values: field -> value, ready for `cls(**values)` (every field the layers set).
        sources: field -> "run" | "file" | "option" for each field a layer set.
        length_changes: on resume, the `ResumeRules.length` fields given with another value.
    """

    values: dict[str, Any]
    sources: dict[str, str]
    length_changes: list[Conflict]


def json_form(value: Any) -> Any:
    """`value` as JSON holds it (tuples become lists, paths absolute strings), so stored and
    given values compare."""
    if isinstance(value, Path):
        return str(value.absolute())
    if isinstance(value, (tuple, list)):
        return [json_form(v) for v in value]
    return value


def field_names(cls: type) -> tuple[str, ...]:
    """The fields of config dataclass `cls`, in declaration order."""
    return tuple(f.name for f in dataclasses.fields(cls))


def check_fields(cls: type, values: Mapping[str, Any], source: str | Path) -> dict[str, Any]:
    """`values` checked against `cls`: every key a field, every value of the field's JSON type.

    Args:
        cls: a config dataclass (`TrainConfig`); its annotations give the types.
        values: field -> JSON value (lists for tuples).
        source: the file the values come from, for messages.

    Raises:
        RunConfigError: an unknown key (with the closest field) or a value of the wrong type.
    """
    hints = typing.get_type_hints(cls)
    names = field_names(cls)
    for key, value in values.items():
        if key not in names:
            close = difflib.get_close_matches(key, names, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise RunConfigError(f"{source}: unknown option {key!r}{hint}")
        if not _fits(value, hints[key]):
            raise RunConfigError(f"{source}: {key}={value!r} is not {_type_text(hints[key])}")
    return dict(values)


def _fits(value: Any, hint: Any) -> bool:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, a) for a in args)
    if origin is typing.Literal:
        return value in args
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_fits(v, args[0]) for v in value)
        return len(value) == len(args) and all(
            _fits(v, a) for v, a in zip(value, args, strict=False)
        )
    return True


def _type_text(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_text(a) for a in args)
    if origin is typing.Literal:
        return "one of " + ", ".join(map(repr, args))
    if hint is type(None):
        return "null"
    if origin is tuple:
        return f"a list of {len(args)} numbers" if args and args[-1] is not Ellipsis else "a list"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        hint, str(hint)
    )


def read_config_file(
    path: str | Path,
    cls: type | None,
    section: str = "train",
    *,
    drop_actions: Sequence[str] = (),
    what: str = "config file",
    run_only: bool = False,
) -> dict[str, Any] | None:
    """The options a config JSON sets: a run's config.json (its `section`) or a flat object.

    Args:
        path: the JSON file.
        cls: the config dataclass the keys are fields of (checked: names and JSON types), or
            None to leave the keys to the caller (`mf360 finetune` checks them with click).
        section: the key of a run's config.json that holds the options ("train", "options").
        drop_actions: keys left out (`ResumeRules.actions`: what to do with RUN_DIR is said on
            the command line, not by the file that describes a run).
        what: the file's kind in messages ("config file", "run config").
        run_only: the file must be a run's config.json: None when it has no `section` (a run
            written by an older version).

    Raises:
        RunConfigError: unreadable JSON, not an object, an unknown key or a wrongly typed value.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RunConfigError(f"{path}: no such {what}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise RunConfigError(f"{path}: unreadable {what}: {err}") from None
    except json.JSONDecodeError as err:
        raise RunConfigError(
            f"{path}: not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})"
        ) from None
    if isinstance(data, dict) and isinstance(data.get(section), dict):
        data = data[section]  # a run's config.json: the run's options are its `section`
    elif run_only:
        return None
    if not isinstance(data, dict):
        raise RunConfigError(f"{path}: a {what} holds a JSON object of options")
    values = check_fields(cls, data, path) if cls is not None else dict(data)
    return {k: v for k, v in values.items() if k not in drop_actions}


def run_config_path(run_dir: str | Path) -> Path:
    """RUN_DIR/config.json."""
    return Path(run_dir) / RUN_CONFIG_NAME


def merge_config(
    cls: type | None,
    given: Mapping[str, Any],
    file_values: Mapping[str, Any] | None,
    stored: Mapping[str, Any] | None,
    rules: ResumeRules,
    run_config: str | Path = RUN_CONFIG_NAME,
) -> MergedConfig:
    """Merge a run's layers (module docstring); on resume, check what may change.

    Args:
        cls: the config dataclass, whose field types `given` is checked against and whose
            field order lists the conflicts; None: `given` was checked already (by click) and
            conflicts are listed in the order the file and the command line name them.
        given: keys set on the command line (field names, dataclass values).
        file_values: keys of `--config FILE` (`read_config_file`), or None.
        stored: the stored run's keys (`read_config_file(run_config)`) when resuming, else None.
        rules: what a resumed run may change.
        run_config: the stored run's file, for messages.

    Raises:
        ResumeConflictError: on resume, a `rules.fixed` key given with another value (all such
            keys are listed).
    """
    if cls is not None:
        check_fields(cls, {k: json_form(v) for k, v in given.items()}, "the command line")
    values: dict[str, Any] = {}
    sources: dict[str, str] = {}
    layers = [("run", stored or {}), ("file", file_values or {}), ("option", given)]
    for name, layer in layers:
        for key, value in layer.items():
            if name != "option" and key in rules.actions:
                continue
            values[key] = value
            sources[key] = name
    conflicts, length = [], []
    if stored is not None:
        order = (
            field_names(cls) if cls is not None else dict.fromkeys([*(file_values or {}), *given])
        )
        for key in order:
            if sources.get(key) in ("file", "option") and key in stored:
                before, now = json_form(stored[key]), json_form(values[key])
                if before == now or (key in rules.paths and _same_path(now, before)):
                    continue
                if key in rules.fixed:
                    conflicts.append(Conflict(key, before, now))
                elif key in rules.length:
                    length.append(Conflict(key, before, now))
        if conflicts:
            raise ResumeConflictError(Path(run_config), conflicts, sources)
    return MergedConfig(values, sources, length)


def _same_path(now: Any, before: Any) -> bool:
    return isinstance(now, str) and str(Path(now).absolute()) == before
