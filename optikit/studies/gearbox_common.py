"""What the gearbox studies share: the problem with G gears, a cycle set's DP, the exact run of a shift
controller, the kept share."""

from __future__ import annotations

import math

import numpy as np

from optikit.backward.model import BackwardModel
from optikit.backward.schema import C, D as ROW, GEAR_PARAMETERS
from optikit.config import Problem
from optikit.controllers import regen_enable_from_gears
from optikit.errors import ConfigError
from optikit.studies.base import StudyContext, evaluate_design
from optikit.studies.gear_ratio import single_speed_problem
from optikit.studies.gearbox_costs import GearCosts
from optikit.studies.ratio import RatioEvaluator
from optikit.units import J_PER_KWH

__all__ = ["n_gears_of", "gearbox_problem", "one_speed_problem", "ratio_params", "kept_pct", "cycle_set",
           "n_shifts", "shift_counts", "energy_with_shifts_kwh", "objective_with_shifts", "map_exact", "dp_exact",
           "dp_controls"]


def n_gears_of(ctx: StudyContext) -> int:
    return int(getattr(ctx.settings, "n_gears", 2))


def gearbox_problem(problem: Problem, ratios=None, n_gears: int | None = None) -> Problem:
    """The problem with a rear gearbox of ``n_gears`` (layout 'two-speed' for two, else 'single').

    Ratios not given keep the problem's; missing gears get a geometric progression below its last.
    """
    pt = problem.powertrain
    if pt.layout == "dual":
        raise ConfigError("a gearbox study needs powertrain.layout 'single' or 'two-speed', got 'dual'",
                          problem.source or None)
    G = len(ratios) if ratios is not None else (n_gears or pt.n_gears)
    vecto = getattr(problem, "vecto", None)
    if vecto is not None and vecto.driveline.gears and G > len(vecto.driveline.gears):
        raise ConfigError(f"field 'study.n_gears': {G} gears on a VECTO truck whose gearbox file has "
                          f"{len(vecto.driveline.gears)} (each gear needs its loss map); allowed: 1 to "
                          f"{len(vecto.driveline.gears)}, or a job whose gearbox lists {G} gears (the E2 with three: "
                          "optikit/data/vecto/generic_e2/BEV_ENG_3speed_derived.vecto)", problem.source or None)
    if ratios is None:
        r = list(pt.gear_ratios)[:G]
        while len(r) < G:
            r.append(r[-1] * 0.75)
        ratios = r
    return problem.replace(powertrain=pt.updated(layout="two-speed" if G == 2 else "single",
                                                 gear_ratios=tuple(float(x) for x in ratios)))


def ratio_params(ratios) -> dict:
    """Model parameters of a set of ratios (gear 1 first)."""
    return {GEAR_PARAMETERS[g]: float(r) for g, r in enumerate(ratios)}


def kept_pct(j_ref, j_map, j_opt):
    """Share of the optimum's saving over ``j_ref`` that ``j_map`` keeps. [%]"""
    if None in (j_ref, j_map, j_opt) or not all(math.isfinite(x) for x in (j_ref, j_map, j_opt)):
        return None
    if j_ref - j_opt <= 0:
        return None
    return 100.0 * (j_ref - j_map) / (j_ref - j_opt)


def one_speed_problem(problem: Problem) -> Problem:
    """The problem with its first rear ratio as a single-speed reduction (one gear, whatever it had)."""
    return single_speed_problem(gearbox_problem(problem, [problem.powertrain.gear_ratio]))


