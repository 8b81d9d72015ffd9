"""Convex co-design (issue 16, study kind 'co-design'): motor scale, battery size and control together.

One second-order cone program (:mod:`optikit.studies.convex_model`, losses from
:mod:`optikit.studies.co_design_losses`) decides the motor torque scale ``s``
(both motors for the dual layout), the battery's nominal energy ``E`` and the
motor torque(s) at every step of one or several cycles, for fixed gear
ratio(s) and gear sequence; the ratios are searched outside (a scan, then a
golden section around its best point).  The solver certifies global
optimality of the convex surrogate (status, duality gap).  Every optimum is
then re-evaluated with the exact backward model and its brake-blending rule
(:mod:`optikit.studies.co_design_exact`): its battery is raised if the exact
range or discharge limit needs it, and (``exact_polish``) an exact search
from it corrects what the surrogate cannot see (the serial rule's
all-regenerative threshold).  Both figures are reported, and their gap.

Functional core (the studies layer's ``run_study`` is to wrap it):

* :func:`settings_from_problem` — the checked :class:`CoDesignSettings` of a problem's ``[study]``;
* :func:`solve_co_design` — one optimum (objective 'energy' or 'cost') -> :class:`CoDesignResult`;
* :func:`pareto_front` — energy per km against component cost by sweeping the weight -> :class:`ParetoResult`;
* :func:`exact_grid` (:func:`optikit.studies.co_design_exact.exact_grid`) — the check: the exact model
  over a grid of (s, E[, ratio]);
* :func:`optikit.results.figures_co_design.plot_pareto` — the figure (plots never solve);
  :meth:`ParetoResult.replay_designs` — the
  ``(label, params)`` the orchestrator replays forward.

Battery: ``E`` is the *nominal* (installed) energy; usable energy ``window ×
E`` (the problem's SoC window unless ``soc_window`` is given) must cover
``(1 + reserve_fraction) × range_km ×`` the weighted energy per km.  Mass
``M = M_truck + m_motor (φ + (1 − φ) s − 1) + ρ_bat (E − E_ref)`` with
``E_ref`` the problem battery's nominal energy (its mass is in the truck's
test mass) and ``φ = motor_mass_fixed_share`` (0: mass ∝ s, the sizing law).
Discharge above ``C_dis E`` is infeasible; charge above ``C_ch E`` goes to
the friction brakes (in both models).
"""

# Size: about 600 lines, at the 600 of the style guide: the study's settings, the convex model's set-up for both truck
# kinds, the outer ratio search, the gear-sequence fixed point (a VECTO shift rule reads the design), the Pareto
# sweep and the study protocol; the program, its losses, the exact model and the results are their own modules.

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from optikit.backward.model import BackwardModel
from optikit.backward.schema import C, D
from optikit.backward.api import controls_for
from optikit.components import transmission
from optikit.config import Problem
from optikit.errors import ConfigError, did_you_mean
from optikit.units import J_PER_KWH, KMH_PER_MPS
from optikit.studies.base import read_settings, setting
from optikit.studies.cycles import resolve_cycles
from optikit.studies.requirements import Requirements, requirement_ratio_bounds
from optikit.studies import co_design_exact as exact
from optikit.studies.co_design_exact import (Design, objective_weights, problem_ratios, ratio_keys,
                                              requirement_function)
from optikit.studies.co_design_losses import fit_switching_loss
from optikit.studies.co_design_results import CoDesignResult, ParetoPoint, ParetoResult
from optikit.studies.convex_model import ConvexModel, ConvexSolution, CycleSteps, DesignSpace
from optikit.studies.co_design_map import build_map_model
from optikit.studies.base import ReplayRun, Solution

__all__ = ["CoDesignSettings", "settings_from_problem", "Design", "CoDesignResult", "ParetoPoint", "ParetoResult",
           "solve_co_design", "pareto_front", "build_model", "STUDY", "KIND", "Settings", "solve", "exact_grid", "exact_evaluate"]

exact_grid = exact.exact_grid
exact_evaluate = exact.exact_evaluate

STUDY = "co-design"


# ----------------------------------------------------------------------------------------------------------
# Settings
# ----------------------------------------------------------------------------------------------------------

def _setting(default, doc: str, unit: str = "-", lo: float | None = None, hi: float | None = None, *,
             source: str = "", lo_open: bool = False, choices: tuple | None = None):
    """:func:`optikit.studies.base.setting` with the type from the default and the source in the doc."""
    kind = type(default) if isinstance(default, (bool, int, str)) else float
    return setting(default, f"{doc} [{source}]" if source else doc, unit, lo, hi, lo_open=lo_open, kind=kind,
                   choices=choices)


