"""Convex co-design against the exact backward model on grids, on the thesis truck, in one run (issue 16).

Work compared: the motor torque scale s, the battery's nominal energy E (and, in the 'golden' rows, the
gear ratio) of the thesis truck (problems/co_design.toml: elfa-200, serial blending, 100 km range with a
25 % reserve, 1C charge / 2C discharge, 160 Wh/kg pack) that minimise the battery energy per km:

* **co-design** — :func:`optikit.studies.co_design.solve_co_design`: one SOCP per ratio (Clarabel),
  the ratio by scan + golden section, the optimum re-evaluated with the exact backward model, the
  battery raised if the exact range needs it, then the exact polish (a coarse exact scan along s and a
  compass search);
* **grid** — :func:`optikit.studies.co_design_exact.exact_grid`: the exact backward model (SoC carried,
  serial blending, charge clipped at the C-rate) at every point of a uniform grid over (s, E) at the
  ratio held fixed (step 0.02 × 2 kWh over s 0.8-2.0, E 150-450 kWh: the feasible part of the box at
  that resolution), and for the searched ratio a two-level grid over (s, E, ratio): the whole box
  coarsely (0.1 × 25 kWh × 0.5), then around the coarse best finely (0.02 × 4 kWh × 0.1).  Each point
  is feasible when every step is followed, the requirements, the range and the discharge limit hold.

The 'gap' columns are ``J / J_grid − 1`` (negative: better than the grid's best point).  The cycles
are loaded (VECTO profiles converted with the truck's envelope) and the CasADi step built before either
is timed.  The Pareto front (12 designs) is then computed and drawn, and each design replayed forward
(:func:`optikit.forward.validate.validate`).  The last line is ``ratio: N.Nx``: the smallest grid time /
co-design time of the table.

``--vecto`` runs the same comparison on VECTO's generic E2 instead (problems/co_design_vecto_e2.toml: the
map-based driveline, the map battery, the job's two gear ratios fixed; the whole urban-delivery mission, 100 km,
23 382 steps), in two settings of the gear sequence: the job's own (VECTO's shift rule run once for the job's
motors and mass, ``gear_sequence = "problem"``) and the rule re-run at the design (``"design"``: a fixed point
in the convex solve, and at every exact evaluation, grid points included), each with and without the exact
polish.  Its grid is two-level over (s, E): the box coarsely (0.1 × 20 kWh over s 0.5-2.0, E 100-600 kWh),
then finely around the coarse best (0.005 × 1 kWh over ±0.1 × ±20 kWh).  The E2's optimum lies on the
traction envelope (the smallest motor that follows the mission's full-load steps at the design's mass), so
the grid's best is up to one s step above it: the fine step matters.

Usage: ``python benchmarks/bench_co_design.py [--quick] [--vecto] [--out FOLDER]`` (``--quick``: 600 s cycle
heads and coarser grids, a smoke run).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np

from optikit.backward.api import load_problem_cycle, simulate
from optikit.config import load_problem
from optikit.forward.validate import validate
from optikit.results.figures_co_design import plot_pareto
from optikit.studies import co_design as cd
from optikit.studies import co_design_exact as ex
from optikit.studies.cycles import WeightedCycle

HERE = os.path.dirname(os.path.abspath(__file__))
SET = (("vecto2015_urban_delivery", 0.5), ("vecto2015_regional_delivery", 0.3), ("vecto2015_long_haul", 0.2))


def _two_level_grid(pr, cycles, st, box, quick):
    """Coarse over the whole box, fine around the coarse best (s, E, ratio); the two runs' results."""
    lo, hi = box["gear_ratio"]
    coarse = ex.exact_grid(pr, cycles, np.arange(st.scale_min, st.scale_max + 1e-9, 0.1 if not quick else 0.25),
                           np.arange(st.battery_min_kwh, st.battery_max_kwh + 1e-9, 25.0 if not quick else 50.0),
                           st, ratio_values={"gear_ratio": np.arange(lo, hi + 1e-9, 0.5)})
    b = coarse.best
    ds, de, dg = (0.02, 4.0, 0.1) if not quick else (0.05, 10.0, 0.25)
    fine = ex.exact_grid(pr, cycles, np.arange(max(st.scale_min, b["scale"] - 0.2), min(st.scale_max, b["scale"] + 0.2)
                                               + 1e-9, ds),
                         np.arange(max(st.battery_min_kwh, b["battery_kwh"] - 40.0),
                                   min(st.battery_max_kwh, b["battery_kwh"] + 40.0) + 1e-9, de), st,
                         ratio_values={"gear_ratio": np.arange(max(lo, b["ratios"]["gear_ratio"] - 0.5),
                                                               min(hi, b["ratios"]["gear_ratio"] + 0.5) + 1e-9, dg)})
    return coarse, fine


