"""A gearbox of 2 to 4 gears: its ratios and its shift map, designed together (study kind 'gearbox').

Formulation
-----------
Decisions: the ratios ``r_1 > ... > r_G`` (``n_gears`` = G) and the shift map
that drives them (:class:`~optikit.controllers.ShiftMap`: per boundary, up- and
downshift speeds over the demanded acceleration, optionally a grade term and a
route preview (``map_preview``: the reference beginning its deceleration to the
boundary's braking downshift speed within a horizon raises its thresholds, so
that the box shifts down before braking), and the minimum time in gear).  Objective: the battery energy per km over the
weighted training cycles when that map drives the truck — the shift rule
executed step by step, the regeneration each shift's traction interruption
(``shift_time_s``) forfeits (the backward model's ``regen_enable``, as the
forward simulator loses it), plus a fixed ``shift_energy_j`` per shift (5 kJ:
the rotor's kinetic-energy change across a shift, an assumption; see
:mod:`optikit.studies.two_speed`).  Constraints: every step within the
envelope in the gear the map picks; start-up gradeability in gear 1, top
speed in gear G (:func:`~optikit.studies.requirements.gearbox_ratio_box`).

Lower bound
-----------
The exact DP over the gears (:class:`~optikit.studies.gearbox_costs.GearCosts`:
the same step energies, shift costs and minimum time in gear; any gear
sequence, the whole cycle known) bounds every map at the same ratios from
below.  Its optimum over the ratios (``dp_bound``) and its value at the
design's ratios are reported; the map's *kept share* is ``(J_single − J_map)
/ (J_single − J_DP)`` with ``J_single`` the single-speed optimum on the same
cycles and ``J_DP`` the DP at the design's ratios.

Solution
--------
1. **Ratios for the bound**: :func:`~optikit.studies.gearbox_costs.ratio_search`
   (coarse grid, compass on the exact DP value, IPOPT with the gears fixed,
   certificate).
2. **Map at those ratios** (:func:`~optikit.studies.gearbox_map.optimise_map`,
   compass search over a smooth parametrisation with the controller in the
   loop; starts: maps imitating the DP's gears, the problem's own map).
3. **Ratios for the map**: the ratio grid (step ``map_ratio_step``) is screened
   with the maps of step 2 and the DP-imitating maps at each point; the map is
   optimised at the best ``map_candidates`` points.
4. **Alternation** (``joint_rounds``): a compass search over the ratios with
   the map fixed, then the map again from the last, while the objective falls.
5. **Exact evaluation**: the map in the backward model (``controls_for``: its
   gears and ``regen_enable``), SoC carried.

Reported besides: the single-speed optimum, VECTO's AMT shift rule
(:class:`~optikit.controllers.VectoAMTShift`; a VECTO truck's with its gearbox
file's timers) at the design's ratios, backward and forward, the
held-out ``validation_cycles`` and, with ``robustness = true``, every built-in
cycle the truck can follow (backward here; the forward replays are in the
plan, :func:`summarise_validation` joins them into the robustness table).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from optikit.backward.api import controls_for
from optikit.backward.model import BackwardModel
from optikit.backward.schema import C, D as ROW, GEAR_PARAMETERS
from optikit.config import Problem
from optikit.controllers import ShiftMap, VectoAMTShift, default_shift_map, problem_controllers
from optikit.errors import ConfigError
from optikit.studies.base import (ReplayRun, Solution, StudyContext, evaluate_design, infeasible, run_study,
                                  setting)
from optikit.studies.gear_ratio import optimise_ratio
from optikit.studies.gearbox_costs import GearCosts, gear_bounds, ordered_grid, ratio_search
from optikit.studies import gearbox_map as gm
from optikit.studies.gearbox_common import (cycle_set, dp_exact, energy_with_shifts_kwh, gearbox_problem,
                                            kept_pct, map_exact, n_gears_of, n_shifts, objective_with_shifts,
                                            one_speed_problem, ratio_params, shift_counts)
from optikit.studies.gearbox_report import (comparison_rows, held_out_rows, robustness_rows, summarise_validation,
                                            vecto_rows)
from optikit.studies.ratio import step_label, unmeetable_table
from optikit.studies.requirements import gearbox_ratio_box, requirement_margins
from optikit.units import J_PER_KWH, KMH_PER_MPS

__all__ = ["KIND", "Settings", "GearboxSettings", "gearbox_problem", "design_problem", "baseline_design",
           "baseline_evaluation", "unmeetable", "solve", "finish", "summarise_validation", "map_exact", "kept_pct"]

KIND = "gearbox"


@dataclass(frozen=True)
class GearboxSettings:
    """``[study]`` keys of the gearbox studies (module docstring)."""

    shift_energy_j: float = setting(5000.0, "Fixed energy per shift.", "J", 0.0, 1e7)
    shift_time_s: float = setting(0.5, "Traction interruption per shift (no regeneration then).", "s", 0.0, 10.0)
    min_time_in_gear_s: float = setting(2.0, "No shift before this long in gear.", "s", 0.0, 30.0)
    coarse_step: float = setting(0.5, "Step of the coarse ratio grid of the DP bound.", "-", 0.01, 5.0)
    scan_step: float = setting(0.25, "Seeding scan of the single-speed optimum.", "-", 1e-3, 10.0, lo_open=True)
    smooth_eps: float = setting(1e-3, "Smoothing of the NLP's model (relative).", "-", 0.0, 0.1)
    max_alternations: int = setting(4, "IPOPT / DP alternations of the bound's ratios.", "-", 0, 50, kind=int)
    map_accel_breakpoints_mps2: tuple = setting((-0.8, -0.3, 0.0, 0.3, 0.6, 1.0), "Shift-map breakpoints "
                                                "(increasing).", "m/s²", kind=list)
    map_hysteresis_kmh: tuple = setting((10.0, 20.0), "Bands of the maps imitating the DP's gears (starts).",
                                        "km/h", 0.0, 50.0, kind=list)
    map_grade: bool = setting(True, "Give each boundary a grade gain (shift later uphill); +6 points of kept saving "
                              "on vecto2015_urban_delivery without the preview, < 1 with it.", kind=bool)
    map_speed_views: bool = setting(True, "Map objective: the mean over the rule deciding on each step's mean, start "
                                    "and end speed (robust to the forward simulator's decision timing).", kind=bool)
    map_preview: bool = setting(True, "Give each boundary a route preview: the reference beginning the braking "
                                "that takes it down to the boundary's braking downshift speed within a horizon raises "
                                "its thresholds (shift down before braking, as the DP does), within a second horizon "
                                "its upshift threshold (no upshift for a short burst).", kind=bool)
    map_brake_hold: bool = setting(True, "Give each boundary a braking hold: no downshift above a floor speed while "
                                   "the demand brakes (a shift then forfeits regeneration).", kind=bool)
    map_max_polls: int = setting(400, "Compass polls per start of the map search.", "-", 1, 100000, kind=int)
    map_ratio_step: float = setting(1.0, "Ratio grid screened for the map (0: only the DP bound's ratios).",
                                    "-", 0.0, 5.0)
    map_candidates: int = setting(3, "Ratio sets of the screening whose map is optimised.", "-", 1, 50, kind=int)
    joint_rounds: int = setting(2, "Ratio / map alternations.", "-", 0, 20, kind=int)
    fixed_ratios: bool = setting(False, "Keep the problem's own ratios: design the shift map only (e.g. the VECTO "
                                 "E2 truck with its own gearbox).", kind=bool)
    robustness: bool = setting(False, "Evaluate on every built-in cycle the truck can follow (and replay).",
                               kind=bool)
    robustness_cycles: tuple = setting((), "The robustness table's cycles (default: every built-in cycle).",
                                       kind=str)
    compare_vecto: bool = setting(True, "VECTO's AMT shift rule at the design's ratios, on the training cycles.",
                                  kind=bool)
    vecto_missions: tuple = setting((), "Cycles of the map-versus-VECTO-rule table (backward and forward).",
                                    kind=str)


@dataclass(frozen=True)
class Settings(GearboxSettings):
    """``[study]`` keys of the gearbox study."""

    n_gears: int = setting(3, "Number of gears.", "-", 2, 4, kind=int)


def design_problem(problem: Problem) -> Problem:
    n = problem.study.get("n_gears", 3 if problem.study.get("kind") == KIND else 2)
    return gearbox_problem(problem, n_gears=int(n))


def baseline_design(ctx: StudyContext) -> dict:
    """The problem's own ratios (and shift speed when it shifts)."""
    pt = ctx.original.powertrain
    out = ratio_params(pt.gear_ratios)
    if pt.n_gears > 1:
        out["shift_speed_kmh"] = pt.shift_speed_kmh
    return out


