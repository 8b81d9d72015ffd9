"""Torque split between a front and a rear motor (issue 5, study kind 'torque-split').

The truck has two motors (two elfa-160 by default, +250 kg), one per axle.  At
every step the controller chooses the *mode* (both motors, front only, rear
only) and the *share*: the front share of the traction force when driving, the
front share of the braking demand offered to the motors when braking (the
'dual' blending of thesis section 6.2.2: each motor takes its share capped by
its regenerative capacity, the friction brakes the rest, equally front and
rear).  A motor not used is either decoupled (no losses) or keeps spinning
(speed losses), ``decouple_idle_motor``.  Optionally the front and rear ratios
are optimised jointly with the split.

Formulation
-----------
Objective: battery energy per km, ``J = Σ_c w_c E_c / d_c / Σ_c w_c`` over the
cycles ``c`` (weights ``problem.cycle_weights``), ``E_c = Σ_k P_batt,k Δt_k``
from the backward model (:class:`~optikit.backward.model.BackwardModel`).

*Inner problem, ratios fixed: exact, per step.*  Given the ratios, step ``k``
of the backward model depends on the controls of that step only, except
through the state of charge, which enters solely through the 90 % regeneration
cut-off.  With the SoC trajectory held fixed the problem separates into one
problem per step::

    min over m in {front, rear, both}, u in [0, 1]:  P_batt,k(m, u)
    s.t. every engaged motor within its torque envelope and speed limit,
         (idle motors within their speed limit unless decoupled)

solved by enumeration of the three modes and, in mode 'both', a nested grid
over the share: 101 shares (0.01), then 41 around the best (0.0005), then 21
(0.000025), plus the proportional share ``F_env,f / (F_env,f + F_env,r)`` that
is feasible whenever any share is (so a narrow feasible window near the
envelope is not missed).  ``P_batt,k`` is smooth in the share between the
kinks at zero torque (the modes' boundaries) and the regenerative caps, so the
nested grid converges on the per-step optimum; ``tests/problems/
test_torque_split.py`` checks it against a dense 0.1 % grid in every mode.
The candidates are evaluated by the model's own step function, mapped over
steps × candidates (CasADi ``map``, JIT-compiled when a C compiler is present).
Afterwards the exact model is re-run over the cycle with the chosen controls
(``mapaccum``, the SoC carried); if the regeneration cut-off changes at any
braking step the per-step problem is solved again on the new SoC trajectory
(at most three times; the count and the separable-vs-exact gap are reported).

*Outer problem, the ratios (``optimise_ratios = true``).*  ``J*(g_f, g_r)`` =
the weighted sum of the per-step minima.  A coarse scan over the box allowed
by the requirements (``ratio_scan_points`` per axis) picks a start; IPOPT then
minimises ``J*`` over the two ratios (limited-memory Hessian), the objective
being the exact inner problem wrapped as a CasADi ``Callback`` whose gradient
is the envelope theorem's ``dJ*/dg = Σ_k Δt_k ∂P_k/∂g`` at the inner optimum
(the step function's exact derivative, mapped over the steps), subject to
the requirements (:func:`~optikit.problems.common.requirement_margins`: both
axles below their maximum speed and together above the road load at top
speed, their start-up forces summed for gradeability) and, per driving step,
the two envelopes covering the demand (so some mode is feasible).  ``J*`` is
piecewise smooth (modes switch at isolated ratios), so IPOPT may stop at an
acceptable point; the result is kept only if the exact ``J*`` there is no
worse than the best scan point.  (A joint NLP over the ratios and all the
per-step shares, modes fixed, was tried first: on 600 steps IPOPT needed over
200 s and did not converge on the kinks, so it was dropped.)

*Split map.*  The per-step optimum is a function of the step; the forward
simulator needs a controller: a :class:`~optikit.controllers.SplitMap` over
demanded wheel force and speed.  Each breakpoint owns the steps nearest to it
(the map's mode lookup is nearest-breakpoint); its (mode, share) minimises the
energy of those steps among the grid candidates, feasible for all of them
(traction: any share; braking: the shares the map executes, 0.5 for 'both', 1
front only, 0 rear only, see :func:`optikit.backward.api.controls_for`).  The
share table holds, at every breakpoint, the best 'both' share (so the
bilinear interpolation of the share stays meaningful next to single-motor
cells).  The map is evaluated in the exact backward model through
``controls_for`` and its energy reported against the per-step optimum.

Comparisons reported (``compare = true``): the thesis's equal split (both
motors, 50 %, at the problem's ratios), the optimised split with and without
decoupling, the optimised ratios (when asked), and a single elfa-200 at 7.21
(serial blending, 25 t) on the same cycle traces.

Study keys (``[study]``), besides the requirements of
:class:`~optikit.problems.common.Requirements`:

=========================  ========  ===============================================
key                        default   meaning
=========================  ========  ===============================================
``decouple_idle_motor``    problem   an unused motor is decoupled (no losses)
``optimise_ratios``        false     optimise front and rear ratios with the split
``ratio_scan_points``      5         coarse scan points per ratio axis (>= 1)
``share_grid_points``      101       first-level share grid (>= 11)
``map_force_points``       25        force breakpoints of the derived split map
``map_speed_points``       18        speed breakpoints of the derived split map
``compare``                true      compute the comparison variants
``max_outer_iterations``   6         IPOPT iterations on the ratios / 10
=========================  ========  ===============================================
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd

from optikit.backward.model import BackwardModel, jit_available, output_index
from optikit.backward.result import BackwardResult
from optikit.components import motor as motor_c, transmission, vehicle
from optikit.config import Problem, load_param_set
from optikit.controllers import MODE_BOTH, MODE_FRONT, MODE_REAR, SplitMap
from optikit.errors import ConfigError, did_you_mean
from optikit.problems.common import (OptimisationResult, Requirements, binding_requirement,
                                     requirement_margins)

__all__ = ["solve", "optimal_split", "derive_split_map", "evaluate_split_map", "ratio_limits", "write_plots",
           "plot_operating_points", "STUDY_KEYS", "CycleSplit", "SplitEvaluator", "prepare_cycles"]

STUDY = "torque-split"
J_PER_M_PER_KWH_PER_KM = 3600.0
MODE_NAMES = {MODE_BOTH: "both", MODE_FRONT: "front", MODE_REAR: "rear"}

#: Keys of this study in the ``[study]`` table: (type, default, check, text).
STUDY_KEYS = {
    "decouple_idle_motor": (bool, None, None, "true or false"),
    "optimise_ratios": (bool, False, None, "true or false"),
    "ratio_scan_points": (int, 5, lambda v: 1 <= v <= 50, "an integer in [1, 50]"),
    "share_grid_points": (int, 101, lambda v: 11 <= v <= 2001, "an integer in [11, 2001]"),
    "map_force_points": (int, 25, lambda v: 2 <= v <= 200, "an integer in [2, 200]"),
    "map_speed_points": (int, 18, lambda v: 2 <= v <= 200, "an integer in [2, 200]"),
    "compare": (bool, True, None, "true or false"),
    "max_outer_iterations": (int, 6, lambda v: 1 <= v <= 50, "an integer in [1, 50]"),
    "jit": (bool, True, None, "true or false"),
}

_I_P = output_index("battery_power_w")
_I_INF = output_index("infeasible")
_I_MARGIN = output_index("traction_torque_margin_nm")
_I_OSPD = output_index("overspeed_margin_rad_s")
_I_SOC = output_index("soc")


# ----------------------------------------------------------------------------
# Options and input checks
# ----------------------------------------------------------------------------

def read_options(problem: Problem, keys: dict, opts: dict, allowed_extra: tuple = ()) -> dict:
    """Study options from the ``[study]`` table and keyword overrides, checked.

    Unknown ``[study]`` keys raise :class:`ConfigError` with a suggestion;
    requirement keys and ``kind`` are allowed (read by :class:`Requirements`).
    """
    src = problem.source or None
    known = set(keys) | set(Requirements.KEYS) | {"kind"} | set(allowed_extra)
    out = {}
    for k in problem.study:
        if k not in known:
            raise ConfigError(f"unknown key 'study.{k}'{did_you_mean(k, sorted(known))}", src)
    for k, v in opts.items():
        if k not in keys and k not in allowed_extra:
            raise ConfigError(f"unknown option '{k}'{did_you_mean(k, sorted(keys))}", src)
    for k, (typ, default, check, text) in keys.items():
        v = opts.get(k, problem.study.get(k, default))
        if v is None:
            out[k] = None
            continue
        if typ is bool and not isinstance(v, bool):
            raise ConfigError(f"field 'study.{k}': expected {text}, got {v!r}", src)
        if typ is int and (isinstance(v, bool) or not isinstance(v, int)):
            raise ConfigError(f"field 'study.{k}': expected {text}, got {v!r}", src)
        if typ is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"field 'study.{k}': expected {text}, got {v!r}", src)
            v = float(v)
        if check is not None and not check(v):
            raise ConfigError(f"field 'study.{k}': {v!r} is not {text}", src)
        out[k] = v
    for k in allowed_extra:
        if k in opts:
            out[k] = opts[k]
    return out


def prepare_cycles(problem: Problem, cycles, weights=None):
    """Cycles as :class:`~optikit.data.cycle.Cycle` objects with their weights, checked.

    ``cycles`` are Cycle objects or names (built-in or path); an empty set is a
    :class:`ConfigError`.  Weights default to ``problem.cycle_weights`` when
    their number matches, else equal.
    """
    from optikit.backward.api import load_problem_cycle
    from optikit.data.cycle import Cycle

    src = problem.source or None
    if cycles is None:
        cycles = list(problem.cycles)
    cycles = list(cycles)
    if not cycles:
        raise ConfigError("the cycle set is empty: give at least one cycle ('problem.cycles')", src)
    out = [c if isinstance(c, Cycle) else load_problem_cycle(problem, c) for c in cycles]
    if weights is None:
        weights = problem.cycle_weights if len(problem.cycle_weights) == len(out) else [1.0] * len(out)
    w = np.asarray(weights, dtype=float)
    if w.shape != (len(out),) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ConfigError(f"cycle weights: expected {len(out)} non-negative numbers with a positive sum, "
                          f"got {list(weights)!r}", src)
    for c in out:
        if c.distance_m <= 0:
            raise ConfigError(f"cycle '{c.name}' covers no distance: energy per km is undefined", src)
    return out, w


def check_dual(problem: Problem) -> None:
    """Raise unless the problem is a dual-motor layout."""
    if problem.powertrain.layout != "dual":
        raise ConfigError(f"study 'torque-split' needs powertrain.layout = 'dual', got "
                          f"'{problem.powertrain.layout}'", problem.source or None)


def with_powertrain(problem: Problem, **changes) -> Problem:
    """Copy of the problem with some powertrain fields replaced (validated)."""
    pt = dataclasses.replace(problem.powertrain, **changes)
    pt.validate(problem.source or None)
    return problem.replace(powertrain=pt)


def single_reference(problem: Problem, motor: str = "elfa-200", inverter: str = "skim600gd126dlm",
                     gear_ratio: float = 7.21) -> Problem:
    """The thesis's single-motor truck (elfa-200 at 7.21, serial blending) with the problem's truck and battery."""
    motors = dict(problem.motors)
    inverters = dict(problem.inverters)
    motors.setdefault(motor, load_param_set("motor", motor))
    inverters.setdefault(inverter, load_param_set("inverter", inverter))
    pt = dataclasses.replace(problem.powertrain, layout="single", motor=motor, inverter=inverter,
                             gear_ratio=gear_ratio, braking="serial", torque_scale=1.0)
    return problem.replace(powertrain=pt, motors=motors, inverters=inverters)


def ratio_limits(problem: Problem, req: Requirements, motors) -> list[tuple[float, float]]:
    """Bounds of each ratio: the requirement bounds, capped by the top-speed overspeed limit.

    ``motors`` are the (scaled) motors of the axles. [-]
    """
    v_top = req.top_speed_kmh / 3.6
    r_w = problem.truck.wheel_radius_m
    out = []
    for m in motors:
        g_top = m.max_speed_rad_s * r_w / v_top if v_top > 0 else math.inf
        out.append((req.ratio_min, min(req.ratio_max, g_top)))
    return out


# ----------------------------------------------------------------------------
# Vectorised evaluation of candidate controls
# ----------------------------------------------------------------------------

def _jit_opts(jit: bool) -> dict:
    if jit and jit_available():
        return {"jit": True, "compiler": "shell", "jit_cleanup": True,
                "jit_options": {"flags": ["-O2"], "verbose": False}}
    return {}


class SplitEvaluator:
    """Battery power and feasibility of one step under candidate split controls.

    Wraps the model's step function as ``h(soc, data[5], u, on_f, on_r, p) ->
    (P_batt, infeasible)`` with ``u`` both the traction and the braking front
    share (only one of them acts at a step), mapped over steps × candidates.

    Parameters
    ----------
    model
        The backward model (exact, dual layout).
    jit
        JIT-compile the step (needs a C compiler; falls back silently).
    """

    def __init__(self, model: BackwardModel, jit: bool = True):
        self.model = model
        step = model.step_function
        soc = ca.SX.sym("soc")
        data = ca.SX.sym("data", 5)
        u = ca.SX.sym("u")
        base = ca.SX.sym("base")
        on_f = ca.SX.sym("on_f")
        on_r = ca.SX.sym("on_r")
        p = ca.SX.sym("p", len(model.param_names))

        def out(share):
            _, y = step(soc, data, ca.vertcat(0.0, share, share, on_f, on_r), p)
            return [y[_I_P], y[_I_INF]]

        opts = _jit_opts(jit)
        self.h = ca.Function("split_candidate", [soc, data, u, on_f, on_r, p], out(u), opts)
        clipped = ca.fmin(ca.fmax(base + u, 0.0), 1.0)
        self.h_off = ca.Function("split_candidate_off", [soc, data, base, u, on_f, on_r, p], out(clipped), opts)
        self.n_calls = 0

    @functools.lru_cache(maxsize=32)
    def _uniform(self, n: int, k: int) -> ca.Function:
        inner = self.h.map("steps", "serial", n, [2, 3, 4, 5], [])
        return inner.map("candidates", "serial", k, [0, 1, 3, 4, 5], [])

    @functools.lru_cache(maxsize=32)
    def _offset(self, n: int, k: int) -> ca.Function:
        inner = self.h_off.map("steps", "serial", n, [3, 4, 5, 6], [])
        return inner.map("candidates", "serial", k, [0, 1, 2, 4, 5, 6], [])

    @functools.lru_cache(maxsize=32)
    def _per_step(self, n: int) -> ca.Function:
        return self.h_off.map("steps", "serial", n, [3, 4, 5, 6], [])

    def uniform(self, soc_dm, data_dm, shares, on_f, on_r, p_dm):
        """P and infeasibility (k × n) for the same ``shares`` (k) at every step."""
        n = data_dm.shape[1]
        k = len(shares)
        self.n_calls += n * k
        P, inf = self._uniform(n, k)(soc_dm, data_dm, ca.DM(np.asarray(shares, float)).T, on_f, on_r, p_dm)
        return np.asarray(P).reshape(k, n), np.asarray(inf).reshape(k, n) > 0.5

    def offset(self, soc_dm, data_dm, base, offsets, on_f, on_r, p_dm):
        """P and infeasibility (k × n) at ``clip(base_k + offset_j)`` (base: n, offsets: k)."""
        n = data_dm.shape[1]
        k = len(offsets)
        self.n_calls += n * k
        P, inf = self._offset(n, k)(soc_dm, data_dm, ca.DM(np.asarray(base, float)).T,
                                    ca.DM(np.asarray(offsets, float)).T, on_f, on_r, p_dm)
        return np.asarray(P).reshape(k, n), np.asarray(inf).reshape(k, n) > 0.5

    def per_step(self, soc_dm, data_dm, shares, on_f, on_r, p_dm):
        """P and infeasibility (n) at a share per step."""
        n = data_dm.shape[1]
        self.n_calls += n
        P, inf = self._per_step(n)(soc_dm, data_dm, ca.DM(np.asarray(shares, float)).T, 0.0, on_f, on_r, p_dm)
        return np.asarray(P).ravel(), np.asarray(inf).ravel() > 0.5


_EVALUATORS: dict = {}


def evaluator_for(problem: Problem, jit: bool = True) -> SplitEvaluator:
    """A :class:`SplitEvaluator` for the problem, cached per problem object (one JIT compile each).

    Problems hold dicts (not hashable), so the cache is keyed by identity and
    keeps the problem alive; it holds the last 8.
    """
    key = (id(problem), bool(jit))
    hit = _EVALUATORS.get(key)
    if hit is not None and hit[0] is problem:
        return hit[1]
    ev = SplitEvaluator(BackwardModel(problem), jit=jit)
    _EVALUATORS[key] = (problem, ev)
    while len(_EVALUATORS) > 8:
        _EVALUATORS.pop(next(iter(_EVALUATORS)))
    return ev


# ----------------------------------------------------------------------------
# Inner problem: the per-step optimum at fixed ratios
# ----------------------------------------------------------------------------

@dataclass(eq=False)
class CycleSplit:
    """Per-step optimal split over one cycle.

    Attributes
    ----------
    mode
        Chosen mode per step (0 both, 1 front only, 2 rear only). [-]
    share
        Front share of the traction force (driving steps) or of the braking
        demand offered to the motors (braking steps). [-]
    power_w
        Battery power at the optimum, from the exact re-evaluation. [W]
    feasible
        Whether some mode and share meet every envelope at the step. [-]
    ctrl
        The model's per-step controls (5 × n).
    f_req_n
        Demanded wheel force. [N]
    energy_j, distance_m
        Battery energy over the cycle (exact re-evaluation) and distance. [J], [m]
    separable_gap_j
        Exact energy minus the sum of the per-step minima (SoC coupling). [J]
    candidates
        Level-1 grid powers for the split map: dict with ``shares`` (k),
        ``both`` (k × n), ``front`` (n), ``rear`` (n), infeasible entries +inf. [W]
    """

    cycle: object
    mode: np.ndarray
    share: np.ndarray
    power_w: np.ndarray
    feasible: np.ndarray
    ctrl: np.ndarray
    f_req_n: np.ndarray
    energy_j: float
    distance_m: float
    separable_gap_j: float
    soc_iterations: int
    Y: np.ndarray = field(repr=False)
    totals: np.ndarray = field(repr=False)
    soc_end: float = 0.0
    candidates: dict = field(default_factory=dict, repr=False)
    p: np.ndarray = field(default=None, repr=False)

    @property
    def kwh_per_km(self) -> float:
        return self.energy_j / self.distance_m / J_PER_M_PER_KWH_PER_KM

    def first_infeasible(self) -> int | None:
        data_moving = self.Y[_I_INF] > 0.5
        bad = np.flatnonzero(~self.feasible | data_moving)
        return int(bad[0]) if bad.size else None


def demanded_force_n(model: BackwardModel, data: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Wheel force demand of each step for parameter vector ``p`` (0 at standstill). [N]"""
    truck = model.truck_with(p)
    mass = float(model.effective_mass_kg(p))
    return data[4] * vehicle.wheel_force_demand_n(truck, data[0], data[1], data[2], mass)


