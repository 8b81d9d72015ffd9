"""Exact re-evaluation of co-design points and the exact-model grid that checks them (issue 16).

A co-design point ``(s, E, ratios)`` becomes an exact backward-model run: the
problem with its battery replaced (usable energy ``window × E``; for the
'rint' battery ``R = R₀ E₀ / E``) and the parameters ``torque_scale = s``
(and ``front_torque_scale`` for dual), the ratios, and ``mass_kg`` such that
the model's own mass (which adds ``m_motor (s − 1)`` per motor and the dual
layout's extra mass) equals the co-design mass law.  The exact model's brake
blending, SoC and envelope checks apply.  For the dual layout the convex
optimum's per-step torque split is passed as the controls.  The range is
computed here from the usable energy and the exact energy per km.

Battery power limits (C-rates), which the exact model's battery does not have:
discharge above ``C_dis E`` makes a design infeasible (the truck could not
follow the cycle), as in the convex model; charge above ``C_ch E`` is cut by
the battery management, the friction brakes taking the rest, so the energy
the battery receives is ``max(p, −C_ch E)`` at every step: the co-design's
energy figures clip the exact trace so (``kwh_per_km``), and the backward
model's own figure is kept (``model_kwh_per_km``).

:func:`exact_grid` evaluates the exact model over a grid of ``(s, E)`` (each
grid point a full cycle run through the backward model's compiled kernel,
SoC carried): it is the reference the convex optimum is checked against.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from optikit.backward.api import controls_for
from optikit.controllers import problem_controllers
from optikit.backward.model import BackwardModel
from optikit.backward.schema import C, D, Y
from optikit.config import Problem
from optikit.errors import ConfigError
from optikit.studies.cycles import resolve_cycles
from optikit.studies.requirements import Requirements, requirement_margins
from optikit.units import J_PER_KWH

__all__ = ["rule_reads_design", "ExactBatch", "polish", "Design", "rear_ratios", "ratio_keys", "problem_ratios", "requirement_function", "objective_weights",
           "requirement_ok", "MassLaw", "mass_law", "rated_kw", "design_problem", "design_params", "make_design", "ExactEvaluation",
           "exact_evaluate", "resize_battery", "GridResult", "exact_grid"]


# ----------------------------------------------------------------------------------------------------------
# Designs, ratios, requirements
# ----------------------------------------------------------------------------------------------------------

def rear_ratios(problem: Problem) -> tuple[float, ...]:
    """The rear gear ratios of the problem, first gear first."""
    pt = problem.powertrain
    if hasattr(pt, "gear_ratios"):
        return tuple(float(g) for g in pt.gear_ratios)
    return (pt.gear_ratio, pt.gear_ratio_2) if pt.layout == "two-speed" else (pt.gear_ratio,)


def ratio_keys(problem: Problem) -> tuple[str, ...]:
    """The exact model's parameter names of the ratios the outer search moves."""
    n = len(rear_ratios(problem))
    keys = ("gear_ratio",) + tuple(f"gear_ratio_{g}" for g in range(2, n + 1))
    return keys + (("front_gear_ratio",) if problem.powertrain.layout == "dual" else ())


def problem_ratios(problem: Problem) -> dict:
    """The problem's own ratios by parameter name."""
    r = dict(zip(ratio_keys(problem), rear_ratios(problem)))
    if problem.powertrain.layout == "dual":
        r["front_gear_ratio"] = float(problem.powertrain.front_gear_ratio)
    return r


