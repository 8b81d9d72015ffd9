"""Forward simulator: agreement with the backward model, the thesis's directions, tracking, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from optikit.backward.api import load_problem_cycle, simulate as backward_simulate
from optikit.backward.model import LOSS_PARTS, BackwardModel
from optikit.components import vehicle
from optikit.config import load_problem
from optikit.controllers import MODE_BOTH, MODE_REAR, ShiftMap, SplitMap
from optikit.data.cycle import Cycle
from optikit.errors import ConfigError
from optikit.forward import DriverSettings, ForwardModel, default_shift_map, simulate, validate
from optikit.forward.driver import check_loop_stability, loop_poles

J_PER_KWH = 3.6e6

#: Cycles the 25 t baseline can follow (VECTO ones converted with its envelope).
FOLLOWABLE = ("vecto2015_urban_delivery", "vecto2015_regional_delivery", "vecto_municipal_utility",
              "carculator_truck40t_regional_delivery")


@pytest.fixture(scope="module")
def baseline():
    return load_problem("problems/baseline.toml")


def _variant(problem, **powertrain):
    return problem.replace(powertrain=dataclasses.replace(problem.powertrain, **powertrain))


@pytest.fixture(scope="module")
def cycles(baseline):
    return {name: load_problem_cycle(baseline, name) for name in FOLLOWABLE + ("carculator_truck40t_urban_delivery",)}


def gap_pct(fwd, bwd) -> float:
    return 100.0 * (fwd.summary["kwh_per_km"] / bwd.summary["kwh_per_km"] - 1.0)


# ----------------------------------------------------------------------
# Agreement with the backward model
# ----------------------------------------------------------------------
@pytest.mark.parametrize("name", FOLLOWABLE)
def test_full_cycles_agree_with_backward_within_1pct(baseline, cycles, name):
    cyc = cycles[name]
    fwd = simulate(baseline, cyc)
    bwd = backward_simulate(baseline, cyc)
    assert abs(gap_pct(fwd, bwd)) < 1.0
    # measured: -0.03, -0.05, +0.04, +0.07 %; a tighter bound keeps the margin visible
    assert abs(gap_pct(fwd, bwd)) < 0.2
    s = fwd.summary
    assert fwd.status == "ok"
    assert s["speed_error_max_off_limit_kmh"] < 2.0
    assert s["time_outside_2kmh_s"] == 0.0
    assert s["distance_km"] == pytest.approx(bwd.summary["distance_km"], rel=1e-3)
    assert s["duration_s"] == pytest.approx(cyc.duration_s)


def test_limit_stretches_are_reported_where_the_truck_is_at_its_limits(baseline, cycles):
    cyc = cycles["carculator_truck40t_urban_delivery"]
    bwd = backward_simulate(baseline, cyc)
    fwd = simulate(baseline, cyc)
    st = fwd.summary["limit_stretches"]
    assert bwd.summary["infeasible_steps"] > 0 and st
    ts_b = bwd.timeseries
    for t in ts_b.loc[ts_b["infeasible"], "time_s"]:  # every backward step beyond the envelope is in a stretch
        assert any(a - 1.0 <= t <= b + 1.0 for a, b in st), t
    assert fwd.summary["speed_error_max_off_limit_kmh"] < 2.0
    assert abs(gap_pct(fwd, bwd)) < 1.0
    assert fwd.summary["unmet_wheel_kwh"] > 0.0


@pytest.mark.parametrize("layout,braking", [("single", "parallel"), ("dual", "dual"), ("dual", "parallel")])
def test_other_blending_strategies_agree(baseline, layout, braking):
    pr = _variant(baseline, layout=layout, braking=braking)
    cyc = load_problem_cycle(pr, "vecto2015_urban_delivery").head(1500)
    fwd, bwd = simulate(pr, cyc), backward_simulate(pr, cyc)
    assert abs(gap_pct(fwd, bwd)) < 1.0
    assert fwd.summary["speed_error_max_off_limit_kmh"] < 2.0


def test_two_speed_agrees_when_shifts_take_no_time_and_shift_time_costs_energy(baseline):
    pr = _variant(baseline, layout="two-speed")
    cyc = load_problem_cycle(pr, "vecto_municipal_utility")
    instant = ShiftMap.at_speed_kmh(35.0, shift_time_s=0.0)
    v0 = validate(pr, cyc, shift_map=instant)
    assert v0.passed and abs(v0.energy_gap_pct) < 0.2
    fwd_g = v0.forward.timeseries["gear"].to_numpy()
    bwd_g = v0.backward.timeseries["ctrl_gear"].to_numpy()
    assert np.abs(np.diff(fwd_g)).sum() == np.abs(np.diff(bwd_g)).sum() > 0  # same number of shifts
    # 0.5 s shifts: no traction or regeneration while shifting; the backward model has no shift time
    v5 = validate(pr, cyc, shift_map=default_shift_map(pr))
    ts = v5.forward.timeseries
    shifting = ts["shifting"].to_numpy()
    assert shifting.sum() > 0
    np.testing.assert_allclose(ts.loc[shifting, "traction_wheel_power_w"], 0.0, atol=1e-9)
    np.testing.assert_allclose(ts.loc[shifting, "regen_wheel_power_w"], 0.0, atol=1e-9)
    assert v5.forward.summary["kwh_per_km"] > v0.forward.summary["kwh_per_km"]
    assert v5.forward.status == "ok"  # no gear hunting at 35 km/h


def test_braking_hold_in_the_forward_simulator(baseline):
    """A 35 km/h two-speed rule with a 4 s preview raising its thresholds to 60 km/h downshifts at about 60 km/h
    while the reference brakes at 0.8 m/s² (the interruption forfeits that regeneration); with a braking floor of
    15 km/h no downshift while braking (reference deceleration beyond 0.5 m/s², far more than the road load) is
    above the map's own 35 km/h, downshifts while driving are unchanged, and less energy is used."""
    pr = _variant(baseline, layout="two-speed")
    cyc = load_problem_cycle(pr, "vecto_municipal_utility")
    kw = dict(preview_time_s=(4.0,), preview_speed_mps=(60.0 / 3.6,))
    free = dataclasses.replace(ShiftMap.at_speed_kmh(35.0), **kw)
    held = dataclasses.replace(free, brake_floor_speed_mps=(15.0 / 3.6,))
    out = []
    for m in (free, held):
        res = simulate(pr, cyc, shift_map=m)
        ts = res.timeseries
        k = np.flatnonzero(np.diff(ts["gear"].to_numpy()) < 0) + 1
        v_kmh, a_ref = ts["speed_mps"].to_numpy()[k - 1] * 3.6, ts["accel_ref_mps2"].to_numpy()[k]
        out.append((v_kmh[a_ref < -0.5], v_kmh[a_ref >= 0.0], res.summary["kwh_per_km"]))
    (brk_free, drv_free, e_free), (brk_held, drv_held, e_held) = out
    assert brk_free.size > 0 and np.max(brk_free) > 55.0
    assert brk_held.size > 0 and np.max(brk_held) < 35.5
    np.testing.assert_allclose(np.sort(drv_held), np.sort(drv_free), atol=1e-6)
    assert e_held < e_free


