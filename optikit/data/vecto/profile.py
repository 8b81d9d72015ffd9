"""VECTO distance-based mission profiles and their conversion to a time trace.

File format (one header line, comma separated, UTF-8 with or without BOM)::

    distance_m,target_speed_kmh,grade_pct,stop_s[,pto_cycle_flag]

Row ``i`` holds from its ``distance_m`` to the next row's: the target speed
[km/h] and the road gradient [%, 100·rise/run] of that stretch.  ``stop_s`` is
a stop *at* the row's distance: the truck comes to rest there and stands for
``stop_s`` seconds.  The last row's distance is the end of the profile.  The
optional ``pto_cycle_flag`` (0/1) marks stops where VECTO runs its PTO cycle;
it is informational and kept in ``Cycle.meta``.

Driver rule of the conversion (:func:`profile_to_cycle`)
--------------------------------------------------------
* The truck starts at rest at the first row's distance and ends at rest at the
  last row's distance.
* A row with target 0 km/h, or with ``stop_s > 0``, is a **stop point**: the
  truck is at 0 m/s there and stands ``stop_s`` seconds (possibly 0).  A target
  of 0 km/h marks the stop, it is not a speed for the stretch after it: that
  stretch is driven towards the next positive target of the profile (the
  previous one if none follows).  This is how the VECTO 2015 profiles, whose
  stop rows hold up to 727 m, can be driven at all.
* **Accelerate** at ``min(a_max(v), a_traction(v, grade))``; ``a_max`` defaults
  to :func:`driver_accel_limit_mps2` (1.0 m/s² up to 20 km/h, linearly down to
  0.3 m/s² at 85 km/h, 0.3 m/s² beyond).
* **Brake** at ``a_brake_mps2`` (default -0.8 m/s²) as late as possible so that
  a lower target, or a stop, is reached exactly at its distance: the braking
  envelope is ``v² = v_target² + 2·|a_brake|·(s_target − s)`` minimised over all
  upcoming targets and stops.  Braking can always hold a target downhill.
* **Traction limit**: where the traction envelope gives a negative acceleration
  (a climb steeper than the truck can hold at its current speed) the truck
  slows down at that (negative) acceleration, which settles on the speed it can
  sustain on that grade, and speeds up again when the grade eases.  If it
  cannot start from rest (at a stop, or at the start) — traction acceleration
  at 0 m/s is <= 0 — or if the sustainable speed falls below
  ``STALL_SPEED_MPS`` (1 km/h) while no stop is near, a :class:`CycleError`
  names the distance and the grade.
* Speeds are sampled every ``dt_s`` seconds from 0 s; the trace ends at the
  first multiple of ``dt_s`` at or after the true end (the truck stands at the
  end meanwhile).  The grade of each sample is looked up by *distance*: the
  grade of the row whose stretch holds the truck's position at that time.

Integration
-----------
The profile is put on a distance grid (every row distance, and sub-steps of at
most ``substep_m``, default 1 m).  Speed squared is integrated over distance
(``d(v²)/ds = 2·a``, Heun's method while accelerating under a speed-dependent
limit, exact while cruising or braking), and time follows exactly for constant
acceleration within a sub-step: ``Δt = 2·Δs/(v_k + v_k+1)``.  The result is a
speed trace that is piecewise linear in time, sampled exactly at ``dt_s``.

The integrator is written by hand rather than with ``scipy.integrate`` because
the problem is a two-pass envelope (a backward braking envelope, vectorised as a
reversed cumulative minimum, and a forward acceleration pass): wherever the
truck can follow the envelope (cruising, braking — most of a long-haul profile)
no integration is needed and the grid is filled vectorised; only the
acceleration and traction-limited stretches are stepped.

Compiled loop
-------------
The grid, the evaluations of ``min(a_max, a_traction)`` along it, the stepped
forward pass and the time along the grid run in C
(:mod:`optikit.data.vecto._profile_c`, compiled once and cached by
:mod:`optikit._codegen`) when a C compiler is there; the traction limit is
evaluated in C when the driver limit is the default one and the callback is
None or has a CasADi form (``casadi_form()``, see :func:`profile_to_cycle`;
:func:`optikit.backward.api.traction_accel_limit_fn` has one) — CasADi's
generated code of the same expressions, not a table.  Every C function does
the Python code's operations in the same order, so the traces are the Python
form's bit for bit without a traction limit, and to rounding with one (CasADi
writes ``x * (1 / y)`` as ``x / y``; measured: 6e-15 relative at most on the
shipped profiles with the thesis truck).  The Python form stays the fallback
without a compiler, and its stepped loop runs for a custom ``a_max_fn`` or a
callback without a CasADi form; ``use_python=True`` forces it.  The thesis
truck on the 100 km VECTO missions: 1.1-4.4 s per conversion in Python,
5-10 ms compiled.
"""

# Size: about 800 lines, over the 600 of the style guide: the simple driver rule with its Python form beside the
# compiled loop it must equal bit for bit, and the profile reader.

from __future__ import annotations

import ctypes
import hashlib
import math
import re
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from optikit import _codegen
from optikit.data.cycle import GRADE_MAX, SPEED_MAX_MPS, Cycle, read_csv_table
from optikit.data.vecto._profile_c import C_HEAD, C_LOOP, C_NO_TRACTION
from optikit.errors import CycleError
from optikit.units import KMH_PER_MPS

