"""The VECTO E2 truck with three gears (issue 14): the derived gearbox file and its stated loss-map rule, one
step's axle and gearbox losses by hand from the .vtlm files, the G = 3 gear DP on the E2's exact per-step
energies against brute force, and the three-speed gearbox study on a short cycle head against the two-speed
and single-speed designs of the same truck."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from optikit.backward.api import load_problem_cycle, simulate
from optikit.backward.model import BackwardModel
from optikit.components import vecto_truck as vt
from optikit.config import load_problem
from optikit.errors import ConfigError
from optikit.data.vecto import GENERIC_E2_JOB
from optikit.methods.dp import gear_dp_n
from optikit.studies.base import run_study
from optikit.studies.gearbox_common import gearbox_problem
from brute_force import best_gear_sequence  # tests/brute_force.py

ROOT = Path(__file__).resolve().parents[2]
E2 = GENERIC_E2_JOB.parent
AXLE, GEARS = 2.59, (3.86, 2.73, 1.93)  # AMT_3speed_derived.vgbx
MOTOR_STAGE = 2.0                       # BatteryElectricVehicle.vveh "Ratio"
RPM = 2.0 * math.pi / 60.0
FAST = {"validation_cycles": [], "coarse_step": 3.0, "map_ratio_step": 0.0, "joint_rounds": 1,
        "map_max_polls": 60, "map_hysteresis_kmh": [10.0], "compare_vecto": False, "scan_step": 0.5}


def _json(path):
    return json.loads(re.sub(r",(\s*[\]}])", r"\1", path.read_text()))  # the E2 .vgbx has a trailing comma


@pytest.fixture(scope="module")
def problem3():
    return load_problem(ROOT / "problems" / "gearbox_3speed_vecto_e2.toml")


@pytest.fixture(scope="module")
def head(problem3):
    return load_problem_cycle(problem3, "vecto_urban_delivery").head(300)


def _fixed_gear_runs(pr, cyc):
    """The exact backward model in each gear for the whole cycle (the problem's own ratios)."""
    m = BackwardModel(pr)
    n = cyc.steps()["dt_s"].size
    out = []
    for g in range(pr.powertrain.n_gears):
        c = m.default_controls(n)
        c[0] = g
        out.append(m.evaluate(cyc, ctrl=c).timeseries)
    return out


# --- the derived gearbox file: the job's gears unchanged, one gear added -------------------------------

def test_derived_files_add_one_gear_and_change_nothing_else():
    own, der = _json(E2 / "AMT.vgbx"), _json(E2 / "AMT_3speed_derived.vgbx")
    g_own, g_der = own["Body"].pop("Gears"), der["Body"].pop("Gears")
    own["Body"].pop("ModelName"), der["Body"].pop("ModelName")
    assert own == der  # every timer, the inertia, TracInt: VECTO's
    assert g_der[:2] == g_own[:2] and g_der[3] == g_own[2]  # axle, gear 1, gear 2 (as gear 3) unchanged
    assert g_der[2] == {"Ratio": 2.73, "LossMap": "Gear_2.vtlm", "ShiftPolygon": "", "MaxTorque": "",
                        "MaxSpeed": ""}
    # the stated rule: the added gear takes the map of the job's gear nearest in ratio, geometric middle
    assert g_der[2]["Ratio"] == pytest.approx(math.sqrt(3.86 * 1.93), abs=0.005)
    assert abs(2.73 - 1.93) < abs(2.73 - 3.86)
    job_own, job_der = _json(GENERIC_E2_JOB), _json(E2 / "BEV_ENG_3speed_derived.vecto")
    for k in ("GearboxFile", "TCU"):
        assert job_own["Body"].pop(k) == "AMT.vgbx" and job_der["Body"].pop(k) == "AMT_3speed_derived.vgbx"
    assert job_own == job_der


def test_three_gear_e2_loads_with_the_stated_maps(problem3):
    e2 = load_problem(ROOT / "problems" / "vecto_e2_two_speed.toml")
    dl, dl2 = problem3.vecto.driveline, e2.vecto.driveline
    assert problem3.powertrain.n_gears == 3 and dl.n_gears == 3
    assert problem3.powertrain.gear_ratios == pytest.approx(tuple(MOTOR_STAGE * AXLE * g for g in GEARS),
                                                            rel=1e-12)
    assert [Path(g.source).name for g in dl.gears] == ["Gear_1.vtlm", "Gear_2.vtlm", "Gear_2.vtlm"]
    # gear 1 and gear 3 are the E2's gear 1 and gear 2; the middle gear has gear 2's table (its own ratio)
    for a, b in ((dl.gears[0], dl2.gears[0]), (dl.gears[2], dl2.gears[1]), (dl.gears[1], dl2.gears[1])):
        np.testing.assert_array_equal(a.backward.z, b.backward.z)
        np.testing.assert_array_equal(a.forward.z, b.forward.z)
    assert dl.gears[1].ratio == pytest.approx(2.73, rel=1e-12)
    # the vehicle, the motors, the axle and the battery are the E2's
    assert problem3.truck.mass_kg == pytest.approx(e2.truck.mass_kg, rel=1e-12)
    assert dl.axle.ratio == pytest.approx(AXLE, rel=1e-12)


# --- one step's losses by hand from the .vtlm files ------------------------------------------------

def _loss_by_hand(vtlm: Path, n_in_rpm: float, t_key_nm: float) -> float:
    """VECTO's backward lookup (Transmission_Losses.md): the loss at input speed n and ``T_in - T_loss =
    t_key``: along each speed row of the file the loss is piecewise linear in ``T_in - T_loss``; between
    the two rows around ``n`` linear in speed (clamped outside the map). [N·m]"""
    a = np.loadtxt(vtlm, delimiter=",", skiprows=1)
    speeds = np.unique(a[:, 0])
    n = min(max(n_in_rpm, speeds[0]), speeds[-1])
    i = min(int(np.searchsorted(speeds, n, side="right")) - 1, speeds.size - 2)

    def row(s):
        r = a[a[:, 0] == s]
        r = r[np.argsort(r[:, 1])]
        return float(np.interp(t_key_nm, r[:, 1] - r[:, 2], r[:, 2]))

    w = (n - speeds[i]) / (speeds[i + 1] - speeds[i])
    return (1.0 - w) * row(speeds[i]) + w * row(speeds[i + 1])


def test_one_step_axle_and_gearbox_losses_by_hand(problem3, head):
    runs = _fixed_gear_runs(problem3, head.head(60))
    r_w = problem3.truck.wheel_radius_m
    maps = ("Gear_1.vtlm", "Gear_2.vtlm", "Gear_2.vtlm")
    for g, ts in enumerate(runs):
        ok = (ts["wheel_force_delivered_n"] > 2000.0) & (ts["speed_mps"] > 3.0) & ~ts["infeasible"].astype(bool)
        k = int(np.flatnonzero(ok.to_numpy())[5])
        step = ts.iloc[k]
        assert step["gear_ratio_used"] == pytest.approx(MOTOR_STAGE * AXLE * GEARS[g], rel=1e-12)
        t_w = step["wheel_force_delivered_n"] * r_w                      # wheel torque [N·m]
        om_ax = step["speed_mps"] / r_w * AXLE                            # axle input speed [rad/s]
        loss_ax = _loss_by_hand(E2 / "Axle_4x2_Tractor.vtlm", om_ax / RPM, t_w / AXLE)
        assert step["loss_axle_w"] == pytest.approx(loss_ax * om_ax, rel=1e-6)
        t_gb_out = t_w / AXLE + loss_ax                                   # gearbox output torque [N·m]
        om_in = om_ax * GEARS[g]
        loss_gb = _loss_by_hand(E2 / maps[g], om_in / RPM, t_gb_out / GEARS[g])
        assert step["loss_gearbox_w"] == pytest.approx(loss_gb * om_in, rel=1e-6)
        if g == 1:  # the check tells the maps apart: gear 1's map at the same point is 1000x the tolerance off
            other = _loss_by_hand(E2 / "Gear_1.vtlm", om_in / RPM, t_gb_out / GEARS[g])
            assert abs(other * om_in - step["loss_gearbox_w"]) > 1e-3 * step["loss_gearbox_w"]


# --- the G = 3 DP on the E2's exact per-step energies against brute force ---------------------------



def test_three_gear_dp_equals_brute_force_on_e2_costs(problem3, head):
    runs = _fixed_gear_runs(problem3, head.head(120))
    e = [np.where(ts["infeasible"].to_numpy(bool), np.inf, (ts["battery_power_w"] * ts["dt_s"]).to_numpy())
         for ts in runs]
    dt = runs[0]["dt_s"].to_numpy()
    # a window of 8 moving steps where the cheapest gear changes (a shift can pay)
    cheapest = np.argmin(np.vstack(e), axis=0)
    moving = runs[0]["speed_mps"].to_numpy() > 1.0
    starts = [i for i in range(dt.size - 8) if moving[i:i + 8].all() and len(set(cheapest[i:i + 8])) > 1]
    assert starts
    sl = slice(starts[0], starts[0] + 8)
    c = [x[sl] for x in e]
    for e_s, t_min in ((5000.0, 2.0), (0.0, 0.0), (2000.0, 3.0)):
        ref = best_gear_sequence(c, np.zeros_like(c), dt[sl], e_s, t_min)
        r = gear_dp_n(c, dt[sl], shift_energy_j=e_s, min_time_in_gear_s=t_min)
        assert np.isfinite(ref[0])
        assert r.cost_j == pytest.approx(ref[0], rel=1e-12)
        by_hand = sum(c[g][k] for k, g in enumerate(r.gears)) + e_s * r.n_shifts
        assert by_hand == pytest.approx(ref[0], rel=1e-12)


def test_more_gears_than_the_gearbox_file_is_an_input_error():
    """The two-gear E2 asked for three gears raised nothing before and gave gear 3 no loss map (NaN)."""
    e2 = load_problem(ROOT / "problems" / "vecto_e2_two_speed.toml")
    with pytest.raises(ConfigError, match="study.n_gears.*3 gears on a VECTO truck whose gearbox file has 2"):
        gearbox_problem(e2, n_gears=3)
    with pytest.raises(ConfigError, match="3 gear ratios for a VECTO gearbox of 2 gears"):
        vt.driveline_with_ratios(e2.vecto.driveline, [20.0, 14.0, 10.0])
    one = vt.driveline_with_ratios(e2.vecto.driveline, [8.54])  # the single-speed reference: gear 1's map
    assert one.n_gears == 1 and Path(one.gears[0].source).name == "Gear_1.vtlm"
    assert one.total_ratios[0] == pytest.approx(8.54, rel=1e-12)


# --- the three-speed study on a short head, against the two-speed and single-speed E2 designs -------

def test_three_speed_e2_study_on_a_head(problem3, head):
    three = run_study(problem3.replace(study={**problem3.study, **FAST}), [head])
    assert three.status == "optimal"
    d = three.details
    r = [three.design[k] for k in ("gear_ratio", "gear_ratio_2", "gear_ratio_3")]
    assert r[0] >= r[1] >= r[2] and all(5.0 - 1e-9 <= x <= 25.0 + 1e-9 for x in r)
    assert d["dp_bound"]["kwh_per_km"] <= d["single_speed"]["kwh_per_km"] + 1e-12
    e2 = load_problem(ROOT / "problems" / "vecto_e2_two_speed.toml")
    two = run_study(e2.replace(study={**e2.study, **FAST}), [load_problem_cycle(e2, "vecto_urban_delivery").head(300)])
    assert two.status == "optimal"
    # the same single-speed problem (the first gear's map): the same single-speed optimum
    assert d["single_speed"]["kwh_per_km"] == pytest.approx(two.details["single_speed"]["kwh_per_km"], rel=1e-9)
    # the study's DP costs every gear through the first gear's map: two of three gears on a grid that holds
    # the two-speed optimum's neighbourhood can do no worse than the two-speed DP bound
    assert d["dp_bound"]["kwh_per_km"] <= two.details["dp_bound"]["kwh_per_km"] * (1 + 1e-3)
    # the map's per-cycle figure by hand: the backward model driven by the map on the 3-gear E2, plus 5 kJ a shift
    keys = ("gear_ratio", "gear_ratio_2", "gear_ratio_3")
    b = simulate(gearbox_problem(problem3, r), head, params=dict(zip(keys, r)), shift_map=three.shift_map)
    g = b.timeseries["ctrl_gear"].to_numpy()
    shifts = int(np.count_nonzero(g != np.concatenate([[0.0], g[:-1]])))
    assert set(np.unique(g)) <= {0.0, 1.0, 2.0}
    j = (b.summary["energy_kwh"] + 5000.0 * shifts / 3.6e6) / b.summary["distance_km"]
    assert three.per_cycle[0]["kwh_per_km"] == pytest.approx(j, rel=1e-9)
    assert three.per_cycle[0]["shifts"] == shifts