def test_split_map_drives_the_two_motors(baseline):
    pr = _variant(baseline, layout="dual")
    cyc = load_problem_cycle(pr, "vecto2015_urban_delivery").head(600)
    rear_low = SplitMap(force_breakpoints_n=(0.0, 15000.0), speed_breakpoints_mps=(0.0,), front_share=((0.0,), (0.5,)),
                        mode=((MODE_REAR,), (MODE_BOTH,)))
    fwd = simulate(pr, cyc, split_map=rear_low)
    ts = fwd.timeseries
    low = (ts["wheel_force_demand_n"] > 0) & (ts["wheel_force_demand_n"] < 7000)
    assert low.sum() > 50
    np.testing.assert_allclose(ts.loc[low, "front_torque_nm"], 0.0, atol=1e-9)
    high = ts["wheel_force_demand_n"] > 20000
    assert high.sum() > 10
    np.testing.assert_allclose(ts.loc[high, "front_torque_nm"], ts.loc[high, "rear_torque_nm"], rtol=1e-9)
    v = validate(pr, cyc, split_map=rear_low)
    assert abs(v.energy_gap_pct) < 1.0


def test_compiled_loop_equals_casadi_vm(baseline, cycles):
    cyc = cycles["vecto2015_urban_delivery"].head(200)
    a = simulate(baseline, cyc, jit=True)
    b = simulate(baseline, cyc, jit=False)
    assert a.timings["backend"] == "c-loop" and b.timings["backend"] == "casadi-vm"
    np.testing.assert_allclose(a.timeseries.to_numpy(dtype=float), b.timeseries.to_numpy(dtype=float), rtol=1e-9,
                               atol=1e-9)
    assert a.summary["energy_kwh"] == pytest.approx(b.summary["energy_kwh"], rel=1e-12)


