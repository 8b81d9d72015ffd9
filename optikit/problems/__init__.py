"""Optimisation problems built on the backward model.

Each study kind has a module with ``solve(problem, cycles=None, **opts) ->
OptimisationResult`` (see :mod:`optikit.problems.common`); :data:`SOLVERS`
names them and :func:`solver_for` imports one on demand, so that importing
this package stays cheap and a study's dependencies load only when it runs.
"""

from __future__ import annotations

import importlib

__all__ = ["SOLVERS", "solver_for", "solver_module"]

#: Study kind → ``"module:function"`` of its solver.
SOLVERS = {
    "gear-ratio": "optikit.problems.gear_ratio:solve",
    "two-speed": "optikit.problems.two_speed:solve",
    "torque-split": "optikit.problems.torque_split:solve",
    "sizing": "optikit.problems.sizing:solve",
}


def solver_module(kind: str):
    """The module of the study ``kind`` (imported now)."""
    from optikit.errors import ConfigError, did_you_mean

    if kind not in SOLVERS:
        raise ConfigError(f"unknown study kind '{kind}'{did_you_mean(str(kind), SOLVERS)}; allowed: "
                          f"{', '.join(SOLVERS)}")
    return importlib.import_module(SOLVERS[kind].split(":")[0])


def solver_for(kind: str):
    """The ``solve`` function of the study ``kind``."""
    return getattr(solver_module(kind), SOLVERS[kind].split(":")[1])
