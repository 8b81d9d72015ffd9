"""The gearbox studies' comparisons: held-out cycles, the robustness table, the forward summary.

Per cycle (backward, exact model, SoC carried; the fixed shift energy added):

* ``dp_kwh_per_km`` — the DP's gears at the design's ratios (the lower bound of any map there);
* ``map_kwh_per_km`` — the design driven by its shift map;
* ``single_speed_kwh_per_km`` — the single-speed optimum of the training cycles;
* ``kept_backward_pct`` — ``(single − map) / (single − dp)``.

The forward replays (:func:`summarise_validation`) add the forward energies of
the map and of the single-speed optimum; the map's forward figure gets the
same fixed shift energy per shift as its backward one (with the backward
shift count: the forward simulator has no synchroniser model), so that the
kept share compares like with like: ``kept_forward_pct = forward saving over
the single-speed design / the DP's backward saving``.  ``worse_than_single_pct``
is the map's forward excess over the single-speed design (target: never above
0.1 %).  A built-in cycle enters the robustness table when every step is
within reach of some ratio in bounds but at most :data:`FOLLOWABLE_SHARE` of
them (0.5 %; those are exempt, as in the training set): the truck can follow it.
"""

from __future__ import annotations

import numpy as np

from optikit.data.catalog import list_cycles
from optikit.studies import gearbox_common as gb
from optikit.studies.base import evaluate_design, saving_pct
from optikit.studies.cycles import resolve_cycles
from optikit.units import J_PER_KWH

#: A built-in cycle enters the robustness table when at most this share of its steps is beyond every ratio in
#: bounds (those steps are exempt, as in the training set); above it the truck cannot follow the cycle. [-]
FOLLOWABLE_SHARE = 0.005

__all__ = ["FOLLOWABLE_SHARE", "cycle_row", "held_out_rows", "robustness_rows", "vecto_rows", "comparison_rows",
           "summarise_validation",
           "TARGETS"]

#: Issue 14's targets: forward kept share on the training and on held-out cycles, the largest forward
#: excess over the single-speed design, the backward/forward gap of a shifting design. [%]
TARGETS = {"kept_training_pct": 90.0, "kept_held_out_pct": 75.0, "worse_than_single_pct": 0.1, "gap_pct": 0.3}


def cycle_row(ctx, wcs, ratios, smap, r_single, prepared=None) -> dict:
    """DP bound, map and single-speed figures of the design on one cycle (module docstring).

    ``prepared`` is the cycle's :func:`~optikit.studies.gearbox_common.cycle_set`, when already built.
    """
    s = ctx.settings
    ev, iv, costs = prepared if prepared is not None else gb.cycle_set(ctx, wcs)
    bad = int(np.count_nonzero(iv["reason"] > 0))
    row = {"cycle": wcs[0].name, "unmeetable_steps": bad, "distance_km": wcs[0].distance_km}
    v_dp, dps = costs.solve(ratios)
    j_dp = gb.dp_exact(ctx.problem, wcs, ratios, dps, s)[0] if np.isfinite(v_dp) else None
    j_map, res, sh = gb.map_exact(ctx.problem, wcs, ratios, smap, s.shift_energy_j)
    j1 = evaluate_design(ctx.cache["single_speed_problem"], wcs, {"gear_ratio": r_single})[0] if r_single else None
    row.update({"dp_kwh_per_km": j_dp, "map_kwh_per_km": j_map, "single_speed_kwh_per_km": j1,
                "map_shifts": int(sh[0]), "map_shifts_per_km": sh[0] / res[0].summary["distance_km"],
                "map_infeasible_steps": int(res[0].summary["infeasible_steps"]),
                "dp_saving_pct": saving_pct(j_dp, j1), "map_saving_pct": saving_pct(j_map, j1),
                "kept_backward_pct": gb.kept_pct(j1, j_map, j_dp)})
    return row


def held_out_rows(ctx, names, ratios, smap, r_single):
    """Rows of :func:`cycle_row` for the named cycles, and the cycles (for the replay plan)."""
    rows, cycles = [], []
    for name in names:
        wcs = resolve_cycles(ctx.original, [name])
        rows.append(cycle_row(ctx, wcs, ratios, smap, r_single))
        cycles.append(wcs[0].cycle)
    return rows, cycles