def _check(ctx: StudyContext) -> None:
    s = ctx.settings
    bp = s.map_accel_breakpoints_mps2
    if any(b <= a for a, b in zip(bp, bp[1:])):
        raise ConfigError(f"field 'study.map_accel_breakpoints_mps2': must increase, got {list(bp)}", ctx.source)
    if s.shift_time_s > s.min_time_in_gear_s:
        raise ConfigError(f"field 'study.shift_time_s': {s.shift_time_s:g} s is longer than the minimum time in "
                          f"gear {s.min_time_in_gear_s:g} s (one interruption per step is modelled)", ctx.source)


def _setup(ctx: StudyContext):
    if "costs" not in ctx.cache:
        _check(ctx)
        ev, iv, costs = cycle_set(ctx, ctx.cycles)
        ctx.cache.update(evaluator=ev, intervals=iv, costs=costs, single_speed_problem=ev.problem)
    return ctx.cache["evaluator"], ctx.cache["intervals"], ctx.cache["costs"]


def unmeetable(ctx: StudyContext):
    """Steps no ratio within the bounds can follow: per-cycle masks and the table."""
    ev, iv, _ = _setup(ctx)
    masks = tuple(iv["reason"][ev.cycle_slice(i)] > 0 for i in range(len(ctx.cycles)))
    return masks, unmeetable_table(ev, iv["reason"])