def envelope_forces_n(model: BackwardModel, data: np.ndarray, p: np.ndarray):
    """Traction envelope at the wheels of the front and the rear motor at each step's speed. [N]"""
    pr = model.problem
    P = dict(zip(model.param_names, p))
    r_w, eta = P["wheel_radius_m"], P["gearbox_efficiency"]
    out = []
    for m, g, s in ((pr.front_motor, P["front_gear_ratio"], P["front_torque_scale"]),
                    (pr.rear_motor, P["gear_ratio"], P["torque_scale"])):
        ms = m.scaled(s)
        w = transmission.motor_speed_rad_s(data[0], g, r_w)
        out.append(np.asarray(motor_c.max_torque_nm(ms, w)) * g * eta / r_w)
    return out


def _idle_overspeed(model: BackwardModel, data: np.ndarray, p: np.ndarray):
    """Per-step flags: the front / rear motor over its speed limit (matters when idle and not decoupled)."""
    pr = model.problem
    P = dict(zip(model.param_names, p))
    r_w = P["wheel_radius_m"]
    flags = []
    for m, g in ((pr.front_motor, P["front_gear_ratio"]), (pr.rear_motor, P["gear_ratio"])):
        w = transmission.motor_speed_rad_s(data[0], g, r_w)
        flags.append((w > m.max_speed_rad_s) & (data[4] > 0))
    return flags


