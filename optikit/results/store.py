"""Run folders under ``results/<study>/<timestamp>-<hash>/``, written atomically.

A run is written into a hidden temporary folder beside its final place and
renamed when complete (``os.rename`` is atomic on one file system), so a run
killed mid-write never leaves a folder that looks complete, and two runs
started at once write two complete folders (the hash includes the process id
and a random part).  ``meta.json`` is written last, inside the temporary
folder; a folder without it is not a finished run.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import importlib
import json
import os
import platform
import shutil
import subprocess
import sys
import uuid
from pathlib import Path
from typing import Any

import pandas as pd

from optikit.io import jsonable

__all__ = ["RunWriter", "default_results_dir", "versions"]


def default_results_dir() -> Path:
    """``$OPTIKIT_RESULTS`` if set, else ``./results``."""
    return Path(os.environ.get("OPTIKIT_RESULTS", "results"))


def versions() -> dict:
    """Versions of Python and the main libraries."""
    out = {"python": platform.python_version()}
    for mod in ("optikit", "casadi", "numpy", "scipy", "pandas", "cvxpy"):
        try:
            out[mod] = importlib.import_module(mod).__version__
        except Exception:  # noqa: BLE001 - a missing optional library is just not listed
            pass
    return out


def _git_commit() -> str | None:
    try:
        here = Path(__file__).resolve().parent
        res = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
        return res.stdout.strip() or None
    except Exception:  # noqa: BLE001
        return None


class RunWriter:
    """Context manager writing one run folder atomically.

    Examples
    --------
    >>> with RunWriter("simulate", problem_path="problems/baseline.toml") as run:  # doctest: +SKIP
    ...     run.write_json("summary.json", summary)
    ...     run.write_table("timeseries", df)
    >>> run.path  # the final folder  # doctest: +SKIP
    """

    def __init__(self, study: str, problem_path: str | None = None, root: str | Path | None = None,
                 run_name: str | None = None, meta: dict | None = None):
        self.study = study
        self.root = Path(root) if root is not None else default_results_dir()
        stamp = _dt.datetime.now().strftime("%Y%m%dT%H%M%S")
        h = hashlib.sha1(f"{os.getpid()}-{uuid.uuid4()}".encode()).hexdigest()[:8]
        self.name = run_name or f"{stamp}-{h}"
        self.final = self.root / study / self.name
        self.tmp = self.root / study / f".tmp-{self.name}"
        self.problem_path = problem_path
        self.meta = dict(meta or {})
        self.path: Path | None = None

    def __enter__(self) -> "RunWriter":
        self.tmp.mkdir(parents=True, exist_ok=False)
        if self.problem_path and Path(self.problem_path).is_file():
            shutil.copy2(self.problem_path, self.tmp / "problem.toml")
        return self

    def file(self, name: str) -> Path:
        """Path of a file inside the run (write it before the run closes)."""
        p = self.tmp / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def write_json(self, name: str, obj: Any) -> Path:
        p = self.file(name)
        p.write_text(json.dumps(jsonable(obj), indent=2, allow_nan=False))
        return p

    def write_table(self, name: str, df: pd.DataFrame) -> Path:
        """Write a table as Parquet (CSV if pyarrow is missing)."""
        try:
            p = self.file(f"{name}.parquet")
            df.to_parquet(p, index=False)
        except ImportError:
            p = self.file(f"{name}.csv")
            df.to_csv(p, index=False)
        return p

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return False
        meta = {
            "study": self.study,
            "run": self.name,
            "created": _dt.datetime.now().isoformat(timespec="seconds"),
            "argv": sys.argv,
            "git_commit": _git_commit(),
            "versions": versions(),
            **self.meta,
        }
        (self.tmp / "meta.json").write_text(json.dumps(jsonable(meta), indent=2, allow_nan=False))
        os.rename(self.tmp, self.final)
        self.path = self.final
        return False