def baseline_evaluation(ctx: StudyContext, params: dict):
    """The problem's own design with its own shift map, and the fixed energy of its shifts."""
    pr = ctx.original
    if pr.powertrain.n_gears == 1:
        j, res = evaluate_design(one_speed_problem(pr), ctx.cycles, params)
        return j, res, None
    _, res = evaluate_design(pr, ctx.cycles, params, shift_map=default_shift_map(pr))
    sh = shift_counts(res)
    extra = [ctx.settings.shift_energy_j * n / J_PER_KWH for n in sh]
    return objective_with_shifts(ctx.cycles, res, sh, ctx.settings.shift_energy_j), res, extra


def _starts(ctx: StudyContext, mc, par, dp_gears, more=()) -> list:
    G = n_gears_of(ctx)
    ok = bool(dp_gears) and all(g is not None for g in dp_gears)  # an infeasible DP has no gears to imitate
    st = gm.dp_starts(mc, par, dp_gears, ctx.settings.map_hysteresis_kmh) if ok else []
    own = problem_controllers(ctx.original)["shift_map"]
    if isinstance(own, ShiftMap) and own.n_gears == G:
        st.append(own)
    st.append(ShiftMap.for_gears(G, ctx.original.powertrain.shift_speed_kmh,
                                 min_time_in_gear_s=ctx.settings.min_time_in_gear_s,
                                 shift_time_s=ctx.settings.shift_time_s))
    return st + list(more)


