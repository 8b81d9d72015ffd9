"""Shift maps optimised as controllers: the map's parameters are the decisions, the truck's energy with
that map driving it the objective.

Objective
---------
For a candidate map, the shift rule (:func:`optikit.controllers.shift.shift_decision`,
the rule the backward model and the forward simulator execute: hysteresis,
minimum time in gear, skip shifts) runs over every step of the weighted
training cycles and picks the gears; the objective is then the DP's cost of
that sequence, ``Σ_c w_c / d_c [Σ_k E_k(r_{g_k}) + Σ_{shifts} (E_s + ΔE_k)]``
(:class:`~optikit.studies.gearbox_costs.GearCosts`: the backward model's step
energies, the fixed shift energy and the regeneration each shift's traction
interruption forfeits).  Evaluated compiled for hundreds of maps per call
(:class:`optikit.controllers.synthesis.MapCosts`).  The DP optimum at the same
ratios and shift costs is a lower bound of every map's objective.

Parametrisation
---------------
Per boundary ``b`` and acceleration breakpoint ``i``: the middle of the
hysteresis band ``m[b, i]`` and its half width ``h[b, i] >= 0`` (km/h;
``U = m + h``, ``D = max(m − h, 0)``, so a downshift threshold never exceeds its
upshift threshold), the thresholds linear in the demanded acceleration between
the breakpoints (smooth in the parameters: each threshold moves continuously
with them); optionally a grade gain per boundary (km/h per % of grade: uphill
shift later); the minimum time in gear (s, from the DP's upwards); optionally
the route preview per boundary (:class:`~optikit.controllers.ShiftMap`: the
horizon ``τ_b`` [s] within which a stop of the reference raises both
thresholds to ``V_b`` [km/h]), so that the map can shift down while cruising
before a stop as the DP does, and optionally its upshift-only horizon ``τ_u,b``
[s]; optionally the braking hold per boundary (the floor ``F_b`` [km/h] above
which no downshift is taken while the demand brakes,
:func:`~optikit.controllers.shift.demand_brakes` of the backward model's step
data, as the backward model and the forward simulator read it).  Both start
off (0) in every start map.

Method, and why
---------------
Compass (pattern) search (:func:`optikit.methods.search.compass`, axes only):
poll ±h along every parameter, move to the best point if it lowers the
objective, else halve h, from 8 km/h (bands 4 km/h, grade gains 2, time 2 s)
down to 0.25.  The objective is a piecewise-*constant* function of the
parameters — a threshold changes the energy only when it moves past a step's
speed and flips a gear — so its gradient is zero almost everywhere and
undefined at the jumps: gradient methods (and relaxations that smooth the
gear choice) would optimise a controller other than the one the truck runs.
A pattern search needs only objective values, takes the exact rule, and with
compiled batch evaluation (2 n polls per call) costs well under a second per
map on a 100 km mission.  It starts from several maps (the map that imitates
the DP's gears with each band of ``map_hysteresis_kmh``, and any map given —
the problem's own, a previous optimum) and keeps the best; a poll point is
accepted only if it is strictly better, so the result is never worse than the
best start (:func:`optimise_map` checks it and returns the start otherwise).
With the preview, a start without one is also tried with the best preview of
a small grid (``τ`` 2-32 s × ``V`` 30-90 km/h, boundary by boundary,
:func:`preview_seed`): with ``τ = 0`` the objective is flat in ``V`` and with
``V`` below the thresholds flat in ``τ``, so a compass step from "off" would
never find the preview.  The compass runs from the best
:data:`COMPASS_STARTS` starts; line sweeps (each parameter over a grid of its
whole range, :func:`line_sweeps`) from the best result then leave the
compass's local minimum, and a finer compass polishes.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from optikit.backward.schema import D as ROW
from optikit.controllers import ShiftMap
from optikit.controllers.shift import demand_brakes
from optikit.controllers.synthesis import MapCosts, initial_thresholds
from optikit.methods import search
from optikit.studies.gearbox_costs import GearCosts
from optikit.units import MPS_PER_KMH

__all__ = ["MapParameters", "map_costs_for", "optimise_map", "MapSearch", "map_objective", "ratio_polish",
           "preview_seed", "PREVIEW_TIMES_S", "PREVIEW_SPEEDS_KMH"]

_PCT = 100.0  # % per unit grade

#: The preview grid of :func:`preview_seed`: horizons [s] and speeds [km/h].
PREVIEW_TIMES_S = (2.0, 4.0, 8.0, 16.0, 32.0)
PREVIEW_SPEEDS_KMH = (30.0, 45.0, 60.0, 90.0)
#: Grid points per parameter and largest number of sweeps of :func:`line_sweeps`.
LINE_GRID = 41
LINE_SWEEPS = 3
#: Starts (the best by their objective) a compass search runs from.
COMPASS_STARTS = 6
#: Preview horizons of the DP-imitating starts (:func:`dp_starts`). [s]
PREVIEW_FIT_TIMES_S = (20.0,)
#: Largest preview horizon of the search. [s]
PREVIEW_TIME_MAX_S = 90.0


def map_costs_for(costs: GearCosts, breakpoints, speed_views: bool = True) -> MapCosts:
    """The compiled map evaluator over the cycle set of ``costs`` (its steps, cycle starts and weights).

    With ``speed_views`` the objective is the mean over the rule deciding on the step's mean speed (the backward
    model's rule), on its start speed and on its end speed with the preview as seen at the step's end (module
    docstring): robust to the forward simulator's decision timing.
    """
    ev = costs.ev
    n = ev.n
    v, a, dt = ev.data[ROW.speed_mps, :n], ev.data[ROW.accel_mps2, :n], ev.data[ROW.dt_s, :n]
    views = [v, np.maximum(v - 0.5 * a * dt, 0.0), np.maximum(v + 0.5 * a * dt, 0.0)] if speed_views else None
    delays = [0.0, 0.0, dt] if speed_views else None
    braking = demand_brakes(ev.model, v, a, ev.data[ROW.grade, :n], ev.data[ROW.moving, :n], ev.p)
    return MapCosts(v, a, ev.data[ROW.grade, :n], dt, [sl.start for sl in costs.slices], ev.omega[:n], breakpoints,
                    costs.G, views, delays, np.asarray(braking, dtype=float))


@dataclass(frozen=True)
class MapParameters:
    """The map's decision vector (module docstring): mids, half bands [km/h], grade gains [km/h per %],
    minimum time in gear [s], preview horizons [s] and speeds [km/h], upshift preview horizons [s] (with
    ``preview_up``), braking floors [km/h] (with ``brake_hold``)."""

    n_boundaries: int
    breakpoints: tuple
    grade: bool = False
    t_min_lo_s: float = 2.0
    t_min_hi_s: float = 15.0
    shift_time_s: float = 0.5
    v_max_kmh: float = 150.0
    preview: bool = False
    preview_up: bool = False
    brake_hold: bool = False

    @property
    def nb(self) -> int:
        return len(self.breakpoints)

    @property
    def preview_offset(self) -> int:
        """Index of the first preview entry (B horizons, then B speeds)."""
        return 2 * self.n_boundaries * self.nb + (self.n_boundaries if self.grade else 0) + 1

    @property
    def size(self) -> int:
        B = self.n_boundaries
        return self.preview_offset + (2 * B if self.preview else 0) + (B if self.preview and self.preview_up else 0) \
            + (B if self.brake_hold else 0)

    def encode(self, smap: ShiftMap) -> np.ndarray:
        """The vector of a map with these breakpoints (thresholds interpolated onto them otherwise)."""
        up, dn = smap.boundary_thresholds(np.asarray(self.breakpoints))
        up, dn = up / MPS_PER_KMH, dn / MPS_PER_KMH
        x = [*(0.5 * (up + dn)).ravel(), *(0.5 * (up - dn)).ravel()]
        if self.grade:
            x += [k / MPS_PER_KMH / _PCT for k in smap.grade_gain_mps]
        x.append(min(max(smap.min_time_in_gear_s, self.t_min_lo_s), self.t_min_hi_s))
        if self.preview:
            x += [*smap.preview_time_s, *(v / MPS_PER_KMH for v in smap.preview_speed_mps)]
            if self.preview_up:
                x += list(smap.preview_up_time_s)
        if self.brake_hold:
            x += [v / MPS_PER_KMH for v in smap.brake_floor_speed_mps]
        return np.array(x, dtype=float)

    def rows(self, X) -> np.ndarray:
        """Rows of :meth:`MapCosts.vector` (SI) for vectors ``X`` (M × size)."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        B, nb = self.n_boundaries, self.nb
        mid, half = X[:, : B * nb], X[:, B * nb: 2 * B * nb]
        up = (mid + half) * MPS_PER_KMH
        dn = np.maximum(mid - half, 0.0) * MPS_PER_KMH
        o = 2 * B * nb
        gg = X[:, o: o + B] * MPS_PER_KMH * _PCT if self.grade else np.zeros((X.shape[0], B))
        o += B if self.grade else 0
        t_min = X[:, o: o + 1]
        zero = np.zeros((X.shape[0], B))
        o += 1
        pt, pv, pu, fl = zero, zero, zero, zero
        if self.preview:
            pt, pv = X[:, o: o + B], X[:, o + B: o + 2 * B] * MPS_PER_KMH
            o += 2 * B
            if self.preview_up:
                pu = X[:, o: o + B]
                o += B
        if self.brake_hold:
            fl = X[:, o: o + B] * MPS_PER_KMH
        return np.hstack([up, dn, gg, t_min, pt, pv, pu, fl])

    def to_map(self, x, name: str = "optimised") -> ShiftMap:
        r = self.rows(x)[0]
        B, nb = self.n_boundaries, self.nb
        o = 2 * B * nb + B
        return ShiftMap(accel_breakpoints_mps2=self.breakpoints, upshift_speed_mps=r[: B * nb].reshape(B, nb),
                        downshift_speed_mps=r[B * nb: 2 * B * nb].reshape(B, nb),
                        grade_gain_mps=r[2 * B * nb: o], min_time_in_gear_s=float(r[o]),
                        preview_time_s=r[o + 1: o + 1 + B], preview_speed_mps=r[o + 1 + B: o + 1 + 2 * B],
                        preview_up_time_s=r[o + 1 + 2 * B: o + 1 + 3 * B],
                        brake_floor_speed_mps=r[o + 1 + 3 * B: o + 1 + 4 * B], shift_time_s=self.shift_time_s,
                        name=name)

    def bounds(self) -> list:
        B, nb = self.n_boundaries, self.nb
        b = [(0.0, self.v_max_kmh)] * (B * nb) + [(0.0, 30.0)] * (B * nb)
        if self.grade:
            b += [(-10.0, 10.0)] * B
        b += [(self.t_min_lo_s, self.t_min_hi_s)]
        if self.preview:
            b += [(0.0, PREVIEW_TIME_MAX_S)] * B + [(0.0, self.v_max_kmh)] * B
            if self.preview_up:
                b += [(0.0, PREVIEW_TIME_MAX_S)] * B
        if self.brake_hold:
            b += [(0.0, self.v_max_kmh)] * B
        return b

    def steps(self) -> tuple[np.ndarray, np.ndarray]:
        """Initial compass steps and their floors."""
        B, nb = self.n_boundaries, self.nb
        h0 = [8.0] * (B * nb) + [4.0] * (B * nb) + ([2.0] * B if self.grade else []) + [2.0] + (
            [8.0] * B + [8.0] * B if self.preview else []) + ([8.0] * B if self.preview and self.preview_up else []) \
            + ([8.0] * B if self.brake_hold else [])
        return np.array(h0), np.full(len(h0), 0.25)


