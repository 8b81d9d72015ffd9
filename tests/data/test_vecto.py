"""Tests of optikit.data.vecto: reader checks, driver rule against hand calculations,
the shipped profiles against PROVENANCE.md, properties, and the compiled loop against the Python one."""

from __future__ import annotations

import math
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from optikit import nonsmooth
from optikit.data.vecto import (
    STALL_SPEED_MPS,
    driver_accel_limit_mps2,
    profile_to_cycle,
    read_vecto_csv,
    read_vecto_profile,
)
from optikit.data.vecto import profile as profile_mod
from optikit.errors import CycleError

CYCLES = Path(__file__).resolve().parents[2] / "optikit" / "data" / "cycles"
G = 9.81
HEADER = "distance_m,target_speed_kmh,grade_pct,stop_s"


def write(tmp_path: Path, rows: list[str], header: str = HEADER, name: str = "p.csv") -> Path:
    p = tmp_path / name
    p.write_text(header + "\n" + "\n".join(rows) + "\n", encoding="utf-8")
    return p


# Hand calculation of the default a_max(v) law: a = 1.0 up to v1 = 20 km/h, then
# a(v) = alpha - beta*v down to 0.3 at v2 = 85 km/h.
V1 = 20 / 3.6
V2 = 85 / 3.6
BETA = 0.7 / (V2 - V1)
ALPHA = 1.0 + BETA * V1


def hand_accel_time_distance(v_end: float) -> tuple[float, float]:
    """Time and distance from rest to v_end (v1 < v_end < v2) under the default law."""
    t_a, s_a = V1 / 1.0, V1**2 / 2.0
    a = lambda v: ALPHA - BETA * v  # noqa: E731
    ratio = a(V1) / a(v_end)
    t_b = math.log(ratio) / BETA  # dv/dt = alpha - beta v
    s_b = ALPHA / BETA**2 * math.log(ratio) - (v_end - V1) / BETA  # ds = v dv / a(v)
    return t_a + t_b, s_a + s_b


# --------------------------------------------------------------------------- a_max
def test_driver_accel_limit_values():
    v_kmh = np.array([0.0, 10.0, 20.0, 52.5, 85.0, 120.0])
    expected = np.array([1.0, 1.0, 1.0, 0.65, 0.3, 0.3])  # 52.5 km/h is half-way: (1.0+0.3)/2
    np.testing.assert_allclose(driver_accel_limit_mps2(v_kmh / 3.6), expected, rtol=0, atol=1e-12)
    for v, a in zip(v_kmh, expected):
        assert driver_accel_limit_mps2(float(v / 3.6)) == pytest.approx(a, abs=1e-12)


# --------------------------------------------------------------------------- hand calcs
def test_flat_accelerate_cruise_brake_stop_matches_hand_calculation(tmp_path):
    # 0 -> 36 km/h on a flat 1 km stretch, stop of 10 s at its end.
    p = write(tmp_path, ["0,36,0,0", "1000,0,0,10"])
    c = read_vecto_csv(p, dt_s=0.5)
    t_acc, s_acc = hand_accel_time_distance(10.0)
    s_brake, t_brake = 10.0**2 / (2 * 0.8), 10.0 / 0.8  # 62.5 m, 12.5 s
    t_cruise = (1000.0 - s_acc - s_brake) / 10.0
    t_total = t_acc + t_cruise + t_brake + 10.0
    assert t_acc == pytest.approx(10.4335, abs=1e-3)  # 5.556 s at 1.0 m/s² + 4.878 s on the slope
    assert c.meta["duration_exact_s"] == pytest.approx(t_total, abs=0.01)
    assert t_total <= c.duration_s < t_total + 0.5
    # constant 1.0 m/s² phase: v(3 s) = 3 m/s, s(3 s) = 4.5 m
    i3 = int(np.argmin(np.abs(c.time_s - 3.0)))
    assert c.speed_mps[i3] == pytest.approx(3.0, abs=1e-9)
    assert c.meta["distance_at_sample_m"][i3] == pytest.approx(4.5, abs=1e-9)
    # cruising at 10 m/s between the end of acceleration and the braking point
    s = c.meta["distance_at_sample_m"]
    cruise = (s > s_acc + 1.0) & (s < 1000.0 - s_brake - 1.0)
    np.testing.assert_allclose(c.speed_mps[cruise], 10.0, rtol=0, atol=1e-9)
    # braking curve v² = 2·0.8·(1000 - s), i.e. exactly -0.8 m/s² while braking
    braking = s > 1000.0 - s_brake + 0.5
    np.testing.assert_allclose(c.speed_mps[braking] ** 2, 1.6 * (1000.0 - s[braking]), rtol=0, atol=1e-6)
    # standing 10 s at the end, at 1000 m
    assert c.speed_mps[-1] == 0.0
    assert np.count_nonzero((c.speed_mps == 0) & (s == 1000.0)) >= 20  # 10 s at 0.5 s steps
    assert c.distance_m == pytest.approx(1000.0, rel=5e-3)


