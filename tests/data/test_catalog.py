"""Tests of optikit.data.catalog and the ``optikit cycles`` command against PROVENANCE.md."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from optikit.cli import main
from optikit.data.catalog import (
    CYCLES_DIR,
    cycle_kind,
    cycle_path,
    cycle_stats,
    list_cycles,
    load_cycle,
    profile_stats,
)
from optikit.data.cycle import Cycle
from optikit.errors import CycleError

# optikit/data/PROVENANCE.md, tables §2, §3, §4 (time-based cycles):
# duration s, distance km, max km/h, mean km/h, idle %, grade min/max % (None = no grade column).
PROVENANCE_TIME = {
    "carculator_truck40t_long_haul": (5824, 108.223, 85.0, 66.9, 10.2, (-6.96, 6.73)),
    "carculator_truck40t_regional_delivery": (1675, 25.836, 85.0, 55.53, 9.9, (-5.26, 5.55)),
    "carculator_truck40t_urban_delivery": (3412, 27.815, 85.0, 29.35, 20.5, (-7.56, 6.11)),
    "fastsim_udds": (1369, 11.99, 91.25, 31.53, 17.6, None),
    "fastsim_hwfet": (765, 16.507, 96.4, 77.68, 0.5, None),
    "fastsim_us06": (600, 12.888, 129.23, 77.33, 6.5, None),
    "fastsim_wltc_class3b": (1800, 23.266, 131.3, 46.53, 12.6, None),
    "fastsim_hhddt_cruise_smooth": (2291.5, 37.141, 94.33, 58.35, 11.4, None),
    "advisor_hd_udds": (1060, 8.935, 93.34, 30.35, 31.9, None),
    "advisor_hhddt_cruise": (2083, 37.132, 95.43, 64.17, 7.8, None),
    "advisor_cshvr": (1780, 10.814, 70.49, 21.87, 20.6, None),
}

# optikit/data/PROVENANCE.md, tables §1 and §1b (distance-based VECTO profiles):
# distance km, stops n, stops total s, max target km/h, dist-weighted mean target km/h,
# ≈time at target+stops s, grade min %, grade max %, ascent m.
PROVENANCE_VECTO = {
    "vecto_long_haul": (100.185, 5, 67, 85, 83.39, 4409, -6.88, 6.63, 470.4),
    "vecto_regional_delivery": (100.0, 12, 746, 85, 76.76, 5659, -8.50, 6.19, 611.1),
    "vecto_urban_delivery": (99.999, 105, 3349, 85, 51.12, 11595, -10.93, 11.54, 770.1),
    "vecto_municipal_utility": (11.24, 103, 272, 85.8, 51.26, 1668, -2.00, 2.60, 38.3),
    "vecto_construction": (99.889, 41, 1074, 89, 67.18, 7188, -8.50, 10.46, 632.3),
    "vecto_bus_heavy_urban": (30.483, 155, 3943, 62.9, 34.56, 7425, -4.20, 4.10, 209.9),
    "vecto_bus_urban": (39.551, 121, 2782.2, 68.1, 38.27, 6836, -7.50, 8.90, 287.9),
    "vecto_bus_suburban": (23.503, 44, 537.1, 67, 45.15, 2550, -3.60, 2.60, 73.9),
    "vecto_bus_interurban": (123.59, 89, 1708.8, 85, 56.87, 10949, -6.71, 13.69, 1111.1),
    "vecto_coach": (275.176, 12, 404, 100, 83.58, 14749, -7.17, 13.69, 2305.6),
    "vecto2015_long_haul": (108.191, 6, 244, 85, 81.9, 5052, -6.96, 6.73, 773.0),
    "vecto2015_regional_delivery": (25.836, 6, 114, 85, 74.53, 1463, -5.26, 5.59, 218.1),
    "vecto2015_urban_delivery": (27.816, 27, 639, 85, 52.43, 2858, -7.56, 6.11, 236.3),
    "vecto2015_municipal_utility": (9.962, 58, 3192, 85.8, 54.92, 3902, -2.00, 2.60, 39.9),
    "vecto2015_construction": (21.219, 23, 650, 82, 55.75, 1867, -11.53, 6.20, 206.8),
}


# --------------------------------------------------------------------------- catalogue
def test_list_cycles_is_every_shipped_csv():
    names = list_cycles()
    assert names == sorted(names)
    assert set(names) == set(PROVENANCE_TIME) | set(PROVENANCE_VECTO)
    assert len(names) == 26


def test_cycle_path_and_kind():
    assert cycle_path("vecto_coach") == CYCLES_DIR / "vecto_coach.csv"
    assert cycle_kind(cycle_path("vecto_coach")) == "distance"
    assert cycle_kind(cycle_path("fastsim_udds")) == "time"


def test_unknown_name_suggests_nearest():
    with pytest.raises(CycleError, match=r"unknown built-in cycle 'vecto_coahc' \(did you mean 'vecto_coach'\?\)"):
        load_cycle("vecto_coahc")
    with pytest.raises(CycleError, match="did you mean 'fastsim_udds'"):
        cycle_path("fastsim_uds")


def test_load_by_name_and_by_path(tmp_path):
    by_name = load_cycle("fastsim_udds")
    assert isinstance(by_name, Cycle) and by_name.meta["kind"] == "time"
    copy = tmp_path / "my_profile.csv"
    shutil.copy(cycle_path("vecto_municipal_utility"), copy)
    by_path = load_cycle(str(copy))
    assert by_path.meta["kind"] == "distance" and by_path.name == "my_profile"
    ref = load_cycle("vecto_municipal_utility")
    np.testing.assert_allclose(by_path.speed_mps, ref.speed_mps, rtol=0, atol=0)
    assert load_cycle(copy, dt_s=0.5).time_s[1] == pytest.approx(0.5)


def test_load_cycle_passes_traction_limit():
    free = load_cycle("vecto_bus_suburban")
    slow = load_cycle("vecto_bus_suburban", traction_accel_mps2=lambda v, g: 0.4 + 0 * np.asarray(v) - 9.81 * np.asarray(g))
    assert slow.meta["traction_limited"] and slow.duration_s > free.duration_s


def test_missing_file_and_bad_header(tmp_path):
    with pytest.raises(CycleError, match="file does not exist"):
        load_cycle(str(tmp_path / "nope.csv"))
    bad = tmp_path / "bad.csv"
    bad.write_text("t,v\n0,0\n1,1\n", encoding="utf-8")
    with pytest.raises(CycleError, match="unknown column 't'"):
        load_cycle(bad)
    with pytest.raises(CycleError, match="needs a distance-based profile"):
        profile_stats("fastsim_udds")


# --------------------------------------------------------------------------- stats vs PROVENANCE
@pytest.mark.parametrize("name", sorted(PROVENANCE_TIME))
def test_time_cycle_stats_match_provenance(name):
    dur, dist, vmax, vmean, idle, grades = PROVENANCE_TIME[name]
    s = cycle_stats(load_cycle(name))
    assert s["duration_s"] == pytest.approx(dur, abs=1e-9)
    assert s["distance_km"] == pytest.approx(dist, abs=6e-4)  # table gives 3 decimals
    assert s["max_speed_kmh"] == pytest.approx(vmax, abs=6e-3)
    assert s["mean_speed_kmh"] == pytest.approx(vmean, abs=6e-3)
    assert s["idle_share_pct"] == pytest.approx(idle, abs=0.05 + 1e-9)  # 1 decimal
    if grades is None:
        assert s["grade_min_pct"] == 0.0 and s["grade_max_pct"] == 0.0 and s["ascent_m"] == 0.0
    else:
        assert s["grade_min_pct"] == pytest.approx(grades[0], abs=6e-3)
        assert s["grade_max_pct"] == pytest.approx(grades[1], abs=6e-3)
        assert s["ascent_m"] > 0


def test_carculator_ascent_close_to_underlying_vecto_profile():
    # carculator's traces are VECTO 2015 profiles driven by PSI (PROVENANCE.md §2); their ascent
    # must be close to the profiles' ascent in §1b (773.0 / 218.1 / 236.3 m).
    for trace, ascent in [
        ("carculator_truck40t_long_haul", 773.0),
        ("carculator_truck40t_regional_delivery", 218.1),
        ("carculator_truck40t_urban_delivery", 236.3),
    ]:
        assert cycle_stats(load_cycle(trace))["ascent_m"] == pytest.approx(ascent, rel=0.02)


@pytest.mark.parametrize("name", sorted(PROVENANCE_VECTO))
def test_profile_stats_match_provenance(name):
    dist, n_stops, t_stops, vmax, vmean, t_lower, gmin, gmax, ascent = PROVENANCE_VECTO[name]
    s = profile_stats(name)
    assert s["distance_km"] == pytest.approx(dist, abs=6e-4)
    assert s["stops_n"] == n_stops
    assert s["stops_total_s"] == pytest.approx(t_stops, abs=0.06)
    assert s["max_target_kmh"] == pytest.approx(vmax, abs=0.06)
    assert s["mean_target_kmh"] == pytest.approx(vmean, abs=6e-3)
    assert s["time_at_target_s"] == pytest.approx(t_lower, abs=0.5)
    assert s["grade_min_pct"] == pytest.approx(gmin, abs=6e-3)
    assert s["grade_max_pct"] == pytest.approx(gmax, abs=6e-3)
    assert s["ascent_m"] == pytest.approx(ascent, abs=0.06)


@pytest.mark.parametrize("name", sorted(PROVENANCE_VECTO))
def test_converted_profile_stats_consistent_with_provenance(name):
    dist, n_stops, t_stops, vmax, _, t_lower, _, _, ascent = PROVENANCE_VECTO[name]
    s = cycle_stats(load_cycle(name))
    assert s["distance_km"] == pytest.approx(dist, rel=5e-3)
    assert s["duration_s"] >= t_lower
    assert s["max_speed_kmh"] <= vmax + 1e-6
    assert s["mean_speed_kmh"] <= dist / t_lower * 3600 + 1e-6
    # 1 Hz samples average the grade over ~20 m steps: ascent within 2 % of the profile's
    assert s["ascent_m"] == pytest.approx(ascent, rel=0.02)
    # the truck stands for the stop times; at 1 Hz a stop of S s holds >= S - 2 whole idle steps
    assert s["idle_share_pct"] / 100 * s["duration_s"] >= t_stops - 2 * n_stops


# --------------------------------------------------------------------------- definitions
def test_idle_share_is_time_weighted_over_steps_idle_at_both_ends():
    # steps: 10 s idle (0 -> 0), 70 s moving (0 -> 5 m/s), 20 s moving (5 -> 0), 10 s idle
    c = Cycle("t", time_s=[0, 10, 80, 100, 110], speed_mps=[0, 0, 5, 0, 0], grade=[0] * 5)
    assert cycle_stats(c)["idle_share_pct"] == pytest.approx(100 * 20 / 110, abs=1e-12)
    # below 0.01 m/s counts as standing
    c = Cycle("t", time_s=[0, 1, 2], speed_mps=[0.005, 0.009, 1.0], grade=[0, 0, 0])
    assert cycle_stats(c)["idle_share_pct"] == pytest.approx(50.0, abs=1e-12)


def test_ascent_hand_calculation():
    # 100 s at 10 m/s, samples at +4 % up to 50 s, -2 % after: 50 steps of 10 m at 4 %, one
    # step at the mean (4 - 2)/2 = 1 %, 49 downhill -> ascent 20 m + 0.1 m (grade·distance)
    t = np.arange(0, 101, 1.0)
    g = np.where(t <= 50, 0.04, -0.02)
    c = Cycle("h", time_s=t, speed_mps=np.full(t.size, 10.0), grade=g)
    s = cycle_stats(c)
    assert s["distance_km"] == pytest.approx(1.0, abs=1e-12)
    assert s["ascent_m"] == pytest.approx(50 * 10 * 0.04 + 10 * 0.01, abs=1e-9)
    assert s["mean_speed_kmh"] == pytest.approx(36.0, abs=1e-12)
    assert s["grade_min_pct"] == pytest.approx(-2.0) and s["grade_max_pct"] == pytest.approx(4.0)


# --------------------------------------------------------------------------- CLI
def test_cli_cycles_json(capsys):
    assert main(["cycles", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["conversion_of_distance_based"]["traction_limit"] is None
    assert out["conversion_of_distance_based"]["a_brake_mps2"] == pytest.approx(-0.8)
    rows = {r["name"]: r for r in out["cycles"]}
    assert set(rows) == set(list_cycles())
    ud = rows["carculator_truck40t_urban_delivery"]  # PROVENANCE.md §2
    assert ud["kind"] == "time"
    assert ud["duration_s"] == pytest.approx(3412, abs=1e-9)
    assert ud["distance_km"] == pytest.approx(27.815, abs=6e-4)
    assert ud["max_speed_kmh"] == pytest.approx(85.0, abs=1e-6)
    assert ud["mean_speed_kmh"] == pytest.approx(29.35, abs=6e-3)
    assert ud["idle_share_pct"] == pytest.approx(20.5, abs=0.05)
    lh = rows["vecto_long_haul"]  # PROVENANCE.md §1
    assert lh["kind"] == "distance"
    assert lh["distance_km"] == pytest.approx(100.185, rel=5e-3)
    assert lh["duration_s"] >= 4409
    assert lh["ascent_m"] == pytest.approx(470.4, rel=0.02)
    for r in rows.values():
        assert set(r) == {"name", "kind", "duration_s", "distance_km", "mean_speed_kmh", "max_speed_kmh",
                          "idle_share_pct", "ascent_m"}


def test_cli_cycles_table(capsys):
    assert main(["cycles"]) == 0
    out = capsys.readouterr().out
    assert "default driver rule" in out and "no traction limit" in out
    for name in list_cycles():
        assert name in out