def _exact(model: BackwardModel, prep, ctrl: np.ndarray, p: np.ndarray):
    f = model.cycle_function(prep.n_steps)
    Y, totals, soc_end = f(model.problem.battery.soc_initial, prep.data_dm, ca.DM(ctrl), ca.DM(p))
    return np.asarray(Y), np.asarray(totals).ravel(), float(soc_end)


def _soc_start(model: BackwardModel, Y: np.ndarray) -> np.ndarray:
    soc0 = model.problem.battery.soc_initial
    return np.concatenate([[soc0], Y[_I_SOC, :-1]])


def optimal_split(evaluator: SplitEvaluator, prep, p: np.ndarray, *, grid_points: int = 101,
                  keep_candidates: bool = True, max_soc_iterations: int = 3) -> CycleSplit:
    """Per-step optimal mode and share over one cycle at fixed parameters (ratios).

    Parameters
    ----------
    evaluator
        The candidate evaluator of the (dual) problem.
    prep
        The cycle prepared by :meth:`BackwardModel.prepare`.
    p
        Model parameter vector (ratios, scales, ...).
    grid_points
        First-level share grid (the refinement levels follow, see the module doc).
    keep_candidates
        Keep the level-1 grid powers (for the split map).
    """
    model = evaluator.model
    data = prep.data
    n = prep.n_steps
    dt = data[3]
    p = np.asarray(p, dtype=float)
    p_dm = ca.DM(p)
    decoupled = model.problem.powertrain.decouple_idle_motor
    f_env_f, f_env_r = envelope_forces_n(model, data, p)
    with np.errstate(invalid="ignore", divide="ignore"):
        s_prop = np.where(f_env_f + f_env_r > 0, f_env_f / (f_env_f + f_env_r), 0.5)
    ospd_f, ospd_r = _idle_overspeed(model, data, p)
    idle_bad = (ospd_f | ospd_r) if not decoupled else np.zeros(n, bool)
    f_req = demanded_force_n(model, data, p)
    grid = np.linspace(0.0, 1.0, grid_points)
    h1 = grid[1] - grid[0]
    levels = [(h1, 41), (h1 / 20.0, 21)]

    # start from the equal split to get a SoC trajectory
    ctrl0 = model.default_controls(n)
    ctrl0[1:3] = 0.5
    Y, _, _ = _exact(model, prep, ctrl0, p)
    soc = _soc_start(model, Y)
    it = 0
    while True:
        it += 1
        soc_dm = ca.DM(soc).T

        def masked(P, inf):
            return np.where(inf | idle_bad, np.inf, P)

        Pg, infg = evaluator.uniform(soc_dm, prep.data_dm, grid, 1.0, 1.0, p_dm)
        Pg = masked(Pg, infg)
        Pp, infp = evaluator.per_step(soc_dm, prep.data_dm, s_prop, 1.0, 1.0, p_dm)
        Pp = masked(Pp, infp)
        j = np.argmin(Pg, axis=0)
        best_s = grid[j]
        best_P = Pg[j, np.arange(n)]
        use_p = Pp < best_P
        best_s = np.where(use_p, s_prop, best_s)
        best_P = np.where(use_p, Pp, best_P)
        for h, k in levels:
            offs = np.linspace(-h, h, k)
            Po, info = evaluator.offset(soc_dm, prep.data_dm, best_s, offs, 1.0, 1.0, p_dm)
            Po = masked(Po, info)
            jo = np.argmin(Po, axis=0)
            cand_P = Po[jo, np.arange(n)]
            better = cand_P < best_P
            best_s = np.where(better, np.clip(best_s + offs[jo], 0.0, 1.0), best_s)
            best_P = np.where(better, cand_P, best_P)
        Pf, inff = evaluator.uniform(soc_dm, prep.data_dm, [1.0], 1.0, 0.0, p_dm)
        Pr, infr = evaluator.uniform(soc_dm, prep.data_dm, [0.0], 0.0, 1.0, p_dm)
        Pf = masked(Pf, inff)[0]
        Pr = masked(Pr, infr)[0]
        # order: front, rear, both; ties go to the first (a single motor)
        allP = np.vstack([Pf, Pr, best_P])
        pick = np.argmin(allP, axis=0)
        P_opt = allP[pick, np.arange(n)]
        feasible = np.isfinite(P_opt)
        mode = np.array([MODE_FRONT, MODE_REAR, MODE_BOTH])[pick]
        share = np.where(mode == MODE_FRONT, 1.0, np.where(mode == MODE_REAR, 0.0, best_s))
        # an infeasible step keeps the equal split (so the exact run shows what is unmet)
        mode = np.where(feasible, mode, MODE_BOTH)
        share = np.where(feasible, share, 0.5)
        ctrl = model.default_controls(n)
        ctrl[1] = share
        ctrl[2] = share
        ctrl[3] = (mode != MODE_REAR).astype(float)
        ctrl[4] = (mode != MODE_FRONT).astype(float)
        Y, totals, soc_end = _exact(model, prep, ctrl, p)
        soc_new = _soc_start(model, Y)
        cut_old = soc >= model.problem.battery.soc_max
        cut_new = soc_new >= model.problem.battery.soc_max
        braking = f_req < 0
        if not np.any((cut_old != cut_new) & braking) or it >= max_soc_iterations:
            break
        soc = soc_new
    energy = float(totals[_I_P])
    sep = float(np.sum(np.where(feasible, P_opt, Y[_I_P]) * dt))
    cands = {}
    if keep_candidates:
        cands = {"shares": grid, "both": Pg, "front": Pf, "rear": Pr}
    return CycleSplit(cycle=prep.cycle, mode=mode.astype(int), share=share, power_w=Y[_I_P].copy(),
                      feasible=feasible & ~(Y[_I_INF] > 0.5), ctrl=ctrl, f_req_n=f_req, energy_j=energy,
                      distance_m=float(data[0] @ dt), separable_gap_j=energy - sep, soc_iterations=it, Y=Y,
                      totals=totals, soc_end=soc_end, candidates=cands, p=p)