__all__ = [
    "VECTO_COLUMNS",
    "VectoProfile",
    "read_vecto_profile",
    "profile_to_cycle",
    "read_vecto_csv",
    "driver_accel_limit_mps2",
    "A_BRAKE_DEFAULT_MPS2",
    "STALL_SPEED_MPS",
    "profile_altitude_m",
    "vecto_step_grade",
]

#: Columns of a distance-based profile; the last one is optional.
VECTO_COLUMNS = ("distance_m", "target_speed_kmh", "grade_pct", "stop_s", "pto_cycle_flag")
_REQUIRED = VECTO_COLUMNS[:4]

#: Default braking deceleration of the driver rule. [m/s²]
A_BRAKE_DEFAULT_MPS2 = -0.8
#: Below this speed a traction-limited truck (no stop ahead) counts as stalled. [m/s]
STALL_SPEED_MPS = 1.0 / KMH_PER_MPS

# Default driver acceleration limit: 1.0 m/s² up to 20 km/h, linear to 0.3 m/s²
# at 85 km/h, 0.3 beyond (the specification of the driver rule).
_A_LOW_MPS2, _A_HIGH_MPS2 = 1.0, 0.3
_V_LOW_MPS, _V_HIGH_MPS = 20.0 / KMH_PER_MPS, 85.0 / KMH_PER_MPS
_A_SLOPE = (_A_HIGH_MPS2 - _A_LOW_MPS2) / (_V_HIGH_MPS - _V_LOW_MPS)


def driver_accel_limit_mps2(speed_mps):
    """Default driver acceleration limit ``a_max(v)``.

    1.0 m/s² up to 20 km/h, falling linearly to 0.3 m/s² at 85 km/h, 0.3 m/s²
    beyond.

    Parameters
    ----------
    speed_mps : float or numpy.ndarray
        Vehicle speed. [m/s]

    Returns
    -------
    float or numpy.ndarray
        Largest acceleration the driver asks for. [m/s²]
    """
    if np.ndim(speed_mps) == 0:
        return _a_max_scalar(float(speed_mps))
    return np.interp(np.asarray(speed_mps, dtype=float), [_V_LOW_MPS, _V_HIGH_MPS], [_A_LOW_MPS2, _A_HIGH_MPS2])


def _a_max_scalar(v: float) -> float:
    if v <= _V_LOW_MPS:
        return _A_LOW_MPS2
    if v >= _V_HIGH_MPS:
        return _A_HIGH_MPS2
    return _A_LOW_MPS2 + _A_SLOPE * (v - _V_LOW_MPS)


@dataclass(frozen=True, eq=False)
class VectoProfile:
    """A checked distance-based mission profile (SI units).

    Attributes
    ----------
    name
        Short name (file stem).
    distance_m
        Row distances, strictly increasing; the last one is the end. [m]
    target_speed_mps
        Target speed of the stretch from each row to the next (0 = stop). [m/s]
    grade
        Gradient of each stretch, rise over run. [-]
    stop_s
        Standing time at each row's distance. [s]
    pto_cycle_flag
        PTO flag per row (zeros when the column is absent). [-]
    source
        The file it was read from.
    """

    name: str
    distance_m: np.ndarray
    target_speed_mps: np.ndarray
    grade: np.ndarray
    stop_s: np.ndarray
    pto_cycle_flag: np.ndarray
    source: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def length_m(self) -> float:
        """Length from the first to the last row. [m]"""
        return float(self.distance_m[-1] - self.distance_m[0])

    @property
    def is_stop(self) -> np.ndarray:
        """Rows that are stop points (target 0 or a standing time). [-]"""
        return (self.target_speed_mps == 0.0) | (self.stop_s > 0.0)

    def effective_target_mps(self) -> np.ndarray:
        """Speed cap of each stretch as the driver rule uses it.

        The file's target, except that a 0 km/h (stop marker) row's stretch
        takes the next positive target (the previous one if none follows).
        [m/s]
        """
        v = self.target_speed_mps
        pos = np.flatnonzero(v > 0)
        if pos.size == 0:
            raise CycleError("every target_speed_kmh is 0; the truck would never move", self.source or self.name)
        nxt = np.searchsorted(pos, np.arange(v.size), side="left")
        nxt = np.minimum(nxt, pos.size - 1)
        return np.where(v > 0, v, v[pos[nxt]])

    def time_at_target_s(self) -> float:
        """Lower bound of the driving time: Σ length/target + Σ stop times. [s]

        Stretches with target 0 are left out, as in PROVENANCE.md.
        """
        ds = np.diff(self.distance_m)
        v = self.target_speed_mps[:-1]
        moving = v > 0
        return float(np.sum(ds[moving] / v[moving]) + np.sum(self.stop_s))


