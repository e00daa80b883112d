"""Typed configuration trees: a frozen dataclass (nested dataclasses for sub-tables) <-> a plain TOML-like dict.

The dataclasses are the only source of the defaults: `from_dict(base, data)` starts from `base` (a default
instance, or one loaded before) and replaces only what `data` names, checking every key against the dataclass
fields and every value against the field's type before the dataclass's own `__post_init__` validates ranges.

Field types a file can hold: bool, int, float (an int is accepted), str, Path, Literal[...], tuple[T, ...] and
fixed tuple[T, T, ...] of those scalars, nested dataclasses (TOML tables), and `X | None`, whose None is written
as the string "none" (TOML has no null). Fields of any other type (a callable, an open file) are not
configuration: a file cannot name them and `to_dict` leaves them out, as it leaves out fields declared with
`field(metadata={"config": False})` (a value computed where the program runs, such as an install path).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import types
import typing
from pathlib import Path
from typing import Any, Literal, TypeVar

T = TypeVar("T")
NONE = "none"  # how a file spells None
_SCALARS = (bool, int, float, str, Path)


class SettingsError(ValueError):
    """A configuration file or value that does not fit its dataclass: names the key (dotted) and what is valid."""


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _optional(tp: Any) -> tuple[Any, bool]:
    """(the type without None, whether None is allowed). A union with str (`str | SkillModel`: a name, or an
    object a program passes) is a str in a file."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        all_args = typing.get_args(tp)
        args = [a for a in all_args if a is not type(None)]
        if len(args) == 1:
            return args[0], len(all_args) == 2
        if str in args:
            return str, type(None) in all_args
    return tp, False


def _supported(tp: Any) -> bool:
    tp, _ = _optional(tp)
    if dataclasses.is_dataclass(tp) or tp in _SCALARS:
        return True
    origin = typing.get_origin(tp)
    if origin is Literal:
        return True
    if origin is tuple:
        return all(a is Ellipsis or a in _SCALARS or typing.get_origin(a) is Literal for a in typing.get_args(tp))
    return False


def config_fields(cls: type) -> dict[str, Any]:
    """The fields of dataclass `cls` that a file can hold, name -> type (in declaration order)."""
    hints = _hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)
            if f.init and f.metadata.get("config", True) and _supported(hints[f.name])}


def field_type(cls: type, path: str) -> Any:
    """The type of the dotted field `path` of dataclass `cls` (SettingsError if there is none)."""
    tp: Any = cls
    for i, part in enumerate(parts := path.split(".")):
        fields = config_fields(_optional(tp)[0])
        if part not in fields:
            _unknown(".".join(parts[: i + 1]), fields)
        tp = fields[part]
    return tp