def _case(name, pr, cycles, st, quick):
    model, fits = cd.build_model(pr, cycles, st)  # loads nothing new: cycles are WeightedCycles
    t0 = time.perf_counter()
    r = cd.solve_co_design(pr, cycles, st)
    t_cd = time.perf_counter() - t0
    t1 = time.perf_counter()
    if st.ratio_search == "fixed":
        g = ex.exact_grid(pr, cycles, np.arange(0.8, 2.0 + 1e-9, 0.02 if not quick else 0.05),
                          np.arange(150.0, 450.0 + 1e-9, 2.0 if not quick else 10.0), st)
        best, n_eval = g.best, g.n_evaluations
    else:
        coarse, fine = _two_level_grid(pr, cycles, st, cd.ratio_box(pr, model, st.scale_max), quick)
        best = min((coarse.best, fine.best), key=lambda b: b["kwh_per_km"])
        n_eval = coarse.n_evaluations + fine.n_evaluations
    t_grid = time.perf_counter() - t1
    jg = best["kwh_per_km"]
    row = {"case": name, "rows": model.step_classes["rows"], "steps": model.n, "t_cd": t_cd, "solves": r.solves,
           "gap_cert": r.duality_gap, "j_convex": r.convex_kwh_per_km, "j_convex_exact": r.exact.kwh_per_km,
           "j_final": r.kwh_per_km, "j_grid": jg, "n_grid": n_eval, "t_grid": t_grid,
           "gap_convex": 100 * (r.exact.kwh_per_km / jg - 1), "gap_final": 100 * (r.kwh_per_km / jg - 1),
           "model_gap": r.model_gap_pct, "design": r.design, "final": r.final, "grid_best": best,
           "fit": r.switching_fit}
    return row


def _vecto_grid(pr, cycles, st, quick):
    """The E2's two-level (s, E) grid: coarse over the box, fine around the coarse best."""
    coarse = ex.exact_grid(pr, cycles, np.arange(st.scale_min, st.scale_max + 1e-9, 0.1 if not quick else 0.25),
                           np.arange(100.0, 600.0 + 1e-9, 20.0 if not quick else 50.0), st)
    b = coarse.best
    ds, de = (0.005, 1.0) if not quick else (0.02, 4.0)
    fine = ex.exact_grid(pr, cycles, np.arange(max(st.scale_min, b["scale"] - 0.1), min(st.scale_max, b["scale"] + 0.1)
                                               + 1e-9, ds),
                         np.arange(max(st.battery_min_kwh, b["battery_kwh"] - 20.0), b["battery_kwh"] + 20.0 + 1e-9, de),
                         st)
    best = min((coarse.best, fine.best), key=lambda q: q["kwh_per_km"])
    return best, coarse.n_evaluations + fine.n_evaluations, coarse.wall_time_s + fine.wall_time_s