# ----------------------------------------------------------------------------
# The split map
# ----------------------------------------------------------------------------

def _breakpoints(lo: float, hi: float, n: int, include_zero: bool = True) -> np.ndarray:
    if hi <= lo:
        hi = lo + 1.0
    bp = np.linspace(lo, hi, n)
    if include_zero and lo < 0 < hi:
        bp[np.argmin(np.abs(bp))] = 0.0
    return np.unique(bp)


def derive_split_map(splits: list[CycleSplit], weights, *, force_points: int = 25, speed_points: int = 18,
                     name: str = "optimal-split") -> SplitMap:
    """A :class:`SplitMap` from per-step optima: per breakpoint, the energy-minimal (mode, share).

    Each breakpoint owns the moving steps nearest to it (as the map's mode
    lookup does); traction candidates are the level-1 shares in mode 'both'
    and the two single-motor modes, braking candidates what the map executes
    (0.5 in 'both', front only, rear only).  Steps are weighted by the cycle
    weight over the cycle distance (the objective's weighting).
    """
    f_all = np.concatenate([s.f_req_n for s in splits])
    v_all = np.concatenate([s.cycle.steps()["speed_mps"] for s in splits])
    moving = np.concatenate([s.Y[_I_P] * 0 + (np.abs(s.f_req_n) > 0) for s in splits]) > 0
    f_lo = float(np.min(f_all[moving], initial=-1.0))
    f_hi = float(np.max(f_all[moving], initial=1.0))
    fb = _breakpoints(min(f_lo, -1.0), max(f_hi, 1.0), force_points)
    vb = _breakpoints(0.0, max(float(np.max(v_all, initial=1.0)), 1.0), speed_points, include_zero=False)
    grid = splits[0].candidates["shares"]
    k = grid.size
    i_half = int(np.argmin(np.abs(grid - 0.5)))
    nf, nv = fb.size, vb.size
    # candidate energies per cell: rows 0..k-1 'both' at grid shares, k front, k+1 rear
    E = np.zeros((nf, nv, k + 2))
    E_brake = np.zeros((nf, nv, 3))  # both at 0.5, front, rear
    count = np.zeros((nf, nv), int)
    for s, w in zip(splits, np.asarray(weights, float)):
        c = s.candidates
        dt = s.cycle.steps()["dt_s"]
        wt = w / s.distance_m * dt
        v = s.cycle.steps()["speed_mps"]
        i = np.abs(np.clip(s.f_req_n, fb[0], fb[-1])[:, None] - fb).argmin(1)
        j = np.abs(np.clip(v, vb[0], vb[-1])[:, None] - vb).argmin(1)
        mv = np.abs(s.f_req_n) > 0
        trac = mv & (s.f_req_n > 0)
        brake = mv & (s.f_req_n < 0)
        cand = np.vstack([c["both"], c["front"][None], c["rear"][None]]) * wt  # (k+2) × n
        cand_b = np.vstack([c["both"][i_half], c["front"], c["rear"]]) * wt
        np.add.at(count, (i[mv], j[mv]), 1)
        # traction steps: every candidate; braking steps: the executable ones, mapped on the same rows
        for idx, sel in ((np.flatnonzero(trac), "t"), (np.flatnonzero(brake), "b")):
            if idx.size == 0:
                continue
            if sel == "t":
                np.add.at(E, (i[idx], j[idx]), cand[:, idx].T)
            else:
                np.add.at(E_brake, (i[idx], j[idx]), cand_b[:, idx].T)
    # combine: a cell's braking steps see 'both' = 0.5 whatever the traction share
    total = E + np.concatenate([np.repeat(E_brake[:, :, :1], k, axis=2), E_brake[:, :, 1:]], axis=2)
    share_tab = np.full((nf, nv), 0.5)
    mode_tab = np.full((nf, nv), MODE_BOTH, int)
    for a in range(nf):
        for b in range(nv):
            if count[a, b] == 0:
                continue
            t = total[a, b]
            both = t[:k]
            if np.isfinite(both).any():
                share_tab[a, b] = grid[int(np.argmin(both))]
            best = int(np.argmin(t))
            if not np.isfinite(t[best]):
                continue  # no candidate feasible for all steps of the cell: equal split
            if best == k:
                mode_tab[a, b] = MODE_FRONT
            elif best == k + 1:
                mode_tab[a, b] = MODE_REAR
    _fill_empty(share_tab, count)
    return SplitMap(force_breakpoints_n=fb, speed_breakpoints_mps=vb, front_share=share_tab, mode=mode_tab,
                    name=name)


