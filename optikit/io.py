"""Small input/output helpers shared by every reader and writer.

:func:`read_text` is the one place where an input file is opened: it names the
file in every error (missing, a directory, not UTF-8) and accepts a UTF-8 BOM.
:func:`jsonable` turns numpy scalars, paths and non-finite floats into what
``json.dump(..., allow_nan=False)`` accepts.
"""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["read_text", "jsonable"]


def read_text(path: str | Path, error_cls, expected: str = "file") -> tuple[str, str]:
    """The text of a UTF-8 file (BOM stripped) and its label for messages.

    Parameters
    ----------
    path
        The file.
    error_cls
        The :class:`~optikit.errors.InputError` subclass to raise.
    expected
        What the file should be, for the "is a directory" message (e.g. "a CSV file").
    """
    p = Path(path)
    label = str(path)
    if not p.exists():
        raise error_cls("file does not exist", label)
    if p.is_dir():
        raise error_cls(f"is a directory, expected {expected}", label)
    if not p.is_file():
        raise error_cls("is not a regular file", label)
    try:
        return p.read_bytes().decode("utf-8-sig"), label
    except UnicodeDecodeError as exc:
        raise error_cls(f"not UTF-8 text (byte {exc.start})", label) from None
    except OSError as exc:
        raise error_cls(f"cannot be read: {exc.strerror}", label) from None


def jsonable(obj: Any):
    """A copy of ``obj`` that strict JSON can hold (NaN and inf become None)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (Path, _dt.date, _dt.datetime, _dt.time)):
        return str(obj)
    return obj