def _vecto_main(args) -> None:
    """The E2 table (``--vecto``)."""
    pr = load_problem(os.path.join(HERE, "..", "problems", "co_design_vecto_e2.toml"))
    print(f"load average: {os.getloadavg()[0]:.1f} (the machine is shared); problem {pr.source}")
    cyc = load_problem_cycle(pr, "vecto_urban_delivery")
    if args.quick:
        cyc = cyc.head(600.0)
    cycles = [WeightedCycle(cyc, 1.0)]
    st = cd.settings_from_problem(pr)
    modes = {"job's sequence": dataclasses.replace(st, gear_sequence="problem"), "rule at the design": st}
    for m in modes.values():  # build the model's step, the kernel and the controllers before timing
        ex.exact_grid(pr, cycles, [1.0], [250.0], m)
        cd.build_model(pr, cycles, m)
    grids = {}
    for name, m in modes.items():
        t0 = time.perf_counter()
        grids[name] = _vecto_grid(pr, cycles, m, args.quick) + (time.perf_counter() - t0,)
    rows = []
    for name, m in modes.items():
        for polish in (True, False):
            s_case = dataclasses.replace(m, exact_polish=polish)
            t0 = time.perf_counter()
            r = cd.solve_co_design(pr, cycles, s_case)
            t_cd = time.perf_counter() - t0
            best, n_grid, _, t_grid = grids[name]
            jg = best["kwh_per_km"]
            rows.append({"case": f"{name}, {'polished' if polish else 'convex optimum'}", "r": r, "t_cd": t_cd,
                         "j_grid": jg, "n_grid": n_grid, "t_grid": t_grid, "best": best,
                         "gap_convex": 100 * (r.exact.kwh_per_km / jg - 1), "gap_final": 100 * (r.kwh_per_km / jg - 1)})
    model, _ = cd.build_model(pr, cycles, st)
    model.build(ex.problem_ratios(pr))
    rep = model.fit_report
    print(f"E2 urban delivery: {model.n} steps, {model.step_classes['rows']} program rows; fits over each row's "
          f"reach: motor map worst {rep['motor_worst_error_w']:.0f} W ({100 * rep['motor_worst_error_rel']:.2f} % of "
          f"the row's loss; mean {rep['motor_mean_error_w']:.0f} W), drivetrain worst {rep['chain_worst_error_nm']:.2f} "
          f"N·m ({100 * rep['chain_worst_error_rel']:.2f} %), battery loss k P² worst "
          f"{rep['battery_worst_error_w'] / 1000:.2f} kW ({100 * rep['battery_worst_error_rel']:.1f} % of the largest, "
          f"over the SoC window)")
    print(f"{'case':40s} {'co-design s':>11s} {'SOCPs':>5s} {'J convex':>9s} {'J cvx@exact':>11s} {'J final':>9s} "
          f"{'J grid':>9s} {'grid pts':>8s} {'grid s':>8s} {'gap cvx %':>9s} {'gap fin %':>9s} {'model %':>7s} "
          f"{'ratio':>6s}")
    for q in rows:
        r = q["r"]
        print(f"{q['case']:40s} {q['t_cd']:11.2f} {r.solves:5d} {r.convex_kwh_per_km:9.5f} {r.exact.kwh_per_km:11.5f} "
              f"{r.kwh_per_km:9.5f} {q['j_grid']:9.5f} {q['n_grid']:8d} {q['t_grid']:8.1f} {q['gap_convex']:+9.3f} "
              f"{q['gap_final']:+9.3f} {r.model_gap_pct:7.2f} {q['t_grid'] / q['t_cd']:5.1f}x")
    law = ex.mass_law(pr, st)
    for q in rows:
        r, b, f = q["r"], q["best"], q["r"].final
        pr_d = ex.design_problem(pr, f.battery_kwh, law)
        sim = simulate(pr_d, cyc, params=ex.design_params(pr_d, f.scale, f.battery_kwh, f.ratios, law))
        seq = "; ".join(f"s {h['scale']:.4f} E {h['battery_kwh']:.1f} J {h['convex_kwh_per_km']:.5f} "
                        f"({h['gear_changes']} gear changes)" for h in r.gear_sequence_history)
        print(f"  {q['case']}: convex s = {r.design.scale:.4f}, E = {r.design.battery_kwh:.1f} kWh (duality gap "
              f"{r.duality_gap:.1e}); final s = {f.scale:.4f}, E = {f.battery_kwh:.1f} kWh; grid s = {b['scale']:.4f}, "
              f"E = {b['battery_kwh']:.1f} kWh; simulate() at the final design (VECTO's rule at it): "
              f"{sim.kwh_per_km:.5f} kWh/km{'; rounds: ' + seq if seq else ''}")
    print(f"ratio: {min(q['t_grid'] / q['t_cd'] for q in rows if q['gap_final'] <= 0.2):.1f}x "
          f"(the smallest over the cases within 0.2 % of their grid's best)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="600 s heads and coarse grids (a smoke run)")
    ap.add_argument("--vecto", action="store_true", help="VECTO's generic E2 (map-based driveline) instead")
    ap.add_argument("--out", default=os.path.join(HERE, "..", "results", "bench_co_design"))
    args = ap.parse_args()
    if args.vecto:
        _vecto_main(args)
        return
    pr = load_problem(os.path.join(HERE, "..", "problems", "co_design.toml"))
    print(f"load average: {os.getloadavg()[0]:.1f} (the machine is shared); problem {pr.source}")
    head = 600.0 if args.quick else None
    cyc = {n: load_problem_cycle(pr, n) for n, _ in SET}
    if head:
        cyc = {n: c.head(head) for n, c in cyc.items()}
    urban = [WeightedCycle(cyc[SET[0][0]], 1.0)]
    mix = [WeightedCycle(cyc[n], w) for n, w in SET]
    st = cd.settings_from_problem(pr)
    fixed = dataclasses.replace(st, ratio_search="fixed")
    ex.exact_grid(pr, urban, [1.0], [250.0], fixed)  # build the model's step before timing (shared)
    cases = [("urban, ratio 7.21", urban, fixed), ("3-cycle mix, ratio 7.21", mix, fixed),
             ("urban, ratio searched", urban, st), ("3-cycle mix, ratio searched", mix, st)]
    rows = [_case(name, pr, cycles, s, args.quick) for name, cycles, s in cases]

    f = rows[0]["fit"]
    print(f"switching-loss fit a I + b I²: a = {f.linear_w_per_a:.4f} W/A, b = {f.quadratic_w_per_a2:.3g} W/A²; "
          f"worst error {f.worst_error_w:.0f} W at {f.worst_error_current_a:.0f} A over 0-{f.envelope_current_a:.0f} A "
          f"({100 * f.worst_relative_error:.1f} % of the inverter loss at worst)")
    hdr = (f"{'case':30s} {'rows/steps':>11s} {'co-design s':>11s} {'SOCPs':>5s} {'J convex':>9s} {'J cvx@exact':>11s} "
           f"{'J final':>9s} {'J grid':>9s} {'grid pts':>8s} {'grid s':>8s} {'gap cvx %':>9s} {'gap fin %':>9s} "
           f"{'model %':>7s} {'ratio':>6s}")
    print(hdr)
    for r in rows:
        print(f"{r['case']:30s} {r['rows']:>5d}/{r['steps']:<5d} {r['t_cd']:11.2f} {r['solves']:5d} {r['j_convex']:9.5f} "
              f"{r['j_convex_exact']:11.5f} {r['j_final']:9.5f} {r['j_grid']:9.5f} {r['n_grid']:8d} {r['t_grid']:8.1f} "
              f"{r['gap_convex']:+9.3f} {r['gap_final']:+9.3f} {r['model_gap']:7.2f} {r['t_grid'] / r['t_cd']:5.1f}x")
    for r in rows:
        d, fi, b = r["design"], r["final"], r["grid_best"]
        print(f"  {r['case']}: convex s = {d.scale:.4f}, E = {d.battery_kwh:.1f} kWh, ratio {d.ratios['gear_ratio']:.3f} "
              f"(duality gap {r['gap_cert']:.1e}); final s = {fi.scale:.4f}, E = {fi.battery_kwh:.1f} kWh, ratio "
              f"{fi.ratios['gear_ratio']:.3f}; grid s = {b['scale']:.3f}, E = {b['battery_kwh']:.0f} kWh, ratio "
              f"{b['ratios']['gear_ratio']:.2f}")

    st_p = dataclasses.replace(st, pareto_points=12)
    t0 = time.perf_counter()
    front = cd.pareto_front(pr, urban, st_p)
    t_front = time.perf_counter() - t0
    os.makedirs(args.out, exist_ok=True)
    png = plot_pareto(front, os.path.join(args.out, "pareto.png"))
    print(f"Pareto front: {len(front.points)} designs in {t_front:.1f} s (target <= 60 s), figure {png}")
    print(f"{'λ':>6s} {'s':>6s} {'E kWh':>7s} {'ratio':>6s} {'cost k€':>8s} {'J convex':>9s} {'J exact':>9s} "
          f"{'forward gap %':>13s}")
    replays = front.replay_designs(pr)
    for p, (label, params), row in zip([q for q in front.points if q.result.final is not None], replays, front.rows()):
        d = p.result.final
        pr_d = ex.design_problem(pr, d.battery_kwh, ex.mass_law(pr, st_p))
        v = validate(pr_d, cyc[SET[0][0]], params=params)
        print(f"{p.weight:6.3f} {d.scale:6.3f} {d.battery_kwh:7.1f} {d.ratios['gear_ratio']:6.3f} "
              f"{d.component_cost_eur / 1000:8.2f} {row['convex_kwh_per_km']:9.5f} {row['exact_kwh_per_km']:9.5f} "
              f"{v.energy_gap_pct:+13.3f}{'' if v.passed else '  (not within tolerance)'}")
    print(f"ratio: {min(r['t_grid'] / r['t_cd'] for r in rows):.1f}x")


if __name__ == "__main__":
    main()