def _fill_empty(tab: np.ndarray, count: np.ndarray) -> None:
    """Cells without steps take the share of the nearest cell with steps (keeps interpolation sane)."""
    filled = np.argwhere(count > 0)
    if filled.size == 0:
        return
    for a, b in np.argwhere(count == 0):
        d = np.abs(filled[:, 0] - a) + np.abs(filled[:, 1] - b)
        fa, fb = filled[int(np.argmin(d))]
        tab[a, b] = tab[fa, fb]


def evaluate_split_map(problem: Problem, prep, split_map: SplitMap, p: np.ndarray):
    """Exact backward evaluation of a split map over a prepared cycle (through ``controls_for``).

    Returns
    -------
    (energy_j, distance_m, infeasible_steps, Y, totals, soc_end, ctrl)
    """
    from optikit.backward.api import controls_for

    model = BackwardModel(problem)
    ctrl = controls_for(model, prep.cycle, split_map=split_map)
    Y, totals, soc_end = _exact(model, prep, ctrl, p)
    dist = float(prep.data[0] @ prep.data[3])
    return float(totals[_I_P]), dist, int(np.count_nonzero(Y[_I_INF] > 0.5)), Y, totals, soc_end, ctrl


# ----------------------------------------------------------------------------
# Outer problem: the ratios
# ----------------------------------------------------------------------------

def _pvec(model: BackwardModel, base: dict, **values) -> np.ndarray:
    return model.parameter_vector({**base, **values})


def _weighted_kwh_per_km(splits, weights) -> float:
    w = np.asarray(weights, float)
    return float(np.sum(w * np.array([s.kwh_per_km for s in splits])) / w.sum())


def _axles(problem: Problem, g_f, g_r, s_f=1.0, s_r=1.0):
    return [(problem.front_motor.scaled(s_f), g_f), (problem.rear_motor.scaled(s_r), g_r)]