def robustness_rows(ctx, ratios, smap, r_single):
    """Rows for every built-in cycle not trained or held out on; only those the truck can follow
    (:data:`FOLLOWABLE_SHARE`) get figures and a replay (module docstring)."""
    skip = {wc.name for wc in ctx.cycles} | set(ctx.common.validation_cycles)
    rows, cycles = [], []
    for name in ctx.settings.robustness_cycles or list_cycles():
        if name in skip:
            continue
        wcs = resolve_cycles(ctx.original, [name])
        prepared = gb.cycle_set(ctx, wcs)
        bad = int(np.count_nonzero(prepared[1]["reason"] > 0))
        if bad > FOLLOWABLE_SHARE * prepared[0].n:
            rows.append({"cycle": name, "followable": False, "unmeetable_steps": bad})
            continue
        row = cycle_row(ctx, wcs, ratios, smap, r_single, prepared)
        row["followable"] = True
        rows.append(row)
        cycles.append(wcs[0].cycle)
    return rows, cycles


def vecto_rows(ctx, names, ratios, smap, rule):
    """The optimised map against VECTO's AMT rule at the design's ratios on each named cycle (backward):
    energy per km (with the fixed shift energy) and shifts per km; and the cycles (for the replay plan)."""
    rows, cycles = [], []
    e_s = ctx.settings.shift_energy_j
    for name in names:
        wcs = resolve_cycles(ctx.original, [name])
        j_m, res_m, sh_m = gb.map_exact(ctx.problem, wcs, ratios, smap, e_s)
        j_v, res_v, sh_v = gb.map_exact(ctx.problem, wcs, ratios, rule, e_s)
        km = res_m[0].summary["distance_km"]
        rows.append({"cycle": name, "map_kwh_per_km": j_m, "map_shifts_per_km": sh_m[0] / km,
                     "map_shifts": int(sh_m[0]), "vecto_kwh_per_km": j_v, "vecto_shifts_per_km": sh_v[0] / km,
                     "vecto_shifts": int(sh_v[0]), "map_saving_vs_vecto_pct": saving_pct(j_m, j_v),
                     "map_infeasible_steps": int(res_m[0].summary["infeasible_steps"]),
                     "vecto_infeasible_steps": int(res_v[0].summary["infeasible_steps"])})
        cycles.append(wcs[0].cycle)
    return rows, cycles


def comparison_rows(ctx, d: dict, j_map: float, res, shifts) -> dict:
    """The design's headline figures on the training cycles."""
    km = sum(r.summary["distance_km"] for r in res)
    j1 = d["single_speed"].get("kwh_per_km")
    j_dp = d["dp_bound"]["at_design"]["exact_kwh_per_km"]
    v = d.get("vecto") or {}
    return {"map_kwh_per_km": j_map, "dp_at_design_kwh_per_km": j_dp,
            "dp_bound_kwh_per_km": d["dp_bound"]["kwh_per_km"], "single_speed_kwh_per_km": j1,
            "kept_backward_pct": gb.kept_pct(j1, j_map, j_dp), "map_saving_vs_single_speed_pct": saving_pct(j_map, j1),
            "dp_saving_vs_single_speed_pct": saving_pct(j_dp, j1), "map_shifts_per_km": sum(shifts) / km,
            "vecto_kwh_per_km": v.get("kwh_per_km"), "vecto_shifts_per_km": v.get("shifts_per_km"),
            "map_saving_vs_vecto_pct": saving_pct(j_map, v.get("kwh_per_km"))}


