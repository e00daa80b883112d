"""Markdown + JSON reports of the analyses: what produced them (the commands), tables, figures."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from teleserver.provenance import describe, provenance


def _fmt(v: Any) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            return "nan" if math.isnan(f) else ("inf" if f > 0 else "-inf")
        if f != 0.0 and (abs(f) < 1e-3 or abs(f) >= 1e5):
            return f"{f:.2e}"
        return f"{f:.3f}"
    return str(v).replace("|", "\\|").replace("\n", " ")


def markdown_table(header: list[str], rows: list[list]) -> str:
    """A GitHub Markdown table; floats with 3 decimals (scientific when tiny or huge), '|' escaped."""
    if not header:
        raise ValueError("a table needs a header")
    for r in rows:
        if len(r) != len(header):
            raise ValueError(f"row {r!r} has {len(r)} cells, the header {len(header)}")
    lines = ["| " + " | ".join(_fmt(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _jsonable(v: Any) -> Any:
    """numpy, dataclass-ish and non-finite values -> JSON (nan/inf become null: strict JSON has neither)."""
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, (np.integer, int)):
        return int(v)
    if isinstance(v, (np.floating, float)):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, Path):
        return str(v)
    if hasattr(v, "to_dict"):
        return _jsonable(v.to_dict())
    return v


SIGNIFICANT_DIGITS = 6  # of every float in report.json: the last bits of a float differ between CPUs


def rounded_floats(v: Any) -> Any:
    """A JSON value with every float rounded to SIGNIFICANT_DIGITS significant digits."""
    if isinstance(v, dict):
        return {k: rounded_floats(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [rounded_floats(x) for x in v]
    if isinstance(v, float):
        return float(f"{v:.{SIGNIFICANT_DIGITS}g}")
    return v


def write_report(out_dir, title: str, sections: list[tuple[str, str]], data: dict,
                 commands: list[str]) -> tuple[Path, Path]:
    """Write out_dir/report.md (title, the producing commands and code, each (heading, markdown) section) and
    out_dir/report.json ({"title", "commands", "provenance", "data"}, floats to SIGNIFICANT_DIGITS significant
    digits; provenance: teleserver.provenance, the code and library versions that wrote it); returns
    (md_path, json_path).

    Sections embed figures with relative links, e.g. `![forces](box_forces.png)` for a PNG written in out_dir.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    code = provenance()
    md = [f"# {title}", "", "Produced by:", "", "```"] + list(commands) + ["```", "", f"Code: {describe(code)}.", ""]
    for heading, body in sections:
        md += [f"## {heading}", "", body.rstrip(), ""]
    md_path = out / "report.md"
    md_path.write_text("\n".join(md))
    json_path = out / "report.json"
    data = rounded_floats(_jsonable(data))
    json_path.write_text(json.dumps({"title": title, "commands": list(commands), "provenance": code, "data": data},
                                    indent=1, allow_nan=False))
    return md_path, json_path


def image_link(path, out_dir, alt: str = "") -> str:
    """Markdown image link to `path`, relative to out_dir (the report's folder)."""
    p = Path(path)
    try:
        rel = p.resolve().relative_to(Path(out_dir).resolve())
    except ValueError:
        rel = p
    return f"![{alt or p.stem}]({rel.as_posix()})"