def test_brakes_to_lower_target_exactly_at_its_distance(tmp_path):
    # 72 km/h for 2 km, then 36 km/h for 1 km.
    p = write(tmp_path, ["0,72,0,0", "2000,36,0,0", "3000,0,0,0"])
    c = read_vecto_csv(p, dt_s=0.2)
    s = c.meta["distance_at_sample_m"]
    s_start_brake = 2000.0 - (20.0**2 - 10.0**2) / (2 * 0.8)  # 1812.5 m
    _, s_acc = hand_accel_time_distance(20.0)
    before = (s > s_acc + 1.0) & (s < s_start_brake - 0.5)
    np.testing.assert_allclose(c.speed_mps[before], 20.0, atol=1e-9)
    on_curve = (s > s_start_brake + 0.5) & (s < 2000.0)
    np.testing.assert_allclose(c.speed_mps[on_curve] ** 2, 10.0**2 + 1.6 * (2000.0 - s[on_curve]), atol=1e-6)
    after = (s >= 2000.0) & (s < 3000.0 - 62.5 - 0.5)
    np.testing.assert_allclose(c.speed_mps[after], 10.0, atol=1e-9)


def test_stop_marker_row_is_driven_at_next_target(tmp_path):
    # VECTO 2015 style: the stop row's stretch (0 km/h) is 500 m long.
    p = write(tmp_path, ["0,0,0,5", "500,36,0,0", "1000,0,0,0"])
    c = read_vecto_csv(p)
    np.testing.assert_allclose(c.meta["effective_target_speed_mps"][:2], [10.0, 10.0])
    assert c.speed_mps.max() == pytest.approx(10.0, abs=1e-9)
    assert np.all(c.speed_mps[: 5] == 0.0)  # stands 5 s at the start
    assert c.distance_m == pytest.approx(1000.0, rel=5e-3)


def test_grade_is_looked_up_by_distance(tmp_path):
    p = write(tmp_path, ["0,50,1.5,0", "300,50,-2,0", "700,50,3,0", "1200,0,0,0"])
    c = read_vecto_csv(p)
    s = c.meta["distance_at_sample_m"]
    expected = np.select([s < 300, s < 700, s < 1200], [0.015, -0.02, 0.03], default=0.0)
    np.testing.assert_allclose(c.grade, expected, atol=1e-12)


def test_traction_limited_constant_acceleration(tmp_path):
    # a_traction = 0.5 - g·grade: 0.2057 m/s² on 3 %, below a_max(v) everywhere up to 10 m/s.
    p = write(tmp_path, ["0,36,3,0", "2000,0,3,0"])
    c = read_vecto_csv(p, traction_accel_mps2=lambda v, g: 0.5 - G * g + 0 * np.asarray(v))
    a = 0.5 - G * 0.03
    t_acc, s_acc = 10.0 / a, 10.0**2 / (2 * a)  # 48.6 s, 243.0 m
    t_total = t_acc + (2000.0 - s_acc - 62.5) / 10.0 + 12.5
    assert c.meta["duration_exact_s"] == pytest.approx(t_total, abs=0.01)
    assert c.meta["traction_limited"] is True
    i = int(np.argmin(np.abs(c.time_s - 20.0)))
    assert c.speed_mps[i] == pytest.approx(a * 20.0, abs=1e-6)