@dataclass(frozen=True)
class Design:
    """A co-design point: motor scale, battery nominal energy, ratios."""

    scale: float
    battery_kwh: float
    ratios: dict
    mass_kg: float
    usable_kwh: float
    component_cost_eur: float

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def requirement_function(problem: Problem, req: Requirements):
    """``ratios -> {name: (a, b)}``: each requirement margin as ``a + b s`` [N] (exact: the margins are linear in s)."""
    keys = ratio_keys(problem)
    rear_keys = [k for k in keys if k != "front_gear_ratio"]
    dual = problem.powertrain.layout == "dual"

    def axles(ratios, s):
        rm = problem.rear_motor.scaled(s)
        if dual:
            fm = problem.front_motor.scaled(s)
            return [(rm, ratios["gear_ratio"]), (fm, ratios["front_gear_ratio"])]
        return {"top": [(rm, ratios[rear_keys[-1]])], "grade": [(rm, ratios[rear_keys[0]])]}

    def fn(ratios):
        m1 = requirement_margins(problem, req, axles(ratios, 1.0))
        m2 = requirement_margins(problem, req, axles(ratios, 2.0))
        out = {}
        for name, key in (("gradeability", "gradeability_force_n"), ("top speed force", "top_speed_force_n")):
            a1, a2 = float(m1[key]), float(m2[key])
            out[name] = (2.0 * a1 - a2, a2 - a1)
        out["top speed overspeed"] = (float(m1["top_speed_overspeed_rad_s"]), 0.0)
        return out

    return fn


def rule_reads_design(problem: Problem, settings) -> bool:
    """True when the gear sequence is to follow the design: ``gear_sequence = "design"`` and the problem's
    shift rule reads the powertrain (a VECTO truck without a ``[shift_map]``: VECTO's AMT rule sees the
    motors' count and the vehicle's mass).  The thesis truck's shift maps read the speed only."""
    return (getattr(settings, "gear_sequence", "problem") == "design" and getattr(problem, "vecto", None) is not None
            and problem_controllers(problem)["shift_map"] is None)


def objective_weights(settings, kind: str) -> tuple[float, float]:
    """(energy weight per kWh/km, cost weight per k€) of the objective."""
    if kind == "energy":
        return 1.0, 0.0
    per_kwh_km = settings.energy_price_per_kwh / settings.charging_efficiency * settings.life_km / 1000.0
    return per_kwh_km, 1.0  # k€ per kWh/km, k€ per k€



@dataclass(frozen=True)
class MassLaw:
    """Vehicle mass ``M = mass_at_zero_kg + mass_per_scale_kg s + mass_per_kwh_kg E`` and the battery window."""

    mass_at_zero_kg: float
    mass_per_scale_kg: float
    mass_per_kwh_kg: float
    window: float
    reference_kwh: float

    def mass_kg(self, s, e_kwh):
        return self.mass_at_zero_kg + self.mass_per_scale_kg * s + self.mass_per_kwh_kg * e_kwh


def mass_law(problem: Problem, settings) -> MassLaw:
    """The co-design mass law of a problem: the truck's test mass holds its own battery and unscaled motors."""
    bat = problem.battery
    window = settings.soc_window if settings.soc_window > 0 else bat.soc_max - bat.soc_min
    e_ref = bat.usable_energy_kwh / (bat.soc_max - bat.soc_min)
    motors = [problem.rear_motor.mass_kg]
    extra = 0.0
    if problem.powertrain.layout == "dual":
        motors.append(problem.front_motor.mass_kg)
        extra = problem.powertrain.dual_extra_mass_kg
    phi, rho = settings.motor_mass_fixed_share, settings.battery_specific_mass_kg_per_kwh
    m_mot = float(sum(motors))
    return MassLaw(problem.truck.mass_kg + extra + m_mot * (phi - 1.0) - rho * e_ref, m_mot * (1.0 - phi), rho,
                   float(window), float(e_ref))


def design_problem(problem: Problem, battery_kwh: float, law: MassLaw) -> Problem:
    """The problem with the battery of nominal energy ``battery_kwh`` (window and resistance scaled)."""
    bat = problem.battery
    changes = {"usable_energy_kwh": law.window * battery_kwh}
    if abs(law.window - (bat.soc_max - bat.soc_min)) > 1e-12:
        soc_min = bat.soc_max - law.window
        if soc_min < 0 or not (soc_min <= bat.soc_initial <= bat.soc_max):
            raise ConfigError(f"field 'study.soc_window': {law.window:g} with battery soc_max {bat.soc_max:g} and "
                              f"soc_initial {bat.soc_initial:g} leaves no valid window (needs soc_max − window in "
                              f"[0, soc_initial])", problem.source or None)
        changes["soc_min"] = soc_min
    if bat.model == "rint":
        changes["r_int_ohm"] = bat.r_int_ohm * law.reference_kwh / battery_kwh
    return problem.replace(battery=dataclasses.replace(bat, **changes))


