"""Convex co-design (issue 16): settings, convexity, hand calculations, a closed-form optimum, solver
independence, the exact-model grid check on short cycles, infeasibility, the Pareto front.

Every number is checked against something written here: the thesis formulas (eqs 3.9, 4.6, 4.9, the
current model of section 4.4) evaluated by hand on the parameter sets, a closed-form optimum, a
second solver, or the exact backward model on a grid.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from optikit.backward.api import load_problem_cycle
from optikit.config import problem_from_dict
from optikit.data.cycle import Cycle
from optikit.errors import ConfigError
from optikit.results.figures_co_design import plot_pareto
from optikit.studies import co_design as cd
from optikit.studies import co_design_exact as ex
from optikit.studies.requirements import Requirements, requirement_margins

URBAN = "vecto2015_urban_delivery"


def _problem(study=None, **sections):
    return problem_from_dict({**sections, "study": {"kind": "co-design", **(study or {})}}, "<test>")


def _hill(v_mps=5.0, grade=0.06, duration_s=600.0):
    """Constant speed up a constant grade: every step is traction with the same torque."""
    t = np.arange(0.0, duration_s + 1.0)
    return Cycle("hill", t, np.full(t.size, v_mps), np.full(t.size, grade))


def _hand_power_w(pr, s, mass_kg, v, grade, ratio, fit, switching="fit"):
    """Battery power at constant speed up a grade, from the thesis formulas written out here. [W]"""
    t, m, inv = pr.truck, pr.rear_motor, pr.rear_inverter
    eta, r = pr.powertrain.gearbox_efficiency, t.wheel_radius_m
    th = math.atan(grade)
    force = t.rolling_resistance * mass_kg * t.gravity_mps2 * math.cos(th) + mass_kg * t.gravity_mps2 * math.sin(th) \
        + 0.5 * t.air_density_kg_m3 * t.drag_coefficient * t.frontal_area_m2 * v * v
    torque = force * r / (ratio * eta)
    w = v * ratio / r
    k_t = m.max_torque_nm / m.max_current_a
    current = torque * max(1.0 / k_t, w / m.rated_voltage_v)
    copper = (m.k_c / s) * (k_t * current) ** 2
    speed = s * (m.k_h * w + m.k_ed * w ** 2 + m.k_w * w ** 3)
    ma = min(1.0, w / (m.rated_voltage_v / k_t))
    cphi = inv.cos_phi_motoring
    cond = inv.n_switches * ((1 / (2 * math.pi) + ma * cphi / 8) * inv.igbt_v0_v * current
                             + (1 / 8 + ma * cphi / (3 * math.pi)) * inv.igbt_r_ohm * current ** 2
                             + (1 / (2 * math.pi) - ma * cphi / 8) * inv.diode_v0_v * current
                             + (1 / 8 - ma * cphi / (3 * math.pi)) * inv.diode_r_ohm * current ** 2)
    if switching == "fit":
        sw = fit.linear_w_per_a * current + fit.quadratic_w_per_a2 * current ** 2
    else:  # eq 4.11, the energies read at the reference current (table 4.1)
        e_on, e_off, e_rr = inv.reference_energies_j()
        i_rel = current / (math.sqrt(2.0) * inv.i_ref_a)
        v_rel = inv.dc_voltage_v / inv.v_ref_v
        k = inv.switching_frequency_hz * math.sqrt(2.0) / math.pi
        sw = inv.n_switches * k * ((e_on + e_off) * i_rel ** inv.k_i_igbt * v_rel ** inv.k_v_igbt
                                   + e_rr * i_rel ** inv.k_i_diode * v_rel ** inv.k_v_diode)
    return t.aux_power_w + torque * w + copper + speed + cond + sw, copper, speed


# ----------------------------------------------------------------------------------------------------------
# Settings
# ----------------------------------------------------------------------------------------------------------

def test_settings_reject_unknown_key_with_suggestion():
    with pytest.raises(ConfigError, match=r"unknown key 'study.range_kmh'.*did you mean 'range_km'"):
        cd.settings_from_problem(_problem({"range_kmh": 200.0}))


def test_settings_out_of_range_names_field_and_range():
    with pytest.raises(ConfigError, match=r"study.pareto_points.*outside the allowed \[10, 200\]"):
        cd.settings_from_problem(_problem({"pareto_points": 5}))
    with pytest.raises(ConfigError, match=r"study.c_rate_charge_per_h.*outside the allowed \(0, 20\]"):
        cd.settings_from_problem(_problem({"c_rate_charge_per_h": 0.0}))
    with pytest.raises(ConfigError, match=r"study.scale_min.*> 'study.scale_max'"):
        cd.settings_from_problem(_problem({"scale_min": 1.5, "scale_max": 1.2}))
    with pytest.raises(ConfigError, match=r"study.objective.*'time' is not one of energy, cost"):
        cd.settings_from_problem(_problem({"objective": "time"}))


def test_life_km_discounting_by_hand():
    st = cd.CoDesignSettings(annual_km=50000.0, life_years=3.0, discount_rate=0.1)
    assert st.life_km == pytest.approx(50000.0 * (1 / 1.1 + 1 / 1.21 + 1 / 1.331), rel=1e-12)


# ----------------------------------------------------------------------------------------------------------
# The convex model
# ----------------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def urban_head():
    pr = _problem({"ratio_search": "fixed"})
    return pr, load_problem_cycle(pr, URBAN).head(300)


def test_program_is_dcp_and_classifies_steps(urban_head):
    pr, cyc = urban_head
    model, fits = cd.build_model(pr, [cyc], cd.settings_from_problem(pr))
    assert model.build({"gear_ratio": 7.21}) == []
    assert model.problem.is_dcp()
    cls = model.step_classes
    assert cls["standstill"] + cls["moving"] == cyc.n_steps
    assert cls["traction"] + cls["braking"] + cls["mixed"] == cls["rows"] <= cls["moving"]
    # the switching fit is convex (non-negative coefficients) and its worst error is a real maximum
    f = fits[0]
    assert f.linear_w_per_a >= 0 and f.quadratic_w_per_a2 >= 0
    i = np.linspace(1.0, f.envelope_current_a, 50)
    inv, mot = pr.rear_inverter, pr.rear_motor
    e_on, e_off, e_rr = inv.reference_energies_j()
    k = inv.switching_frequency_hz * math.sqrt(2) / math.pi
    exact = inv.n_switches * k * ((e_on + e_off) * (i / (math.sqrt(2) * inv.i_ref_a)) * (650 / 600) ** 1.35
                                  + e_rr * (i / (math.sqrt(2) * inv.i_ref_a)) ** 0.6 * (650 / 600) ** 0.6)
    assert mot.rated_voltage_v == pytest.approx(650.0) and inv.dc_voltage_v == pytest.approx(650.0)
    assert np.max(np.abs(f(i) - exact)) <= f.worst_error_w * (1 + 1e-9)
    assert f.worst_error_w < 0.2 * np.max(exact)


def test_energy_equals_hand_calculation_at_a_fixed_design():
    pr = _problem({"ratio_search": "fixed", "range_km": 10.0})
    st = cd.settings_from_problem(pr)
    model, fits = cd.build_model(pr, [_hill()], st)
    s, e = 1.3, 200.0
    model.build({"gear_ratio": 7.21}, fix=(s, e))
    sol = model.solve()
    assert sol.status == "optimal"
    law = ex.mass_law(pr, st)
    p, _, _ = _hand_power_w(pr, s, law.mass_kg(s, e), 5.0, 0.06, 7.21, fits[0])
    assert sol.kwh_per_km == pytest.approx(p / (3600.0 * 5.0), rel=1e-6)
    # the exact backward model at the same design differs only by the switching-loss fit
    d = ex.make_design(pr, s, e, {"gear_ratio": 7.21}, st, law)
    ev = ex.exact_evaluate(pr, [_hill()], d, st)
    p_exact, _, _ = _hand_power_w(pr, s, law.mass_kg(s, e), 5.0, 0.06, 7.21, fits[0], switching="exact")
    assert ev.kwh_per_km == pytest.approx(p_exact / (3600.0 * 5.0), rel=1e-6)


def test_closed_form_optimum_of_a_toy():
    """Massless motor and battery, constant speed uphill: J(s) = C + A/s + B s, so s* = √(A/B).

    A is the copper loss at s = 1 and B the iron and windage losses at s = 1 (the inverter's loss does not
    depend on s).
    """
    pr = _problem({"ratio_search": "fixed", "range_km": 10.0, "battery_specific_mass_kg_per_kwh": 0.0,
                   "exact_polish": False}, motors={"elfa-200": {"mass_kg": 1e-6}})  # (the thermal model needs a mass)
    st = cd.settings_from_problem(pr)
    r = cd.solve_co_design(pr, [_hill()], st)
    assert r.status == "optimal"
    m = pr.truck.mass_kg
    _, copper1, speed1 = _hand_power_w(pr, 1.0, m, 5.0, 0.06, 7.21, r.switching_fit)
    s_star = math.sqrt(copper1 / speed1)
    assert 0.5 < s_star < 2.0
    assert r.design.scale == pytest.approx(s_star, rel=2e-4)  # J is flat at s*: an IPM's tolerance, squared
    p, _, _ = _hand_power_w(pr, s_star, m, 5.0, 0.06, 7.21, r.switching_fit)
    j = p / (3600.0 * 5.0)
    assert r.convex_kwh_per_km == pytest.approx(j, rel=1e-7)
    # a massless battery costs nothing above what the range needs: E is any value from there up
    assert r.design.battery_kwh >= 1.25 * 10.0 * r.convex_kwh_per_km / 0.8 * (1 - 1e-7)
    assert abs(r.duality_gap) < 1e-6


def test_requirement_margins_are_affine_in_scale():
    pr = _problem()
    req = Requirements.from_study(pr.study)
    fn = ex.requirement_function(pr, req)({"gear_ratio": 6.3})
    for s in (0.7, 1.7):
        m = requirement_margins(pr, req, {"top": [(pr.rear_motor.scaled(s), 6.3)],
                                          "grade": [(pr.rear_motor.scaled(s), 6.3)]})
        a, b = fn["gradeability"]
        assert a + b * s == pytest.approx(float(m["gradeability_force_n"]), rel=1e-12, abs=1e-6)
        a, b = fn["top speed force"]
        assert a + b * s == pytest.approx(float(m["top_speed_force_n"]), rel=1e-12, abs=1e-6)


@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")
def test_optimum_does_not_move_with_the_solver_or_the_starting_data(urban_head):
    pr, cyc = urban_head
    st = cd.settings_from_problem(pr)
    model, _ = cd.build_model(pr, [cyc], st)
    model.build({"gear_ratio": 6.0})
    a = model.solve("CLARABEL")
    b = model.solve("SCS", eps_abs=1e-7, eps_rel=1e-7, max_iters=20000)  # SCS stops on its iteration limit
    assert a.status == "optimal" and b.status in ("optimal", "optimal-inaccurate")
    assert b.scale == pytest.approx(a.scale, rel=2e-3)
    assert b.battery_kwh == pytest.approx(a.battery_kwh, rel=2e-3)
    assert b.kwh_per_km == pytest.approx(a.kwh_per_km, rel=2e-4)
    assert abs(a.duality_gap) < 1e-6
    # the problem's own motor scale and ratio (the baseline, the search's start) do not matter
    pr2 = problem_from_dict({"powertrain": {"torque_scale": 1.6, "gear_ratios": [5.0]},
                             "study": {"kind": "co-design", "ratio_search": "golden"}}, "<test>")
    st1 = cd.settings_from_problem(pr, ratio_search="golden", exact_polish=False)
    st2 = cd.settings_from_problem(pr2, exact_polish=False)
    r1 = cd.solve_co_design(pr, [cyc], st1)
    r2 = cd.solve_co_design(pr2, [cyc], st2)
    assert r1.design.ratios["gear_ratio"] == pytest.approx(r2.design.ratios["gear_ratio"], abs=0.1)
    assert r1.convex_kwh_per_km == pytest.approx(r2.convex_kwh_per_km, rel=2e-4)
    assert r1.design.scale == pytest.approx(r2.design.scale, rel=2e-2)


# ----------------------------------------------------------------------------------------------------------
# Against the exact model
# ----------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("braking, convex_tol", [("parallel", 0.002), ("serial", 0.03)])
def test_optimum_against_exact_grid_on_a_short_cycle(braking, convex_tol):
    """The exact backward model on a grid over (s, E) is the reference.

    Parallel blending is represented exactly by the convex model (the motors take at most the
    regenerative share): the convex optimum itself is within 0.2 % of the grid's best.  The serial
    rule is not concave in s: the convex optimum is a few tenths of a percent off, the exact polish
    brings it within 0.2 %.
    """
    pr = _problem({"ratio_search": "fixed"}, powertrain={"braking": braking})
    cyc = load_problem_cycle(pr, URBAN).head(600)
    st = cd.settings_from_problem(pr)
    r = cd.solve_co_design(pr, [cyc], st)
    assert r.status == "optimal" and r.exact_final.feasible
    assert abs(r.exact.range_margin_kwh) < 0.01 * r.exact.usable_kwh or r.exact.range_margin_kwh > 0
    g = cd.exact_grid(pr, [cyc], np.arange(0.8, 2.0001, 0.025), np.arange(150.0, 450.1, 10.0), st)
    best = g.best["kwh_per_km"]
    assert 0.9 < g.best["scale"] < 2.0 and 150.0 < g.best["battery_kwh"] < 450.0  # inside the grid
    assert r.exact.kwh_per_km <= best * (1 + convex_tol)
    assert r.kwh_per_km <= best * 1.002
    assert 0.0 < r.model_gap_pct < 3.0  # the relaxation regenerates at least what the rule does


def test_range_no_battery_can_give_is_infeasible_with_the_range_named():
    pr = _problem({"ratio_search": "fixed", "range_km": 3000.0})
    r = cd.solve_co_design(pr, [_hill(v_mps=10.0, grade=0.0, duration_s=120.0)], cd.settings_from_problem(pr))
    assert r.status == "infeasible"
    assert r.binding == "range"
    assert r.design is None and r.kwh_per_km is None
    assert "range" in r.message


def test_pareto_front_is_non_dominated_and_drawn(tmp_path, urban_head):
    pr, cyc = urban_head
    st = cd.settings_from_problem(pr, pareto_points=10, exact_polish=False)
    front = cd.pareto_front(pr, [cyc], st)
    rows = [r for r in front.rows() if r["status"] == "optimal"]
    assert len(rows) == 10
    c = np.array([r["convex_cost_eur"] for r in rows])
    j = np.array([r["convex_kwh_per_km"] for r in rows])
    assert np.all(np.diff(c) <= 1e-6 * c[0]) and np.all(np.diff(j) >= -1e-9)  # cheaper, then less efficient
    assert c[0] > c[-1] * 1.005 and j[-1] > j[0] * 1.005
    runs = front.replay_designs(pr)
    assert len(runs) == 10 and all({"torque_scale", "mass_kg", "gear_ratio"} <= set(p) for _, p in runs)
    out = plot_pareto(front, tmp_path / "pareto.png")
    assert out.exists() and out.stat().st_size > 10000


def test_dual_layout_shares_the_scale_and_passes_the_split():
    pr = _problem({"ratio_search": "fixed", "exact_polish": False}, powertrain={"layout": "dual",
                                                                                 "braking": "dual"})
    cyc = load_problem_cycle(pr, URBAN).head(300)
    st = cd.settings_from_problem(pr)
    r = cd.solve_co_design(pr, [cyc], st)
    assert r.status == "optimal"
    tf, tr = r.solution.torque_nm[1], r.solution.torque_nm[0]
    assert np.any(np.abs(tf) > 1.0) and np.any(np.abs(tr) > 1.0)
    assert r.exact.params["front_torque_scale"] == pytest.approx(r.exact.params["torque_scale"])
    # dual blending with a free front share is what the convex model does: the models agree closely
    assert abs(r.model_gap_pct) < 1.0


def test_optimise_runs_co_design_as_a_study(tmp_path):
    """kind = 'co-design' through optikit optimise: the exact re-evaluation of run_study is the plain
    backward run of the design (its design.toml simulates back to it) and the forward replay agrees."""
    from pathlib import Path

    from optikit.backward.api import simulate
    from optikit.config import load_problem
    from optikit.study import optimise

    root = Path(__file__).resolve().parents[2]
    pr = load_problem(root / "problems" / "co_design.toml")
    cyc = load_problem_cycle(pr).head(300)
    r = optimise(pr, [cyc], results_root=tmp_path, ratio_search="fixed")
    assert r.status == "optimal"
    assert set(r.design) >= {"torque_scale", "gear_ratio", "battery_kwh"}
    assert r.validation["passed"]
    d = load_problem(r.design_file)
    assert simulate(d, cyc).kwh_per_km == pytest.approx(r.objective_kwh_per_km, rel=1e-12)
    assert (Path(r.run_dir) / "operating_points.png").is_file()


# ----------------------------------------------------------------------------------------------------------
# A map-based truck: VECTO's generic E2 (problems/co_design_vecto_e2.toml)
# ----------------------------------------------------------------------------------------------------------

def _e2():
    from pathlib import Path

    from optikit.config import load_problem

    return load_problem(Path(__file__).resolve().parents[2] / "problems" / "co_design_vecto_e2.toml")


@pytest.fixture(scope="module")
def e2_head():
    pr = _e2()
    return pr, load_problem_cycle(pr, "vecto_urban_delivery").head(300)


def test_vecto_program_is_dcp_and_its_fits_follow_the_maps(e2_head):
    from optikit.components import motor_map as mm
    from optikit.studies.co_design_map import MapConvexModel

    pr, cyc = e2_head
    st = cd.settings_from_problem(pr)
    model, _ = cd.build_model(pr, [cyc], st)
    assert isinstance(model, MapConvexModel)
    assert model.build(ex.problem_ratios(pr)) == []
    assert model.problem.is_dcp()
    k, on = model.coef, model._on
    # convex: non-negative curvatures, and the kink at zero torque bends upwards
    assert np.all(k.quadratic_motoring_w_per_nm2 >= 0) and np.all(k.quadratic_generating_w_per_nm2 >= 0)
    assert np.all(k.linear_motoring_w_per_nm[on] + k.linear_generating_w_per_nm[on] >= -1e-9)
    # the group's fitted loss at s = 1 against the motor map itself, at points between the fit's samples
    m, n = pr.vecto.driveline.motor.motor, k.count
    i = np.flatnonzero(on)
    u = np.random.default_rng(3).uniform(0.0, 1.0, (i.size, 40))
    t = k.motor_torque_lo_nm[i, None] + u * (k.motor_torque_hi_nm - k.motor_torque_lo_nm)[i, None]
    tp, tn = np.maximum(t, 0.0), np.maximum(-t, 0.0)
    fit = (k.no_load_w[i, None] + k.linear_motoring_w_per_nm[i, None] * tp + k.linear_generating_w_per_nm[i, None] * tn
           + k.quadratic_motoring_w_per_nm2[i, None] * tp ** 2 + k.quadratic_generating_w_per_nm2[i, None] * tn ** 2)
    exact = n * np.asarray(mm.loss_w(m, t / n, np.broadcast_to(k.omega_rad_s[i, None], t.shape)), dtype=float)
    rel = np.max(np.abs(fit - exact), axis=1) / np.maximum(np.max(np.abs(exact), axis=1), 1.0)
    assert np.max(rel) < 0.03  # the map at a fixed speed is nearly quadratic in the torque
    rep = model.fit_report
    assert rep["motor_worst_error_rel"] < 0.03 and rep["chain_worst_error_rel"] < 0.05
    assert rep["battery_worst_error_rel"] < 0.2


def test_vecto_convex_energy_equals_hand_calculation_on_a_climb():
    """A constant climb (every step traction, one gear): the convex energy at a fixed design is VECTO's road
    load written out here, through the maps' drivetrain and the motor map read by hand; the exact backward
    model at that design is the same hand calculation with no fit."""
    from optikit.components import motor_map as mm, vecto_truck as vt

    pr = _e2()
    st = cd.settings_from_problem(pr, range_km=10.0)
    v, grade = 40.0 / 3.6, 0.03
    t = np.arange(0.0, 301.0)
    hill = Cycle("hill", t, np.full(t.size, v), np.full(t.size, grade))
    model, _ = cd.build_model(pr, [hill], st)
    s, e = 1.1, 300.0
    ratios = ex.problem_ratios(pr)
    assert model.build(ratios, fix=(s, e)) == []
    sol = model.solve()
    assert sol.status == "optimal"
    gear = int(model.steps["gear"][model.active[0]])
    assert np.all(model.steps["gear"][model.active] == gear)
    law = ex.mass_law(pr, st)
    mass = law.mass_kg(s, e)
    truck = pr.vecto
    th = math.atan(grade)
    g = truck.road.gravity_mps2
    force = (truck.rrc * mass * g * math.cos(th) + mass * g * math.sin(th)
             + 0.5 * truck.air_density_kg_m3 * float(vt.drag_area_m2(truck.road, truck.cd_a0_m2, v)) * v * v)
    dl = truck.driveline
    r_w = truck.r_dyn_m
    # the drivetrain backwards, stage by stage: axle gear, gear, motor stage (T_in = T_out / r + T_loss)
    om, tq = v / r_w, force * r_w
    for stage in (dl.axle, dl.gears[gear]):
        tq = tq / stage.ratio + float(np.asarray(mm.lm.interp2(stage.backward, om * stage.ratio, tq / stage.ratio)))
        om = om * stage.ratio
    tq_motors = tq / dl.motor.stage.ratio / dl.motor.stage.efficiency
    w_m = om * dl.motor.stage.ratio
    count = dl.motor.count * s
    p_hand = truck.aux_power_w + count * float(mm.electrical_power_w(dl.motor.motor, tq_motors / count, w_m))
    j_hand = p_hand / (3600.0 * v)
    assert sol.kwh_per_km == pytest.approx(j_hand, rel=2e-3)  # the fits: a line for the drivetrain, a quadratic
    d = ex.make_design(pr, s, e, ratios, st, law)
    ev = ex.exact_evaluate(pr, [hill], d, st)
    assert ev.kwh_per_km == pytest.approx(j_hand, rel=1e-6)


def test_vecto_co_design_on_a_head_against_an_exact_grid_and_simulate(e2_head):
    """The E2 on 300 s of urban delivery: the final design is at least as good as the best point of an exact
    (s, E) grid (0.2 % allowed), the convex optimum's own exact figure within 0.5 %, and the exact
    re-evaluation is the backward model as `simulate` runs it (VECTO's shift rule at the design)."""
    from optikit.backward.api import simulate

    pr, cyc = e2_head
    st = cd.settings_from_problem(pr, range_km=40.0)
    r = cd.solve_co_design(pr, [cyc], st)
    assert r.status == "optimal" and abs(r.duality_gap) < 1e-6
    assert r.exact_final.feasible
    assert len(r.gear_sequence_history) >= 1
    f = r.final
    g = ex.exact_grid(pr, [cyc], np.arange(0.5, 1.5 + 1e-9, 0.02),
                      np.arange(max(st.battery_min_kwh, f.battery_kwh - 20.0), f.battery_kwh + 20.0 + 1e-9, 2.0), st)
    assert g.best is not None
    assert r.kwh_per_km <= g.best["kwh_per_km"] * (1 + 0.002)
    assert r.exact.kwh_per_km <= g.best["kwh_per_km"] * (1 + 0.005)
    law = ex.mass_law(pr, st)
    pr_d = ex.design_problem(pr, f.battery_kwh, law)
    sim = simulate(pr_d, cyc, params=r.exact_final.params)
    assert sim.kwh_per_km == pytest.approx(r.exact_final.model_kwh_per_km, rel=1e-9)
    assert sim.summary["infeasible_steps"] == 0