def summarise_validation(result, outcomes: list[dict]) -> dict:
    """The forward side of every per-cycle row: the table of the training, held-out and robustness cycles."""
    ex = result.extra
    e_s = ex.get("shift_model", {}).get("shift_energy_j", 0.0)
    back = {}
    for p in ex.get("per_cycle", []):
        back[p["cycle"]] = {"role": "optimisation", "dp_kwh_per_km": p.get("dp_kwh_per_km"),
                            "map_kwh_per_km": p["kwh_per_km"],
                            "single_speed_kwh_per_km": p.get("single_speed_kwh_per_km"),
                            "map_shifts": p.get("shifts")}
    for role, key in (("held-out", "held_out"), ("robustness", "robustness")):
        for h in ex.get(key) or []:
            if h.get("followable", True):
                back[h["cycle"]] = {"role": role, **{k: h.get(k) for k in ("dp_kwh_per_km", "map_kwh_per_km",
                                                                           "single_speed_kwh_per_km", "map_shifts")}}
    fwd: dict = {}
    for o in outcomes:
        v = o.get("validation") or {}
        fwd.setdefault(o["cycle"].name, {})[o["label"]] = v
    vecto = []
    for m in ex.get("vecto_missions") or []:
        f = {}
        for o in outcomes:
            if o.get("role") == "vecto-mission" and o["cycle"].name == m["cycle"]:
                f[o["label"]] = o.get("validation") or {}
        row = dict(m)
        for lab, key in (("shift map", "map"), ("VECTO AMT rule", "vecto")):
            v = f.get(lab)
            if v:
                km = v["forward"]["distance_km"]
                row[f"forward_{key}_kwh_per_km"] = v["forward"]["kwh_per_km"] + (
                    e_s * m[f"{key}_shifts"] / J_PER_KWH / km if km else 0.0)
                row[f"gap_{key}_pct"] = v.get("energy_gap_pct")
        row["forward_map_saving_vs_vecto_pct"] = saving_pct(row.get("forward_map_kwh_per_km"),
                                                             row.get("forward_vecto_kwh_per_km"))
        vecto.append(row)
    rows = []
    for name, b in back.items():
        f = fwd.get(name, {})
        fm, f1 = f.get("shift map"), f.get("single-speed optimum")
        row = {"cycle": name, **b}
        if fm and f1:
            km = fm["forward"]["distance_km"]
            f_map = fm["forward"]["kwh_per_km"] + (e_s * (b.get("map_shifts") or 0) / J_PER_KWH / km if km else 0.0)
            f_one = f1["forward"]["kwh_per_km"]
            s_dp = saving_pct(b.get("dp_kwh_per_km"), b.get("single_speed_kwh_per_km"))
            s_fwd = saving_pct(f_map, f_one)
            row.update({"forward_map_kwh_per_km": f_map, "forward_single_speed_kwh_per_km": f_one,
                        "forward_saving_pct": s_fwd,
                        "kept_forward_pct": 100.0 * s_fwd / s_dp if s_fwd is not None and s_dp else None,
                        "worse_than_single_pct": -s_fwd if s_fwd is not None else None,
                        "gap_map_pct": fm.get("energy_gap_pct"), "gap_single_speed_pct": f1.get("energy_gap_pct"),
                        "forward_status": fm["forward"].get("status")})
        fv = f.get("VECTO AMT rule")
        if fv:
            row["forward_vecto_kwh_per_km"] = fv["forward"]["kwh_per_km"]
            row["gap_vecto_pct"] = fv.get("energy_gap_pct")
        rows.append(row)

    def pick(role, key, fn):
        vals = [r[key] for r in rows if r["role"] in role and r.get(key) is not None]
        return fn(vals) if vals else None

    summary = {
        "kept_forward_training_min_pct": pick(("optimisation",), "kept_forward_pct", min),
        "kept_forward_held_out_min_pct": pick(("held-out",), "kept_forward_pct", min),
        "kept_forward_robustness_min_pct": pick(("robustness",), "kept_forward_pct", min),
        "worse_than_single_max_pct": pick(("optimisation", "held-out", "robustness"), "worse_than_single_pct", max),
        "gap_map_max_abs_pct": pick(("optimisation", "held-out", "robustness"), "gap_map_pct",
                                    lambda v: max(abs(x) for x in v)),
        "gap_single_speed_max_abs_pct": pick(("optimisation", "held-out", "robustness"), "gap_single_speed_pct",
                                             lambda v: max(abs(x) for x in v)),
    }
    met = {
        "kept_training": None if summary["kept_forward_training_min_pct"] is None else
        summary["kept_forward_training_min_pct"] >= TARGETS["kept_training_pct"],
        "kept_held_out": None if summary["kept_forward_held_out_min_pct"] is None else
        summary["kept_forward_held_out_min_pct"] >= TARGETS["kept_held_out_pct"],
        "never_worse_than_single": None if summary["worse_than_single_max_pct"] is None else
        summary["worse_than_single_max_pct"] <= TARGETS["worse_than_single_pct"],
        "gap": None if summary["gap_map_max_abs_pct"] is None else summary["gap_map_max_abs_pct"] <= TARGETS["gap_pct"],
    }
    return {"robustness_table": rows, "robustness_summary": summary, "targets": TARGETS, "targets_met": met,
            "vecto_missions": vecto,
            "note": "backward: exact model with the fixed shift energy; forward: the map's forward energy plus the "
                    "same fixed energy per (backward) shift; kept = forward saving over the single-speed design / "
                    "the DP's backward saving at the design's ratios"}
