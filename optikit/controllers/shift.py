"""Gear shift maps for gearboxes of 2 to 4 gears, and the rule that runs them.

A map for ``G`` gears (0 = first, the largest ratio) has ``G - 1`` boundaries;
boundary ``b`` lies between gear ``b`` and gear ``b + 1`` and has an
**upshift** threshold ``U_b`` (gear ``b`` shifts up above it) and a
**downshift** threshold ``D_b <= U_b`` (gear ``b + 1`` shifts down below it;
the band between them is the hysteresis).  Each threshold is a speed that is
a piecewise-linear curve over the **demanded acceleration** (the reference
acceleration of the cycle; breakpoints ``accel_breakpoints_mps2``, held at the
ends) plus an optional linear **grade** term ``k_b × grade`` (the same for
both thresholds of a boundary: uphill, shift later)::

    U_b(a, θ) = Σ_i w_i(a) up[b, i] + k_b θ,     D_b(a, θ) = Σ_i w_i(a) down[b, i] + k_b θ

and an optional **preview** per boundary — the route ahead, as a truck with
predictive powertrain control knows it from its map and route data (the same
preview of the cycle reference VECTO's driver uses for look-ahead coasting):
when the reference *begins the deceleration* that takes it down to the
boundary's braking downshift speed ``L_b = D_b(a_min, 0)`` (its downshift
threshold at the lowest acceleration breakpoint, on the level) within ``τ_b``
(``preview_time_s``) of now, both thresholds of the boundary are raised to at
least ``V_b`` (``preview_speed_mps``)::

    U_b' = max(U_b, V_b),   D_b' = max(D_b, V_b)    when  T(L_b) < τ_b

so that the gearbox takes, before the deceleration, the downshift the map
would otherwise make while braking (a shift then forfeits regeneration for
``shift_time_s``), and stays below the boundary until the speed has fallen —
as the DP does: it shifts down while cruising before a stop or a slow-down and
brakes without a shift.  ``T(L)`` (:func:`time_to_slowdown_s`) is the time
from the decision to the first reference sample of the strictly falling run
of samples that ends at the first sample at or below ``L`` (0 once that run
has begun; while the reference stays at or below ``L`` the time to its next
sample, so that the preview holds the lower gear there), tabulated at the
levels :data:`PREVIEW_LEVELS_MPS` (a standstill, then every 5 km/h) and
interpolated linearly between them; ``τ_b = 0`` turns
the preview off (the default).  Anticipating the start of the deceleration,
not its end, makes the preview independent of how hard the cycle brakes.
Given whether each interval's demand brakes (:func:`demand_brakes`: the
backward model's wheel-force demand at the reference's speed, acceleration
and grade is negative on a moving step), the falling run is extended back
over the braking intervals that lead into it (a descent braked at constant
speed is announced too).  A second, upshift-only horizon ``τ_u,b``
(``preview_up_time_s``) raises ``U_b`` alone when ``T(L_b) < τ_u,b``: no
upshift for a burst that ends in a slow-down soon, while the downshift
threshold stays the map's::

    U_b' = max(U_b, V_b)    when  T(L_b) < max(τ_b, τ_u,b)

An optional **braking hold** per boundary, the floor ``F_b``
(``brake_floor_speed_mps``): while the demand brakes, the downshift threshold
(the preview's raise included) is capped at ``F_b`` but not below the map's
own ``D_b``, so that the gearbox does not shift down above ``F_b`` while it
regenerates (the 0.5 s interruption would forfeit that regeneration)::

    D_b'' = max(D_b, min(D_b', F_b))    while braking and F_b > 0

``F_b = 0`` turns the hold off (the default).  The backward model
(:func:`optikit.backward.api.controls_for`), the map optimiser
(:class:`~optikit.controllers.synthesis.MapCosts`) and the forward simulator
(from its reference) read the same :func:`demand_brakes`.

The rule (:func:`shift_decision`), the one the backward model, the forward
simulator and every optimiser execute: no shift before ``min_time_in_gear_s``
in the current gear nor while a shift is still in progress; otherwise gear
``g`` shifts up across every consecutive boundary ``g, g + 1, ...`` whose
upshift threshold the speed exceeds (skip shifts), else down across every
consecutive boundary ``g - 1, g - 2, ...`` whose downshift threshold the speed
is below.  It is written once with plain comparisons and products, so that
it accepts floats, numpy arrays and CasADi symbols (the gear is discrete: the
comparisons are exact under any smoothing, and :mod:`optikit.nonsmooth` is
not used).  :func:`gear_sequences` runs it over a cycle for many maps at once.

A shift interrupts the driveline for ``shift_time_s``: the forward simulator
gives no traction and no regeneration then; :func:`regen_enable_from_gears`
gives the backward model the share of each step outside the interruption
(its ``regen_enable`` control), so that both lose the same regeneration.

Maps are read from TOML (``[shift_map]``: ``accel_breakpoints_mps2``,
``upshift_speed_kmh``, ``downshift_speed_kmh`` — a list for two gears, a list
of lists (one per boundary) for more — ``grade_gain_kmh_per_pct``,
``min_time_in_gear_s``, ``shift_time_s``, ``preview_time_s``, ``preview_speed_kmh``,
``preview_up_time_s``, ``brake_floor_speed_kmh``; the keys of
:meth:`ShiftMap.to_dict`).
"""