def map_objective(mc: MapCosts, par: MapParameters):
    """The batch objective ``f(list of vectors) -> kWh/km`` of the compass search."""
    def f(points):
        return mc.evaluate(par.rows(np.asarray(points)))[0]
    return f


@dataclass
class MapSearch:
    """Outcome of :func:`optimise_map`."""

    shift_map: ShiftMap
    objective_kwh_per_km: float
    start_objective_kwh_per_km: float
    starts: list = field(default_factory=list)
    evaluations: int = 0
    polls: int = 0
    time_s: float = 0.0


def dp_starts(mc: MapCosts, par: MapParameters, dp_gears: list[np.ndarray], hysteresis_kmh) -> list[ShiftMap]:
    """Maps imitating the DP's gears (:func:`initial_thresholds`), one per band of ``hysteresis_kmh``; with the
    preview also, for each horizon of :data:`PREVIEW_FIT_TIMES_S`, the thresholds fitted to the steps farther
    from a stop than the horizon, with the preview holding the lower gears within it (at any speed)."""
    g = np.concatenate([np.asarray(x) for x in dp_gears])
    B = par.n_boundaries
    fits = [(0.0, mc.v > 0)]
    if par.preview:
        fits += [(tau, (mc.v > 0) & (mc.t_levels[0] >= tau)) for tau in PREVIEW_FIT_TIMES_S]
    out = []
    for tau, sel in fits:
        thr = initial_thresholds(mc.v, mc.a, g, sel, par.breakpoints, B + 1) / MPS_PER_KMH
        for hb in hysteresis_kmh:
            x = np.concatenate([thr.ravel(), np.full(thr.size, 0.5 * float(hb)), np.zeros(B) if par.grade else [],
                                [par.t_min_lo_s], np.full(B, tau) if par.preview else [],
                                np.full(B, par.v_max_kmh if tau > 0 else 0.0) if par.preview else [],
                                np.zeros(B) if par.preview and par.preview_up else [],
                                np.zeros(B) if par.brake_hold else []])
            label = f"dp-fit-{float(hb):g}kmh" + (f"-preview-{tau:g}s" if tau > 0 else "")
            out.append(par.to_map(x, name=label))
    return out