def read_vecto_profile(path: str | Path, name: str | None = None) -> VectoProfile:
    """Read and check a distance-based profile CSV.

    Parameters
    ----------
    path
        CSV with ``distance_m, target_speed_kmh, grade_pct, stop_s`` and
        optionally ``pto_cycle_flag``.
    name
        Profile name; defaults to the file stem.

    Returns
    -------
    VectoProfile

    Raises
    ------
    CycleError
        Naming the file, row and column: missing or unknown columns, fewer
        than 2 rows, non-numbers or NaN/inf, distance not strictly increasing,
        negative target speed or stop time, targets beyond 200 km/h, grades
        beyond ±40 %, a PTO flag other than 0/1, or no positive target at all.
    """
    header, data, label = read_csv_table(path, VECTO_COLUMNS)
    cols = {h: data[:, i] for i, h in enumerate(header)}
    for c in _REQUIRED:
        if c not in cols:
            raise CycleError(f"missing column '{c}'; a distance-based profile needs {', '.join(_REQUIRED)}", label)
    s = cols["distance_m"]
    if s.size < 2:
        raise CycleError(f"needs at least 2 data rows (the last one is the end), got {s.size}", label)
    bad = np.flatnonzero(np.diff(s) <= 0)
    if bad.size:
        i = int(bad[0])
        raise CycleError(
            f"row {i + 3}, column 'distance_m': {s[i + 1]:g} m does not increase (previous {s[i]:g} m)", label
        )
    v_kmh = cols["target_speed_kmh"]
    bad = np.flatnonzero(v_kmh < 0)
    if bad.size:
        i = int(bad[0])
        raise CycleError(f"row {i + 2}, column 'target_speed_kmh': {v_kmh[i]:g} is negative; allowed 0 to 200", label)
    bad = np.flatnonzero(v_kmh > SPEED_MAX_MPS * KMH_PER_MPS)
    if bad.size:
        i = int(bad[0])
        raise CycleError(
            f"row {i + 2}, column 'target_speed_kmh': {v_kmh[i]:g} exceeds the allowed {SPEED_MAX_MPS * KMH_PER_MPS:g}", label
        )
    stop = cols["stop_s"]
    bad = np.flatnonzero(stop < 0)
    if bad.size:
        i = int(bad[0])
        raise CycleError(f"row {i + 2}, column 'stop_s': {stop[i]:g} is negative; stop time must be >= 0 s", label)
    g_pct = cols["grade_pct"]
    bad = np.flatnonzero(np.abs(g_pct) > GRADE_MAX * 100.0)
    if bad.size:
        i = int(bad[0])
        raise CycleError(
            f"row {i + 2}, column 'grade_pct': {g_pct[i]:g} is outside the allowed ±{GRADE_MAX * 100:g} %", label
        )
    if "pto_cycle_flag" in cols:
        pto = cols["pto_cycle_flag"]
        bad = np.flatnonzero((pto != 0) & (pto != 1))
        if bad.size:
            i = int(bad[0])
            raise CycleError(f"row {i + 2}, column 'pto_cycle_flag': {pto[i]:g} is not 0 or 1", label)
    else:
        pto = np.zeros_like(s)
    if not np.any(v_kmh > 0):
        raise CycleError("every target_speed_kmh is 0; the truck would never move", label)
    return VectoProfile(
        name=name or Path(path).stem,
        distance_m=s.copy(),
        target_speed_mps=v_kmh / KMH_PER_MPS,
        grade=g_pct / 100.0,
        stop_s=stop.copy(),
        pto_cycle_flag=pto.copy(),
        source=label,
    )


def _check_accel(values, what: str, where_m: np.ndarray, label: str) -> np.ndarray:
    a = np.broadcast_to(np.asarray(values, dtype=float), where_m.shape)
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        i = int(bad[0])
        raise CycleError(f"{what} returned {float(a[i])} at {where_m[i]:g} m; it must be a finite acceleration", label)
    return a


def profile_altitude_m(distance_m, grade) -> np.ndarray:
    """Altitude at each row of a profile, 0 at the first: ``Δh = Δs · grade`` of each stretch. [m]"""
    return np.concatenate(([0.0], np.cumsum(np.diff(distance_m) * np.asarray(grade, dtype=float)[:-1])))


def vecto_step_grade(cycle: Cycle) -> np.ndarray | None:
    """VECTO's gradient of each step of a cycle driven from a distance-based profile, else None. [-]

    ``Δh/Δs`` between the step's ends on the profile's altitude
    (:func:`profile_altitude_m`, linear between rows; VECTO's
    ``ComputeGradient``): the VECTO driver's own ``meta['step_grade']`` when it
    drove the cycle, else from the samples' distances
    (``meta['distance_at_sample_m']``) of :func:`profile_to_cycle`.  A step
    that covers no distance keeps the mean of its samples.
    """
    meta = cycle.meta
    n = cycle.n_steps
    if "step_grade" in meta and len(meta["step_grade"]) >= n:
        return np.asarray(meta["step_grade"][:n], dtype=float)
    if not all(k in meta for k in ("distance_at_sample_m", "profile_distance_m", "profile_grade")):
        return None
    s = np.asarray(meta["distance_at_sample_m"], dtype=float)[: n + 1]
    if s.size != n + 1:
        return None
    ps = np.asarray(meta["profile_distance_m"], dtype=float)
    alt = np.interp(s, ps, profile_altitude_m(ps, meta["profile_grade"]))
    ds = np.diff(s)
    mean = 0.5 * (cycle.grade[1:] + cycle.grade[:-1])
    return np.where(ds > 1e-9, np.diff(alt) / np.where(ds > 1e-9, ds, 1.0), mean)