def cycle_set(ctx: StudyContext, wcs):
    """(single-speed evaluator, its intervals, GearCosts) of a cycle set, unmeetable steps exempt."""
    s, req = ctx.settings, ctx.requirements
    ev = RatioEvaluator(one_speed_problem(ctx.problem), wcs, smooth_eps=s.smooth_eps)
    iv = ev.intervals(req.ratio_min, req.ratio_max)
    if getattr(s, "fixed_ratios", False):  # the gearbox's own ratios: steps none of its gears can follow too
        rows = [ev.rows(r) for r in ctx.problem.powertrain.gear_ratios]
        moving = ev.data[ROW.moving, : ev.n] > 0
        bad = moving & (iv["reason"] == 0) & np.all([r[1] > 0.5 for r in rows], axis=0)
        over = np.all([r[3] < 0.0 for r in rows], axis=0)
        torque = np.all([r[2] < -1e-6 for r in rows], axis=0)
        reason = iv["reason"].copy()
        reason[bad] = np.where(over[bad], 2, np.where(torque[bad], 1, 3))
        iv = {**iv, "reason": reason}
    ev.set_exempt(iv["reason"] > 0)
    costs = GearCosts(ev, n_gears_of(ctx), shift_energy_j=s.shift_energy_j, shift_time_s=s.shift_time_s,
                      min_time_in_gear_s=s.min_time_in_gear_s)
    return ev, iv, costs


def n_shifts(gears) -> int:
    """Gear changes of a gear sequence (from first gear at the start)."""
    g = np.asarray(gears)
    return int(np.count_nonzero(g != np.concatenate([[0.0], g[:-1]])))


def shift_counts(res) -> list[int]:
    """Gear changes of backward results (from first gear at the start)."""
    return [n_shifts(r.timeseries["ctrl_gear"].to_numpy()) for r in res]


def energy_with_shifts_kwh(r, shifts: int, shift_energy_j: float) -> float:
    """A backward result's battery energy plus the fixed energy of its ``shifts`` gear changes. [kWh]"""
    return r.summary["energy_kwh"] + shift_energy_j * shifts / J_PER_KWH


def objective_with_shifts(wcs, res, shifts, shift_energy_j: float) -> float:
    """The weighted energy per km of backward results (one per cycle of ``wcs``) with the fixed energy of
    their shifts. [kWh/km]"""
    return float(sum(wc.weight * energy_with_shifts_kwh(r, n, shift_energy_j) / r.summary["distance_km"]
                     for wc, r, n in zip(wcs, res, shifts)))


def map_exact(problem: Problem, wcs, ratios, smap, shift_energy_j: float):
    """A shift controller in the exact backward model (its gears and ``regen_enable`` by ``controls_for``,
    SoC carried) with the fixed shift energy: (kWh/km, results, shifts per cycle)."""
    pr = gearbox_problem(problem, ratios)
    _, res = evaluate_design(pr, wcs, ratio_params(ratios), shift_map=smap)
    sh = shift_counts(res)
    return objective_with_shifts(wcs, res, sh, shift_energy_j), res, sh


def dp_exact(problem: Problem, wcs, ratios, dps, s):
    """The DP's gears (one :class:`~optikit.methods.dp.DPResult` per cycle) in the exact backward model
    (:func:`dp_controls`, SoC carried) with the fixed shift energy of the settings ``s``: (kWh/km, results)."""
    pr = gearbox_problem(problem, ratios)
    j, res = evaluate_design(pr, wcs, ratio_params(ratios), ctrls=[dp_controls(pr, wc, d.gears, s)
                                                                   for wc, d in zip(wcs, dps)])
    j += sum(wc.weight * s.shift_energy_j * d.n_shifts / J_PER_KWH / r.summary["distance_km"]
             for wc, d, r in zip(wcs, dps, res))
    return float(j), res


def dp_controls(pr: Problem, wc, gears, s) -> np.ndarray:
    """Controls of the exact model for the DP's gears: the gear and the interruption of each shift."""
    m = BackwardModel(pr)
    c = m.default_controls(wc.cycle.n_steps)
    c[C.gear] = gears
    c[C.regen_enable] = regen_enable_from_gears(gears, m.cycle_data(wc.cycle)[ROW.dt_s], s.shift_time_s)
    return c