A = "ASSUMPTION: "


@dataclass(frozen=True)
class CoDesignSettings:
    """Settings of the co-design study (``[study]`` with ``kind = "co-design"``), each key a field.

    Costs, masses, C-rates and the life are assumptions (marked, with the
    public source of their order of magnitude); override them for a real study.
    """

    scale_min: float = _setting(0.5, "Lower bound of the motor torque scale s.", "-", 0.05, 20.0)
    scale_max: float = _setting(2.0, "Upper bound of the motor torque scale s.", "-", 0.05, 20.0)
    battery_min_kwh: float = _setting(50.0, "Lower bound of the battery's nominal energy.", "kWh", 1.0, 10000.0)
    battery_max_kwh: float = _setting(1000.0, "Upper bound of the battery's nominal energy.", "kWh", 1.0, 10000.0)
    c_rate_discharge_per_h: float = _setting(
        2.0, "Discharge power limit per kWh of nominal energy (C-rate); above it the truck cannot follow.", "1/h",
        0.0, 20.0, lo_open=True, source=A + "2C, a usual rating of heavy-duty NMC/LFP packs")
    c_rate_charge_per_h: float = _setting(
        1.0, "Charge power limit per kWh of nominal energy; regeneration above it goes to the friction brakes.",
        "1/h", 0.0, 20.0, lo_open=True, source=A + "1C continuous charge acceptance")
    soc_window: float = _setting(0.0, "Usable share of the nominal energy; 0 = the battery's soc_max − soc_min.",
                                 "-", 0.0, 1.0)
    range_km: float = _setting(100.0, "Distance per charge on the weighted cycle mix.", "km", 0.0, 5000.0,
                               source=A + "an urban-delivery day (ICCT e-truck studies: 100-200 km)")
    reserve_fraction: float = _setting(0.25, "Reserve on the missions' energy: usable >= (1 + this) × energy.",
                                       "-", 0.0, 5.0, source=A + "80 % state of health at end of life (1/0.8)")
    battery_specific_mass_kg_per_kwh: float = _setting(
        6.25, "Pack mass per kWh of nominal energy.", "kg/kWh", 0.0, 50.0,
        source=A + "160 Wh/kg at pack level, the order of 2023 heavy-duty packs (ICCT, BNEF)")
    motor_mass_fixed_share: float = _setting(
        0.0, "Share φ of the motor mass that does not scale: m(s) = m₁ (φ + (1 − φ) s).", "-", 0.0, 0.95,
        source="0: the sizing law of Motor.scaled, mass ∝ s")
    motor_inverter_cost_per_kw: float = _setting(
        20.0, "Motor + inverter cost per kW of peak power.", "€/kW", 0.0, 1000.0,
        source=A + "the order of heavy-duty e-drive costs in ICCT truck purchase-cost studies (2022-2023)")
    battery_cost_per_kwh: float = _setting(
        150.0, "Battery pack cost per kWh of nominal energy.", "€/kWh", 0.0, 2000.0,
        source=A + "BNEF battery price survey 2023 (about 139 $/kWh, all packs) with a heavy-duty premium")
    energy_price_per_kwh: float = _setting(0.25, "Electricity price at the charger.", "€/kWh", 0.0, 5.0,
                                           source=A + "EU non-household price 2023 (Eurostat: 0.2-0.3 €/kWh)")
    charging_efficiency: float = _setting(0.92, "Grid-to-battery efficiency.", "-", 0.0, 1.0, lo_open=True,
                                          source=A + "DC charging, 90-95 %")
    annual_km: float = _setting(60000.0, "Distance per year.", "km", 0.0, 1e6,
                                source=A + "delivery truck (ICCT TCO studies: 40 000-80 000 km)")
    life_years: float = _setting(10.0, "Service life.", "years", 0.0, 50.0, lo_open=True, source=A + "10 years")
    discount_rate: float = _setting(0.0, "Yearly discount rate of the energy cost.", "-", 0.0, 0.5,
                                    source=A + "none")
    objective: str = _setting("energy", "'energy' (battery kWh per km, weighted over the cycles) or 'cost' (life "
                              "energy cost + component cost).", choices=("energy", "cost"))
    pareto: bool = _setting(False, "Also compute the energy/cost Pareto front (pareto_points designs, each "
                            "re-evaluated exactly and replayed forward by optikit optimise).")
    pareto_points: int = _setting(12, "Designs of the energy/cost Pareto front.", "-", 10, 200)
    ratio_search: str = _setting("golden", "'golden' (scan, then golden section), 'scan' or 'fixed' (the problem's "
                                 "ratios).", choices=("golden", "scan", "fixed"))
    ratio_scan_points: int = _setting(5, "Points of the ratio scan (per ratio).", "-", 2, 201)
    ratio_tolerance: float = _setting(0.1, "The golden section stops when its bracket is this narrow (the exact "
                                      "polish refines the ratio to 0.01).", "-", 0.0, 1.0, lo_open=True)
    solver: str = _setting("CLARABEL", "Conic solver.", choices=("CLARABEL", "SCS", "ECOS"))
    resize_battery: bool = _setting(True, "Raise the battery of each optimum until the exact model meets the range "
                                    "and discharge limits.")
    exact_polish: bool = _setting(True, "Follow each convex optimum by an exact compass search in (s, E[, ratios]) "
                                  "(the braking relaxation is not the serial rule).")
    gear_sequence: str = _setting(
        "design", "Where the problem's shift rule reads the design (VECTO's AMT rule: the motors' count, the mass): "
        "'design' re-runs it at each convex optimum and solves again (gear_sequence_rounds), and at every exact "
        "evaluation; 'problem' keeps the sequence of the problem's own design.  No effect on shift maps (they read "
        "the speed only).", choices=("design", "problem"))
    gear_sequence_rounds: int = _setting(4, "Most convex solves of the gear-sequence fixed point ('design').", "-",
                                         1, 20)

    def validate(self, source=None):
        for lo, hi in (("scale_min", "scale_max"), ("battery_min_kwh", "battery_max_kwh")):
            if getattr(self, lo) > getattr(self, hi):
                raise ConfigError(f"field 'study.{lo}' {getattr(self, lo):g} > 'study.{hi}' "
                                  f"{getattr(self, hi):g}: lower bound above upper bound", source)

    @property
    def life_km(self) -> float:
        """Discounted distance over the life, Σ_y annual_km / (1 + r)^y. [km]"""
        n = int(math.floor(self.life_years))
        years = [1.0 / (1.0 + self.discount_rate) ** y for y in range(1, n + 1)]
        frac = self.life_years - n
        if frac > 0:
            years.append(frac / (1.0 + self.discount_rate) ** (n + 1))
        return self.annual_km * float(sum(years))