# --------------------------------------------------------------------------- the compiled loop
#: Relative agreement the traction Function must show with the Python callback before the compiled loop
#: uses it (its C code and numpy differ at most by rounding: CasADi writes ``x * (1 / y)`` as ``x / y``). [-]
FORM_CHECK_RTOL = 1e-9

#: Loaded libraries by the digest of their traction Function ("" = no traction limit); None = not available.
_LIBS: dict = {}
_PROBE_SPEEDS = 12


class _CompiledLoop:
    """The C form of the rule's acceleration evaluations and forward pass (:mod:`._profile_c`).

    ``p`` is the parameter vector of the traction Function (a one-element dummy without one).
    """

    def __init__(self, lib: ctypes.CDLL, p: np.ndarray):
        self.lib = lib
        self.p = np.ascontiguousarray(p, dtype=float)
        self.rule = np.array([_V_LOW_MPS, _V_HIGH_MPS, _A_LOW_MPS2, _A_HIGH_MPS2, _A_SLOPE])

    def traction(self, v: np.ndarray, g: np.ndarray) -> np.ndarray:
        """The traction Function at the points (v, g). [m/s²]"""
        v, g = (np.ascontiguousarray(x, dtype=float) for x in (v, g))
        out = np.empty(v.size)
        self.lib.pt_traction_many(v.size, v.ctypes.data, g.ctypes.data, self.p.ctypes.data, out.ctypes.data)
        return out

    def avail(self, v: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, int, float]:
        """``min(a_max(v), a_traction(v, g))``, the first index with a non-finite traction value (-1: none) and
        that value."""
        v, g = (np.ascontiguousarray(x, dtype=float) for x in (v, g))
        a = np.empty(v.size)
        bad = ctypes.c_double(0.0)
        i = self.lib.pt_avail(v.size, v.ctypes.data, g.ctypes.data, self.p.ctypes.data, self.rule.ctypes.data,
                              a.ctypes.data, ctypes.byref(bad))
        return a, int(i), float(bad.value)

    def infeasible(self, env2: np.ndarray, g_step: np.ndarray, ds: np.ndarray) -> np.ndarray | None:
        """Grid steps along which the envelope cannot be followed (ascending); None when a traction value is
        not finite."""
        env2, g_step, ds = (np.ascontiguousarray(x, dtype=float) for x in (env2, g_step, ds))
        out = np.empty(ds.size, dtype=np.int64)
        n = self.lib.pt_infeasible(ds.size, env2.ctypes.data, g_step.ctypes.data, ds.ctypes.data, self.p.ctypes.data,
                                   self.rule.ctypes.data, out.ctypes.data)
        return None if n < 0 else out[:n].copy()

    def forward(self, env2: np.ndarray, g_step: np.ndarray, ds: np.ndarray, infeasible: np.ndarray,
                stall2: float) -> tuple[np.ndarray, int, np.ndarray]:
        """Speed squared along the grid, the error code (0 = none) and ``(k, v, grade, a)`` of the error."""
        env2, g_step, ds = (np.ascontiguousarray(x, dtype=float) for x in (env2, g_step, ds))
        inf = np.ascontiguousarray(infeasible, dtype=np.int64)
        w = np.empty(env2.size)
        err = np.zeros(4)
        code = self.lib.pt_forward(env2.size, env2.ctypes.data, g_step.ctypes.data, ds.ctypes.data, inf.ctypes.data,
                                   inf.size, float(stall2), self.p.ctypes.data, self.rule.ctypes.data,
                                   w.ctypes.data, err.ctypes.data)
        return w, int(code), err


def _grid_c(lib, s_row, grade_row, c2, node_w2, tb, n_sub, first):
    """``pt_grid``: the grid distances, steps, step grades and braking envelope (speed squared)."""
    m = int(first[-1])
    s_grid, env2 = np.empty(m + 1), np.empty(m + 1)
    ds, g_step = np.empty(m), np.empty(m)
    arrs = [np.ascontiguousarray(x, dtype=float) for x in (s_row, grade_row, c2, node_w2)]
    ints = [np.ascontiguousarray(x, dtype=np.int64) for x in (n_sub, first)]
    lib.pt_grid(arrs[0].size, *(a.ctypes.data for a in arrs), float(tb), *(a.ctypes.data for a in ints),
                s_grid.ctypes.data, ds.ctypes.data, g_step.ctypes.data, env2.ctypes.data)
    return s_grid, ds, g_step, env2


def _times_c(lib, v, s_grid, ds, stand):
    """``pt_times``: the trace's points (time, distance, speed), the end time and the first grid step the
    truck does not move on (-1: none)."""
    v, s_grid, ds, stand = (np.ascontiguousarray(x, dtype=float) for x in (v, s_grid, ds, stand))
    m_max = v.size + int(np.count_nonzero(stand > 0.0))
    pt_t, pt_s, pt_v = np.empty(m_max), np.empty(m_max), np.empty(m_max)
    t_end = ctypes.c_double(0.0)
    m = lib.pt_times(v.size, v.ctypes.data, s_grid.ctypes.data, ds.ctypes.data, stand.ctypes.data, pt_t.ctypes.data,
                     pt_s.ctypes.data, pt_v.ctypes.data, ctypes.byref(t_end))
    if m < 0:
        return pt_t, pt_s, pt_v, float("nan"), int(-m - 1)
    return pt_t[:m], pt_s[:m], pt_v[:m], float(t_end.value), -1


