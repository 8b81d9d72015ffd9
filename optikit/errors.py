"""The package's exceptions.

Every error a user can provoke with an input file or a CLI argument is an
:class:`InputError` (a :class:`ValueError`), whose message is one line naming
the file, the field or row, the value and what is allowed.  The CLI prints it
and exits with code 2.  Solver failures are not exceptions: they are result
objects with a status (see :mod:`optikit.results`).
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable

__all__ = [
    "OptikitError",
    "InputError",
    "ConfigError",
    "CycleError",
    "MapError",
    "InfeasibleCycleError",
    "SimulationError",
    "did_you_mean",
]


class OptikitError(Exception):
    """Base class of every optikit error."""


class InputError(OptikitError, ValueError):
    """Bad user input: a file, a field or an argument.

    Parameters
    ----------
    message
        What is wrong and what is allowed.
    source
        The file (or other origin) the bad value came from, if known.
    """

    def __init__(self, message: str, source: str | None = None):
        self.source = source
        self.bare_message = message
        text = f"{source}: {message}" if source else message
        super().__init__(text.replace("\n", " "))


class ConfigError(InputError):
    """A problem, parameter or sweep file is malformed."""


class CycleError(InputError):
    """A drive-cycle file is malformed or physically implausible."""


class MapError(InputError):
    """An efficiency-map file is malformed."""


class InfeasibleCycleError(InputError):
    """``--strict`` was asked and the truck cannot follow the cycle."""


class SimulationError(OptikitError, RuntimeError):
    """A simulation diverged or produced non-finite values."""


def did_you_mean(name: str, allowed: Iterable[str]) -> str:
    """Return ``" (did you mean 'x'?)"`` for the nearest allowed name, or ``""``."""
    allowed = list(allowed)
    close = difflib.get_close_matches(name, allowed, n=1, cutoff=0.5)
    return f" (did you mean '{close[0]}'?)" if close else ""