# Size: about 700 lines, over the 600 of the style guide: the shift map is one controller (thresholds over demand,
# grade gain, route preview, braking hold, minimum time in gear, the regeneration a shift forfeits) written once for
# floats, arrays and CasADi, with its TOML form and the preview times both models read.

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from optikit.controllers.common import as_tuple, pwl_interp, pwl_weights, read_fields
from optikit.errors import ConfigError
from optikit.units import KMH_PER_MPS, MPS_PER_KMH

__all__ = ["ShiftMap", "MIN_TIME_IN_GEAR_S", "shift_decision", "gear_sequences", "regen_enable_from_gears",
           "gear_indicator", "time_to_slowdown_s", "step_time_to_slowdown_s", "preview_time_to_level",
           "preview_thresholds", "braking_hold", "demand_brakes", "STOP_SPEED_MPS", "PREVIEW_LEVELS_MPS", "NO_STOP_S"]

#: Minimum time in gear of the ready shift rules (assumption: a typical
#: automated-manual-transmission setting; long enough that a shift's lost speed
#: is regained before the next decision; VECTO's TimeBetweenGearshifts for the
#: E2 truck is 2 s too). [s]
MIN_TIME_IN_GEAR_S = 2.0

#: ``grade_gain_kmh_per_pct`` in the TOML file: km/h per % of grade = (m/s per unit grade) × this. [-]
_GRADE_GAIN_FACTOR = MPS_PER_KMH * 100.0

#: A reference sample at or below this speed is a standstill. [m/s]
STOP_SPEED_MPS = 1e-3
#: Optional per-boundary fields of a :class:`ShiftMap` (0 = off).
_PER_BOUNDARY = ("preview_time_s", "preview_speed_mps", "preview_up_time_s", "brake_floor_speed_mps")
#: The preview's speed levels: a standstill, then every 5 km/h to 60 km/h (``T(L)`` is interpolated between
#: them, held at the ends). [m/s]
PREVIEW_LEVELS_MPS = tuple([STOP_SPEED_MPS] + [k * 5.0 * MPS_PER_KMH for k in range(1, 13)])
#: ``T(L)`` where the reference does not fall to the level again. [s]
NO_STOP_S = 1e9


def time_to_slowdown_s(time_s, speed_mps, at_s, levels_mps=PREVIEW_LEVELS_MPS, braking=None) -> np.ndarray:
    """Time from each of ``at_s`` to the start of the reference's deceleration to each level (module docstring):
    the first sample after the time at or below the level ends a strictly falling run of samples; the time to
    that run's first sample, 0 once it has begun (``NO_STOP_S`` when the reference does not fall to the level
    again). [s]

    Parameters
    ----------
    time_s, speed_mps
        The reference's samples (increasing times). [s], [m/s]
    at_s
        When the decisions are taken. [s]
    levels_mps
        The speed levels. [m/s]
    braking
        Per interval between samples (n - 1 values), 1 where the demand brakes: the falling run then starts at
        the first sample of the braking intervals that lead into it (the preview announces the braking phase
        that ends in the slow-down, not only its falling part); None: the falling run alone.

    Returns
    -------
    array (n_levels, n_times). [s]
    """
    t = np.asarray(time_s, dtype=float)
    v = np.asarray(speed_mps, dtype=float)
    q = np.asarray(at_s, dtype=float)
    idx = np.arange(v.size)
    falling = np.r_[False, v[1:] < v[:-1]]
    run_start = np.maximum.accumulate(np.where(falling, 0, idx))  # first sample of the falling run ending here
    if braking is not None:  # back over the braking intervals before the run: interval i ends at sample i
        brakes = np.r_[False, np.asarray(braking, dtype=float) > 0.5]
        brake_start = np.maximum.accumulate(np.where(brakes, 0, idx))
        run_start = brake_start[run_start]
    out = np.full((len(levels_mps), q.size), NO_STOP_S)
    for j, lev in enumerate(levels_mps):
        hits = np.flatnonzero(v <= lev)
        i = np.searchsorted(t[hits], q, side="right")  # the first sample at the level strictly after each time
        ok = i < hits.size
        out[j, ok] = np.maximum(t[run_start[hits[i[ok]]]] - q[ok], 0.0)
    return out