def test_summary_only_run_matches_full_run(baseline, cycles):
    cyc = cycles["carculator_truck40t_urban_delivery"]
    a = simulate(baseline, cyc)
    b = simulate(baseline, cyc, timeseries=False)
    assert b.timeseries is None
    for k, v in a.summary.items():
        if isinstance(v, float):
            assert b.summary[k] == pytest.approx(v, rel=1e-12, abs=1e-12), k
    assert b.summary["limit_stretches"] == a.summary["limit_stretches"]


# ----------------------------------------------------------------------
# Energy balance and integration scheme
# ----------------------------------------------------------------------
def test_energy_balance_closes(baseline, cycles):
    cyc = cycles["carculator_truck40t_urban_delivery"]
    r = simulate(baseline, cyc)
    s, ts = r.summary, r.timeseries
    L = s["losses_kwh"]
    # electrical side, exactly as the backward model: terminal energy = wheel energy + losses behind the wheels
    electrical = s["traction_wheel_kwh"] - s["regen_wheel_kwh"] + sum(
        L[k] for k in LOSS_PARTS if k not in ("friction_brakes", "battery"))
    assert s["energy_kwh"] == pytest.approx(electrical, rel=1e-12)
    # mechanical side: what the wheels deliver = kinetic energy change + road-load work
    model = BackwardModel(baseline)
    mass = model.effective_mass_kg(model.parameter_vector())
    k_m = baseline.truck.rotating_mass_factor * mass
    dt = ts["dt_s"].to_numpy()
    d_ke = 0.5 * k_m * (ts["speed_mps"].iloc[-1] ** 2 - cyc.speed_mps[0] ** 2) / J_PER_KWH
    road = float(np.sum(ts["road_load_force_n"] * ts["speed_eval_mps"] * dt)) / J_PER_KWH
    friction = float(np.sum(ts["friction_force_n"] * ts["speed_eval_mps"] * dt)) / J_PER_KWH
    assert friction == pytest.approx(L["friction_brakes"], rel=1e-9)
    wheels = s["traction_wheel_kwh"] - s["regen_wheel_kwh"] - L["friction_brakes"]
    # the predictor-midpoint scheme leaves k M a (a - a_prev) dt²/2 per step: measured 1.7 Wh of 38.7 kWh traction
    assert wheels == pytest.approx(d_ke + road, abs=1e-4 * s["traction_wheel_kwh"])
    # the road load is the component function at the evaluated speed
    f = vehicle.road_load_force_n(baseline.truck, ts["speed_eval_mps"].to_numpy(),
                                  np.interp(ts["time_s"] - 0.05, cyc.time_s, cyc.grade), mass)
    np.testing.assert_allclose(ts["road_load_force_n"], f, rtol=1e-3, atol=50.0)


def test_standstill_and_stopping(baseline):
    t = np.arange(0.0, 61.0)
    v = np.interp(t, [0, 10, 20, 30, 40, 60], [0, 0, 10, 10, 0, 0])
    cyc = Cycle("stop-go", t, v, np.r_[np.zeros(40), np.full(21, -0.04)])  # standing on a downhill at the end
    r = simulate(baseline, cyc)
    ts = r.timeseries
    standing = ts["time_s"] <= 10.0
    np.testing.assert_allclose(ts.loc[standing, "speed_mps"], 0.0, atol=0.0)
    np.testing.assert_allclose(ts.loc[standing, "traction_wheel_power_w"], 0.0, atol=0.0)
    np.testing.assert_allclose(ts.loc[standing, "battery_power_w"], baseline.truck.aux_power_w, rtol=1e-12)
    assert (ts["speed_mps"] >= 0.0).all()  # a braking truck stops, it does not reverse
    end = ts["time_s"] >= 45.0
    assert ts.loc[end, "hold"].all()
    np.testing.assert_allclose(ts.loc[end, "speed_mps"], 0.0, atol=0.0)
    assert r.status == "ok"


def test_fixed_step_covers_the_cycle(baseline, cycles):
    cyc = cycles["vecto2015_urban_delivery"].head(100.05)
    r = simulate(baseline, cyc, dt_s=0.25)
    ts = r.timeseries
    assert r.summary["dt_s"] == pytest.approx(cyc.duration_s / round(cyc.duration_s / 0.25))
    assert ts["time_s"].iloc[-1] == pytest.approx(cyc.time_s[-1])
    ref = np.interp(ts["time_s"], cyc.time_s, cyc.speed_mps)  # the reference is interpolated between samples
    np.testing.assert_allclose(ts["speed_ref_mps"], ref, rtol=1e-12, atol=1e-12)
    for bad in (0.0, -0.1, 2.0):
        with pytest.raises(ConfigError, match="dt_s"):
            simulate(baseline, cyc, dt_s=bad)


def test_result_interface(baseline, cycles):
    r = simulate(baseline, cycles["vecto2015_urban_delivery"].head(300))
    b = backward_simulate(baseline, cycles["vecto2015_urban_delivery"].head(300))
    assert set(b.summary) <= set(r.summary)
    assert set(r.summary["losses_kwh"]) == set(LOSS_PARTS)
    for k in ("speed_error_max_kmh", "speed_error_rms_kmh", "time_outside_2kmh_s", "limit_stretches"):
        assert k in r.summary
    d = r.to_dict()
    assert d["status"] == r.status and d["cycle"] == r.cycle_name
    for col in ("time_s", "speed_ref_mps", "speed_mps", "pedal", "gear", "rear_torque_nm", "rear_speed_rad_s",
                "front_torque_nm", "front_speed_rad_s", *(f"loss_{p}_w" for p in LOSS_PARTS), "battery_power_w",
                "soc", "trace_miss", "at_limit"):
        assert col in r.timeseries.columns, col
    assert r.timeseries["pedal"].between(-1.0, 1.0).all()


# ----------------------------------------------------------------------
# The thesis's directions
# ----------------------------------------------------------------------
def test_parallel_blending_uses_more_energy_than_serial(baseline, cycles):
    """Thesis table 5.8: parallel blending recovers less than serial."""
    cyc = cycles["vecto2015_urban_delivery"]
    serial = simulate(baseline, cyc)
    parallel = simulate(_variant(baseline, braking="parallel"), cyc)
    assert parallel.summary["kwh_per_km"] > serial.summary["kwh_per_km"]
    assert parallel.summary["regen_kwh"] < serial.summary["regen_kwh"]


def test_min_regen_speed_raises_consumption_a_little_monotonically(baseline, cycles):
    """Thesis table 5.7: 0 -> 5 -> 10 -> 15 km/h minimum regeneration speed."""
    cyc = cycles["vecto2015_urban_delivery"]
    model = ForwardModel(baseline)
    inputs = model.prepare(cyc)
    e = [model.run(cyc, params={"v_min_regen_mps": v / 3.6}, inputs=inputs, timeseries=False).summary["kwh_per_km"]
         for v in (0.0, 5.0, 10.0, 15.0)]
    assert all(b > a for a, b in zip(e, e[1:])), e
    assert e[-1] / e[0] - 1.0 < 0.05  # "a little"