OWN_KEYS = tuple(f.name for f in dataclasses.fields(CoDesignSettings))


def settings_from_problem(problem: Problem, **overrides) -> CoDesignSettings:
    """The checked settings of ``problem.study`` (kind 'co-design'), ``overrides`` (keyword options) first.

    Raises
    ------
    ConfigError
        Another kind; an unknown key (with a suggestion and the allowed list); a value of the wrong type or
        out of range (naming the field and the range); bounds in the wrong order.
    """
    src = problem.source or None
    kind = problem.study.get("kind", STUDY)
    if kind != STUDY:
        raise ConfigError(f"field 'study.kind': '{kind}' is not '{STUDY}'{did_you_mean(str(kind), [STUDY])}", src)
    st = read_settings(CoDesignSettings, problem, overrides)
    st.validate(src)
    return st


# ----------------------------------------------------------------------------------------------------------
# Building the convex model
# ----------------------------------------------------------------------------------------------------------

def cycle_steps(problem: Problem, cycles, params: dict | None = None) -> list[CycleSteps]:
    """The cycle set as :class:`CycleSteps` (the exact model's step data and its controllers' gears, the
    controllers run at the model parameters ``params``, default the problem's)."""
    model = BackwardModel(problem)
    out = []
    for wc in resolve_cycles(problem, cycles):
        data = model.cycle_data(wc.cycle)
        ctrl = controls_for(model, wc.cycle, params=params)
        out.append(CycleSteps(wc.name, wc.weight, data[D.speed_mps], data[D.accel_mps2], data[D.grade], data[D.dt_s],
                              data[D.moving], ctrl[C.gear].astype(int), ctrl[C.regen_enable], ctrl[C.motor_off]))
    return out


def design_space(problem: Problem, st: CoDesignSettings) -> DesignSpace:
    """Bounds, mass law and costs in the convex model's form."""
    law = exact.mass_law(problem, st)
    bat = problem.battery
    r0 = bat.r_int_ohm * law.reference_kwh if bat.model == "rint" else 0.0
    return DesignSpace(st.scale_min, st.scale_max, st.battery_min_kwh, st.battery_max_kwh, st.c_rate_discharge_per_h,
                       st.c_rate_charge_per_h, law.window, st.range_km, st.reserve_fraction,
                       law.mass_at_zero_kg, law.mass_per_scale_kg, law.mass_per_kwh_kg, exact.rated_kw(problem),
                       st.motor_inverter_cost_per_kw, st.battery_cost_per_kwh, r0, bat.ocv_v)


def _axle_list(problem: Problem):
    """(motor, inverter, ratio function) of each driven axle: ``ratios, gear -> per-step ratio``."""
    keys = ratio_keys(problem)
    rear_keys = [k for k in keys if k != "front_gear_ratio"]

    def rear(ratios, gear):
        return np.asarray([ratios[k] for k in rear_keys], dtype=float)[np.asarray(gear, dtype=int)]

    axles = [(problem.rear_motor, problem.rear_inverter, rear)]
    if problem.powertrain.layout == "dual":
        axles.append((problem.front_motor, problem.front_inverter,
                      lambda ratios, gear: np.full(np.shape(gear), float(ratios["front_gear_ratio"]))))
    return axles


def build_model(problem: Problem, cycles, settings: CoDesignSettings, *,
                design: Design | None = None) -> tuple[ConvexModel, list]:
    """The convex model of the problem over the cycle set, and its switching fits (one per axle).

    ``design``: the gear sequence is the problem's shift rule run at that design (where the rule reads it,
    :func:`~optikit.studies.co_design_exact.rule_reads_design`), else at the problem's own.
    """
    wcs = resolve_cycles(problem, cycles)
    params = None
    if design is not None and exact.rule_reads_design(problem, settings):
        law = exact.mass_law(problem, settings)
        pr_d = exact.design_problem(problem, design.battery_kwh, law)
        params = exact.design_params(pr_d, design.scale, design.battery_kwh, design.ratios, law)
    steps = cycle_steps(problem, wcs, params)
    space = design_space(problem, settings)
    if getattr(problem, "vecto", None) is not None:  # a map-based driveline and battery (a VECTO job)
        model = build_map_model(problem, steps, space, settings.scale_max)
        model.weighted_cycles = wcs
        return model, []
    axles, fits = [], []
    for motor, inverter, ratio_of in _axle_list(problem):
        fit = fit_switching_loss(inverter, motor, motor.max_current_a, motor.max_current_a * settings.scale_max)
        axles.append((motor, inverter, fit, ratio_of))
        fits.append(fit)
    req = Requirements.from_study(problem.study, problem.source or None)
    pt = problem.powertrain
    share = pt.parallel_regen_share if pt.blending == "parallel" else 1.0
    model = ConvexModel(axles, problem.truck, pt.gearbox_efficiency, steps, space, requirement_function(problem, req),
                        regen_share=share)
    model.weighted_cycles = wcs  # loaded once: the exact re-evaluations use the same traces
    return model, fits


def ratio_box(problem: Problem, model: ConvexModel, scale_max: float) -> dict:
    """Search interval of each ratio: the requirement bounds (gradeability at ``scale_max`` for the first
    gear of a single rear axle), less the motor's speed limit on the cycle and at top speed."""
    req = Requirements.from_study(problem.study, problem.source or None)
    grade_lo = req.ratio_min
    if problem.powertrain.layout != "dual":
        b = requirement_ratio_bounds(problem, req, motor=problem.rear_motor.scaled(scale_max))
        if math.isfinite(b["grade_min"]):
            grade_lo = max(grade_lo, b["grade_min"])
    r_w = problem.truck.wheel_radius_m
    st = model.steps
    keys = ratio_keys(problem)
    box = {}
    for i, k in enumerate(keys):
        front = k == "front_gear_ratio"
        motor = problem.front_motor if front else problem.rear_motor
        in_gear = np.ones(st["gear"].size, bool) if front or len(keys) == 1 else st["gear"] == i
        v = float(np.max(st["speed_mps"][in_gear], initial=0.0))
        if front or k == [q for q in keys if q != "front_gear_ratio"][-1]:
            v = max(v, req.top_speed_kmh / KMH_PER_MPS)
        hi = req.ratio_max if v <= 0 else min(req.ratio_max, transmission.max_ratio_for_speed(
            motor.max_speed_rad_s, v, r_w))
        box[k] = (grade_lo if i == 0 else req.ratio_min, float(max(hi, req.ratio_min)))
    return box


# ----------------------------------------------------------------------------------------------------------
# Solving
# ----------------------------------------------------------------------------------------------------------

class _Search:
    """The outer search over the ratios: the convex model solved at each candidate, results cached."""

    def __init__(self, model: ConvexModel, settings: CoDesignSettings, weights: tuple[float, float]):
        self.model, self.settings, self.weights = model, settings, weights
        self.cache: dict = {}
        self.solve_time_s = 0.0
        self.history: list = []

    def __call__(self, ratios: dict) -> ConvexSolution:
        key = tuple(round(float(ratios[k]), 9) for k in sorted(ratios))
        if key not in self.cache:
            bad = self.model.build(ratios, *self.weights)
            if bad:
                sol = ConvexSolution("infeasible", self.settings.solver, "ratio outside its limits", binding=bad[0])
            else:
                sol = self.model.solve(self.settings.solver)
                self.solve_time_s += sol.wall_time_s
            self.cache[key] = (dict(ratios), sol)
            self.history.append({**{k: float(v) for k, v in ratios.items()}, "status": sol.status,
                                 "objective": sol.objective})
        return self.cache[key][1]

    @staticmethod
    def value(sol: ConvexSolution) -> float:
        return sol.objective if sol.status in ("optimal", "optimal-inaccurate") else math.inf

    def best(self):
        cands = [(self.value(s), r, s) for r, s in self.cache.values()]
        return min(cands, key=lambda c: c[0])

    def line(self, ratios: dict, key: str, lo: float, hi: float, scan: bool) -> None:
        """Minimise over one ratio in [lo, hi]: a scan (when ``scan``), then a golden section."""
        st = self.settings
        if scan:
            xs = np.linspace(lo, hi, st.ratio_scan_points)
            vals = [self.value(self({**ratios, key: float(x)})) for x in xs]
            i = int(np.argmin(vals))
            lo, hi = float(xs[max(i - 1, 0)]), float(xs[min(i + 1, xs.size - 1)])
            if st.ratio_search == "scan":
                ratios[key] = float(xs[i])
                return
        a, b = lo, hi
        inv = (math.sqrt(5.0) - 1.0) / 2.0
        c, d = b - inv * (b - a), a + inv * (b - a)
        fc, fd = self.value(self({**ratios, key: c})), self.value(self({**ratios, key: d}))
        while b - a > st.ratio_tolerance:
            if fc <= fd:
                b, d, fd = d, c, fc
                c = b - inv * (b - a)
                fc = self.value(self({**ratios, key: c}))
            else:
                a, c, fc = c, d, fd
                d = a + inv * (b - a)
                fd = self.value(self({**ratios, key: d}))
        _, best_r, _ = self.best()
        ratios[key] = best_r[key]

    def run(self, start: dict, box: dict, bracket: dict | None = None) -> tuple[dict, ConvexSolution]:
        """Cyclic search over the ratios (two rounds when there are several), from ``start``.

        ``bracket`` (per key a (lo, hi)) replaces the first scan by a golden section in it.
        """
        ratios = dict(start)
        if self.settings.ratio_search == "fixed":
            return ratios, self(ratios)
        keys = list(box)
        for rnd in range(1 if len(keys) == 1 else 2):
            for k in keys:
                lo, hi = box[k]
                if bracket and k in bracket and rnd == 0:
                    self.line(ratios, k, max(lo, bracket[k][0]), min(hi, bracket[k][1]), scan=False)
                elif rnd == 0:
                    self.line(ratios, k, lo, hi, scan=True)
                else:
                    step = (hi - lo) / max(self.settings.ratio_scan_points - 1, 1)
                    self.line(ratios, k, max(lo, ratios[k] - step), min(hi, ratios[k] + step), scan=False)
        _, r, sol = self.best()
        return dict(r), sol


def solve_co_design(problem: Problem, cycles=None, settings: CoDesignSettings | None = None, *,
                    objective: str | None = None, model: ConvexModel | None = None, fits=None,
                    weights: tuple[float, float] | None = None, bracket: dict | None = None,
                    start: dict | None = None) -> CoDesignResult:
    """Co-design of motor scale, battery and control for fixed-then-searched ratios; exact re-evaluation.

    Parameters
    ----------
    problem
        The problem (truck, powertrain, battery; ``[study]`` read by :func:`settings_from_problem` when
        ``settings`` is None).
    cycles
        Cycle names, :class:`~optikit.data.cycle.Cycle` objects or weighted cycles; None: the problem's.
    settings
        The settings.
    objective
        'energy' or 'cost' (default ``settings.objective``).
    model, fits
        A model built by :func:`build_model` for these cycles and settings (re-used by :func:`pareto_front`).
    weights
        (energy, cost) weights overriding the objective (the Pareto sweep).
    bracket, start
        Ratio search interval per key (golden section only) and the starting ratios.
    """
    t0 = time.perf_counter()
    st = settings or settings_from_problem(problem)
    kind = objective or st.objective
    if model is None:
        model, fits = build_model(problem, cycles, st)
    cycles = model.weighted_cycles
    search = _Search(model, st, weights or objective_weights(st, kind))
    ratios, sol = search.run(start or problem_ratios(problem), ratio_box(problem, model, st.scale_max), bracket)
    res = CoDesignResult(sol.status, st.solver, sol.solver_status, kind, solve_time_s=search.solve_time_s,
                         solves=len(search.cache), ratio_history=search.history,
                         switching_fit=fits[0] if fits else None, solution=sol)
    if not res.success:
        _explain_failure(res, model, search, st)
        res.wall_time_s = time.perf_counter() - t0
        return res
    law = exact.mass_law(problem, st)
    if exact.rule_reads_design(problem, st):  # the gear sequence of the optimum's own design: a fixed point
        model, ratios, sol = _gear_sequence_fixed_point(problem, cycles, st, model, search, ratios, sol, law,
                                                        res, bracket)
        res.solve_time_s, res.solves = search.solve_time_s, res.solves + len(res.gear_sequence_history) - 1
    res.duality_gap, res.objective = sol.duality_gap, sol.objective
    res.design = exact.make_design(problem, sol.scale, sol.battery_kwh, ratios, st, law)
    res.convex_kwh_per_km, res.convex_per_cycle_kwh_per_km = sol.kwh_per_km, sol.per_cycle_kwh_per_km
    t1 = time.perf_counter()
    tq = sol.torque_nm if problem.powertrain.layout == "dual" else None
    res.exact = exact.exact_evaluate(problem, cycles, res.design, st, torques=tq, steps=model.cycles)
    res.model_gap_pct = 100.0 * (res.exact.kwh_per_km - sol.kwh_per_km) / res.exact.kwh_per_km
    start_design, start_ev = res.design, res.exact
    if st.resize_battery:
        res.sized, res.exact_sized = exact.resize_battery(problem, cycles, res.design, st, res.exact,
                                                          torques=tq, steps=model.cycles)
        start_design, start_ev = res.sized, res.exact_sized
    if st.exact_polish and problem.powertrain.layout != "dual":  # dual: the split is the convex one, fixed
        batch = exact.ExactBatch(problem, cycles, st)
        w = weights or objective_weights(st, kind)
        res.polished, _, res.polish_evaluations = exact.polish(batch, start_design, w, ratio_box(problem, model, st.scale_max),
                                                               search_ratios=st.ratio_search != "fixed")
        res.exact_polished = (start_ev if res.polished == start_design else
                              exact.exact_evaluate(problem, cycles, res.polished, st, steps=model.cycles))
    res.exact_time_s = time.perf_counter() - t1
    res.wall_time_s = time.perf_counter() - t0
    return res


def _gear_sequence_fixed_point(problem, cycles, st, model, search, ratios, sol, law, res, bracket):
    """Re-run the shift rule at the convex optimum and solve again, until the sequence repeats or the design
    stops moving (``gear_sequence_rounds`` solves at most); the last solved round is kept.

    Returns (model, ratios, solution) of the last round; ``res.gear_sequence_history`` gets one row per
    round (the design, the convex energy, the sequence's gear changes).
    """
    def shifts(m):
        g = m.steps["gear"]
        return int(np.count_nonzero(np.diff(g)))

    seen = [model.steps["gear"].copy()]
    res.gear_sequence_history = [{"round": 0, "scale": sol.scale, "battery_kwh": sol.battery_kwh,
                                  "convex_kwh_per_km": sol.kwh_per_km, "gear_changes": shifts(model)}]
    for rnd in range(1, st.gear_sequence_rounds):
        d = exact.make_design(problem, sol.scale, sol.battery_kwh, ratios, st, law)
        new_model, _ = build_model(problem, cycles, st, design=d)
        new_model.weighted_cycles = model.weighted_cycles
        if any(g.shape == new_model.steps["gear"].shape and np.array_equal(g, new_model.steps["gear"])
               for g in seen):
            break  # the rule at this design gives a sequence already solved: the fixed point (or its cycle)
        seen.append(new_model.steps["gear"].copy())
        s2 = _Search(new_model, st, search.weights)
        r2, sol2 = s2.run(ratios, ratio_box(problem, new_model, st.scale_max), bracket)
        search.solve_time_s += s2.solve_time_s
        if not sol2.status.startswith("optimal"):
            break
        moved = abs(sol2.scale - sol.scale) + abs(sol2.battery_kwh - sol.battery_kwh) / max(sol.battery_kwh, 1.0)
        model, ratios, sol = new_model, r2, sol2
        res.gear_sequence_history.append({"round": rnd, "scale": sol.scale, "battery_kwh": sol.battery_kwh,
                                          "convex_kwh_per_km": sol.kwh_per_km, "gear_changes": shifts(model)})
        if moved < 1e-4:
            break
    return model, ratios, sol