def _unknown(key: str, valid: dict[str, Any]) -> typing.NoReturn:
    name = key.rpartition(".")[2]
    close = difflib.get_close_matches(name, list(valid), n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise SettingsError(f"unknown key {key!r}{hint}; valid keys here: {', '.join(valid)}")


def _scalar(tp: Any, value: Any, key: str) -> Any:
    if typing.get_origin(tp) is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise SettingsError(f"{key}: {value!r} is not one of {', '.join(map(repr, choices))}")
        return value
    ok = {bool: isinstance(value, bool),
          int: isinstance(value, int) and not isinstance(value, bool),
          float: isinstance(value, int | float) and not isinstance(value, bool),
          str: isinstance(value, str),
          Path: isinstance(value, str | Path)}[tp]
    if not ok:
        raise SettingsError(f"{key}: expected {tp.__name__.lower()}, got {type(value).__name__} {value!r}")
    return float(value) if tp is float else Path(value) if tp is Path else value


def convert(tp: Any, value: Any, key: str) -> Any:
    """`value` (as a file or a flag gives it) as a value of field type `tp`; SettingsError naming `key`."""
    inner, optional = _optional(tp)
    if optional and (value is None or value == NONE):
        return None
    origin = typing.get_origin(inner)
    if origin is tuple:
        args = typing.get_args(inner)
        if not isinstance(value, list | tuple):
            raise SettingsError(f"{key}: expected an array, got {type(value).__name__} {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_scalar(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise SettingsError(f"{key}: expected {len(args)} values, got {len(value)}")
        return tuple(_scalar(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if dataclasses.is_dataclass(inner):
        raise SettingsError(f"{key}: is a table ([{key}]), not a value")
    return _scalar(inner, value, key)


def from_dict(base: T, data: dict[str, Any], prefix: str = "") -> T:
    """`base` with the values `data` names replaced, recursively; unknown keys and wrong types are SettingsError,
    and so is a ValueError of a dataclass's own validation (prefixed with its table)."""
    cls = type(base)
    fields = config_fields(cls)
    changes: dict[str, Any] = {}
    # A key that implies others (a class's SETTINGS_IMPLIES, e.g. a Zenoh file implies its own endpoints): the
    # implied fields take these values unless the same table sets them too, as the matching flag does.
    for name, implied in getattr(cls, "SETTINGS_IMPLIES", {}).items():
        if name in data:
            changes.update({k: v for k, v in implied.items() if k not in data})
    for name, value in data.items():
        key = f"{prefix}{name}"
        if name not in fields:
            _unknown(key, fields)
        tp = fields[name]
        inner, optional = _optional(tp)
        if dataclasses.is_dataclass(inner):
            if not isinstance(value, dict):
                raise SettingsError(f"{key}: expected a table ([{key}]), got {type(value).__name__} {value!r}")
            current = getattr(base, name)
            if current is None and optional:
                current = inner()
            changes[name] = from_dict(current, value, f"{key}.")
        else:
            changes[name] = convert(tp, value, key)
    if not changes:
        return base
    try:
        return dataclasses.replace(base, **changes)
    except SettingsError:
        raise
    except (ValueError, TypeError) as e:
        where = prefix.rstrip(".") or cls.__name__
        raise SettingsError(f"{where}: {e}") from None


def to_dict(obj: Any) -> dict[str, Any]:
    """The configuration `obj` holds as a plain dict (tuples -> lists, Path -> str, None -> "none")."""
    out: dict[str, Any] = {}
    for name, tp in config_fields(type(obj)).items():
        value = getattr(obj, name)
        if value is None:
            out[name] = NONE
        elif dataclasses.is_dataclass(value):
            out[name] = to_dict(value)
        elif _optional(tp)[0] is str and not isinstance(value, str):
            continue  # an object a program passed for a name (`str | SkillModel`): not a file's value
        elif isinstance(value, tuple):
            out[name] = [str(v) if isinstance(v, Path) else v for v in value]
        else:
            out[name] = str(value) if isinstance(value, Path) else value
    return out


def set_paths(obj: T, values: dict[str, Any]) -> T:
    """`obj` with the dotted fields of `values` set (already of the fields' types), all of one dataclass at once,
    so that fields validated together (a choice and what it needs) change together."""
    here: dict[str, Any] = {}
    below: dict[str, dict[str, Any]] = {}
    for path, value in values.items():
        head, _, rest = path.partition(".")
        if rest:
            below.setdefault(head, {})[rest] = value
        else:
            here[head] = value
    for head, sub in below.items():
        child = getattr(obj, head)
        if child is None:
            child = _optional(config_fields(type(obj))[head])[0]()
        here[head] = set_paths(child, sub)
    try:
        return dataclasses.replace(obj, **here)
    except (ValueError, TypeError) as e:
        raise SettingsError(str(e)) from None


def set_path(obj: T, path: str, value: Any) -> T:
    """`obj` with the dotted field `path` set to `value` (already of the field's type)."""
    return set_paths(obj, {path: value})


def get_path(obj: Any, path: str) -> Any:
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj
