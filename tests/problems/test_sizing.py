"""Sizing study: the joint optimum against grids over the motor scale, each layout, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from optikit.backward.api import load_problem_cycle
from optikit.config import problem_from_dict
from optikit.errors import ConfigError
from optikit.problems import sizing
from optikit.problems import torque_split as ts
from optikit.problems.common import Requirements, resolve_cycles


def problem(layout="single", study=None, **powertrain):
    pt = {"layout": layout, **powertrain}
    if layout == "dual":
        pt.update(motor="elfa-160", inverter="skim304gd12t4d")
    return problem_from_dict({"problem": {"cycle": "carculator_truck40t_urban_delivery"}, "powertrain": pt,
                              "study": {"kind": "sizing", **(study or {})}}, "<test>")


@pytest.fixture(scope="module")
def head():
    return load_problem_cycle(problem(), "carculator_truck40t_urban_delivery").head(300)


def test_motor_scaling_law():
    m = problem().rear_motor
    s = 1.5
    ms = m.scaled(s)
    assert ms.max_torque_nm == pytest.approx(3800.0 * s)
    assert ms.peak_power_w == pytest.approx(m.peak_power_w * s)
    assert ms.k_c == pytest.approx(m.k_c / s)
    for k in ("k_h", "k_ed", "k_w"):
        assert getattr(ms, k) == pytest.approx(getattr(m, k) * s)
    assert ms.mass_kg == pytest.approx(480.0 * s)


@pytest.mark.parametrize("braking", ["serial", "parallel"])
def test_single_joint_optimum_against_a_dense_grid(head, braking):
    pr = problem("single", {"scale_min": 0.8, "scale_max": 2.0, "scale_grid_points": 7}, braking=braking)
    r = sizing.solve(pr, [head])
    assert r.status == "optimal", r.message
    curve = [c for c in r.extra["tradeoff"] if c["status"] == "optimal"]
    assert len(curve) >= 3
    # never worse than the trade-off curve it started from
    assert r.objective_kwh_per_km <= min(c["kwh_per_km"] for c in curve) + 1e-12
    # a dense exact grid over (s, g): the optimum within 0.1 % of its best
    wcs = resolve_cycles(pr, [head])
    grid = sizing.ExactGrid(pr, wcs, Requirements(), [np.zeros(head.n_steps, int)])
    designs = [(s, g) for s in np.arange(0.8, 2.0001, 0.025) for g in np.arange(2.0, 7.37, 0.05)]
    J, ok = grid(designs)
    assert ok.any()
    assert r.objective_kwh_per_km <= J.min() * (1 + 1e-3)
    # the reported objective is the exact model at the design
    assert r.design["torque_scale"] == pytest.approx(r.extra["params"]["torque_scale"])
    (j_here,), _ = grid([(r.design["torque_scale"], r.design["gear_ratio"])])
    assert j_here == pytest.approx(r.objective_kwh_per_km, rel=1e-12)
    assert all(v >= -1e-6 for v in r.constraint_activity["requirements"].values())
    assert r.extra["problem"].powertrain.torque_scale == pytest.approx(r.design["torque_scale"])


def test_parallel_blending_ipopt_agrees_with_the_compass_search(head):
    pr = problem("single", {"scale_min": 0.8, "scale_max": 2.0, "scale_grid_points": 7}, braking="parallel")
    r = sizing.solve(pr, [head])
    nlp = r.solver_stats["joint"]["nlp"]
    assert nlp["success"]
    assert nlp["x"][0] == pytest.approx(r.design["torque_scale"], abs=0.02)
    assert nlp["x"][1] == pytest.approx(r.design["gear_ratio"], abs=0.05)


def test_dual_optimum_against_the_scale_grid(head):
    pr = problem("dual", {"scale_min": 0.8, "scale_max": 1.8, "scale_grid_points": 6})
    r = sizing.solve(pr, [head])
    assert r.status == "optimal", r.message
    curve = [c for c in r.extra["tradeoff"] if c["status"] == "optimal"]
    assert r.objective_kwh_per_km <= min(c["kwh_per_km"] for c in curve) + 1e-12
    # locally optimal in s on the exact inner problem
    s = r.design["torque_scale"]
    wcs = resolve_cycles(pr, [head])
    for ds in (-0.01, 0.01):
        other = ts.optimise_split(pr, wcs, Requirements(), scale=s + ds, keep_candidates=False)
        if other.status == "optimal":
            assert r.objective_kwh_per_km <= other.kwh_per_km + 1e-6
    assert r.extra["params"]["front_torque_scale"] == pytest.approx(s)
    assert r.design["motor_mass_kg"] == pytest.approx(2 * 350.0 * s)


def test_two_speed_uses_the_two_speed_study(head):
    pytest.importorskip("optikit.problems.two_speed")
    pr = problem("two-speed", {"scale_min": 1.0, "scale_max": 1.5, "scale_grid_points": 2, "coarse_step": 1.0},
                 braking="serial")
    r = sizing.solve(pr, [head.head(200)])
    assert r.status == "optimal", r.message
    curve = [c for c in r.extra["tradeoff"] if c["status"] == "optimal"]
    assert r.objective_kwh_per_km <= min(c["kwh_per_km"] for c in curve) + 1e-12
    assert r.design["gear_ratio"] >= r.design["gear_ratio_2"]
    assert r.extra["shift_map"] is not None


def test_tradeoff_plot(tmp_path, head):
    pr = problem("single", {"scale_min": 0.8, "scale_max": 2.0, "scale_grid_points": 4})
    r = sizing.solve(pr, [head])
    paths = sizing.write_plots(r, tmp_path)
    assert {"tradeoff.png", "operating_points_rear.png"} <= {p.name for p in paths}


# --- bad input -------------------------------------------------------------------------------------

def test_bounds_lower_above_upper(head):
    with pytest.raises(ConfigError, match="scale_min 2 > scale_max 1"):
        sizing.solve(problem("single", {"scale_min": 2.0, "scale_max": 1.0}), [head])
    with pytest.raises(ConfigError, match="ratio_min"):
        sizing.solve(problem("single", {"ratio_min": 9.0, "ratio_max": 3.0}), [head])


def test_unknown_key_and_empty_cycles(head):
    with pytest.raises(ConfigError, match="did you mean"):
        sizing.solve(problem("single", {"scale_mx": 2.0}), [head])
    with pytest.raises(ConfigError, match="empty cycle set"):
        sizing.solve(problem("single"), [])


@pytest.mark.parametrize("layout", ["single", "dual"])
def test_requirement_no_design_can_meet(head, layout):
    r = sizing.solve(problem(layout, {"gradeability_pct": 60.0, "scale_grid_points": 3}), [head])
    assert r.status == "infeasible"
    assert r.binding == "gradeability_force_n"
    assert r.objective_kwh_per_km is None
    assert all(c["status"] == "infeasible" for c in r.extra["tradeoff"])


def test_nan_in_an_evaluation_is_named(monkeypatch, head):
    real = sizing.ExactGrid.__call__

    def with_nan(self, designs):
        J, ok = real(self, designs)
        designs = list(designs)
        hit = [i for i, (s, g) in enumerate(designs) if abs(s - 1.4) < 1e-9]
        if hit:  # a fault in the evaluation of one scale
            self.nan_designs.append(designs[hit[0]])
        return J, ok

    monkeypatch.setattr(sizing.ExactGrid, "__call__", with_nan)
    r = sizing.solve(problem("single", {"scale_min": 0.8, "scale_max": 2.0, "scale_grid_points": 7}), [head])
    assert r.status == "nan" and r.objective_kwh_per_km is None
    assert "NaN" in r.message and r.last_iterate["torque_scale"] == pytest.approx(1.4)