class _OuterObjective(ca.Callback):
    """``J*(g_f, g_r)`` for IPOPT: the exact inner optimum, with its envelope-theorem gradient."""

    def __init__(self, fn, name: str = "J_star"):
        ca.Callback.__init__(self)
        self.fn = fn
        self._jac = None
        self.construct(name, {"enable_fd": False})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(2, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(1, 1)

    def eval(self, arg):
        return [self.fn(np.asarray(arg[0]).ravel())[0]]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._jac = _OuterGradient(self.fn, name, opts)
        return self._jac


class _OuterGradient(ca.Callback):
    def __init__(self, fn, name, opts):
        ca.Callback.__init__(self)
        self.fn = fn
        self.construct(name, {**opts, "enable_fd": False})

    def get_n_in(self):
        return 2

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(2, 1) if i == 0 else ca.Sparsity.dense(1, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(1, 2)

    def eval(self, arg):
        return [ca.DM(self.fn(np.asarray(arg[0]).ravel())[1]).T]


@functools.lru_cache(maxsize=8)
def _dpower_dp(step: ca.Function, n: int) -> ca.Function:
    """``Σ_k Δt_k ∂P_batt,k/∂p`` over n steps (controls and SoC held)."""
    soc, data, ctrl, p = step.sx_in()
    _, y = step(soc, data, ctrl, p)
    g = ca.jacobian(y[_I_P], p) * data[3]
    f = ca.Function("dPdp", [soc, data, ctrl, p], [g])
    return f.map("steps", "serial", n, [3], [0])


def envelope_gradient(model: BackwardModel, prep, sp: CycleSplit, names=("front_gear_ratio", "gear_ratio")):
    """Derivative of the cycle's optimal energy with respect to parameters, at the inner optimum. [J/unit]

    The envelope theorem: with the optimal (mode, share) of each step held,
    ``dE*/dθ = Σ_k Δt_k ∂P_k/∂θ`` wherever the inner optimum is interior or on
    a bound that does not move with θ.
    """
    f = _dpower_dp(model.step_function, prep.n_steps)
    soc = ca.DM(_soc_start(model, sp.Y)).T
    g = np.asarray(f(soc, prep.data_dm, ca.DM(sp.ctrl), ca.DM(sp.p))).ravel()
    return np.array([g[model.param_names.index(n)] for n in names])


def _cycle_constraints(problem: Problem, preps, gf, gr, scale: float):
    """Closed-form per-step conditions on the ratios (CasADi): some mode feasible at every step.

    For each driving step the two envelopes together must cover the demand
    (the proportional share is then feasible), and every motor stays below its
    maximum speed at the cycle's top speed (idle motors included, as they may
    keep spinning).  Scaled: forces / 10 kN, speeds / 100 rad/s.
    """
    model = BackwardModel(problem)
    pt = problem.powertrain
    r_w, eta = problem.truck.wheel_radius_m, pt.gearbox_efficiency
    fm, rm = problem.front_motor.scaled(scale), problem.rear_motor.scaled(scale)
    p0 = model.parameter_vector({"torque_scale": scale, "front_torque_scale": scale})
    cons = []
    v_max = 0.0
    for prep in preps:
        data = prep.data
        f_req = demanded_force_n(model, data, p0)
        v_max = max(v_max, float(np.max(data[0] * (data[4] > 0), initial=0.0)))
        idx = np.flatnonzero(f_req > 0)
        if idx.size == 0:
            continue
        v = ca.DM(data[0][idx])
        env = 0.0
        for m, g in ((fm, gf), (rm, gr)):
            w = v * g / r_w
            env = env + motor_c.max_torque_nm(m, w) * g * eta / r_w
        cons.append((env - ca.DM(f_req[idx])) / 1e4)
    for m, g in ((fm, gf), (rm, gr)):
        cons.append((m.max_speed_rad_s - v_max * g / r_w) / 100.0)
    return ca.vertcat(*cons)


def _ratio_nlp(problem: Problem, preps, weights, req: Requirements, g0, bounds, inner, scale: float,
               max_iter: int = 40):
    """IPOPT over (g_f, g_r): objective the exact inner optimum J*(g) with its envelope gradient.

    ``inner(gf, gr)`` returns (splits, J); the Callback caches the last point.
    Limited-memory Hessian; constraints: the requirements and
    :func:`_cycle_constraints`.  Returns (g_f, g_r, stats, history).
    """
    model = BackwardModel(problem)
    w = np.asarray(weights, float)
    cache = {}
    history = []

    def fn(x):
        key = (round(float(x[0]), 12), round(float(x[1]), 12))
        if key not in cache:
            sps, J = inner(float(x[0]), float(x[1]))
            grad = np.zeros(2)
            for prep, sp, wc in zip(preps, sps, w):
                grad += wc * envelope_gradient(model, prep, sp) / sp.distance_m / J_PER_M_PER_KWH_PER_KM
            grad /= w.sum()
            feasible = all(s.feasible.all() for s in sps)
            cache.clear()
            cache[key] = (J, grad)
            history.append({"front_gear_ratio": key[0], "rear_gear_ratio": key[1], "kwh_per_km": J,
                            "feasible": feasible})
        return cache[key]

    obj = _OuterObjective(fn)
    x = ca.MX.sym("g", 2)
    gf, gr = x[0], x[1]
    marg = requirement_margins(problem, req, _axles(problem, gf, gr, scale, scale))
    cons = [marg["top_speed_overspeed_rad_s"] / 100.0, marg["top_speed_force_n"] / 1e4,
            marg["gradeability_force_n"] / 1e4, _cycle_constraints(problem, preps, gf, gr, scale)]
    g = ca.vertcat(*cons)
    solver = ca.nlpsol("ratio_nlp", "ipopt", {"x": x, "f": obj(x), "g": g},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": max_iter,
                        "ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-4, "ipopt.acceptable_iter": 2,
                        "ipopt.acceptable_obj_change_tol": 1e-8, "ipopt.sb": "yes",
                        "ipopt.hessian_approximation": "limited-memory",
                        "ipopt.limited_memory_max_history": 6})
    sol = solver(x0=list(g0), lbx=[bounds[0][0], bounds[1][0]], ubx=[bounds[0][1], bounds[1][1]], lbg=0.0,
                 ubg=np.inf)
    st = solver.stats()
    xv = np.asarray(sol["x"]).ravel()
    stats = {"return_status": st.get("return_status"), "iterations": st.get("iter_count"),
             "success": bool(st.get("success")), "objective_kwh_per_km": float(sol["f"]),
             "inner_evaluations": len(history)}
    return float(xv[0]), float(xv[1]), stats, history


# ----------------------------------------------------------------------------
# The study
# ----------------------------------------------------------------------------

@dataclass
class SplitSolution:
    """What :func:`optimise_split` found (at fixed or optimised ratios)."""

    problem: Problem
    params: dict
    splits: list
    kwh_per_km: float
    status: str
    binding: str | None
    message: str
    margins: dict
    stats: dict
    scan: list


def _infeasible_step_message(sp: CycleSplit, problem: Problem) -> str:
    k = sp.first_infeasible()
    st = sp.cycle.steps()
    t = float(sp.cycle.time_s[1:][k])
    v = float(st["speed_mps"][k])
    return (f"cycle '{sp.cycle.name}' at t = {t:g} s: demanded wheel force {sp.f_req_n[k] / 1000:.1f} kN at "
            f"{v * 3.6:.1f} km/h is beyond both motors' envelope (or speed limit) in every mode")


def optimise_split(problem: Problem, cycles, weights, req: Requirements, *, optimise_ratios: bool = False,
                   scale: float = 1.0, grid_points: int = 101, scan_points: int = 5,
                   max_outer: int = 6, jit: bool = True, keep_candidates: bool = True) -> SplitSolution:
    """The per-step optimal split, with the ratios fixed or optimised (see the module doc).

    ``scale`` is the torque scale of both motors (the sizing study).
    """
    t0 = time.perf_counter()
    ev = evaluator_for(problem, jit)
    model = ev.model
    preps = [model.prepare(c) for c in cycles]
    pt = problem.powertrain
    base = {"torque_scale": scale, "front_torque_scale": scale}
    stats: dict = {"jit": bool(jit and jit_available())}
    scan = []

    def inner(gf, gr, keep=False):
        p = _pvec(model, base, front_gear_ratio=gf, gear_ratio=gr)
        sps = [optimal_split(ev, pr, p, grid_points=grid_points, keep_candidates=keep) for pr in preps]
        return sps, _weighted_kwh_per_km(sps, weights)

    def margins_at(gf, gr):
        m = requirement_margins(problem, req, _axles(problem, gf, gr, scale, scale))
        return {k: float(v) for k, v in m.items()}

    gf0, gr0 = pt.front_gear_ratio, pt.gear_ratio
    if optimise_ratios:
        lim = ratio_limits(problem, req, [problem.front_motor.scaled(scale), problem.rear_motor.scaled(scale)])
        for k, (lo, hi) in zip(("front", "rear"), lim):
            if hi < lo:
                return SplitSolution(problem, {}, [], math.nan, "infeasible", "top_speed_overspeed_rad_s",
                                     f"no {k} ratio >= ratio_min {lo:g} keeps the motor below its maximum speed "
                                     f"at {req.top_speed_kmh:g} km/h (needs <= {hi:.3f})", {}, stats, [])
        if scan_points == 1:
            pts = [(min(max(gf0, lim[0][0]), lim[0][1]), min(max(gr0, lim[1][0]), lim[1][1]))]
        else:
            pts = [(a, b) for a in np.linspace(*lim[0], scan_points) for b in np.linspace(*lim[1], scan_points)]
        best = None
        worst_margin = None
        for gf, gr in pts:
            m = margins_at(gf, gr)
            if binding_requirement(m) is not None:
                scan.append({"front_gear_ratio": gf, "rear_gear_ratio": gr, "kwh_per_km": None,
                             "binding": binding_requirement(m)})
                if worst_margin is None or min(m.values()) > min(worst_margin[1].values()):
                    worst_margin = ((gf, gr), m)
                continue
            sps, J = inner(gf, gr)
            ok = all(s.feasible.all() for s in sps)
            scan.append({"front_gear_ratio": gf, "rear_gear_ratio": gr, "kwh_per_km": J if ok else None,
                         "binding": None if ok else "cycle traction envelope"})
            if ok and (best is None or J < best[2]):
                best = (gf, gr, J, sps)
        stats["scan_points"] = len(pts)
        if best is None:
            if worst_margin is not None and all(r["binding"] != "cycle traction envelope" for r in scan):
                (gf, gr), m = worst_margin
                b = binding_requirement(m)
                return SplitSolution(problem, {}, [], math.nan, "infeasible", b,
                                     f"no front/rear ratios within the bounds meet the requirements: '{b}' is "
                                     f"violated by {-m[b]:.4g} at the best scanned ratios ({gf:.3f}, {gr:.3f})",
                                     m, stats, scan)
            return SplitSolution(problem, {}, [], math.nan, "infeasible", "cycle traction envelope",
                                 "no scanned front/rear ratios drive every step of the cycle(s) within the motors' "
                                 "envelopes", {}, stats, scan)
        gf, gr, J, sps = best
        stats["scan_best"] = {"front_gear_ratio": gf, "rear_gear_ratio": gr, "kwh_per_km": J}
        try:
            gf_n, gr_n, st, hist = _ratio_nlp(problem, preps, weights, req, (gf, gr), lim, inner, scale,
                                              max_iter=max_outer * 10)
        except RuntimeError as exc:  # a CasADi/IPOPT error: keep the scan point, say so
            st, hist = {"return_status": f"error: {exc}".splitlines()[0]}, []
            gf_n, gr_n = gf, gr
        stats["nlp"] = st
        stats["nlp_history"] = hist
        if not st.get("success", False):
            status = "iteration-limit" if st.get("return_status") == "Maximum_Iterations_Exceeded" else "failed"
            m = margins_at(gf_n, gr_n)
            return SplitSolution(problem, {"front_gear_ratio": gf_n, "gear_ratio": gr_n}, [], math.nan, status,
                                 None, f"IPOPT on the ratios stopped: {st.get('return_status')} (best scan point "
                                 f"front {gf:.4f}, rear {gr:.4f})", m, stats, scan)
        if binding_requirement(margins_at(gf_n, gr_n)) is None:
            sps_n, J_n = inner(gf_n, gr_n)
            if all(s.feasible.all() for s in sps_n) and J_n <= J:
                gf, gr, J = gf_n, gr_n, J_n
            else:
                stats["nlp"]["kept_scan_point"] = True
    else:
        gf, gr = gf0, gr0
    p = _pvec(model, base, front_gear_ratio=gf, gear_ratio=gr)
    sps = [optimal_split(ev, pr, p, grid_points=grid_points, keep_candidates=keep_candidates) for pr in preps]
    J = _weighted_kwh_per_km(sps, weights)
    stats["step_evaluations"] = ev.n_calls
    stats["soc_iterations"] = [s.soc_iterations for s in sps]
    stats["separable_gap_kwh"] = [s.separable_gap_j / 3.6e6 for s in sps]
    stats["time_s"] = time.perf_counter() - t0
    m = margins_at(gf, gr)
    params = {"front_gear_ratio": gf, "gear_ratio": gr, "torque_scale": scale, "front_torque_scale": scale}
    design_problem = with_powertrain(problem, front_gear_ratio=gf, gear_ratio=gr, torque_scale=scale)
    b = binding_requirement(m)
    if b is not None:
        return SplitSolution(design_problem, params, sps, J, "infeasible", b,
                             f"requirement '{b}' is violated by {-m[b]:.4g} at ratios ({gf:.3f}, {gr:.3f})", m,
                             stats, scan)
    bad = [s for s in sps if s.first_infeasible() is not None]
    if bad:
        return SplitSolution(design_problem, params, sps, J, "infeasible", "cycle traction envelope",
                             _infeasible_step_message(bad[0], problem), m, stats, scan)
    return SplitSolution(design_problem, params, sps, J, "optimal", None, "", m, stats, scan)


def _timeseries(problem: Problem, sps) -> pd.DataFrame:
    model = BackwardModel(problem)
    frames = []
    for s in sps:
        r = BackwardResult.from_arrays(model, s.cycle, s.Y, s.totals, s.soc_end, s.p, s.ctrl)
        df = r.timeseries
        df.insert(0, "cycle", s.cycle.name)
        df["mode"] = [MODE_NAMES[int(m)] for m in s.mode]
        frames.append(df)
    return pd.concat(frames, ignore_index=True)


def _per_cycle_kwh(problem: Problem, cycles, **kw) -> list[dict]:
    from optikit.backward.api import simulate

    out = []
    for c in cycles:
        r = simulate(problem, c, **kw)
        out.append({"cycle": c.name, "kwh_per_km": r.kwh_per_km, "infeasible_steps": r.summary["infeasible_steps"]})
    return out


def comparison_table(problem: Problem, cycles, weights, req: Requirements, sol: SplitSolution, opts: dict,
                     split_map_rows: list[dict]) -> list[dict]:
    """kWh/km per cycle of each variant (the report's table)."""
    rows = []

    def add(variant, per_cycle, note=""):
        w = np.asarray(weights, float)
        vals = [r["kwh_per_km"] for r in per_cycle]
        rows.append({"variant": variant, "weighted_kwh_per_km": float(np.sum(w * vals) / w.sum()),
                     "per_cycle": per_cycle, "note": note})

    pt = problem.powertrain
    add("dual, equal split (thesis), problem ratios", _per_cycle_kwh(problem, cycles, split_map=SplitMap.equal()))
    for dec in (True, False):
        pr = with_powertrain(problem, decouple_idle_motor=dec)
        s = optimise_split(pr, cycles, weights, req, grid_points=opts["share_grid_points"], jit=opts["jit"],
                           keep_candidates=False)
        add(f"dual, optimised split, {'decoupled' if dec else 'idle motor spinning'}, problem ratios",
            [{"cycle": x.cycle.name, "kwh_per_km": x.kwh_per_km,
              "infeasible_steps": int(np.count_nonzero(~x.feasible))} for x in s.splits])
    if opts["optimise_ratios"]:
        add(f"dual, optimised split and ratios ({sol.params.get('front_gear_ratio', math.nan):.3f} front, "
            f"{sol.params.get('gear_ratio', math.nan):.3f} rear), "
            f"{'decoupled' if pt.decouple_idle_motor else 'idle motor spinning'}",
            [{"cycle": x.cycle.name, "kwh_per_km": x.kwh_per_km,
              "infeasible_steps": int(np.count_nonzero(~x.feasible))} for x in sol.splits])
    if split_map_rows:
        add("dual, derived split map (controls_for), optimum's ratios", split_map_rows)
    single = single_reference(problem)
    add("single elfa-200 at 7.21 (thesis baseline)", _per_cycle_kwh(single, cycles),
        "infeasible steps: the single motor cannot deliver the demand there (energy of what it delivers)")
    ref = rows[-1]["per_cycle"]
    for r in rows:
        for pc, rc in zip(r["per_cycle"], ref):
            pc["vs_single_pct"] = 100.0 * (pc["kwh_per_km"] / rc["kwh_per_km"] - 1.0)
        r["vs_single_pct"] = 100.0 * (r["weighted_kwh_per_km"] / rows[-1]["weighted_kwh_per_km"] - 1.0)
    return rows


def solve(problem: Problem, cycles=None, **opts) -> OptimisationResult:
    """Optimise the torque split (and optionally the ratios) of a dual-motor truck.

    Parameters
    ----------
    problem
        A problem with ``powertrain.layout = 'dual'``.
    cycles
        Cycles (objects or names); default the problem's.  Weighted by
        ``problem.cycle_weights`` (or ``weights=``).
    **opts
        Overrides of the study keys (see the module doc).

    Returns
    -------
    OptimisationResult
        ``extra`` holds ``split_map``, ``params``, ``problem``, ``timeseries``,
        ``comparison``, ``split_map_energy`` and ``per_cycle``.
    """
    t0 = time.perf_counter()
    o = read_options(problem, STUDY_KEYS, opts, allowed_extra=("weights",))
    check_dual(problem)
    req = Requirements.from_study(problem.study, problem.source or None)
    cycles, weights = prepare_cycles(problem, cycles, o.get("weights"))
    if o["decouple_idle_motor"] is not None:
        problem = with_powertrain(problem, decouple_idle_motor=o["decouple_idle_motor"])
    sol = optimise_split(problem, cycles, weights, req, optimise_ratios=o["optimise_ratios"],
                         grid_points=o["share_grid_points"], scan_points=o["ratio_scan_points"],
                         max_outer=o["max_outer_iterations"], jit=o["jit"])
    t_opt = time.perf_counter() - t0
    pt = problem.powertrain
    design = {"front_gear_ratio": sol.params.get("front_gear_ratio"), "rear_gear_ratio": sol.params.get("gear_ratio"),
              "decouple_idle_motor": pt.decouple_idle_motor, "front_motor": pt.front_motor,
              "rear_motor": pt.motor}
    activity = {"requirements": sol.margins}
    stats = dict(sol.stats)
    if sol.status != "optimal":
        return OptimisationResult(study=STUDY, status=sol.status, design=design, binding=sol.binding,
                                  message=sol.message, constraint_activity=activity, solver_stats=stats,
                                  timings_s={"optimise": t_opt}, last_iterate=design,
                                  extra={"ratio_scan": sol.scan})
    req_lim = ratio_limits(problem, req, [problem.front_motor, problem.rear_motor])
    activity.update(_activity(sol, req, req_lim, o["optimise_ratios"]))
    # the split map and its exact energy
    t1 = time.perf_counter()
    smap = derive_split_map(sol.splits, weights, force_points=o["map_force_points"],
                            speed_points=o["map_speed_points"])
    model = BackwardModel(sol.problem)
    p = model.parameter_vector(sol.params)
    map_rows = []
    for s in sol.splits:
        e, d, ninf, *_ = evaluate_split_map(sol.problem, model.prepare(s.cycle), smap, p)
        map_rows.append({"cycle": s.cycle.name, "kwh_per_km": e / d / J_PER_M_PER_KWH_PER_KM,
                         "infeasible_steps": ninf,
                         "vs_per_step_optimum_pct": 100.0 * (e / s.energy_j - 1.0)})
    t_map = time.perf_counter() - t1
    baseline = {"design": {"front_gear_ratio": pt.front_gear_ratio, "rear_gear_ratio": pt.gear_ratio,
                           "split": "equal (thesis)"},
                "per_cycle": _per_cycle_kwh(problem, cycles, split_map=SplitMap.equal())}
    w = np.asarray(weights, float)
    baseline["kwh_per_km"] = float(np.sum(w * [r["kwh_per_km"] for r in baseline["per_cycle"]]) / w.sum())
    comparison = []
    t2 = time.perf_counter()
    if o["compare"]:
        comparison = comparison_table(problem, cycles, weights, req, sol, o, map_rows)
    t_cmp = time.perf_counter() - t2
    per_cycle = []
    for s in sol.splits:
        mv = np.abs(s.f_req_n) > 0
        per_cycle.append({
            "cycle": s.cycle.name, "kwh_per_km": s.kwh_per_km, "distance_km": s.distance_m / 1000.0,
            "mode_fraction": {MODE_NAMES[m]: float(np.mean(s.mode[mv] == m)) if mv.any() else 0.0
                              for m in MODE_NAMES},
            "soc_iterations": s.soc_iterations, "separable_gap_kwh": s.separable_gap_j / 3.6e6})
    ts = _timeseries(sol.problem, sol.splits)
    return OptimisationResult(
        study=STUDY, status="optimal", design=design, objective_kwh_per_km=sol.kwh_per_km, baseline=baseline,
        constraint_activity=activity, solver_stats=stats,
        timings_s={"optimise": t_opt, "split_map": t_map, "compare": t_cmp, "total": time.perf_counter() - t0},
        extra={"split_map": smap, "params": sol.params, "problem": sol.problem, "timeseries": ts,
               "split_map_energy": map_rows, "comparison": comparison, "per_cycle": per_cycle,
               "ratio_scan": sol.scan, "thesis_claim_pct": -9.11})


def _activity(sol: SplitSolution, req: Requirements, lim, optimised: bool) -> dict:
    """Which constraints are active at the optimum."""
    out = {}
    tol_t = 1.0  # N·m
    steps_at_env = 0
    min_margin = math.inf
    for s in sol.splits:
        mv = s.Y[_I_MARGIN][np.abs(s.f_req_n) > 0]
        if mv.size:
            steps_at_env += int(np.count_nonzero(mv < tol_t))
            min_margin = min(min_margin, float(mv.min()))
    out["cycle"] = {"steps_at_torque_envelope": steps_at_env, "min_torque_margin_nm": min_margin}
    req_active = {k: bool(abs(v) < 1e-3 * (100.0 if k.endswith('rad_s') else 1e4)) for k, v in sol.margins.items()}
    out["requirements_active"] = req_active
    if optimised:
        gf, gr = sol.params["front_gear_ratio"], sol.params["gear_ratio"]
        out["ratio_bounds_active"] = {
            "front_min": abs(gf - lim[0][0]) < 1e-4, "front_max": abs(gf - lim[0][1]) < 1e-4,
            "rear_min": abs(gr - lim[1][0]) < 1e-4, "rear_max": abs(gr - lim[1][1]) < 1e-4}
    return out


# ----------------------------------------------------------------------------
# Plots (matplotlib, Agg; plots never solve)
# ----------------------------------------------------------------------------

def drive_efficiency_map(motor, inverter, n_torque: int = 81, n_speed: int = 71):
    """Motor + inverter efficiency over the torque-speed plane (motoring and generating).

    Returns (omega_rad_s (n_speed), torque_nm (n_torque), eta (n_torque × n_speed), NaN outside the envelope).
    """
    from optikit.components import inverter as inverter_c

    w = np.linspace(1.0, motor.max_speed_rad_s, n_speed)
    t = np.linspace(-motor.max_torque_nm, motor.max_torque_nm, n_torque)
    T, W = np.meshgrid(t, w, indexing="ij")
    ml = motor_c.losses_w(motor, T, W)
    il = inverter_c.losses_w(inverter, motor, ml["current_a"], W, T)
    loss = np.asarray(ml["total"]) + np.asarray(il["total"])
    pm = T * W
    with np.errstate(divide="ignore", invalid="ignore"):
        eta = np.where(T > 0, pm / (pm + loss), (pm + loss) / pm)
    env = np.asarray(motor_c.max_torque_nm(motor, W))
    eta = np.where((np.abs(T) <= env) & (np.abs(T) > 1e-9), eta, np.nan)
    return w, t, np.clip(eta, 0.0, 1.0)


def plot_operating_points(problem: Problem, timeseries: pd.DataFrame, path, params: dict | None = None,
                          title: str = "") -> Path:
    """Operating points of each motor on its motor + inverter efficiency map (as thesis figs 6.1, 6.4)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    params = params or {}
    pt = problem.powertrain
    axles = [("rear", problem.rear_motor.scaled(params.get("torque_scale", pt.torque_scale)),
              problem.rear_inverter)]
    if pt.layout == "dual":
        axles.insert(0, ("front", problem.front_motor.scaled(params.get("front_torque_scale", pt.torque_scale)),
                         problem.front_inverter))
    fig, axs = plt.subplots(1, len(axles), figsize=(6.5 * len(axles), 5), squeeze=False)
    for ax, (name, m, inv) in zip(axs[0], axles):
        w, t, eta = drive_efficiency_map(m, inv)
        rpm = w * 60 / (2 * math.pi)
        cs = ax.contourf(rpm, t, eta * 100, levels=[50, 70, 80, 85, 88, 90, 92, 94, 95, 96, 97, 98],
                         cmap="viridis", extend="both")
        fig.colorbar(cs, ax=ax, label="motor + inverter efficiency [%]")
        wv = np.linspace(1.0, m.max_speed_rad_s, 200)
        env = np.asarray(motor_c.max_torque_nm(m, wv))
        ax.plot(wv * 60 / (2 * math.pi), env, "k-", lw=1)
        ax.plot(wv * 60 / (2 * math.pi), -env, "k-", lw=1)
        tq = timeseries.get(f"{name}_torque_nm")
        sp = timeseries.get(f"{name}_speed_rad_s")
        if tq is not None and sp is not None:
            on = np.abs(tq.to_numpy()) > 1e-6
            ax.scatter(sp.to_numpy()[on] * 60 / (2 * math.pi), tq.to_numpy()[on], s=4, c="r", alpha=0.5,
                       label=f"{name} motor operating points")
            ax.legend(loc="upper right", fontsize=8)
        ax.set_xlabel("motor speed [rpm]")
        ax.set_ylabel("motor torque [N·m]")
        ax.set_title(f"{name}: {m.name} (s = {m.max_torque_nm / problem.motors[m.name].max_torque_nm:.3g})"
                     if m.name in problem.motors else f"{name}: {m.name}")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_split_map(split_map: SplitMap, path) -> Path:
    """The split map: mode and front share over demanded wheel force and speed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fb = np.asarray(split_map.force_breakpoints_n) / 1000.0
    vb = np.asarray(split_map.speed_breakpoints_mps) * 3.6
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.5))
    im = axs[0].pcolormesh(vb, fb, np.asarray(split_map.mode), shading="nearest", cmap="Set2", vmin=0, vmax=2)
    cb = fig.colorbar(im, ax=axs[0], ticks=[0, 1, 2])
    cb.ax.set_yticklabels(["both", "front", "rear"])
    axs[0].set_title("mode")
    im2 = axs[1].pcolormesh(vb, fb, np.asarray(split_map.front_share), shading="nearest", cmap="coolwarm",
                            vmin=0, vmax=1)
    fig.colorbar(im2, ax=axs[1], label="front share [-]")
    axs[1].set_title("front share (mode 'both')")
    for ax in axs:
        ax.set_xlabel("speed [km/h]")
        ax.set_ylabel("demanded wheel force [kN]")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_plots(result: OptimisationResult, out_dir) -> list[Path]:
    """The study's figures into ``out_dir``: operating points on the efficiency maps and the split map."""
    out_dir = Path(out_dir)
    paths = []
    ex = result.extra
    if result.status != "optimal" or "timeseries" not in ex:
        return paths
    paths.append(plot_operating_points(ex["problem"], ex["timeseries"], out_dir / "operating_points.png",
                                       ex.get("params"), title="torque-split optimum"))
    if isinstance(ex.get("split_map"), SplitMap):
        paths.append(plot_split_map(ex["split_map"], out_dir / "split_map.png"))
    return paths