def power_limited(p_per_m_w_kg: float):
    """a = min(1.5, P/(m v)) - g·grade: a truck with a power limit, no resistances."""

    def f(v, g):
        v = np.maximum(np.asarray(v, dtype=float), 1e-3)
        return np.minimum(1.5, p_per_m_w_kg / v) - G * np.asarray(g)

    return f


def test_traction_limited_climb_settles_on_sustainable_speed(tmp_path):
    # 5 W/kg on a 5 % climb sustains v* = 5 / (9.81·0.05) = 10.19 m/s (36.7 km/h) < 80 km/h.
    p = write(tmp_path, ["0,80,0,0", "1000,80,5,0", "6000,80,0,0", "9000,0,0,0"])
    c = read_vecto_csv(p, traction_accel_mps2=power_limited(5.0))
    free = read_vecto_csv(p)
    s = c.meta["distance_at_sample_m"]
    v_star = 5.0 / (G * 0.05)
    late_climb = (s > 4000) & (s < 6000)
    np.testing.assert_allclose(c.speed_mps[late_climb], v_star, rtol=0.01)
    climb = (s > 1000) & (s < 6000)
    assert c.speed_mps[climb].min() >= 0.99 * v_star  # slows down, never stuck
    assert c.speed_mps[s > 6000].max() > 60 / 3.6  # speeds up again after the climb
    assert c.duration_s > free.duration_s + 100
    assert c.distance_m == pytest.approx(9000.0, rel=5e-3)


def test_cannot_start_on_steep_climb_names_distance_and_grade(tmp_path):
    p = write(tmp_path, ["0,50,0,0", "500,0,8,20", "900,50,8,0", "1500,0,0,0"])
    with pytest.raises(CycleError, match=r"cannot start at 500 m \(row 3\) on grade 8 %"):
        read_vecto_csv(p, traction_accel_mps2=lambda v, g: 0.5 - G * np.asarray(g) + 0 * np.asarray(v))


def test_stalls_on_climb_it_cannot_hold_names_distance_and_grade(tmp_path):
    # 0.3 - g·0.06 < 0 at every speed: the truck rolls to a stall on the 6 % climb.
    p = write(tmp_path, ["0,60,0,0", "1000,60,6,0", "5000,0,0,0"])
    with pytest.raises(CycleError, match=r"stalls at \d+ m on grade 6 %") as exc:
        read_vecto_csv(p, traction_accel_mps2=lambda v, g: 0.3 - G * np.asarray(g) + 0 * np.asarray(v))
    s_stall = float(str(exc.value).split("stalls at ")[1].split(" m")[0])
    # At 0.3 m/s² it reaches 60 km/h after 463 m on the flat; on the climb it decelerates at
    # 0.3 - 9.81·0.06 = -0.2886 m/s² until the stall speed of 1 km/h:
    a = 0.3 - G * 0.06
    s_hand = 1000.0 + ((60 / 3.6) ** 2 - (1 / 3.6) ** 2) / (2 * -a)  # 1481.1 m
    assert s_stall == pytest.approx(s_hand, abs=3.0)