def _explain_failure(res: CoDesignResult, model: ConvexModel, search: _Search, st: CoDesignSettings) -> None:
    """Name what binds: a ratio-only limit, else the phase-one problem at the least-infeasible ratio tried."""
    cands = [(r, s) for r, s in search.cache.values()]
    ratio_only = [s.binding for _, s in cands if s.solver_status == "ratio outside its limits"]
    solved = [(r, s) for r, s in cands if s.solver_status != "ratio outside its limits"]
    if res.status != "infeasible":
        res.message = f"solver {st.solver} returned '{res.solver_status}'"
        return
    if not solved:
        res.binding = ratio_only[0] if ratio_only else None
        res.message = f"no ratio in the search box meets '{res.binding}'"
        return
    best = None
    for r, _ in solved:
        model.build(r)
        d = model.diagnose(st.solver)
        total = sum(d.slacks.values()) if d.status == "infeasible" else math.inf
        if best is None or total < best[0]:
            best = (total, r, d)
    _, r, d = best
    res.binding, res.slacks = d.binding, d.slacks
    res.message = (f"infeasible at every ratio tried; at {', '.join(f'{k} = {v:.3f}' for k, v in r.items())} the "
                   f"phase-one problem cannot meet '{d.binding}' within the bounds (normalised shortfall "
                   f"{d.slacks.get(d.binding, 0.0):.3g}; s = {d.scale:.3f}, E = {d.battery_kwh:.0f} kWh)")


def pareto_front(problem: Problem, cycles=None, settings: CoDesignSettings | None = None, *,
                 model: ConvexModel | None = None, fits=None,
                 energy_optimum: CoDesignResult | None = None) -> ParetoResult:
    """Energy per km against component cost, ``pareto_points`` designs by sweeping the weight λ.

    The two ends first: the energy optimum (λ = 0) and the cost optimum (components only, the energy as a
    10⁻³ tie-break), each with the full ratio search.  In between, ``(1 − λ) J / ΔJ + λ C / ΔC`` is
    minimised for λ evenly spaced in (0, 1), ``ΔJ, ΔC`` the front's extent between its ends (so that the
    points spread along it); each point's ratio is a golden section within a quarter scan step around
    the ratio interpolated between the ends (one golden-section step: the exact polish refines it).
    Each design is re-evaluated exactly (and polished when ``exact_polish``).

    ``model, fits`` (:func:`build_model` for these cycles and settings) and ``energy_optimum`` (the result of
    :func:`solve_co_design` with objective 'energy' on that model) are re-used when given.
    """
    t0 = time.perf_counter()
    st = settings or settings_from_problem(problem)
    if model is None:
        model, fits = build_model(problem, cycles, st)
    cycles = model.weighted_cycles
    first = energy_optimum or solve_co_design(problem, cycles, st, objective="energy", model=model, fits=fits)
    if not first.success:
        return ParetoResult([ParetoPoint(0.0, first)], time.perf_counter() - t0, math.nan, math.nan, st)
    j0, c0 = first.convex_kwh_per_km, first.design.component_cost_eur
    last = solve_co_design(problem, cycles, st, model=model, fits=fits, objective="pareto",
                           weights=(1e-3 / j0, 1.0 / (c0 / 1000.0)))
    if not last.success:
        return ParetoResult([ParetoPoint(0.0, first), ParetoPoint(1.0, last)], time.perf_counter() - t0, j0, c0, st)
    d_j = max(last.convex_kwh_per_km - j0, 1e-9 * j0)
    d_c = max(c0 - last.design.component_cost_eur, 1e-9 * c0)
    box = ratio_box(problem, model, st.scale_max)
    r0, r1 = first.design.ratios, last.design.ratios
    points = [ParetoPoint(0.0, first)]
    step = {k: 0.25 * (hi - lo) / max(st.ratio_scan_points - 1, 1) for k, (lo, hi) in box.items()}
    # one golden-section step in the bracket: the exact polish refines the ratio to 0.01
    st_in = dataclasses.replace(st, ratio_tolerance=min(1.0, max(st.ratio_tolerance, 1.2 * max(step.values()))))
    for lam in np.linspace(0.0, 1.0, st.pareto_points)[1:-1]:
        guess = {k: r0[k] + lam * (r1[k] - r0[k]) for k in box}
        bracket = {k: (guess[k] - step[k], guess[k] + step[k]) for k in box}
        r = solve_co_design(problem, cycles, st_in, model=model, fits=fits, bracket=bracket, start=guess,
                            weights=((1.0 - lam) / d_j, lam / (d_c / 1000.0)), objective="pareto")
        points.append(ParetoPoint(float(lam), r))
    points.append(ParetoPoint(1.0, last))
    return ParetoResult(points, time.perf_counter() - t0, j0, c0, st)


