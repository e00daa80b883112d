"""Configuration files: TOML read with the standard library's tomllib, written by a small emitter that covers what
a configuration tree holds (scalars, arrays of scalars, tables), so that `dumps(to_dict(c))` loads back to `c`."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any, TypeVar

from teleserver.settings.tree import SettingsError, from_dict, to_dict

T = TypeVar("T")


def load(base: T, path: str | Path) -> T:
    """`base` with what the TOML file at `path` sets (SettingsError naming the file, the key and the valid ones)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SettingsError(f"{path}: no such configuration file") from None
    except tomllib.TOMLDecodeError as e:
        raise SettingsError(f"{path}: not valid TOML: {e}") from None
    try:
        return from_dict(base, data)
    except SettingsError as e:
        raise SettingsError(f"{path}: {e}") from None


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        text = repr(v)  # the shortest text that reads back to the same float
        return text if any(c in text for c in ".en") else text + ".0"
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string: JSON's escapes are TOML's
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} {v!r} to TOML")


def dumps(data: dict[str, Any], header: str = "", comments: dict[str, str] | None = None) -> str:
    """`data` (a dict of scalars, arrays and sub-dicts) as TOML: each table's values, then its sub-tables.
    `comments` maps dotted keys (tables or values) to a line written above them."""
    comments = comments or {}
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]

    def table(d: dict[str, Any], prefix: str) -> None:
        values = [(k, v) for k, v in d.items() if not isinstance(v, dict)]
        tables = [(k, v) for k, v in d.items() if isinstance(v, dict)]
        if prefix and (values or not tables):
            if lines:
                lines.append("")
            if c := comments.get(prefix):
                lines.append(f"# {c}")
            lines.append(f"[{prefix}]")
        for k, v in values:
            if c := comments.get(f"{prefix}.{k}" if prefix else k):
                lines.append(f"# {c}")
            lines.append(f"{k} = {_value(v)}")
        for k, v in tables:
            table(v, f"{prefix}.{k}" if prefix else k)

    if lines and any(not isinstance(v, dict) for v in data.values()):
        lines.append("")
    table(data, "")
    return "\n".join(lines) + "\n"


def dump_config(config: Any, header: str = "") -> str:
    """The whole configuration tree `config` as TOML (defaults included) that `load` reads back unchanged."""
    return dumps(to_dict(config), header)