def test_custom_a_max_and_brake(tmp_path):
    p = write(tmp_path, ["0,36,0,0", "1000,0,0,0"])
    c = read_vecto_csv(p, a_max_fn=lambda v: 0.5 + 0 * np.asarray(v), a_brake_mps2=-0.5)
    t_total = 10 / 0.5 + (1000 - 100 - 100) / 10 + 10 / 0.5  # 100 m up, 100 m down
    assert c.meta["duration_exact_s"] == pytest.approx(t_total, abs=0.01)


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "rows, header, match",
    [
        (["0,50,0,0", "100,50,0,0", "100,0,0,0"], HEADER, r"row 4, column 'distance_m': 100 m does not increase"),
        (["0,50,0,0", "100,-5,0,0", "200,0,0,0"], HEADER, r"row 3, column 'target_speed_kmh': -5 is negative"),
        (["0,50,0,0", "100,50,0,-1", "200,0,0,0"], HEADER, r"row 3, column 'stop_s': -1 is negative"),
        (["0,50,0,0", "100,250,0,0", "200,0,0,0"], HEADER, r"row 3, column 'target_speed_kmh': 250 exceeds"),
        (["0,50,0,0", "100,50,45,0", "200,0,0,0"], HEADER, r"row 3, column 'grade_pct': 45 is outside the allowed ±40 %"),
        (["0,50,0,0", "100,nan,0,0", "200,0,0,0"], HEADER, r"row 3, column 'target_speed_kmh': nan is not a finite number"),
        (["0,50,0,0", "100,fast,0,0", "200,0,0,0"], HEADER, r"row 3, column 'target_speed_kmh': 'fast' is not a number"),
        (["0,50,0", "200,0,0"], "distance_m,target_speed_kmh,grade_pct", r"missing column 'stop_s'"),
        (["0,50,0,0", "200,0,0,0"], "distance_m,target_speed_kmh,grade_pc,stop_s", r"unknown column 'grade_pc' \(did you mean 'grade_pct'\?\)"),
        (["0,50,0,0,0", "100,50,0,0,2", "200,0,0,0,0"], HEADER + ",pto_cycle_flag", r"row 3, column 'pto_cycle_flag': 2 is not 0 or 1"),
        (["0,50,0,0"], HEADER, r"at least 2 data rows"),
        (["0,0,0,5", "200,0,0,0"], HEADER, r"every target_speed_kmh is 0"),
    ],
)
def test_bad_input_raises_cycle_error_naming_row(tmp_path, rows, header, match):
    p = write(tmp_path, rows, header=header)
    with pytest.raises(CycleError, match=match) as exc:
        read_vecto_csv(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize(
    "kwargs, match",
    [({"dt_s": 0.0}, "dt_s must be"), ({"dt_s": float("nan")}, "dt_s must be"), ({"a_brake_mps2": 0.8}, "a_brake_mps2 must be")],
)
def test_bad_parameters(tmp_path, kwargs, match):
    p = write(tmp_path, ["0,50,0,0", "200,0,0,0"])
    with pytest.raises(CycleError, match=match):
        read_vecto_csv(p, **kwargs)


def test_traction_returning_nan_is_an_error(tmp_path):
    p = write(tmp_path, ["0,50,0,0", "200,0,0,0"])
    with pytest.raises(CycleError, match="traction_accel_mps2 returned nan"):
        read_vecto_csv(p, traction_accel_mps2=lambda v, g: np.full(np.shape(v), np.nan))


def test_missing_file():
    with pytest.raises(CycleError, match="file does not exist"):
        read_vecto_csv("/nonexistent/profile.csv")


def test_pto_flag_kept_in_meta():
    c = read_vecto_csv(CYCLES / "vecto_municipal_utility.csv")
    flags = c.meta["profile_pto_cycle_flag"]
    assert flags.size == c.meta["profile_distance_m"].size and set(np.unique(flags)) <= {0.0, 1.0}
    assert flags.sum() > 0


# --------------------------------------------------------------------------- shipped profiles
# From optikit/data/PROVENANCE.md, tables §1 and §1b: distance km, '≈time at
# target+stops s' (a lower bound of the cycle time).
PROVENANCE_VECTO = {
    "vecto_long_haul": (100.185, 4409),
    "vecto_regional_delivery": (100.0, 5659),
    "vecto_urban_delivery": (99.999, 11595),
    "vecto_municipal_utility": (11.24, 1668),
    "vecto_construction": (99.889, 7188),
    "vecto_bus_heavy_urban": (30.483, 7425),
    "vecto_bus_urban": (39.551, 6836),
    "vecto_bus_suburban": (23.503, 2550),
    "vecto_bus_interurban": (123.59, 10949),
    "vecto_coach": (275.176, 14749),
    "vecto2015_long_haul": (108.191, 5052),
    "vecto2015_regional_delivery": (25.836, 1463),
    "vecto2015_urban_delivery": (27.816, 2858),
    "vecto2015_municipal_utility": (9.962, 3902),
    "vecto2015_construction": (21.219, 1867),
}


def check_trace(c, a_brake=-0.8, a_max=driver_accel_limit_mps2, tol=1e-9, tol_accel=1e-3):
    """Speed never above the (effective) target at the truck's position; accelerations within limits.

    ``tol_accel``: a sample interval can start inside an integration sub-step that
    began at a lower speed (higher a_max); with 1 m sub-steps the excess is < 3e-4 m/s².
    """
    s = c.meta["distance_at_sample_m"]
    rows = np.clip(np.searchsorted(c.meta["profile_distance_m"], s, side="right") - 1, 0, None)
    cap = c.meta["effective_target_speed_mps"][rows]
    assert np.all(c.speed_mps <= cap + tol)
    dv = np.diff(c.speed_mps) / np.diff(c.time_s)
    v_low = np.minimum(c.speed_mps[1:], c.speed_mps[:-1])
    assert np.all(dv <= a_max(v_low) + tol_accel)
    assert np.all(dv >= a_brake - tol_accel)
    np.testing.assert_allclose(c.grade, c.meta["profile_grade"][rows], atol=0)


@pytest.mark.parametrize("name", sorted(PROVENANCE_VECTO))
def test_shipped_profile_conversion(name):
    dist_km, t_lower_s = PROVENANCE_VECTO[name]
    c = read_vecto_csv(CYCLES / f"{name}.csv")
    assert c.distance_m / 1000 == pytest.approx(dist_km, rel=5e-3)
    assert c.meta["length_m"] / 1000 == pytest.approx(dist_km, abs=6e-4)
    assert c.duration_s >= t_lower_s
    assert c.meta["time_at_target_s"] == pytest.approx(t_lower_s, abs=0.5)
    np.testing.assert_allclose(np.diff(c.time_s), 1.0, atol=1e-9)
    assert c.speed_mps[0] == 0.0 and c.speed_mps[-1] == 0.0
    check_trace(c)


@pytest.mark.parametrize("name", ["vecto_long_haul", "vecto_coach"])
def test_conversion_is_fast(name):
    t0 = time.perf_counter()
    read_vecto_csv(CYCLES / f"{name}.csv")
    assert time.perf_counter() - t0 < 3.0


def test_traction_limited_shipped_profile_is_slower_and_within_limits():
    f = power_limited(8.0)
    c = read_vecto_csv(CYCLES / "vecto_long_haul.csv", traction_accel_mps2=f)
    free = read_vecto_csv(CYCLES / "vecto_long_haul.csv")
    assert c.duration_s > free.duration_s
    assert c.distance_m == pytest.approx(100185.0, rel=5e-3)
    check_trace(c, a_brake=-np.inf)  # on climbs the truck may slow faster than it brakes


# --------------------------------------------------------------------------- properties
segment = st.tuples(
    st.integers(min_value=20, max_value=1500),  # length m
    st.sampled_from([0.0, 0.0, 15.0, 30.0, 50.0, 63.5, 85.0, 100.0]),  # target km/h (0 = stop)
    st.floats(min_value=-8.0, max_value=8.0, allow_nan=False),  # grade %
    st.sampled_from([0.0, 0.0, 3.0, 20.0]),  # stop s
)


def segment_rows(segs) -> list[str]:
    """Profile rows of drawn segments (a first segment at 40 km/h when every target is a stop), ending at rest."""
    if all(v == 0.0 for _, v, _, _ in segs):
        segs = [(segs[0][0], 40.0, segs[0][2], segs[0][3])] + segs[1:]
    rows, s = [], 0
    for length, v, g, stop in segs:
        rows.append(f"{s},{v},{g},{stop}")
        s += length
    rows.append(f"{s},0,0,0")
    return rows


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(segs=st.lists(segment, min_size=1, max_size=8), dt=st.sampled_from([1.0, 0.5, 2.0]))
def test_property_never_above_target_distance_preserved(tmp_path, segs, dt):
    p = write(tmp_path, segment_rows(segs), name="h.csv")
    prof = read_vecto_profile(p)
    c = profile_to_cycle(prof, dt_s=dt)
    check_trace(c)
    assert c.distance_m == pytest.approx(prof.length_m, rel=5e-3, abs=1.0)
    assert c.meta["distance_at_sample_m"][-1] == pytest.approx(prof.length_m, abs=1e-6)
    assert c.meta["duration_exact_s"] >= prof.time_at_target_s() - 1e-9


# --------------------------------------------------------------------------- compiled loop
# The simple rule's loop runs in C when the traction callback has a CasADi form (casadi_form(), as
# optikit.backward.api.traction_accel_limit_fn gives); use_python=True runs the Python loop.  The two
# must give the same trace to 1e-12 (they differ by rounding only: CasADi writes x*(1/y) as x/y).
TRACE_RTOL = 1e-12


def with_casadi_form(accel, p):
    """A traction callback ``accel(v, grade, p)`` (written once for floats, arrays and CasADi symbols) with
    its CasADi form; counts its Python calls in ``.calls``."""
    v, g, ps = ca.SX.sym("v"), ca.SX.sym("g"), ca.SX.sym("p", len(p))
    fn = ca.Function("test_traction", [v, g, ps], [accel(v, g, ps)])
    p = np.asarray(p, dtype=float)

    def f(speed, grade):
        f.calls += 1
        vv, gg = np.asarray(speed, dtype=float), np.asarray(grade, dtype=float)
        return np.asarray(accel(vv, gg, p), dtype=float) * np.ones(np.broadcast(vv, gg).shape)

    f.calls = 0
    f.casadi_form = lambda: (fn, p)
    return f


def truck_accel(v, g, p):
    """A truck with a force and a power limit, rolling, air and grade resistance:
    a = (min(F, P / max(v, 0.1)) - m g (c_r + grade) - c v |v|) / (1.05 m). [m/s²]"""
    f = nonsmooth.fmin(p[0], p[1] / nonsmooth.fmax(v, 0.1))
    return (f - p[2] * G * (p[3] + g) - p[4] * v * nonsmooth.fabs(v)) / (1.05 * p[2])


#: 70 kN, 250 kW, 20 t, c_r 0.006, ½ρC_dA 3.6 kg/m: traction-limited on the climbs of every shipped profile.
TRUCK_P = (70e3, 250e3, 20e3, 0.006, 3.6)


def assert_same_trace(c, ref, rtol=TRACE_RTOL):
    assert c.time_s.size == ref.time_s.size
    np.testing.assert_allclose(c.time_s, ref.time_s, rtol=rtol, atol=0)
    np.testing.assert_allclose(c.speed_mps, ref.speed_mps, rtol=rtol, atol=rtol * 1e-3)
    np.testing.assert_allclose(c.grade, ref.grade, rtol=0, atol=0)  # same rows: the same grades
    np.testing.assert_allclose(c.meta["distance_at_sample_m"], ref.meta["distance_at_sample_m"], rtol=rtol, atol=0)
    assert c.meta["duration_exact_s"] == pytest.approx(ref.meta["duration_exact_s"], rel=rtol)


def test_compiled_loop_is_available():
    # the compiler of optikit._codegen is there in the test environment: the C path is what is tested below
    assert profile_mod._load(None) is not None


@pytest.mark.parametrize("name", sorted(PROVENANCE_VECTO))
def test_compiled_loop_equals_python_loop_on_every_shipped_profile(name):
    prof = read_vecto_profile(CYCLES / f"{name}.csv")
    tr = with_casadi_form(truck_accel, TRUCK_P)
    c = profile_to_cycle(prof, traction_accel_mps2=tr)
    assert tr.calls == 1  # the form check only: every other evaluation is the compiled Function's
    ref = profile_to_cycle(prof, traction_accel_mps2=tr, use_python=True)
    assert tr.calls > 1000  # the Python loop calls it per sub-step
    assert_same_trace(c, ref)
    free = profile_to_cycle(prof)
    assert c.meta["duration_exact_s"] > free.meta["duration_exact_s"]  # the limit binds somewhere
    assert_same_trace(free, profile_to_cycle(prof, use_python=True))  # no traction limit: C and Python too
    check_trace(c, a_brake=-np.inf)


def test_compiled_loop_equals_python_loop_on_the_baseline_problem():
    # the thesis truck's own traction limit (the backward model's envelope and road load) on the baseline's cycle
    from optikit.backward.api import load_problem_cycle, traction_accel_limit_fn
    from optikit.config import load_problem

    problem = load_problem(Path(__file__).resolve().parents[2] / "problems" / "baseline.toml")
    c = load_problem_cycle(problem)
    assert c.name == "vecto2015_urban_delivery" and c.meta["traction_limited"] is True
    limit = traction_accel_limit_fn(problem)
    fn, p = limit.casadi_form()
    rng = np.random.default_rng(13)
    v, g = rng.uniform(0.0, 30.0, 200), rng.uniform(-0.12, 0.12, 200)
    got = np.array([float(fn(a, b, p)) for a, b in zip(v, g)])
    np.testing.assert_allclose(got, limit(v, g), rtol=1e-13, atol=1e-15)  # same physics, rounding apart
    ref = profile_to_cycle(read_vecto_profile(CYCLES / "vecto2015_urban_delivery.csv"), traction_accel_mps2=limit,
                           use_python=True)
    assert_same_trace(c, ref)


def test_compiled_loop_hand_calculation_constant_traction(tmp_path):
    # as test_traction_limited_constant_acceleration, through the compiled loop
    p = write(tmp_path, ["0,36,3,0", "2000,0,3,0"])
    tr = with_casadi_form(lambda v, g, q: q[0] - G * g + 0 * v, (0.5,))
    c = profile_to_cycle(read_vecto_profile(p), traction_accel_mps2=tr)
    assert tr.calls == 1
    a = 0.5 - G * 0.03
    t_acc, s_acc = 10.0 / a, 10.0**2 / (2 * a)  # 48.6 s, 243.0 m
    t_total = t_acc + (2000.0 - s_acc - 62.5) / 10.0 + 12.5
    assert c.meta["duration_exact_s"] == pytest.approx(t_total, abs=0.01)
    i = int(np.argmin(np.abs(c.time_s - 20.0)))
    assert c.speed_mps[i] == pytest.approx(a * 20.0, abs=1e-6)


def test_compiled_loop_settles_on_sustainable_speed(tmp_path):
    # 5 W/kg on a 5 % climb sustains v* = 5 / (9.81·0.05) = 10.19 m/s, as in the Python-loop test
    p = write(tmp_path, ["0,80,0,0", "1000,80,5,0", "6000,80,0,0", "9000,0,0,0"])
    tr = with_casadi_form(lambda v, g, q: nonsmooth.fmin(1.5, q[0] / nonsmooth.fmax(v, 1e-3)) - G * g, (5.0,))
    c = profile_to_cycle(read_vecto_profile(p), traction_accel_mps2=tr)
    s = c.meta["distance_at_sample_m"]
    np.testing.assert_allclose(c.speed_mps[(s > 4000) & (s < 6000)], 5.0 / (G * 0.05), rtol=0.01)


def test_compiled_loop_errors_are_the_python_loops(tmp_path):
    prof = read_vecto_profile(write(tmp_path, ["0,60,0,0", "1000,60,6,0", "5000,0,0,0"]))
    tr = with_casadi_form(lambda v, g, q: q[0] - G * g + 0 * v, (0.3,))
    msgs = []
    for py in (False, True):
        with pytest.raises(CycleError, match=r"stalls at \d+ m on grade 6 %") as exc:
            profile_to_cycle(prof, traction_accel_mps2=tr, use_python=py)
        msgs.append(str(exc.value))
    assert msgs[0] == msgs[1]
    # hand calculation: 0.3 m/s² to 60 km/h, then -0.2886 m/s² on the climb down to the stall speed
    s_hand = 1000.0 + ((60 / 3.6) ** 2 - STALL_SPEED_MPS**2) / (2 * (G * 0.06 - 0.3))  # 1481.1 m
    assert float(msgs[0].split("stalls at ")[1].split(" m")[0]) == pytest.approx(s_hand, abs=3.0)
    prof = read_vecto_profile(write(tmp_path, ["0,50,0,0", "500,0,8,20", "900,50,8,0", "1500,0,0,0"], name="q.csv"))
    with pytest.raises(CycleError, match=r"cannot start at 500 m \(row 3\) on grade 8 %"):
        profile_to_cycle(prof, traction_accel_mps2=with_casadi_form(lambda v, g, q: q[0] - G * g + 0 * v, (0.5,)))
    nan = with_casadi_form(lambda v, g, q: q[0] + 0 * v + 0 * g, (float("nan"),))
    with pytest.raises(CycleError, match="traction_accel_mps2 returned nan at 0 m"):
        profile_to_cycle(read_vecto_profile(write(tmp_path, ["0,50,0,0", "200,0,0,0"], name="n.csv")),
                         traction_accel_mps2=nan)


def test_a_form_that_is_not_the_callbacks_physics_is_not_used(tmp_path):
    # the CasADi form says 0.5 m/s², the callback 0.2: the Python loop runs, with the callback's numbers
    prof = read_vecto_profile(write(tmp_path, ["0,36,0,0", "2000,0,0,0"]))
    wrong = with_casadi_form(lambda v, g, q: q[0] - G * g + 0 * v, (0.5,))
    tr = with_casadi_form(lambda v, g, q: q[0] - G * g + 0 * v, (0.2,))
    tr.casadi_form = wrong.casadi_form
    with pytest.warns(RuntimeWarning, match="does not give the callback's values"):
        c = profile_to_cycle(prof, traction_accel_mps2=tr)
    assert c.meta["duration_exact_s"] == pytest.approx(10 / 0.2 + (2000 - 250 - 62.5) / 10 + 12.5, abs=0.01)


def test_without_a_compiler_the_python_loop_runs(tmp_path, monkeypatch):
    prof = read_vecto_profile(write(tmp_path, ["0,50,2,0", "800,30,-1,5", "2000,0,0,0"]))
    tr = with_casadi_form(truck_accel, TRUCK_P)
    ref = profile_to_cycle(prof, traction_accel_mps2=tr)
    monkeypatch.setattr(profile_mod, "_LIBS", {})
    monkeypatch.setattr(profile_mod._codegen, "load_library", lambda code, name: None)
    with pytest.warns(RuntimeWarning, match="runs its Python loop"):
        c = profile_to_cycle(prof, traction_accel_mps2=tr)
    assert tr.calls > 100  # called per sub-step again
    assert_same_trace(c, ref)


def test_callback_calls_do_not_grow_with_the_profile():
    # speed-independent form of the target: the compiled conversion calls the Python callback once (the check
    # of its CasADi form), however long the profile; the Python loop calls it twice per stepped sub-step
    long = read_vecto_profile(CYCLES / "vecto_long_haul.csv")
    short = read_vecto_profile(CYCLES / "vecto2015_municipal_utility.csv")
    for prof in (long, short):
        tr = with_casadi_form(truck_accel, TRUCK_P)
        profile_to_cycle(prof, traction_accel_mps2=tr)
        assert tr.calls == 1


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(segs=st.lists(segment, min_size=1, max_size=8), dt=st.sampled_from([1.0, 0.5, 2.0]),
       substep=st.sampled_from([1.0, 0.37, 2.5]), power_w=st.sampled_from([120e3, 250e3, 400e3]))
def test_property_compiled_equals_python(tmp_path, segs, dt, substep, power_w):
    prof = read_vecto_profile(write(tmp_path, segment_rows(segs), name="c.csv"))
    tr = with_casadi_form(truck_accel, (70e3, power_w, 20e3, 0.006, 3.6))
    for traction in (None, tr):
        c = profile_to_cycle(prof, dt_s=dt, substep_m=substep, traction_accel_mps2=traction)
        ref = profile_to_cycle(prof, dt_s=dt, substep_m=substep, traction_accel_mps2=traction, use_python=True)
        assert_same_trace(c, ref)