# ----------------------------------------------------------------------------------------------------------
# The study (optikit.studies.base protocol): optikit optimise runs it like every other kind
# ----------------------------------------------------------------------------------------------------------

KIND = STUDY
Settings = CoDesignSettings


def baseline_design(ctx) -> dict:
    """The problem's own design: its motor scale, battery and ratios."""
    pr = ctx.problem
    return {"torque_scale": pr.powertrain.torque_scale, **problem_ratios(pr),
            "battery_kwh": exact.mass_law(pr, ctx.settings).reference_kwh}


def solve(ctx):
    """The certified convex optimum, re-evaluated and polished with the exact model (:func:`solve_co_design`);
    with ``pareto_points`` designs of the energy/cost front in ``details`` (each re-evaluated exactly and
    replayed forward by the orchestrator)."""

    st = ctx.settings
    st.validate(ctx.source)
    model, fits = build_model(ctx.problem, ctx.cycles, st)  # one model for the optimum and the front
    res = solve_co_design(ctx.problem, ctx.cycles, st, model=model, fits=fits)
    info = res.to_dict()
    stats = {"solver": res.solver, "solver_status": res.solver_status, "duality_gap": res.duality_gap,
             "solve_time_s": res.solve_time_s, "solves": res.solves, "polish_evaluations": res.polish_evaluations}
    if not res.success:
        status = res.status if res.status in ("infeasible",) else "failed"
        return Solution(status, binding=res.binding, message=res.message, solver_stats=stats,
                        details={"co_design": info})
    d = res.final
    law = exact.mass_law(ctx.problem, st)
    pr_d = exact.design_problem(ctx.problem, d.battery_kwh, law)
    params = exact.design_params(pr_d, d.scale, d.battery_kwh, d.ratios, law)
    design = {"torque_scale": d.scale, **d.ratios, "battery_kwh": d.battery_kwh, "mass_kg": d.mass_kg,
              "component_cost_eur": d.component_cost_eur}
    details = {"co_design": info, "convex_kwh_per_km": res.convex_kwh_per_km, "model_gap_pct": res.model_gap_pct,
               "co_design_exact_kwh_per_km": res.kwh_per_km}
    replay = [ReplayRun("optimum", pr_d, wc.cycle, params) for wc in ctx.cycles]
    if st.pareto:
        front = pareto_front(ctx.problem, ctx.cycles, st, model=model, fits=fits,
                             energy_optimum=res if res.objective_kind == "energy" else None)
        details["pareto"] = front.rows()
        details["_pareto"] = front
        for label, p in front.replay_designs(ctx.problem):
            bat = p["usable_energy_j"] / J_PER_KWH / law.window if p.get("usable_energy_j") else d.battery_kwh
            pr_p = exact.design_problem(ctx.problem, bat, law)
            replay += [ReplayRun(f"pareto {label}", pr_p, wc.cycle, p, role="comparison", optimum=False)
                       for wc in ctx.cycles[:1]]
    return Solution("optimal", design=design, params=params, problem=pr_d, solver_stats=stats,
                    solver_objective_kwh_per_km=res.kwh_per_km, details=details, replay=replay)