# ----------------------------------------------------------------------
# Driver
# ----------------------------------------------------------------------
def test_thesis_pure_pi_follows_the_trace(baseline, cycles):
    cyc = cycles["vecto2015_regional_delivery"]
    r = simulate(baseline, cyc, driver=DriverSettings.thesis())
    b = backward_simulate(baseline, cyc)
    assert r.summary["speed_error_max_off_limit_kmh"] < 2.0
    assert abs(gap_pct(r, b)) < 1.0
    ff = simulate(baseline, cyc)
    assert r.summary["speed_error_rms_kmh"] > 5 * ff.summary["speed_error_rms_kmh"]  # the feed-forward's job


def test_driver_settings_validation():
    for kwargs, field in (({"kp_per_mps": -0.1}, "kp_per_mps"), ({"ki_per_m": float("nan")}, "ki_per_m"),
                          ({"kp_per_mps": 0.0, "ki_per_m": 0.0}, "both 0"), ({"chatter_steps": 1}, "chatter_steps"),
                          ({"feedforward": "yes"}, "feedforward")):
        with pytest.raises(ConfigError, match=field):
            DriverSettings(**kwargs)


def test_loop_stability_check_matches_jury_bound():
    b, dt, ki = 7.848, 0.1, 0.1
    limit = 2.0 / (b * dt) + ki * dt / 2.0
    assert max(abs(loop_poles(0.99 * limit, ki, b, dt))) < 1.0
    assert max(abs(loop_poles(1.01 * limit, ki, b, dt))) > 1.0
    with pytest.raises(ConfigError, match=r"unstable in braking .* allowed: 0.01 < kp_per_mps < 2.5"):
        check_loop_stability(DriverSettings(kp_per_mps=3.0), {"braking": b}, dt)


def test_unstable_gains_are_refused_before_the_run(baseline, cycles):
    with pytest.raises(ConfigError, match="kp_per_mps=5"):
        simulate(baseline, cycles["vecto2015_urban_delivery"].head(50), driver=DriverSettings(kp_per_mps=5.0))


def test_divergence_stops_the_run_with_its_time(baseline, cycles):
    cyc = cycles["vecto2015_urban_delivery"].head(300)
    r = simulate(baseline, cyc, driver=DriverSettings(kp_per_mps=5.0, check_stability=False))
    assert r.status == "diverged"
    t = r.summary["diverged_at_s"]
    assert 0.0 < t < 300.0
    assert r.timeseries["time_s"].iloc[-1] <= t + 1e-9
    assert r.summary["duration_s"] == pytest.approx(t - cyc.time_s[0])
    # a sluggish pure-P driver lets the error run away: also divergence, not a crash
    r2 = simulate(baseline, cyc, driver=DriverSettings(kp_per_mps=0.01, ki_per_m=0.0, feedforward=False,
                                                       check_stability=False))
    assert r2.status == "diverged" and r2.summary["diverged_at_s"] > 0
    # non-finite values: caught at the first step where the bad parameter enters (the truck starts moving)
    r3 = simulate(baseline, cyc, params={"cd_a_m2": float("nan")})
    t_start = cyc.time_s[np.flatnonzero(cyc.speed_mps > 0)[0] - 1]
    assert r3.status == "diverged" and t_start < r3.summary["diverged_at_s"] <= t_start + 0.2 + 1e-9


def test_cycle_the_truck_cannot_follow_is_a_reported_trace_miss(baseline):
    t = np.arange(0.0, 121.0)
    v = np.minimum(t * 2.2, 80 / 3.6)  # 2.2 m/s² up to 80 km/h: beyond 240 kW
    v[100:] = np.maximum(80 / 3.6 - (t[100:] - 100) * 2.0, 0.0)
    r = simulate(baseline, Cycle("sprint", t, v, np.zeros_like(t)))
    assert r.status == "trace-miss"
    st = r.summary["limit_stretches"]
    assert st and st[0][0] == pytest.approx(0.0) and st[0][1] > 20.0
    assert r.summary["speed_error_max_kmh"] > 10.0
    assert r.summary["speed_error_max_off_limit_kmh"] < 2.0
    assert r.summary["time_outside_2kmh_s"] > 10.0
    assert r.summary["unmet_wheel_kwh"] > 0.0
