"""Helpers shared by the CLI commands: output as a table or as JSON."""

from __future__ import annotations

import json
import sys
from typing import Any

import numpy as np

from optikit.io import jsonable


def print_json(obj: Any) -> None:
    """Print ``obj`` as indented JSON (NaN/inf become null)."""
    json.dump(jsonable(obj), sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


def format_value(v: Any) -> str:
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if f == 0 or 1e-3 <= abs(f) < 1e6:
            return f"{f:.4f}".rstrip("0").rstrip(".") if abs(f) < 1000 else f"{f:.1f}"
        return f"{f:.4g}"
    return str(v)


def print_table(rows: list[dict], columns: list[str] | None = None, file=None) -> None:
    """Print rows of dicts as an aligned text table."""
    file = file or sys.stdout
    if not rows:
        print("(no rows)", file=file)
        return
    columns = columns or list(rows[0].keys())
    cells = [[format_value(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths)), file=file)
    print("  ".join("-" * w for w in widths), file=file)
    numeric = [all(_num(row[i]) or row[i] in ("", "-") for row in cells) for i in range(len(columns))]
    for row in cells:
        print("  ".join(v.rjust(w) if num else v.ljust(w) for v, w, num in zip(row, widths, numeric)), file=file)


def print_mapping(d: dict, title: str | None = None, file=None) -> None:
    """Print a flat or nested mapping as ``key  value`` lines."""
    file = file or sys.stdout
    if title:
        print(title, file=file)
    width = max((len(k) for k in d), default=0)
    for k, v in d.items():
        if isinstance(v, dict):
            print(f"{k}:", file=file)
            inner = max((len(kk) for kk in v), default=0)
            for kk, vv in v.items():
                print(f"  {kk.ljust(inner)}  {format_value(vv)}", file=file)
        else:
            print(f"{k.ljust(width)}  {format_value(v)}", file=file)


def _num(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False