def step_time_to_slowdown_s(speed_mps, accel_mps2, dt_s, braking=None) -> np.ndarray:
    """:func:`time_to_slowdown_s` at the start of each backward step, from the steps' mean speed, acceleration and
    length (the samples are the cycle's start and the steps' ends; it starts at time 0; ``braking`` per step),
    shape (n_levels, N). [s]"""
    v = np.asarray(speed_mps, dtype=float)
    a = np.asarray(accel_mps2, dtype=float)
    dt = np.broadcast_to(np.asarray(dt_s, dtype=float), v.shape)
    t_end = np.cumsum(dt)
    v_end = v + 0.5 * a * dt
    v0 = v[:1] - 0.5 * a[:1] * dt[:1]
    return time_to_slowdown_s(np.r_[0.0, t_end], np.r_[v0, v_end], t_end - dt, braking=braking)


def preview_time_to_level(level_mps, times_to_levels):
    """``T(L)`` at the level ``level_mps``: the tabulated times (one per :data:`PREVIEW_LEVELS_MPS`)
    interpolated linearly, held at the ends (floats, arrays or CasADi symbols). [s]"""
    return pwl_interp(level_mps, PREVIEW_LEVELS_MPS, times_to_levels)


def preview_thresholds(up, down, time_to_level, preview_time_s, preview_speed_mps, preview_up_time_s=0.0):
    """The thresholds of one boundary with the preview (module docstring): both raised to at least
    ``preview_speed_mps`` when ``time_to_level`` (``T(L_b)``) is below ``preview_time_s``, the upshift threshold
    also when it is below ``preview_up_time_s`` (floats, arrays or CasADi symbols). [m/s]"""
    on = time_to_level < preview_time_s
    on_up = 1.0 - (1.0 - on) * (1.0 - (time_to_level < preview_up_time_s))
    u = up + on_up * (preview_speed_mps - up) * (preview_speed_mps > up)
    d = down + on * (preview_speed_mps - down) * (preview_speed_mps > down)
    return u, d


def braking_hold(down, own_down, braking, floor_mps):
    """The downshift threshold of one boundary with the braking hold (module docstring): while the demand brakes
    (``braking`` 1) and the floor is set (> 0), the preview's raise of ``down`` is capped at ``floor_mps``, the
    map's own threshold ``own_down`` staying in force: ``max(own_down, min(down, floor_mps))`` (floats, arrays or
    CasADi symbols). [m/s]"""
    capped = down + (down > floor_mps) * (floor_mps - down)
    held = capped + (own_down > capped) * (own_down - capped)
    return down + braking * (floor_mps > 0.0) * (held - down)


def demand_brakes(model, speed_mps, accel_mps2, grade, moving, p):
    """1 where the reference's wheel-force demand (``model.wheel_force_demand_n`` at the speed, demanded
    acceleration and grade, in first gear) is negative on a moving step, else 0: what the braking hold reads
    (floats, arrays or CasADi symbols; ``model`` the backward model of the truck, ``p`` its parameter vector). [-]"""
    return moving * (model.wheel_force_demand_n(speed_mps, accel_mps2, grade, p) < 0.0)


def gear_indicator(gear, g: int):
    """1 where ``gear`` is the whole number ``g``, else 0 (floats, arrays or CasADi symbols)."""
    return (gear > g - 0.5) * (gear < g + 0.5)


def shift_decision(gear, time_in_gear_s, speed_mps, upshift_mps, downshift_mps, min_time_in_gear_s, busy=0.0):
    """The shift rule: the gear for this step (floats, arrays or CasADi symbols).

    Parameters
    ----------
    gear
        Current gear (0 = first).
    time_in_gear_s
        Time since the last shift. [s]
    speed_mps
        Vehicle speed. [m/s]
    upshift_mps, downshift_mps
        The thresholds of each boundary at this step: one value each for two
        gears, a sequence of ``G - 1`` for ``G`` gears. [m/s]
    min_time_in_gear_s
        No shift before this long in the current gear. [s]
    busy
        1 while a shift is still in progress (forward simulation only: the
        backward model's shifts take no time of the decision).

    Returns
    -------
    (gear, shifted) with ``shifted`` 1 when the gear changed. [-]
    """
    ups = list(upshift_mps) if isinstance(upshift_mps, (list, tuple)) else [upshift_mps]
    downs = list(downshift_mps) if isinstance(downshift_mps, (list, tuple)) else [downshift_mps]
    nb = len(ups)
    can = (time_in_gear_s >= min_time_in_gear_s) * (1.0 - busy)
    above = [speed_mps > u for u in ups]
    below = [speed_mps < d for d in downs]
    n_up = 0.0
    n_down = 0.0
    for g in range(nb + 1):
        ind = gear_indicator(gear, g)
        run, cnt = 1.0, 0.0
        for b in range(g, nb):  # consecutive boundaries above gear g whose upshift speed is exceeded
            run = run * above[b]
            cnt = cnt + run
        n_up = n_up + ind * cnt
        run, cnt = 1.0, 0.0
        for b in range(g - 1, -1, -1):  # consecutive boundaries below gear g whose downshift speed is not reached
            run = run * below[b]
            cnt = cnt + run
        n_down = n_down + ind * cnt
    going_up = n_up > 0.5
    up = can * n_up
    down = can * (1.0 - going_up) * n_down
    return gear + up - down, (up + down) > 0.5