def _load(fn: ca.Function | None) -> ctypes.CDLL | None:
    """The compiled loop with the traction Function ``fn`` (None: without a traction limit), loaded once."""
    key = "" if fn is None else hashlib.sha1(fn.serialize().encode()).hexdigest()
    if key not in _LIBS:
        if fn is None:
            code = C_HEAD + C_NO_TRACTION + C_LOOP.format(has_tr=0, fname="none", sz_arg=0, sz_res=0, sz_iw=0, sz_w=0)
        else:
            cg = ca.CodeGenerator("simple_driver.c", {"with_header": False})
            cg.add(fn)
            code = C_HEAD + cg.dump() + C_LOOP.format(has_tr=1, fname=fn.name(), sz_arg=fn.sz_arg(),
                                                      sz_res=fn.sz_res(), sz_iw=fn.sz_iw(), sz_w=fn.sz_w())
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            lib = _codegen.load_library(code, "simple_driver")
        if lib is None:
            reasons = "; ".join(str(w.message) for w in caught) or "no library"
            warnings.warn(f"optikit: the simple driver rule runs its Python loop (same numbers to rounding, slower): "
                          f"{reasons}", RuntimeWarning, stacklevel=4)
        else:
            vp, ll = ctypes.c_void_p, ctypes.c_longlong
            lib.pt_traction_many.argtypes = [ll, vp, vp, vp, vp]
            lib.pt_traction_many.restype = None
            lib.pt_avail.argtypes = [ll, vp, vp, vp, vp, vp, vp]
            lib.pt_avail.restype = ll
            lib.pt_infeasible.argtypes = [ll, vp, vp, vp, vp, vp, vp]
            lib.pt_infeasible.restype = ll
            lib.pt_forward.argtypes = [ll, vp, vp, vp, vp, ll, ctypes.c_double, vp, vp, vp, vp]
            lib.pt_forward.restype = ll
            lib.pt_grid.argtypes = [ll, vp, vp, vp, vp, ctypes.c_double, vp, vp, vp, vp, vp, vp]
            lib.pt_grid.restype = None
            lib.pt_times.argtypes = [ll, vp, vp, vp, vp, vp, vp, vp, vp]
            lib.pt_times.restype = ll
        _LIBS[key] = lib
    return _LIBS[key]