def design_params(problem: Problem, scale: float, battery_kwh: float, ratios: dict, law: MassLaw,
                  model: BackwardModel | None = None) -> dict:
    """Exact-model parameters of a design (``mass_kg`` set so that the model's mass is the mass law's)."""
    model = model or BackwardModel(problem)
    p = {"torque_scale": float(scale), **{k: float(v) for k, v in ratios.items()}}
    if problem.powertrain.layout == "dual":
        p["front_torque_scale"] = float(scale)
    offset = float(model.effective_mass_kg(model.parameter_vector({**p, "mass_kg": 0.0})))
    p["mass_kg"] = float(law.mass_kg(scale, battery_kwh)) - offset
    if "usable_energy_j" in model.param_index:
        p["usable_energy_j"] = law.window * battery_kwh * J_PER_KWH
    return p


def rated_kw(problem: Problem) -> float:
    """Peak power of the unscaled motor(s), both for the dual layout (the cost law's power at s = 1). [kW]"""
    return (problem.rear_motor.peak_power_w + (problem.front_motor.peak_power_w
                                               if problem.powertrain.layout == "dual" else 0.0)) / 1000.0


def make_design(problem: Problem, scale: float, battery_kwh: float, ratios: dict, settings, law: MassLaw):
    """A :class:`~optikit.studies.co_design.Design` with its mass, usable energy and cost."""
    cost = settings.motor_inverter_cost_per_kw * rated_kw(problem) * scale + settings.battery_cost_per_kwh * battery_kwh
    return Design(float(scale), float(battery_kwh), {k: float(v) for k, v in ratios.items()},
                  float(law.mass_kg(scale, battery_kwh)), float(law.window * battery_kwh), float(cost))


# ----------------------------------------------------------------------------------------------------------
# One design
# ----------------------------------------------------------------------------------------------------------