def gear_sequences(speed_mps, dt_s, upshift_mps, downshift_mps, min_time_in_gear_s, gear0: int = 0) -> np.ndarray:
    """Gears over a cycle of one or many shift maps, by :func:`shift_decision` step after step.

    The one loop over steps of the shift rule in numpy (each decision depends
    on the previous gear): :meth:`ShiftMap.gear_sequence` runs it for one map;
    the map optimiser runs the same rule compiled
    (:class:`optikit.controllers.synthesis.MapCosts`).

    Parameters
    ----------
    speed_mps
        Speed at each of the N steps. [m/s]
    dt_s
        Step lengths (or one for all). [s]
    upshift_mps, downshift_mps
        Thresholds at each step, shape (M, N) for two gears or (M, G - 1, N): one row per map. [m/s]
    min_time_in_gear_s
        A number or one per map. [s]

    Returns
    -------
    int8 array (M, N) of gears.
    """
    v = np.asarray(speed_mps, dtype=float)
    U = np.asarray(upshift_mps, dtype=float)
    D = np.asarray(downshift_mps, dtype=float)
    if U.ndim == 1:
        U, D = U[None, None, :], D[None, None, :]
    elif U.ndim == 2:
        U, D = U[:, None, :], D[:, None, :]
    M, nb = U.shape[0], U.shape[1]
    dt = np.broadcast_to(np.asarray(dt_s, dtype=float), v.shape)
    g = np.full(M, float(gear0))
    t_in = np.full(M, np.inf)
    t_min = np.broadcast_to(np.asarray(min_time_in_gear_s, dtype=float), (M,))
    out = np.empty((M, v.size), dtype=np.int8)
    for k in range(v.size):
        g, shifted = shift_decision(g, t_in, v[k], [U[:, b, k] for b in range(nb)], [D[:, b, k] for b in range(nb)],
                                    t_min)
        t_in = np.where(shifted, 0.0, t_in) + dt[k]
        out[:, k] = g
    return out


def regen_enable_from_gears(gears, dt_s, shift_time_s: float, gear0: int = 0) -> np.ndarray:
    """Share of each step outside a shift's traction interruption (the backward model's ``regen_enable``).

    A shift into the gear of step ``k`` (the gear differs from the previous
    step's, or from ``gear0`` at step 0) interrupts the driveline from the
    start of step ``k`` for ``shift_time_s``, as the forward simulator does
    from the step it decides the shift: the step loses the share of its
    length that the interruption covers, and the next steps the rest when the
    interruption is longer than the step. [-]

    Parameters
    ----------
    gears
        Gear of every step.
    dt_s
        Step lengths (or one for all). [s]
    shift_time_s
        Traction interruption per shift. [s]
    """
    g = np.asarray(gears)
    n = g.size
    dt = np.broadcast_to(np.asarray(dt_s, dtype=float), (n,)).astype(float)
    out = np.ones(n)
    if n == 0 or shift_time_s <= 0.0:
        return out
    prev = np.concatenate([[gear0], g[:-1]])
    t0 = np.concatenate([[0.0], np.cumsum(dt)])  # start of each step
    for k in np.flatnonzero(g != prev):
        end = t0[k] + shift_time_s
        j = k
        while j < n and t0[j] < end - 1e-12:
            cover = min(end, t0[j + 1]) - t0[j]
            if dt[j] > 0:
                out[j] -= cover / dt[j]
            j += 1
    return np.clip(out, 0.0, 1.0)


def _boundary_rows(x, name: str) -> tuple[tuple[float, ...], ...]:
    """Thresholds as (boundaries × breakpoints): a flat sequence is one boundary."""
    a = np.asarray(x, dtype=float)
    if a.ndim <= 1:
        a = np.atleast_1d(a)[None, :]
    if a.ndim != 2:
        raise ConfigError(f"shift map: {name} must be a list (two gears) or a list of lists (one per boundary)")
    return tuple(tuple(float(v) for v in r) for r in a)