def _compiled_loop(traction: Callable | None, profile: VectoProfile) -> _CompiledLoop | None:
    """The compiled loop for this traction callback, or None: run the Python loop.

    None when there is no C compiler (a warning says so), or when the callback
    has no ``casadi_form`` (a custom physics: it is called from Python), or
    when that form does not give the callback's values (a warning).
    """
    if traction is None:
        lib = _load(None)
        return None if lib is None else _CompiledLoop(lib, np.zeros(1))
    form = getattr(traction, "casadi_form", None)
    if not callable(form):
        return None
    fn, p = form()
    p = np.asarray(p, dtype=float).ravel()
    if not (isinstance(fn, ca.Function) and fn.n_in() == 3 and fn.n_out() == 1 and fn.numel_in(0) == 1
            and fn.numel_in(1) == 1 and fn.numel_in(2) == p.size and fn.numel_out(0) == 1
            and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", fn.name()) is not None):
        warnings.warn("optikit: traction_accel_mps2.casadi_form() is not a Function f(speed, grade, p[n]) -> a "
                      "with its n parameters; the simple driver runs its Python loop", RuntimeWarning, stacklevel=3)
        return None
    lib = _load(fn)
    if lib is None:
        return None
    loop = _CompiledLoop(lib, p)
    # the Function must be the callback's physics: compare them on speeds x the profile's grades
    v = np.linspace(0.0, 1.25 * float(np.max(profile.target_speed_mps)) + 2.0, _PROBE_SPEEDS)
    gr = profile.grade
    g = np.unique(np.concatenate(([0.0, gr.min(), gr.max()], gr[np.linspace(0, gr.size - 1, 4).astype(np.int64)])))
    vv, gg = (np.ravel(x) for x in np.meshgrid(v, g))
    ref = np.asarray(traction(vv, gg), dtype=float) * np.ones(vv.size)
    got = loop.traction(vv, gg)
    fin = np.isfinite(ref)
    ok = np.array_equal(fin, np.isfinite(got)) and bool(np.all(
        np.abs(got[fin] - ref[fin]) <= FORM_CHECK_RTOL * np.maximum(1.0, np.abs(ref[fin]))))
    if not ok:
        warnings.warn("optikit: traction_accel_mps2.casadi_form() does not give the callback's values; the simple "
                      "driver runs its Python loop", RuntimeWarning, stacklevel=3)
        return None
    return loop


def _forward_python(env2, g_step, ds, infeasible, stall2, s_grid, a_scalar, label) -> np.ndarray:
    """The forward pass in Python (the form of ``_profile_c.pt_forward``): speed squared along the grid. [m²/s²]"""
    n_grid = env2.size
    w = np.empty(n_grid)
    w[0] = 0.0
    k = 0
    pos_inf = infeasible.size
    while k < n_grid - 1:
        if w[k] >= env2[k]:
            # On the envelope: follow it up to the next point it cannot follow.
            p = int(np.searchsorted(infeasible, k))
            if p == pos_inf:
                w[k:] = env2[k:]
                break
            j = int(infeasible[p])
            w[k : j + 1] = env2[k : j + 1]
            k = j
        # Off the envelope: step until it is reached again.
        while k < n_grid - 1:
            wk = w[k]
            g = g_step[k]
            h = ds[k]
            vk = math.sqrt(wk)
            a0s = a_scalar(vk, g)
            if wk == 0.0 and a0s <= 0.0:
                _raise_loop_error(2, (k, vk, g, a0s), s_grid, label)
            wp = wk + 2.0 * a0s * h
            if wp < 0.0:
                wp = 0.0
            a1s = a_scalar(math.sqrt(wp), g)
            wn = wk + (a0s + a1s) * h
            k += 1
            if wn >= env2[k]:
                w[k] = env2[k]
                break
            if wn < stall2 and a0s < 0.0 and env2[k] >= stall2:
                _raise_loop_error(3, (k, math.sqrt(wn) if wn > 0.0 else 0.0, g, a0s), s_grid, label)
            w[k] = wn if wn > 0.0 else 0.0
    return w


def _raise_loop_error(code: int, err, s_grid: np.ndarray, label: str) -> None:
    """The CycleError of a loop error ``code`` (compiled or Python loop) at ``err = (k, v, grade, a)``: 1 a
    non-finite acceleration limit, 2 no traction at standstill, 3 the truck cannot hold the stall speed."""
    k, v, g, a = int(err[0]), float(err[1]), float(err[2]), float(err[3])
    if code == 1:
        raise CycleError(f"acceleration limit is {a} at {v:g} m/s on grade {g * 100:g} %; it must be finite", label)
    if code == 2:
        raise CycleError(
            f"the truck stalls at {s_grid[k]:.0f} m on grade {g * 100:g} %: "
            f"traction allows {a:.3g} m/s² at standstill",
            label,
        )
    raise CycleError(
        f"the truck stalls at {s_grid[k]:.0f} m on grade {g * 100:g} %: "
        f"its traction cannot hold {STALL_SPEED_MPS * KMH_PER_MPS:g} km/h there",
        label,
    )


def profile_to_cycle(
    profile: VectoProfile,
    *,
    dt_s: float = 1.0,
    a_brake_mps2: float = A_BRAKE_DEFAULT_MPS2,
    a_max_fn: Callable | None = None,
    traction_accel_mps2: Callable | None = None,
    name: str | None = None,
    substep_m: float = 1.0,
    use_python: bool = False,
) -> Cycle:
    """Drive a distance-based profile by the driver rule and return the time trace.

    See the module docstring for the rule and the integrator.

    Parameters
    ----------
    profile
        The checked profile.
    dt_s
        Sampling step of the returned trace. [s]
    a_brake_mps2
        Braking deceleration, < 0. [m/s²]
    a_max_fn
        ``a_max(speed_mps) -> acceleration`` of the driver, accepting floats and
        arrays; None = :func:`driver_accel_limit_mps2`. [m/s²]
    traction_accel_mps2
        ``f(speed_mps, grade) -> largest acceleration`` the truck's traction
        envelope allows (negative where it cannot hold the speed), accepting
        floats and arrays; None = no traction limit.  When it has a method
        ``casadi_form()`` returning ``(function, p)`` — the same physics as a
        CasADi Function ``function(speed_mps, grade, p) -> acceleration`` and
        its parameter vector ``p`` (as
        :func:`optikit.backward.api.traction_accel_limit_fn` gives) — the
        stepped loop runs in compiled C with that Function's generated code
        (checked first against the callback at 12 speeds x up to 7 of the
        profile's grades); otherwise the callback is called from the Python
        loop. [m/s²]
    name
        Name of the trace; defaults to the profile's.
    substep_m
        Largest distance sub-step of the integration. [m]
    use_python
        Run the Python form throughout even when the compiled one is
        available (the two agree to rounding; tests compare them).

    Returns
    -------
    Cycle
        ``meta`` holds the profile's arrays (``profile_distance_m``,
        ``profile_target_speed_mps``, ``profile_grade``, ``profile_stop_s``,
        ``profile_pto_cycle_flag``, ``effective_target_speed_mps``), the rule's
        parameters, the exact end time ``duration_exact_s`` and the
        lower bound ``time_at_target_s``.

    Raises
    ------
    CycleError
        Bad parameters, or a truck that cannot start or stalls on a climb
        (naming the distance and the grade).
    """
    label = profile.source or profile.name
    if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0):
        raise CycleError(f"dt_s must be a finite number > 0 s, got {dt_s!r}", label)
    if not (isinstance(a_brake_mps2, (int, float)) and math.isfinite(a_brake_mps2) and a_brake_mps2 < 0):
        raise CycleError(f"a_brake_mps2 must be a finite number < 0 m/s², got {a_brake_mps2!r}", label)
    if not (isinstance(substep_m, (int, float)) and math.isfinite(substep_m) and substep_m > 0):
        raise CycleError(f"substep_m must be a finite number > 0 m, got {substep_m!r}", label)
    b = -float(a_brake_mps2)

    s_row = profile.distance_m
    n = s_row.size
    cap = profile.effective_target_mps()  # per row (stretch)
    stop_row = profile.is_stop.copy()
    stop_row[-1] = True  # the truck ends at rest
    grade_row = profile.grade

    # --- node constraints and the backward braking envelope (squared speed) --
    c2 = cap**2
    node_c2 = c2.copy()
    node_c2[1:] = np.minimum(c2[1:], c2[:-1])
    node_c2[-1] = 0.0
    node_c2[stop_row] = 0.0
    # W_j = min_{k>=j} (C_k + 2b (s_k - s_j)): a reversed cumulative minimum.
    key = node_c2 + 2.0 * b * s_row
    node_w2 = np.minimum.accumulate(key[::-1])[::-1] - 2.0 * b * s_row
    node_w2 = np.maximum(node_w2, 0.0)
    node_w2[stop_row] = 0.0

    # --- distance grid ---------------------------------------------------------
    seg_len = np.diff(s_row)
    n_sub = np.maximum(1, np.ceil(seg_len / substep_m - 1e-9).astype(np.int64))
    first = np.concatenate(([0], np.cumsum(n_sub)))  # grid index of each row
    # the compiled forms of the grid and time steps (the same operations; the Python form without a compiler)
    base = None if use_python else _load(None)
    if base is not None:
        s_grid, ds, g_step, env2 = _grid_c(base, s_row, grade_row, c2, node_w2, 2.0 * b, n_sub, first)
    else:
        seg_of = np.repeat(np.arange(n - 1), n_sub)  # segment of each grid step
        frac = (np.arange(seg_of.size) - first[seg_of]) / n_sub[seg_of]
        s_grid = np.concatenate((s_row[seg_of] + frac * seg_len[seg_of], [s_row[-1]]))
        s_grid[first] = s_row  # row distances exactly
        ds = np.diff(s_grid)
        g_step = grade_row[seg_of]
        env2 = np.empty(s_grid.size)
        env2[:-1] = np.minimum(c2[seg_of], node_w2[seg_of + 1] + 2.0 * b * (s_row[seg_of + 1] - s_grid[:-1]))
        env2[first] = node_w2
        env2 = np.maximum(env2, 0.0)
    n_grid = s_grid.size

    # --- acceleration available (vectorised along the envelope) -----------------
    use_default = a_max_fn is None
    a_max_vec = driver_accel_limit_mps2 if use_default else a_max_fn

    # the compiled loop: the default a_max and a traction limit with a CasADi form (or none)
    loop = None if (use_python or not use_default) else _compiled_loop(traction_accel_mps2, profile)

    def a_avail_vec(v, g, where):
        if loop is not None:
            a, bad, value = loop.avail(v, np.broadcast_to(g, np.shape(v)))
            if bad >= 0:
                raise CycleError(f"traction_accel_mps2 returned {value} at {where[bad]:g} m; it must be a finite "
                                 "acceleration", label)
            return a
        a = _check_accel(a_max_vec(v), "a_max_fn", where, label)
        if traction_accel_mps2 is not None:
            a = np.minimum(a, _check_accel(traction_accel_mps2(v, g), "traction_accel_mps2", where, label))
        return a

    infeasible = None if loop is None else loop.infeasible(env2, g_step, ds)
    if infeasible is None:  # the Python form (or a non-finite traction value, named here)
        env = np.sqrt(env2)
        a_k = a_avail_vec(env[:-1], g_step, s_grid[:-1])
        a_k1 = a_avail_vec(env[1:], g_step, s_grid[:-1])
        feasible = env2[1:] - env2[:-1] <= (a_k + a_k1) * ds + 1e-12
        infeasible = np.flatnonzero(~feasible)

    # The truck must be able to start at every stop it stands at (and the start).
    start_rows = np.flatnonzero(stop_row[:-1])
    if start_rows.size == 0 or start_rows[0] != 0:
        start_rows = np.concatenate(([0], start_rows))
    a0 = a_avail_vec(np.zeros(start_rows.size), grade_row[start_rows], s_row[start_rows])
    bad = np.flatnonzero(a0 <= 0)
    if bad.size:
        r = int(start_rows[bad[0]])
        raise CycleError(
            f"the truck cannot start at {s_row[r]:g} m (row {r + 2}) on grade {grade_row[r] * 100:g} %: "
            f"traction allows {a0[bad[0]]:.3g} m/s² at standstill, must be > 0",
            label,
        )

    # --- scalar acceleration for the stepped stretches ---------------------------
    tr = traction_accel_mps2

    def a_scalar(v: float, g: float) -> float:
        a = _a_max_scalar(v) if use_default else float(a_max_fn(v))
        if tr is not None:
            a_tr = float(tr(v, g))
            if a_tr < a or not math.isfinite(a_tr):
                a = a_tr
        if not math.isfinite(a):
            _raise_loop_error(1, (0, v, g, a), s_grid, label)
        return a

    # --- forward pass -----------------------------------------------------------
    stall2 = STALL_SPEED_MPS**2
    if loop is not None:
        w, code, err = loop.forward(env2, g_step, ds, infeasible, stall2)
        if code:
            _raise_loop_error(code, err, s_grid, label)
    else:
        w = _forward_python(env2, g_step, ds, infeasible, stall2, s_grid, a_scalar, label)
    v = np.sqrt(w)

    # --- time along the grid, stops inserted ------------------------------------
    stand = np.zeros(n_grid)
    stand[first[stop_row]] = profile.stop_s[stop_row]
    if base is not None:
        pt_t, pt_s, pt_v, t_end, bad = _times_c(base, v, s_grid, ds, stand)
    else:
        vsum = v[:-1] + v[1:]
        bad = np.flatnonzero(vsum <= 0)
        bad = int(bad[0]) if bad.size else -1
    if bad >= 0:  # pragma: no cover - excluded by the start/stall checks above
        raise CycleError(f"the truck does not move at {s_grid[bad]:g} m", label)
    if base is None:
        dt_step = 2.0 * ds / vsum
        t_arr = np.concatenate(([0.0], np.cumsum(stand[:-1] + dt_step)))
        t_end = float(t_arr[-1] + stand[-1])
        has_stand = stand > 0
        reps = np.where(has_stand, 2, 1)
        idx = np.repeat(np.arange(n_grid), reps)
        pt_t = t_arr[idx].copy()
        second = np.concatenate(([False], idx[1:] == idx[:-1]))
        pt_t[second] += stand[idx[second]]
        pt_s = s_grid[idx]
        pt_v = v[idx]
    if pt_t.size < 2 or pt_t[-1] <= pt_t[0]:  # pragma: no cover - a profile always takes time
        raise CycleError("the converted trace has no duration", label)

    # --- sample at dt_s (exact: piecewise constant acceleration) --------------
    n_out = int(math.ceil(t_end / dt_s - 1e-9))
    t_out = np.arange(n_out + 1) * dt_s
    m = pt_t.size
    j = np.clip(np.searchsorted(pt_t, t_out, side="right") - 1, 0, m - 2)
    span = pt_t[j + 1] - pt_t[j]
    tau = np.clip(t_out - pt_t[j], 0.0, span)
    acc = np.where(span > 0, (pt_v[j + 1] - pt_v[j]) / np.where(span > 0, span, 1.0), 0.0)
    v_out = np.maximum(pt_v[j] + acc * tau, 0.0)
    s_out = np.minimum(pt_s[j] + pt_v[j] * tau + 0.5 * acc * tau**2, pt_s[j + 1])
    row = np.clip(np.searchsorted(s_row, s_out, side="right") - 1, 0, n - 1)
    g_out = grade_row[row]

    meta = {
        "kind": "distance",
        "profile_distance_m": s_row,
        "profile_target_speed_mps": profile.target_speed_mps,
        "profile_grade": grade_row,
        "profile_stop_s": profile.stop_s,
        "profile_pto_cycle_flag": profile.pto_cycle_flag,
        "effective_target_speed_mps": cap,
        "distance_at_sample_m": s_out,
        "dt_s": float(dt_s),
        "a_brake_mps2": float(a_brake_mps2),
        "a_max_rule": (
            "default: 1.0 m/s² up to 20 km/h, linear to 0.3 m/s² at 85 km/h, 0.3 beyond"
            if use_default
            else f"custom: {getattr(a_max_fn, '__name__', repr(a_max_fn))}"
        ),
        "traction_limited": traction_accel_mps2 is not None,
        "substep_m": float(substep_m),
        "duration_exact_s": t_end,
        "time_at_target_s": profile.time_at_target_s(),
        "length_m": profile.length_m,
    }
    return Cycle(
        name=name or profile.name,
        time_s=t_out,
        speed_mps=v_out,
        grade=g_out,
        source=profile.source,
        meta=meta,
    )