def design_map(ctx: StudyContext, costs: GearCosts, box, r_dp, dp_res, t: dict):
    """Steps 2-4 of the module docstring: (ratios, map, objective, info)."""
    s = ctx.settings
    G = n_gears_of(ctx)
    bp = tuple(s.map_accel_breakpoints_mps2)
    mc = gm.map_costs_for(costs, bp, s.map_speed_views)
    v_top = float(np.max(costs.ev.data[ROW.speed_mps, : costs.ev.n])) * KMH_PER_MPS + 10.0
    par = gm.MapParameters(G - 1, bp, grade=s.map_grade, t_min_lo_s=s.min_time_in_gear_s,
                           shift_time_s=s.shift_time_s, v_max_kmh=v_top, preview=s.map_preview,
                           preview_up=s.map_preview, brake_hold=s.map_brake_hold)
    t0 = time.perf_counter()
    mc.set_costs(*costs.map_rows(r_dp))
    first = gm.optimise_map(mc, par, _starts(ctx, mc, par, [d.gears for d in dp_res]), max_polls=s.map_max_polls)
    t["map_at_dp_ratios"] = time.perf_counter() - t0
    best = (tuple(r_dp), first.shift_map, first.objective_kwh_per_km)
    screening = []
    if s.map_ratio_step > 0:  # screen a ratio grid with the maps found so far and the DP-imitating maps there
        t0 = time.perf_counter()
        pts = ordered_grid(box, s.map_ratio_step)
        costs.prefetch(pts.ravel())
        vals, starts = [], []  # the starts at each point are kept: the candidates' searches begin from them
        for p in pts:
            _, dps = costs.solve(p)
            mc.set_costs(*costs.map_rows(p))
            starts.append(_starts(ctx, mc, par, [d.gears for d in dps], [first.shift_map]))
            vals.append(min(mc.value(m) for m in starts[-1]))
        order = np.argsort(vals)[: s.map_candidates]
        for i in order:
            p = tuple(float(x) for x in pts[i])
            mc.set_costs(*costs.map_rows(p))
            r = gm.optimise_map(mc, par, starts[i], max_polls=s.map_max_polls)
            screening.append({"ratios": list(p), "screen_kwh_per_km": float(vals[i]),
                              "map_kwh_per_km": r.objective_kwh_per_km})
            if r.objective_kwh_per_km < best[2]:
                best = (p, r.shift_map, r.objective_kwh_per_km)
        t["map_ratio_screening"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    ratios, smap, f = best
    rounds = []
    for _ in range(s.joint_rounds):
        r_new, f_new, _ = gm.ratio_polish(costs, mc, smap, ratios, box)
        mc.set_costs(*costs.map_rows(r_new))
        m = gm.optimise_map(mc, par, [smap], max_polls=s.map_max_polls)
        rounds.append({"ratios": list(r_new), "kwh_per_km": m.objective_kwh_per_km})
        if m.objective_kwh_per_km < f - 1e-12 * abs(f):
            ratios, smap, f = r_new, m.shift_map, m.objective_kwh_per_km
        else:
            break
    t["joint_rounds"] = time.perf_counter() - t0
    smap = dataclasses.replace(smap, name=f"{KIND}-optimum" if G > 2 else "two-speed-optimum")
    info = {"objective_kwh_per_km": f, "at_dp_ratios": {"kwh_per_km": first.objective_kwh_per_km,
                                                        "start_kwh_per_km": first.start_objective_kwh_per_km,
                                                        "starts": first.starts, "evaluations": first.evaluations},
            "screening": screening, "rounds": rounds, "map_evaluations": mc.evaluations,
            "parameters": {"breakpoints_mps2": list(bp), "grade": s.map_grade, "preview": s.map_preview,
                           "brake_hold": s.map_brake_hold}}
    return tuple(float(x) for x in ratios), smap, f, info


def solve(ctx: StudyContext, cycles=None, **opts):
    """Design the ratios and the shift map (module docstring)."""
    if isinstance(ctx, Problem):  # the whole study, for callers not on optikit.studies.base
        return run_study(ctx, cycles, kind=KIND, **opts)
    t0 = time.perf_counter()
    s, req, wcs = ctx.settings, ctx.requirements, ctx.cycles
    G = n_gears_of(ctx)
    ev, iv, costs = _setup(ctx)
    pr1 = ctx.cache["single_speed_problem"]
    box = gearbox_ratio_box(pr1, req, G)
    stats = {"steps": ev.n, "cycles": len(wcs), "n_gears": G}
    if box["binding"]:
        return infeasible(box["binding"], solver_stats=stats)
    box = box["bounds"]
    t = {"setup": time.perf_counter() - t0}
    t1 = time.perf_counter()
    if s.fixed_ratios:  # the problem's own ratios: the bound is the DP there, the map the only design
        own = tuple(ctx.problem.powertrain.gear_ratios)
        if len(own) != G:
            raise ConfigError(f"field 'study.fixed_ratios': the problem has {len(own)} ratio(s), the study "
                              f"{G} gears", ctx.source)
        box = [(r, r) for r in own]
    rs = ratio_search(costs, box, iv, coarse_step=s.coarse_step, max_alternations=s.max_alternations,
                      max_iter=ctx.common.ipopt_max_iter)
    t["dp_bound"] = time.perf_counter() - t1
    stats["dp_bound"] = {**rs.counts, "ipopt": rs.nlp, "history": [list(h) for h in rs.history],
                         "certificate": rs.certificate}
    if rs.status != "optimal":
        return Solution(rs.status, binding="cycle steps beyond the envelope in every gear", message=rs.message,
                        solver_stats=stats, timings_s=t)
    t1 = time.perf_counter()
    one = optimise_ratio(ev, req, scan_step=s.scan_step, iv=iv, max_iter=ctx.common.ipopt_max_iter)
    single = {"status": one.status}
    if one.status == "optimal":
        j1, res1 = evaluate_design(pr1, wcs, {"gear_ratio": one.ratio})
        single.update({"gear_ratio": one.ratio, "kwh_per_km": j1,
                       "per_cycle": [{"cycle": r.cycle_name, "kwh_per_km": r.kwh_per_km} for r in res1]})
    t["single_speed"] = time.perf_counter() - t1
    ratios, smap, f_map, map_info = design_map(ctx, costs, box, rs.ratios, rs.dp, t)
    stats["map"] = {k: map_info[k] for k in ("map_evaluations",)}
    v_dp, dps = costs.solve(ratios)
    pr = gearbox_problem(ctx.problem, ratios)
    j_dp, dp_res = dp_exact(ctx.problem, wcs, ratios, dps, s)
    dp_bound = {"ratios": list(rs.ratios), "kwh_per_km": rs.objective_kwh_per_km,
                "at_design": {"kwh_per_km": v_dp, "exact_kwh_per_km": j_dp,
                              "shifts": int(sum(d.n_shifts for d in dps))}}
    t1 = time.perf_counter()
    vecto, vr = None, None
    if s.compare_vecto:
        # VECTO's rule (optikit.controllers.VectoAMTShift): a VECTO truck with its gearbox file's timers (TracInt,
        # ...), the thesis truck with the study's interruption and minimum time in gear; run as an explicit
        # controller like the map (same basis: a VECTO truck's default controls add its driver's motor-off modes,
        # reported beside as own_controls_kwh_per_km)
        own_vecto = getattr(ctx.problem, "vecto", None) is not None
        vr = VectoAMTShift.for_vecto_truck(ctx.problem.vecto) if own_vecto else VectoAMTShift(
            shift_time_s=s.shift_time_s, time_between_shifts_s=s.min_time_in_gear_s)
        jv, resv, shv = map_exact(ctx.problem, wcs, ratios, vr, s.shift_energy_j)
        km = sum(r.summary["distance_km"] for r in resv)
        vecto = {"rule": vr.to_dict(), "kwh_per_km": jv, "shifts_per_km": sum(shv) / km,
                 "infeasible_steps": int(sum(r.summary["infeasible_steps"] for r in resv))}
        if own_vecto:
            vecto["own_controls_kwh_per_km"] = map_exact(ctx.problem, wcs, ratios, None, s.shift_energy_j)[0]
    t["vecto"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    r_single = one.ratio if one.status == "optimal" else None
    held, held_cycles = held_out_rows(ctx, ctx.common.validation_cycles, ratios, smap, r_single)
    t["held_out"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    robust, robust_cycles = robustness_rows(ctx, ratios, smap, r_single) if s.robustness else ([], [])
    t["robustness"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    missions, mission_cycles = vecto_rows(ctx, s.vecto_missions, ratios, smap, vr) if vecto is not None else ([], [])
    t["vecto_missions"] = time.perf_counter() - t1
    params = ratio_params(ratios)
    model = BackwardModel(pr)
    map_shifts = [n_shifts(controls_for(model, wc.cycle, smap, params=params)[C.gear]) for wc in wcs]
    row_extras = [{"dp_kwh_per_km": energy_with_shifts_kwh(r, d.n_shifts, s.shift_energy_j) /
                   r.summary["distance_km"], "dp_shifts": d.n_shifts, "shifts": n,
                   "single_speed_kwh_per_km": (single["per_cycle"][i]["kwh_per_km"] if "per_cycle" in single
                                               else None)}
                  for i, (r, d, n) in enumerate(zip(dp_res, dps, map_shifts))]
    replay = []
    plan = [(wc.cycle, "optimisation") for wc in wcs] + [(c, "held-out") for c in held_cycles] + \
        [(c, "robustness") for c in robust_cycles]
    for cyc, role in plan:
        replay.append(ReplayRun("shift map", pr, cyc, params, smap, role=role))
        if r_single is not None:
            replay.append(ReplayRun("single-speed optimum", pr1, cyc, {"gear_ratio": r_single}, role=role,
                                    optimum=False))
    if vecto is not None:
        for wc in wcs:
            replay.append(ReplayRun("VECTO AMT rule", pr, wc.cycle, params, vr, role="vecto", optimum=False))
        for cyc in mission_cycles:
            replay.append(ReplayRun("shift map", pr, cyc, params, smap, role="vecto-mission", optimum=False))
            replay.append(ReplayRun("VECTO AMT rule", pr, cyc, params, vr, role="vecto-mission", optimum=False))
    details = {"n_gears": G, "dp_bound": dp_bound, "single_speed": single, "map": map_info, "vecto": vecto,
               "held_out": held, "robustness": robust, "vecto_missions": missions,
               "shift_model": {k: getattr(s, k) for k in ("shift_energy_j", "shift_time_s", "min_time_in_gear_s")},
               "_single_speed_problem": pr1, "_dp_gears": [d.gears for d in dps], "_box": box}
    return Solution("optimal", design=params, params=params, problem=pr, shift_map=smap,
                    solver_objective_kwh_per_km=f_map, solver_stats=stats, timings_s=t, details=details,
                    replay=replay, row_extras=row_extras,
                    extra_energy_kwh=[s.shift_energy_j * n / J_PER_KWH for n in map_shifts])


def finish(ctx: StudyContext, sol: Solution, res) -> dict:
    """The map's exact energy with its shift energy, the comparisons, which constraints bind."""
    d = sol.details
    box = d.pop("_box")
    s = ctx.settings
    sh = shift_counts(res)
    j_map = objective_with_shifts(ctx.cycles, res, sh, s.shift_energy_j)
    per_cycle = [energy_with_shifts_kwh(r, n, s.shift_energy_j) / r.summary["distance_km"] for r, n in zip(res, sh)]
    ratios = [sol.design[k] for k in GEAR_PARAMETERS[: n_gears_of(ctx)]]
    for row, r, n, j in zip(sol.row_extras, res, sh, per_cycle):
        row["shifts_per_km"] = n / r.summary["distance_km"]
        row["kept_backward_pct"] = kept_pct(row["single_speed_kwh_per_km"], j, row["dp_kwh_per_km"])
    d["comparison"] = comparison_rows(ctx, d, j_map, res, sh)
    return {"constraint_activity": _activity(ctx, ratios, res, box), "comparison": d["comparison"],
            "shift_map_backward": {"kwh_per_km": j_map, "shifts": int(sum(sh)),
                                   "per_cycle": [{"cycle": r.cycle_name, "shifts": n, "kwh_per_km": j}
                                                 for r, n, j in zip(res, sh, per_cycle)]}}


def _activity(ctx: StudyContext, ratios, res, box) -> dict:
    """Requirement margins, the ratios' bounds and the steps nearest the envelope in each gear."""
    ev, iv, costs = _setup(ctx)
    pr1 = ctx.cache["single_speed_problem"]
    m = pr1.rear_motor.scaled(pr1.powertrain.torque_scale)
    margins = requirement_margins(pr1, ctx.requirements, {"top": [(m, ratios[-1])], "grade": [(m, ratios[0])]})
    gears = [r.timeseries["ctrl_gear"].to_numpy().astype(int) for r in res]
    lb, ub = gear_bounds(costs, iv, gears, box)
    out = {"requirement_margins": {k: float(v) for k, v in margins.items()},
           "box": [list(b) for b in box], "gear_bounds": [[float(a), float(b)] for a, b in zip(lb, ub)],
           "infeasible_steps_at_optimum": int(sum(r.summary["infeasible_steps"] for r in res))}
    g = np.concatenate(gears)
    for gear, r in enumerate(ratios):
        rows = ev.rows(r)
        sel = (g == gear) & (ev.data[ROW.moving, : ev.n] > 0) & (ev.exempt[: ev.n] == 0)
        if sel.any():
            kt = int(np.flatnonzero(sel)[np.argmin(rows[2][sel])])
            ko = int(np.flatnonzero(sel)[np.argmin(rows[3][sel])])
            out[f"gear_{gear + 1}"] = {
                "min_traction_torque_margin_nm": {"value": float(rows[2][kt]), "at": step_label(ev, kt)},
                "min_overspeed_margin_rad_s": {"value": float(rows[3][ko]), "at": step_label(ev, ko)},
                "steps": int(sel.sum())}
    return out
