"""The one place where non-smooth physics is written.

Every ``max``, ``min``, ``abs``, sign switch and ``if`` in the physics goes
through these helpers, so that the same component functions work on floats,
numpy arrays and CasADi symbols, and so that an optimiser can ask for a smooth
form of the same physics.

Exact form (the default) is used for evaluation, by the backward model and the
forward simulator.  A smoothed form is selected with the :func:`smoothing`
context manager while CasADi expressions are *built*; the expressions keep the
form they were built with.  The smoothing width ``eps`` is in the units of the
arguments (the caller knows them); ``eps = 0`` is exact.

Smooth forms:

* ``fmax(a, b) = (a + b + sqrt((a - b)^2 + eps^2)) / 2`` (error <= eps/2),
* ``fmin(a, b) = (a + b - sqrt((a - b)^2 + eps^2)) / 2``,
* ``fabs(a) = sqrt(a^2 + eps^2)``,
* ``where_positive(m, a, b)`` (``a`` where ``m > 0``): a logistic blend
  ``s a + (1 - s) b``, ``s = 1 / (1 + exp(-m / eps))``.

``eps`` set by :func:`smoothing` is relative: each call site passes ``scale``,
the typical magnitude of its argument in its own unit (newtons, amperes, ...),
and the width used is ``eps * scale``.

We write these by hand rather than use ``casadi.fmax`` directly because numpy
arrays and CasADi symbols need different calls and because CasADi has no
switchable smoothing.
"""

from __future__ import annotations

import contextlib
import contextvars
from typing import Any

import casadi as ca
import numpy as np

__all__ = [
    "is_symbolic",
    "fmax",
    "fmin",
    "fabs",
    "clip",
    "where_positive",
    "sqrt",
    "smoothing",
    "current_eps",
]

_EPS: contextvars.ContextVar[float] = contextvars.ContextVar("optikit_smoothing_eps", default=0.0)

_CA_TYPES = (ca.SX, ca.MX, ca.DM)


def is_symbolic(*xs: Any) -> bool:
    """True when any argument is a CasADi SX, MX or DM."""
    return any(isinstance(x, _CA_TYPES) for x in xs)


def current_eps() -> float:
    """The smoothing width in force (0 = exact)."""
    return _EPS.get()


@contextlib.contextmanager
def smoothing(eps: float):
    """Build expressions with smoothed non-smooth operations.

    Parameters
    ----------
    eps
        Smoothing width, in the units of the smoothed quantities. [-]
    """
    if not (eps >= 0.0 and np.isfinite(eps)):
        raise ValueError(f"smoothing eps must be finite and >= 0, got {eps!r}")
    token = _EPS.set(float(eps))
    try:
        yield
    finally:
        _EPS.reset(token)


def sqrt(a):
    """Square root of a float, array or CasADi symbol."""
    return ca.sqrt(a) if is_symbolic(a) else np.sqrt(a)


def fmax(a, b, scale: float = 1.0):
    """Element-wise maximum (smoothed under :func:`smoothing`, width ``eps*scale``)."""
    eps = _EPS.get() * scale
    if eps > 0.0:
        return 0.5 * (a + b + sqrt((a - b) ** 2 + eps**2))
    if is_symbolic(a, b):
        return ca.fmax(a, b)
    return np.maximum(a, b)


def fmin(a, b, scale: float = 1.0):
    """Element-wise minimum (smoothed under :func:`smoothing`, width ``eps*scale``)."""
    eps = _EPS.get() * scale
    if eps > 0.0:
        return 0.5 * (a + b - sqrt((a - b) ** 2 + eps**2))
    if is_symbolic(a, b):
        return ca.fmin(a, b)
    return np.minimum(a, b)


def fabs(a, scale: float = 1.0):
    """Absolute value (smoothed under :func:`smoothing`, width ``eps*scale``)."""
    eps = _EPS.get() * scale
    if eps > 0.0:
        return sqrt(a**2 + eps**2)
    if is_symbolic(a):
        return ca.fabs(a)
    return np.abs(a)


def clip(a, lo, hi, scale: float = 1.0):
    """``min(max(a, lo), hi)``."""
    return fmin(fmax(a, lo, scale), hi, scale)


def where_positive(margin, a, b, scale: float = 1.0):
    """``a`` where ``margin > 0``, else ``b`` (logistic blend under :func:`smoothing`).

    Parameters
    ----------
    margin
        Signed quantity whose sign selects the branch (e.g. wheel force). Its
        units set the meaning of the smoothing width.
    a, b
        Values of the two branches.
    scale
        Typical magnitude of ``margin``; the smoothing width is ``eps * scale``.
    """
    eps = _EPS.get() * scale
    if eps > 0.0:
        if is_symbolic(margin, a, b):
            s = 0.5 + 0.5 * ca.tanh(0.5 * margin / eps)
        else:
            s = 0.5 + 0.5 * np.tanh(0.5 * np.asarray(margin) / eps)
        return s * a + (1.0 - s) * b
    if is_symbolic(margin, a, b):
        return ca.if_else(margin > 0, a, b)
    return np.where(np.asarray(margin) > 0, a, b)
