"""Command-line flags generated from a configuration tree: each flag names the dotted fields it sets, and takes its
type, choices and shown default from the dataclass, so no default is written twice.

Flags override the file: they are parsed with no argparse defaults (an absent flag leaves no attribute), then
`apply` sets what was given, in declaration order, on the configuration loaded from the file (or the defaults).
"""

from __future__ import annotations

import argparse
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

from teleserver.settings.tree import SettingsError, _optional, convert, field_type, get_path, set_paths

T = TypeVar("T")
_UNSET = object()


@dataclass(frozen=True)
class Flag:
    """One option: `names` ("--silence-timeout"), the dotted `paths` it sets (several: `type` returns one value
    per path), `const` for a switch (the value(s) it sets), `append` for a repeatable option (a tuple field)."""

    names: tuple[str, ...]
    paths: tuple[str, ...]
    help: str = ""
    type: Callable[[str], Any] | None = None  # text -> value; default: from the field's type
    const: Any = _UNSET
    append: bool = False
    metavar: str | None = None
    show: Callable[[Any], str] | None = None  # the default as the help shows it (default: the value)

    @property
    def dest(self) -> str:
        return "flag_" + self.names[-1].lstrip("-").replace("-", "_")


def flag(names: str | Sequence[str], paths: str | Sequence[str], help: str = "", **kw: Any) -> Flag:
    return Flag((names,) if isinstance(names, str) else tuple(names),
                (paths,) if isinstance(paths, str) else tuple(paths), help, **kw)


def _text(value: Any) -> str:
    if value is None:
        return "none"
    if isinstance(value, tuple):
        return ",".join(map(str, value)) or "(none)"
    if isinstance(value, bool):
        return "on" if value else "off"
    return str(value)


def _parser_for(tp: Any) -> tuple[Callable[[str], Any] | None, tuple[Any, ...] | None]:
    inner, optional = _optional(tp)
    if typing.get_origin(inner) is Literal:
        return None, typing.get_args(inner)
    base = {int: int, float: float, str: str, Path: Path}.get(inner)
    if base is None:
        return None, None
    if not optional:
        return base, None
    return (lambda text: None if text.lower() == "none" else base(text)), None


def add(parser: argparse.ArgumentParser | Any, flags: Sequence[Flag], root: type, defaults: Any) -> None:
    """Add `flags` to `parser` (or an argument group); their help ends with the default `defaults` holds."""
    for f in flags:
        kw: dict[str, Any] = {"dest": f.dest, "default": argparse.SUPPRESS}
        values = tuple(get_path(defaults, p) for p in f.paths)
        shown = f.show(values if len(values) > 1 else values[0]) if f.show else _text(values[0])
        help_text = f.help
        if f.const is not _UNSET:
            kw["action"] = "store_const"
            kw["const"] = f.const
        else:
            tp = field_type(root, f.paths[0])
            conv, choices = _parser_for(tp if not f.append else typing.get_args(_optional(tp)[0])[0])
            kw["type"] = f.type or conv
            if choices is not None and f.type is None:
                kw["choices"] = choices
            if f.append:
                kw["action"] = "append"
            if f.metavar or choices is None or f.type is not None:
                kw["metavar"] = f.metavar or f.names[-1].lstrip("-").upper().replace("-", "_")
            help_text = f"{help_text} (default {shown})" if help_text else f"default {shown}"
        parser.add_argument(*f.names, help=help_text.replace("%", "%%"), **kw)


def apply(config: T, flags: Sequence[Flag], args: argparse.Namespace) -> T:
    """`config` with every flag given in `args` applied, in the order of `flags`."""
    for f in flags:
        if not hasattr(args, f.dest):
            continue
        value = getattr(args, f.dest)
        values = value if len(f.paths) > 1 else (value,)
        try:
            config = set_paths(config, {path: convert(field_type(type(config), path), v, path)
                                        for path, v in zip(f.paths, values, strict=True)})
        except SettingsError as e:
            raise SettingsError(f"{f.names[-1]}: {e}") from None
    return config


def given(args: argparse.Namespace, flags: Sequence[Flag]) -> list[str]:
    """The names of the flags `args` holds (for the start-up line that says what overrode the file)."""
    return [f.names[-1] for f in flags if hasattr(args, f.dest)]