@dataclass
class ExactEvaluation:
    """The exact backward model at one design.

    Attributes
    ----------
    kwh_per_km
        Battery energy per km, weighted over the cycles, the charge power clipped at ``C_ch E``. [kWh/km]
    model_kwh_per_km
        The backward model's own figure (no charge limit). [kWh/km]
    per_cycle
        Per cycle: name, weight, kWh/km, infeasible steps, largest and smallest battery power [W].
    range_km
        Usable energy / energy per km. [km]
    range_margin_kwh
        ``window E − (1 + reserve) range_req × kWh/km`` (>= 0: the range requirement is met). [kWh]
    discharge_margin_kw
        ``C_dis E − max p`` over all steps (>= 0: within the discharge C-rate). [kW]
    charge_clipped_kwh
        Regeneration the charge limit sends to the friction brakes (weighted per km × 1 km). [kWh/km]
    requirement_margins
        Top speed and gradeability margins of :func:`optikit.studies.requirements.requirement_margins`.
    feasible
        Every step followed, every margin >= 0.
    """

    kwh_per_km: float
    model_kwh_per_km: float
    per_cycle: list
    infeasible_steps: int
    usable_kwh: float
    range_km: float
    range_margin_kwh: float
    discharge_margin_kw: float
    charge_clipped_kwh: float
    requirement_margins: dict
    feasible: bool
    params: dict = field(default_factory=dict)
    wall_time_s: float = 0.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _split_controls(ctrl: np.ndarray, torques: dict, a: int, b: int) -> np.ndarray:
    """The dual layout's per-step controls from the convex torques: front share of traction and of regeneration."""
    tf, tr = torques[1][a:b], torques[0][a:b]
    pos = np.maximum(tf, 0) + np.maximum(tr, 0)
    neg = np.maximum(-tf, 0) + np.maximum(-tr, 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        share = np.where(pos > 1e-9, np.maximum(tf, 0) / pos, ctrl[C.front_share])
        rshare = np.where(neg > 1e-9, np.maximum(-tf, 0) / neg, ctrl[C.front_regen_share])
    ctrl = ctrl.copy()
    ctrl[C.front_share] = share
    ctrl[C.front_regen_share] = rshare
    return ctrl


def requirement_ok(problem: Problem, scale: float, ratios: dict) -> dict:
    """The requirement margins of the scaled motor(s) at the ratios (>= 0 met)."""
    req = Requirements.from_study(problem.study, problem.source or None)
    fn = requirement_function(problem, req)(ratios)
    return {k: a + b * scale for k, (a, b) in fn.items()}


def exact_evaluate(problem: Problem, cycles, design, settings, *, torques: dict | None = None,
                   steps=None) -> ExactEvaluation:
    """Run the exact backward model at ``design`` over the cycle set (SoC carried, the blending rule applied).

    ``torques`` (the convex optimum's per-step torques by axle) set the dual layout's split; ``steps``
    (the convex model's :class:`CycleSteps`) locate each cycle's steps in them.  The gear sequence is the
    problem's shift rule at the problem's own design, or at ``design`` (:func:`rule_reads_design`).
    """
    t0 = time.perf_counter()
    law = mass_law(problem, settings)
    pr = design_problem(problem, design.battery_kwh, law)
    model = BackwardModel(pr)
    params = design_params(pr, design.scale, design.battery_kwh, design.ratios, law, model)
    wcs = resolve_cycles(problem, cycles)
    per, j, j_model, n_inf, pmax, pmin = [], 0.0, 0.0, 0, -np.inf, np.inf
    cap_w = -settings.c_rate_charge_per_h * design.battery_kwh * 1000.0
    bounds = np.cumsum([0] + [c.n_steps for c in steps]) if steps else None
    per_design = rule_reads_design(problem, settings)
    for i, wc in enumerate(wcs):
        ctrl = controls_for(model, wc.cycle, params=params if per_design else None)
        if model.dual and torques is not None and bounds is not None:
            ctrl = _split_controls(ctrl, torques, bounds[i], bounds[i + 1])
        r = model.evaluate(wc.cycle, params=params, ctrl=ctrl)
        p = r.timeseries["battery_power_w"].to_numpy()
        dt = r.timeseries["dt_s"].to_numpy()
        kwh_km = float(np.maximum(p, cap_w) @ dt) / J_PER_KWH / wc.distance_km
        per.append({"cycle": wc.name, "weight": wc.weight, "kwh_per_km": kwh_km, "model_kwh_per_km": r.kwh_per_km,
                    "infeasible_steps": int(r.summary["infeasible_steps"]), "battery_power_max_w": float(p.max()),
                    "battery_power_min_w": float(p.min())})
        j += wc.weight * kwh_km
        j_model += wc.weight * r.kwh_per_km
        n_inf += int(r.summary["infeasible_steps"])
        pmax, pmin = max(pmax, float(p.max())), min(pmin, float(p.min()))
    usable = law.window * design.battery_kwh
    marg = requirement_ok(problem, design.scale, design.ratios)
    ev = ExactEvaluation(
        kwh_per_km=float(j), model_kwh_per_km=float(j_model), per_cycle=per, infeasible_steps=n_inf,
        usable_kwh=usable, range_km=usable / j if j > 0 else float("inf"),
        range_margin_kwh=usable - (1.0 + settings.reserve_fraction) * settings.range_km * j,
        discharge_margin_kw=settings.c_rate_discharge_per_h * design.battery_kwh - pmax / 1000.0,
        charge_clipped_kwh=float(j - j_model), requirement_margins=marg, feasible=False, params=params,
        wall_time_s=time.perf_counter() - t0)
    tol_kwh = 1e-6 * usable
    ev.feasible = (n_inf == 0 and ev.range_margin_kwh >= -tol_kwh and ev.discharge_margin_kw >= -1e-6
                   and all(v >= -1e-6 for v in marg.values()))
    return ev


def resize_battery(problem: Problem, cycles, design, settings, ev: ExactEvaluation, *, torques=None, steps=None,
                   iterations: int = 8):
    """The battery raised, if needed, until the range and discharge limits hold *in the exact model*.

    Fixed point ``E ← max(E₀, (1 + r) R J(E) / window, p_max / C_dis)`` from the design's ``E₀``: the
    exact energy per km depends on ``E`` through the mass and the charge clipping, weakly, so it
    converges in a few steps.
    Returns (design, evaluation); the design unchanged when the bound ``battery_max_kwh`` is exceeded.
    """
    law = mass_law(problem, settings)
    d, cur = design, ev
    for _ in range(iterations):
        pmax = max(c["battery_power_max_w"] for c in cur.per_cycle) / 1000.0
        need = max(design.battery_kwh,
                   (1.0 + settings.reserve_fraction) * settings.range_km * cur.kwh_per_km / law.window,
                   pmax / settings.c_rate_discharge_per_h)
        if need > settings.battery_max_kwh:
            return design, ev
        if abs(need - d.battery_kwh) < 1e-3:
            break
        d = make_design(problem, d.scale, need, d.ratios, settings, law)
        cur = exact_evaluate(problem, cycles, d, settings, torques=torques, steps=steps)
    return d, cur


# ----------------------------------------------------------------------------------------------------------
# The grid
# ----------------------------------------------------------------------------------------------------------

@dataclass
class GridResult:
    """The exact model over a grid of (s, E) at fixed ratios.

    Attributes
    ----------
    kwh_per_km, feasible
        Arrays ``[len(scales), len(capacities)]``: exact energy per km (charge clipped at ``C_ch E``) and
        feasibility (every step followed, requirements, range and the discharge limit met).
    objective
        What the best point minimises ('energy': kWh/km; 'cost': life energy cost + component cost [€]).
    best
        The best feasible point: ``scale``, ``battery_kwh``, ``kwh_per_km``, ``value``; None when none is.
    """

    scales: np.ndarray
    capacities: np.ndarray
    ratios: dict
    kwh_per_km: np.ndarray
    feasible: np.ndarray
    objective: str
    values: np.ndarray
    best: dict | None
    n_evaluations: int
    wall_time_s: float


class ExactBatch:
    """The exact backward model for many designs ``(s, E, ratios)``, one compiled kernel run each.

    Returns per design the energy per km (charge clipped at ``C_ch E``), the component cost and feasibility
    (no step beyond an envelope, the requirements, the range and the discharge limit).  Counts the designs.
    Each design is one run of the backward model's compiled kernel (:mod:`optikit.backward.kernel`) with its
    step outputs (the charge clipping and the largest power need them); the gear sequence is the problem's
    shift rule at the problem's own design, or at each design (:func:`rule_reads_design`).

    One model serves every design: the battery size is its parameter ``usable_energy_j``; the model is built
    at the first design's battery (what is not a parameter, a 'rint' battery's resistance, is that one's).
    """

    def __init__(self, problem: Problem, cycles, settings):
        self.problem, self.settings = problem, settings
        self.law = mass_law(problem, settings)
        self.wcs = resolve_cycles(problem, cycles)
        self.per_design = rule_reads_design(problem, settings)  # the shift rule run at every design
        self.n_evaluations = 0
        self._built = None

    def _model(self, battery_kwh: float):
        """The model and its prepared cycles, built on the first call at ``battery_kwh``."""
        if self._built is None:
            m = BackwardModel(design_problem(self.problem, float(battery_kwh), self.law))
            self._built = (m, [m.prepare(wc.cycle, controls_for(m, wc.cycle)) for wc in self.wcs])
        return self._built

    def __call__(self, designs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(kWh/km, component cost [€], feasible) of ``[(s, E, ratios), ...]``."""
        designs = [(float(a), float(b), dict(r)) for a, b, r in designs]
        k = len(designs)
        self.n_evaluations += k
        energy, pmax, n_inf = np.zeros(k), np.full(k, -np.inf), np.zeros(k)
        st = self.settings
        if designs:
            model, preps = self._model(designs[0][1])
            P = np.array([model.parameter_vector(design_params(model.problem, a, b, r, self.law, model))
                          for a, b, r in designs])
            caps = [-st.c_rate_charge_per_h * b * 1000.0 for _, b, _ in designs]
            x0 = model.initial_state()
            for wc, prep in zip(self.wcs, preps):
                dt = prep.data[D.dt_s]
                for q in range(k):  # the compiled kernel, one run per design (its step outputs kept)
                    ctrl = prep.ctrl
                    if self.per_design:
                        ctrl = controls_for(model, wc.cycle, params=dict(zip(model.param_names, P[q])))
                    y = model.kernel.run(x0, prep.data, ctrl, P[q], timeseries=True).Y
                    p = y[:, Y.battery_power_w]
                    energy[q] += wc.weight * float(np.maximum(p, caps[q]) @ dt) / J_PER_KWH / wc.distance_km
                    pmax[q] = max(pmax[q], float(p.max()))
                    n_inf[q] += float(np.count_nonzero(y[:, Y.infeasible] > 0.5))
        cost = np.array([make_design(self.problem, a, b, r, st, self.law).component_cost_eur for a, b, r in designs])
        ok = np.array([all(v >= -1e-6 for v in requirement_ok(self.problem, a, r).values()) for a, _, r in designs])
        caps = np.array([b for _, b, _ in designs])
        ok &= self.law.window * caps >= (1.0 + st.reserve_fraction) * st.range_km * energy * (1 - 1e-9)
        ok &= pmax <= st.c_rate_discharge_per_h * caps * 1000.0 + 1e-6
        ok &= (n_inf < 0.5) & np.isfinite(energy)
        return energy, cost, ok


def polish(batch: ExactBatch, design, weights: tuple[float, float], box: dict, *, search_ratios: bool,
           scale_step: float = 0.05, scale_tol: float = 0.0025, battery_rel_step: float = 0.05,
           battery_tol_kwh: float = 0.5, ratio_step: float = 0.1, ratio_tol: float = 0.01, scan_points: int = 13):
    """Exact search from ``design`` on ``weights[0] J + weights[1] C [k€]`` (infeasible = +inf).

    First a coarse scan along the scale in one batch (``scan_points`` values over the scale bounds,
    the battery at the design's and at the design's × s / s₀: the battery's charge acceptance is what a
    larger motor's regeneration needs): the exact rule's all-regenerative threshold (serial blending)
    rewards larger motors more than the convex relaxation shows, and the exact objective has local
    minima.  Then a compass search from the better start: ``s``, ``E`` (and the ratios when
    ``search_ratios``) by ± a step, and the four (s, E) diagonals (a design on the range constraint
    moves along it), all neighbours of an iterate in one batch; the best improving one is taken,
    else the steps are halved, until each is below its tolerance.

    Returns (design, objective value, number of exact evaluations).
    """
    st = batch.settings
    keys = list(box) if search_ratios else []
    x = [design.scale, design.battery_kwh] + [design.ratios[k] for k in keys]
    lo = [st.scale_min, st.battery_min_kwh] + [box[k][0] for k in keys]
    hi = [st.scale_max, st.battery_max_kwh] + [box[k][1] for k in keys]
    step = [scale_step, battery_rel_step * design.battery_kwh] + [ratio_step] * len(keys)
    tol = [scale_tol, battery_tol_kwh] + [ratio_tol] * len(keys)

    def as_design(v):
        return v[0], v[1], {**design.ratios, **dict(zip(keys, v[2:]))}

    def values(points):
        j, c, ok = batch([as_design(v) for v in points])
        return np.where(ok, weights[0] * j + weights[1] * c / 1000.0, np.inf)

    n0 = batch.n_evaluations
    scan = [list(x)]
    for sc in np.linspace(st.scale_min, st.scale_max, scan_points):
        for e in (x[1], x[1] * sc / x[0]):
            scan.append([float(sc), float(min(max(e, lo[1]), hi[1]))] + list(x[2:]))
    vals = values(scan)
    q = int(np.argmin(vals))
    x, fx = scan[q], float(vals[q])
    while any(h > t for h, t in zip(step, tol)):
        cand = []
        for d in range(len(x)):
            if step[d] <= tol[d]:
                continue
            for sgn in (1.0, -1.0):
                v = list(x)
                v[d] = min(max(v[d] + sgn * step[d], lo[d]), hi[d])
                if v[d] != x[d]:
                    cand.append(v)
        for ds, de in ((1, 1), (1, -1), (-1, 1), (-1, -1)):  # (s, E) diagonals: along the range constraint
            if step[0] > tol[0] or step[1] > tol[1]:
                v = list(x)
                v[0] = min(max(v[0] + ds * step[0], lo[0]), hi[0])
                v[1] = min(max(v[1] + de * step[1], lo[1]), hi[1])
                if v[:2] != x[:2]:
                    cand.append(v)
        vals = values(cand) if cand else np.array([])
        if vals.size and vals.min() < fx - 1e-12 * max(abs(fx), 1.0):
            q = int(np.argmin(vals))
            x, fx = cand[q], float(vals[q])
        else:
            step = [h / 2.0 for h in step]
    s, e, r = as_design(x)
    return make_design(batch.problem, s, e, r, st, batch.law), fx, batch.n_evaluations - n0


def exact_grid(problem: Problem, cycles, scales, capacities, settings, ratios: dict | None = None,
               ratio_values: dict | None = None) -> GridResult:
    """The exact backward model at every point of a grid over ``(s, E)`` (and, optionally, ratios).

    Each point is a full run of every cycle (SoC carried, the blending rule, the envelope checks); many
    points go through the compiled kernel (:class:`ExactBatch`).  Feasible: no step beyond an envelope,
    the requirements, the range and the discharge limit met; charge clipped at ``C_ch E``.  The same mass
    law and costs as the co-design.

    Parameters
    ----------
    ratios
        The fixed ratios (default the problem's).
    ratio_values
        Per ratio name, a list of values to grid over as well (the best over them is kept for each
        (s, E)); None: the ratios are fixed.
    """
    t0 = time.perf_counter()
    scales, caps = np.asarray(scales, dtype=float), np.asarray(capacities, dtype=float)
    ratios = dict(ratios or problem_ratios(problem))
    batch = ExactBatch(problem, cycles, settings)
    combos = [ratios]
    for k, vals in (ratio_values or {}).items():
        combos = [{**c, k: float(v)} for c in combos for v in vals]
    we, wc_ = objective_weights(settings, settings.objective)
    ns, ne = scales.size, caps.size
    energy = np.full((ns, ne), np.inf)
    values = np.full((ns, ne), np.inf)
    cost = np.zeros((ns, ne))
    feasible = np.zeros((ns, ne), bool)
    best_r = np.empty((ns, ne), dtype=object)
    for r in combos:
        designs = [(scales[i], caps[j], r) for i in range(ns) for j in range(ne)]
        for a in range(0, len(designs), 2000):
            chunk = designs[a:a + 2000]
            j_, c_, ok = batch(chunk)
            v = np.where(ok, j_ if settings.objective == "energy" else 1000.0 * we * j_ + wc_ * c_, np.inf)
            for q, (jj, cc, okq, vq) in enumerate(zip(j_, c_, ok, v)):
                i, j = divmod(a + q, ne)
                if best_r[i, j] is None or vq < values[i, j]:
                    energy[i, j], cost[i, j], feasible[i, j], values[i, j], best_r[i, j] = jj, cc, okq, vq, r
    best = None
    if feasible.any():
        i, j = np.unravel_index(np.argmin(np.where(feasible, values, np.inf)), values.shape)
        best = {"scale": float(scales[i]), "battery_kwh": float(caps[j]), "kwh_per_km": float(energy[i, j]),
                "value": float(values[i, j]), "component_cost_eur": float(cost[i, j]), "ratios": dict(best_r[i, j])}
    return GridResult(scales, caps, ratios, energy, feasible, settings.objective, values, best,
                      batch.n_evaluations, time.perf_counter() - t0)