def preview_seed(mc: MapCosts, par: MapParameters, smap: ShiftMap) -> ShiftMap:
    """``smap`` (on the search's breakpoints) with the best preview of the grid :data:`PREVIEW_TIMES_S` ×
    :data:`PREVIEW_SPEEDS_KMH`, boundary by boundary from the first (no preview where no grid point is better)."""
    x = par.encode(smap)
    f_best = float(mc.evaluate(par.rows(x))[0][0])
    B = par.n_boundaries
    o = par.preview_offset  # the preview entries: B horizons, then B speeds
    for b in range(B):
        cands = []
        for tau in PREVIEW_TIMES_S:
            for v_kmh in PREVIEW_SPEEDS_KMH:
                c = x.copy()
                c[o + b], c[o + B + b] = tau, v_kmh
                cands.append(c)
        vals = mc.evaluate(par.rows(np.array(cands)))[0]
        i = int(np.argmin(vals))
        if vals[i] < f_best:
            x, f_best = cands[i], float(vals[i])
    return par.to_map(x, name=f"{smap.name}+preview")


def line_sweeps(f, x0, f0: float, bounds, n_grid: int = LINE_GRID, max_sweeps: int = LINE_SWEEPS):
    """Coordinate line searches: each parameter in turn over a grid of ``n_grid`` values across its bounds (the
    others fixed, one batch call), moved to the best value when strictly better; sweeps repeat while one
    improves.  Returns (x, f, sweeps)."""
    x = np.asarray(x0, dtype=float).copy()
    fx = float(f0)
    sweeps = 0
    for sweeps in range(1, max_sweeps + 1):
        improved = False
        for i, (lo, hi) in enumerate(bounds):
            pts = np.repeat(x[None], n_grid, axis=0)
            pts[:, i] = np.linspace(lo, hi, n_grid)
            vals = np.asarray(f(list(pts)), dtype=float)
            j = int(np.argmin(vals))
            if vals[j] < fx - 1e-12 * abs(fx):
                x, fx, improved = pts[j], float(vals[j]), True
        if not improved:
            break
    return x, fx, sweeps