def read_vecto_csv(
    path: str | Path,
    *,
    dt_s: float = 1.0,
    a_brake_mps2: float = A_BRAKE_DEFAULT_MPS2,
    a_max_fn: Callable | None = None,
    traction_accel_mps2: Callable | None = None,
    name: str | None = None,
) -> Cycle:
    """Read a VECTO distance-based profile and convert it to a time trace.

    :func:`read_vecto_profile` followed by :func:`profile_to_cycle`; see the
    module docstring for the driver rule.

    Parameters
    ----------
    path
        Profile CSV (``distance_m, target_speed_kmh, grade_pct, stop_s``
        [, ``pto_cycle_flag``]).
    dt_s
        Sampling step of the trace. [s]
    a_brake_mps2
        Braking deceleration, < 0. [m/s²]
    a_max_fn
        Driver acceleration limit ``a_max(speed_mps)``; None = the default
        :func:`driver_accel_limit_mps2`. [m/s²]
    traction_accel_mps2
        ``f(speed_mps, grade) -> largest acceleration`` of the truck; None = no
        traction limit. [m/s²]
    name
        Cycle name; defaults to the file stem.

    Returns
    -------
    Cycle

    Raises
    ------
    CycleError
        Malformed file (row and column named), bad parameters, or a truck that
        cannot start or stalls (distance and grade named).
    """
    profile = read_vecto_profile(path, name=name)
    return profile_to_cycle(
        profile,
        dt_s=dt_s,
        a_brake_mps2=a_brake_mps2,
        a_max_fn=a_max_fn,
        traction_accel_mps2=traction_accel_mps2,
    )
