"""Tests of optikit.data.vecto: reader checks, driver rule against hand calculations,
the shipped profiles against PROVENANCE.md, and properties."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from optikit.data.vecto import (
    driver_accel_limit_mps2,
    profile_to_cycle,
    read_vecto_csv,
    read_vecto_profile,
)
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


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(segs=st.lists(segment, min_size=1, max_size=8), dt=st.sampled_from([1.0, 0.5, 2.0]))
def test_property_never_above_target_distance_preserved(tmp_path, segs, dt):
    if all(v == 0.0 for _, v, _, _ in segs):
        segs = [(segs[0][0], 40.0, segs[0][2], segs[0][3])] + segs[1:]
    rows, s = [], 0
    for length, v, g, stop in segs:
        rows.append(f"{s},{v},{g},{stop}")
        s += length
    rows.append(f"{s},0,0,0")
    p = write(tmp_path, rows, name="h.csv")
    prof = read_vecto_profile(p)
    c = profile_to_cycle(prof, dt_s=dt)
    check_trace(c)
    assert c.distance_m == pytest.approx(prof.length_m, rel=5e-3, abs=1.0)
    assert c.meta["distance_at_sample_m"][-1] == pytest.approx(prof.length_m, abs=1e-6)
    assert c.meta["duration_exact_s"] >= prof.time_at_target_s() - 1e-9