def optimise_map(mc: MapCosts, par: MapParameters, starts: list[ShiftMap], *, max_polls: int = 400,
                 name: str = "optimised", n_compass: int = COMPASS_STARTS, sweep_starts: int = 1) -> MapSearch:
    """Compass searches from the ``n_compass`` best starts, line sweeps from the best ``sweep_starts`` of their
    results (:func:`line_sweeps`, then a finer compass); the best of all (module docstring).

    Never worse than the best start: every start is evaluated, a move needs a
    strict improvement, and the result is checked against the starts.  With
    the preview, each start without one is tried with its :func:`preview_seed` too.
    """
    t0 = time.perf_counter()
    if par.preview:
        starts = list(starts) + [preview_seed(mc, par, s) for s in starts if not s.has_preview]
    f = map_objective(mc, par)
    bounds = par.bounds()
    h0, floor = par.steps()
    e0 = mc.evaluations
    X0 = np.array([np.clip(par.encode(s), [b[0] for b in bounds], [b[1] for b in bounds]) for s in starts])
    F0 = f(list(X0))
    # the starts as given (their own breakpoints) are the reference "never worse than"
    f_given = [mc.value(s) if tuple(s.accel_breakpoints_mps2) != tuple(par.breakpoints) else float(F0[i])
               for i, s in enumerate(starts)]
    best_start = int(np.argmin(f_given))
    info, best, polls, finals = [], None, 0, []
    order = [i for i in np.argsort(F0, kind="stable") if math.isfinite(F0[i])][:max(1, n_compass)]
    for i in range(len(starts)):
        if i not in order:
            info.append({"start": starts[i].name, "kwh_per_km": float(f_given[i]) if math.isfinite(f_given[i])
                         else None, "final_kwh_per_km": None})
            continue
        r = search.compass(f, X0[i], float(F0[i]), h0, bounds, floor, rel_improvement=1e-12, max_polls=max_polls)
        polls += r.polls
        info.append({"start": starts[i].name, "kwh_per_km": float(f_given[i]), "final_kwh_per_km": float(r.f),
                     "polls": r.polls, "moves": r.moves})
        finals.append((float(r.f), r.x))
        if best is None or r.f < best[1] - 1e-15:
            best = (r.x, r.f)
    # line sweeps from the best compass results (out of the compass's local minima), then a finer compass
    for fx, x in sorted(finals, key=lambda t: t[0])[:sweep_starts]:
        xs, fs, n_sw = line_sweeps(f, x, fx, bounds)
        if fs < fx - 1e-12 * abs(fx):
            r = search.compass(f, xs, fs, 0.25 * h0, bounds, floor, rel_improvement=1e-12, max_polls=max_polls)
            polls += r.polls
            xs, fs = r.x, float(r.f)
        info.append({"start": "line sweeps", "kwh_per_km": float(fx), "final_kwh_per_km": float(fs), "sweeps": n_sw})
        if fs < best[1] - 1e-15:
            best = (xs, fs)
    if best is None or best[1] > f_given[best_start]:  # no start improved on itself: keep the best start
        smap, fbest = starts[best_start], float(f_given[best_start])
    else:
        smap, fbest = par.to_map(best[0], name=name), float(best[1])
    return MapSearch(smap, fbest, float(f_given[best_start]), info, mc.evaluations - e0, polls,
                     time.perf_counter() - t0)


def map_value(costs: GearCosts, mc: MapCosts, ratios, smap: ShiftMap) -> float:
    """The objective of ``smap`` at ``ratios``. [kWh/km]"""
    C, S = costs.map_rows(ratios)
    mc.set_costs(C, S)
    return mc.value(smap)


def ratio_polish(costs: GearCosts, mc: MapCosts, smap: ShiftMap, ratios, box: list, *, h0: float = 0.25,
                 h_min: float = 0.01):
    """Compass search over the ratios with the map fixed (the map's objective): (ratios, kWh/km, result)."""
    def f(points):  # falling ratios only: gear 1 is the largest
        return np.array([map_value(costs, mc, p, smap) if all(a >= b for a, b in zip(p, p[1:])) else np.inf
                         for p in points])

    x0 = np.asarray(ratios, dtype=float)
    f0 = map_value(costs, mc, x0, smap)
    r = search.compass(f, x0, f0, h0, box, h_min, rel_improvement=1e-12)
    return tuple(float(v) for v in r.x), float(r.f), r