@dataclass(frozen=True)
class ShiftMap:
    """Shift map of a gearbox of ``G`` = 2 to 4 gears (module docstring).

    Attributes
    ----------
    accel_breakpoints_mps2
        Demanded-acceleration breakpoints, increasing (one value = thresholds independent of the demand). [m/s²]
    upshift_speed_mps
        Upshift speed of each boundary at each breakpoint, shape (G - 1, n_breakpoints); a flat
        sequence is read as the one boundary of a two-gear map. [m/s]
    downshift_speed_mps
        Downshift speeds, same shape, each <= the upshift speed of its boundary and breakpoint. [m/s]
    min_time_in_gear_s
        No shift before this long in the current gear. [s]
    shift_time_s
        Traction is interrupted for this long at each shift. [s]
    grade_gain_mps
        Per boundary, added to both its thresholds per unit grade (rise / run); empty = 0. [m/s]
    preview_time_s
        Per boundary, the preview horizon τ_b: the reference falling to the boundary's braking downshift
        speed within it raises the boundary's thresholds to ``preview_speed_mps``; empty or 0 = no preview. [s]
    preview_speed_mps
        Per boundary, V_b: the speed the thresholds are raised to while the preview is on. [m/s]
    preview_up_time_s
        Per boundary, the upshift's own horizon τ_u,b: the reference falling to the boundary's braking downshift
        speed within it raises the upshift threshold (only) to ``preview_speed_mps``; empty or 0 = the
        preview's horizon only. [s]
    brake_floor_speed_mps
        Per boundary, F_b: while the demand brakes, the downshift threshold is capped at it (no downshift
        above it while regenerating); empty or 0 = no hold. [m/s]
    """

    accel_breakpoints_mps2: tuple[float, ...] = (0.0,)
    upshift_speed_mps: tuple = (35.0 / 3.6,)
    downshift_speed_mps: tuple = (35.0 / 3.6,)
    min_time_in_gear_s: float = 0.0
    shift_time_s: float = 0.5
    name: str = "shift-map"
    grade_gain_mps: tuple = ()
    preview_time_s: tuple = ()
    preview_speed_mps: tuple = ()
    preview_up_time_s: tuple = ()
    brake_floor_speed_mps: tuple = ()

    def __post_init__(self):
        object.__setattr__(self, "accel_breakpoints_mps2", as_tuple(self.accel_breakpoints_mps2))
        object.__setattr__(self, "upshift_speed_mps", _boundary_rows(self.upshift_speed_mps, "upshift speeds"))
        object.__setattr__(self, "downshift_speed_mps", _boundary_rows(self.downshift_speed_mps, "downshift speeds"))
        for f in ("grade_gain_mps", *_PER_BOUNDARY):
            pv = as_tuple(getattr(self, f)) if len(np.atleast_1d(getattr(self, f))) else ()
            object.__setattr__(self, f, pv or (0.0,) * len(self.upshift_speed_mps))
        object.__setattr__(self, "min_time_in_gear_s", float(self.min_time_in_gear_s))
        object.__setattr__(self, "shift_time_s", float(self.shift_time_s))
        self.validate()

    def validate(self, source: str | None = None) -> None:
        a, up, dn = self.accel_breakpoints_mps2, self.upshift_speed_mps, self.downshift_speed_mps
        nb = len(up)
        if not 1 <= nb <= 3:
            raise ConfigError(f"shift map '{self.name}': {nb} boundaries ({nb + 1} gears); allowed: 1 to 3 "
                              "(2 to 4 gears)", source)
        if len(dn) != nb or len(self.grade_gain_mps) != nb:
            raise ConfigError(f"shift map '{self.name}': upshift speeds, downshift speeds and grade gains need one "
                              f"row per boundary, got {nb}, {len(dn)}, {len(self.grade_gain_mps)}", source)
        if len(a) == 0 or any(len(r) != len(a) for r in (*up, *dn)):
            raise ConfigError(f"shift map '{self.name}': breakpoints, upshift and downshift speeds need the same "
                              f"non-zero length, got {len(a)}, {[len(r) for r in up]}, {[len(r) for r in dn]}", source)
        if any(b <= c for c, b in zip(a, a[1:])):
            raise ConfigError(f"shift map '{self.name}': accel_breakpoints_mps2 must increase, got {a}", source)
        for b in range(nb):
            where = f" of boundary {b + 1} (gear {b + 1} <-> {b + 2})" if nb > 1 else ""
            for i, (u, d) in enumerate(zip(up[b], dn[b])):
                if not (math.isfinite(u) and math.isfinite(d) and u >= 0 and d >= 0):
                    raise ConfigError(f"shift map '{self.name}': speeds must be finite and >= 0 (breakpoint {i}"
                                      f"{where})", source)
                if d > u:
                    raise ConfigError(
                        f"shift map '{self.name}': thresholds overlap at breakpoint {i} "
                        f"(a = {a[i]:g} m/s²){where}: downshift {d * KMH_PER_MPS:.2f} km/h > upshift "
                        f"{u * KMH_PER_MPS:.2f} km/h", source)
            if not math.isfinite(self.grade_gain_mps[b]):
                raise ConfigError(f"shift map '{self.name}': grade gain{where} must be finite", source)
        for f in _PER_BOUNDARY:
            vals = getattr(self, f)
            if len(vals) != nb:
                raise ConfigError(f"shift map '{self.name}': {f} needs one value per boundary ({nb}), got "
                                  f"{len(vals)}", source)
            for b, v in enumerate(vals):
                if not (math.isfinite(v) and v >= 0.0):
                    raise ConfigError(f"shift map '{self.name}': {f} of boundary {b + 1} = {v!r} must be finite "
                                      "and >= 0", source)
        for f in ("min_time_in_gear_s", "shift_time_s"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"shift map '{self.name}': {f} = {v!r} must be >= 0 s", source)

    # --- shape ----------------------------------------------------------------------------------------
    @property
    def n_boundaries(self) -> int:
        """Number of shift boundaries, ``G - 1``."""
        return len(self.upshift_speed_mps)

    @property
    def n_gears(self) -> int:
        """Number of gears the map drives."""
        return self.n_boundaries + 1

    @property
    def n_breakpoints(self) -> int:
        """Number of acceleration breakpoints."""
        return len(self.accel_breakpoints_mps2)

    @property
    def has_preview(self) -> bool:
        """True when some boundary looks ahead (a preview time > 0)."""
        return any(t > 0.0 for t in (*self.preview_time_s, *self.preview_up_time_s))

    @property
    def has_braking_hold(self) -> bool:
        """True when some boundary holds its downshifts while the demand brakes (a floor > 0)."""
        return any(f > 0.0 for f in self.brake_floor_speed_mps)

    # --- ready rules ----------------------------------------------------------------------------------
    @classmethod
    def thesis(cls) -> "ShiftMap":
        """The thesis's rule: 7.21 / 5.5, shift at 35 km/h both ways (table 6.1), 0.5 s shifts.

        With :data:`MIN_TIME_IN_GEAR_S` in gear (an assumption: the thesis's
        backward model needs none, but in a forward simulation each shift
        interrupts traction and costs speed, so a rule with no hysteresis and
        no minimum time shifts back at once and hunts at 35 km/h).
        """
        return cls.at_speed_kmh(35.0, name="thesis-35kmh")

    @classmethod
    def at_speed_kmh(cls, speed_kmh, min_time_in_gear_s: float | None = None, shift_time_s: float = 0.5,
                     name: str | None = None) -> "ShiftMap":
        """The simple rule: up- and downshift at one speed per boundary, whatever the demand.

        The default for a multi-speed problem is ``at_speed_kmh(powertrain.shift_speed_kmh)``.

        Parameters
        ----------
        speed_kmh
            Shift speed (one number for two gears, one per boundary for more). [km/h]
        min_time_in_gear_s
            Minimum time in gear; default :data:`MIN_TIME_IN_GEAR_S`. [s]
        shift_time_s
            Traction interruption per shift. [s]
        """
        v = [[float(s) * MPS_PER_KMH] for s in np.atleast_1d(speed_kmh)]
        t_min = MIN_TIME_IN_GEAR_S if min_time_in_gear_s is None else min_time_in_gear_s
        label = "-".join(f"{float(s):g}" for s in np.atleast_1d(speed_kmh))
        return cls(upshift_speed_mps=v, downshift_speed_mps=v, min_time_in_gear_s=t_min, shift_time_s=shift_time_s,
                   name=name or f"shift-at-{label}kmh")

    @classmethod
    def for_gears(cls, n_gears: int, shift_speed_kmh: float, top_speed_kmh: float = 85.0, **kw) -> "ShiftMap":
        """A constant map for ``n_gears``: boundaries evenly spread from ``shift_speed_kmh`` (the first)
        towards ``top_speed_kmh`` (two gears: :meth:`at_speed_kmh`). [km/h]"""
        n = int(n_gears)
        if n < 2:
            raise ConfigError(f"a shift map needs 2 to 4 gears, got {n}")
        if n == 2:
            return cls.at_speed_kmh(shift_speed_kmh, **kw)
        step = max(top_speed_kmh - shift_speed_kmh, 0.0) / n
        return cls.at_speed_kmh([shift_speed_kmh + b * step for b in range(n - 1)], **kw)

    # --- numeric evaluation ---------------------------------------------------------------------------
    @property
    def preview_levels_mps(self) -> tuple:
        """Per boundary, the preview's level ``L_b``: the downshift speed at the lowest acceleration breakpoint
        (the map's braking downshift, on the level). [m/s]"""
        return tuple(r[0] for r in self.downshift_speed_mps)

    def boundary_thresholds(self, accel_mps2, grade=0.0, slowdown_times_s=None, braking=None):
        """(upshift, downshift) speeds of every boundary, shape (G - 1, *accel.shape); with ``slowdown_times_s``
        (:func:`step_time_to_slowdown_s`: one row per :data:`PREVIEW_LEVELS_MPS`) the preview's raise, with
        ``braking`` (1 where the demand brakes) the braking hold. [m/s]"""
        a = np.asarray(accel_mps2, dtype=float)
        th = np.asarray(grade, dtype=float)
        bp = self.accel_breakpoints_mps2
        up = np.stack([np.interp(a, bp, r) + k * th for r, k in zip(self.upshift_speed_mps, self.grade_gain_mps)])
        dn = np.stack([np.interp(a, bp, r) + k * th for r, k in zip(self.downshift_speed_mps, self.grade_gain_mps)])
        own = dn.copy()
        if slowdown_times_s is not None and self.has_preview:
            tl = np.asarray(slowdown_times_s, dtype=float)
            for b, (tau, vp, lev, tau_u) in enumerate(zip(self.preview_time_s, self.preview_speed_mps,
                                                          self.preview_levels_mps, self.preview_up_time_s)):
                up[b], dn[b] = preview_thresholds(up[b], dn[b], preview_time_to_level(lev, tl), tau, vp, tau_u)
        if braking is not None and self.has_braking_hold:
            br = np.asarray(braking, dtype=float)
            dn = np.stack([braking_hold(dn[b], own[b], br, f) for b, f in enumerate(self.brake_floor_speed_mps)])
        return up, dn

    def thresholds(self, accel_mps2, grade=0.0):
        """(upshift, downshift) speeds at the demanded acceleration: shape of ``accel`` for two gears, with
        a leading boundary axis for more (:meth:`boundary_thresholds`). [m/s]"""
        up, dn = self.boundary_thresholds(accel_mps2, grade)
        return (up[0], dn[0]) if self.n_boundaries == 1 else (up, dn)

    def gear_sequence(self, speed_mps, accel_mps2, dt_s, gear0: int = 0, grade=0.0, braking=None) -> np.ndarray:
        """Gear at each step of a backward cycle when the map drives the gearbox.

        The gear of step ``k`` is decided from the speed, demanded acceleration
        and grade of that step, and, with a preview, the times from the step's
        start to the reference's decelerations to the preview's levels
        (:func:`step_time_to_slowdown_s`), and with the braking hold whether the step's demand brakes
        (``braking``: 1 where the wheel-force demand of the step is negative, :func:`demand_brakes`; None: no
        hold, and the preview's falling runs alone), by
        :func:`shift_decision` (hysteresis and the minimum time in gear), the rule the forward simulator runs too.
        """
        v = np.asarray(speed_mps, dtype=float)
        br = None if braking is None else np.broadcast_to(np.asarray(braking, dtype=float), v.shape)
        tts = step_time_to_slowdown_s(v, accel_mps2, dt_s, br) if self.has_preview else None
        up, dn = self.boundary_thresholds(accel_mps2, grade, tts, br)
        up = np.broadcast_to(up, (self.n_boundaries, v.size))
        dn = np.broadcast_to(dn, (self.n_boundaries, v.size))
        return gear_sequences(v, dt_s, up[None], dn[None], self.min_time_in_gear_s, gear0)[0]

    def regen_enable(self, gears, dt_s, gear0: int = 0) -> np.ndarray:
        """The backward model's ``regen_enable`` for a gear sequence this map drives
        (:func:`regen_enable_from_gears` with this map's shift time). [-]"""
        return regen_enable_from_gears(gears, dt_s, self.shift_time_s, gear0)

    # --- as one vector (the forward simulator's compiled step takes it as an input) --------------------
    def parameter_vector(self) -> np.ndarray:
        """The map as one vector: breakpoints, upshift speeds (boundary by boundary), downshift speeds,
        min time in gear, shift time, grade gains, preview times, preview speeds, upshift preview times, braking
        floors (SI units; :meth:`unpack`)."""
        return np.array([*self.accel_breakpoints_mps2, *np.ravel(self.upshift_speed_mps),
                         *np.ravel(self.downshift_speed_mps), self.min_time_in_gear_s, self.shift_time_s,
                         *self.grade_gain_mps, *self.preview_time_s, *self.preview_speed_mps,
                         *self.preview_up_time_s, *self.brake_floor_speed_mps])

    @staticmethod
    def unpack(vec, n_breakpoints: int, n_boundaries: int = 1) -> dict:
        """Split a :meth:`parameter_vector` (numbers or a CasADi vector) into its fields."""
        n, B = n_breakpoints, n_boundaries
        o_dn = n + B * n
        o_t = n + 2 * B * n
        return {"accel": [vec[i] for i in range(n)],
                "up": [[vec[n + b * n + i] for i in range(n)] for b in range(B)],
                "down": [[vec[o_dn + b * n + i] for i in range(n)] for b in range(B)],
                "min_time_in_gear_s": vec[o_t], "shift_time_s": vec[o_t + 1],
                "grade_gain": [vec[o_t + 2 + b] for b in range(B)],
                "preview_time": [vec[o_t + 2 + B + b] for b in range(B)],
                "preview_speed": [vec[o_t + 2 + 2 * B + b] for b in range(B)],
                "preview_up_time": [vec[o_t + 2 + 3 * B + b] for b in range(B)],
                "brake_floor": [vec[o_t + 2 + 4 * B + b] for b in range(B)]}

    def thresholds_expr(self, accel_mps2, vec=None, grade=0.0, slowdown_times_s=None, braking=None):
        """(upshift, downshift) speeds of every boundary as expressions (lists of ``G - 1``). [m/s]

        Parameters
        ----------
        accel_mps2
            Demanded acceleration (float, array or CasADi symbol). [m/s²]
        vec
            The map's :meth:`parameter_vector`, possibly symbolic; default this map's values.
        grade
            Road grade (rise / run). [-]
        slowdown_times_s
            Times to the reference's decelerations to each of :data:`PREVIEW_LEVELS_MPS`
            (:func:`time_to_slowdown_s`); None: no preview. [s]
        braking
            1 where the demand brakes (the braking hold); None: no hold.
        """
        f = self.unpack(self.parameter_vector() if vec is None else vec, self.n_breakpoints, self.n_boundaries)
        w = pwl_weights(accel_mps2, f["accel"])
        up = [sum(wi * y for wi, y in zip(w, r)) + k * grade for r, k in zip(f["up"], f["grade_gain"])]
        dn = [sum(wi * y for wi, y in zip(w, r)) + k * grade for r, k in zip(f["down"], f["grade_gain"])]
        own = list(dn)
        if slowdown_times_s is not None:
            for b in range(self.n_boundaries):
                t_lev = preview_time_to_level(f["down"][b][0], slowdown_times_s)
                up[b], dn[b] = preview_thresholds(up[b], dn[b], t_lev, f["preview_time"][b], f["preview_speed"][b],
                                                  f["preview_up_time"][b])
        if braking is not None:
            dn = [braking_hold(d, o, braking, fl) for d, o, fl in zip(dn, own, f["brake_floor"])]
        return up, dn

    # --- TOML -----------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict, source: str | None = None) -> "ShiftMap":
        """Build from the keys of :meth:`to_dict` (speeds in km/h), checking every key and value."""
        kw = read_fields(data, source, "shift_map", {
            "name": ("name", str, None),
            "kind": ("kind", str, None),
            "accel_breakpoints_mps2": ("accel_breakpoints_mps2", list, None),
            "upshift_speed_kmh": ("upshift_speed_mps", "table", MPS_PER_KMH),
            "downshift_speed_kmh": ("downshift_speed_mps", "table", MPS_PER_KMH),
            "grade_gain_kmh_per_pct": ("grade_gain_mps", list, _GRADE_GAIN_FACTOR),
            "min_time_in_gear_s": ("min_time_in_gear_s", float, None),
            "shift_time_s": ("shift_time_s", float, None),
            "preview_time_s": ("preview_time_s", list, None),
            "preview_speed_kmh": ("preview_speed_mps", list, MPS_PER_KMH),
            "preview_up_time_s": ("preview_up_time_s", list, None),
            "brake_floor_speed_kmh": ("brake_floor_speed_mps", list, MPS_PER_KMH),
        })
        kind = kw.pop("kind", "map")
        if kind != "map":
            raise ConfigError(f"field 'shift_map.kind': {kind!r} is not a shift map (expected 'map')", source)
        for k in ("upshift_speed_mps", "downshift_speed_mps"):
            if k in kw and len(kw[k]) == 1:
                kw[k] = kw[k][0]
        try:
            return cls(**kw)
        except ConfigError as exc:
            raise ConfigError(exc.bare_message, source) from None

    def to_dict(self) -> dict:
        one = self.n_boundaries == 1
        up = [[u / MPS_PER_KMH for u in r] for r in self.upshift_speed_mps]
        dn = [[d / MPS_PER_KMH for d in r] for r in self.downshift_speed_mps]
        out = {
            "name": self.name,
            "accel_breakpoints_mps2": list(self.accel_breakpoints_mps2),
            "upshift_speed_kmh": up[0] if one else up,
            "downshift_speed_kmh": dn[0] if one else dn,
            "min_time_in_gear_s": self.min_time_in_gear_s,
            "shift_time_s": self.shift_time_s,
        }
        if any(k != 0.0 for k in self.grade_gain_mps):
            out["grade_gain_kmh_per_pct"] = [k / _GRADE_GAIN_FACTOR for k in self.grade_gain_mps]
        if self.has_preview:
            out["preview_time_s"] = list(self.preview_time_s)
            out["preview_speed_kmh"] = [v / MPS_PER_KMH for v in self.preview_speed_mps]
            if any(t > 0.0 for t in self.preview_up_time_s):
                out["preview_up_time_s"] = list(self.preview_up_time_s)
        if self.has_braking_hold:
            out["brake_floor_speed_kmh"] = [v / MPS_PER_KMH for v in self.brake_floor_speed_mps]
        return out
