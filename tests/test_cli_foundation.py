"""CLI of the foundation: simulate, point, map, and bad input (exit 2, one line, nothing written)."""

import json
import os
from pathlib import Path

import pytest

from optikit.cli import main

ROOT = Path(__file__).resolve().parent.parent
BASELINE = str(ROOT / "problems" / "baseline.toml")


def _results(root):
    return [p for p in Path(root).rglob("*") if p.is_file()]


def test_simulate_json_writes_run(capsys, _results_in_tmp):
    assert main(["simulate", BASELINE, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("energy_kwh", "distance_km", "kwh_per_km", "range_km", "regen_kwh", "infeasible_steps"):
        assert key in out
    assert set(out["losses_kwh"]) >= {"motor_copper", "motor_hysteresis", "motor_eddy", "motor_windage",
                                      "inverter_conduction", "inverter_switching", "gearbox", "friction_brakes",
                                      "auxiliaries"}
    assert out["range_km"] == pytest.approx(150 / out["kwh_per_km"])
    run = Path(out["run_dir"])
    assert (run / "meta.json").is_file() and (run / "summary.json").is_file()
    assert (run / "problem.toml").read_text() == Path(BASELINE).read_text()
    assert (run / "timeseries.parquet").is_file()


def test_point_json_matches_sanity_point(capsys):
    assert main(["point", BASELINE, "--torque-nm", "1000", "--speed-rpm", "1000", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["current_a"] == pytest.approx(161.1, abs=0.05)
    assert out["motor_losses_w"]["total"] == pytest.approx(3562, abs=1)
    assert out["motor_efficiency"] == pytest.approx(0.967, abs=5e-4)
    assert 0 < out["drive_efficiency"] < out["motor_efficiency"]


def test_point_generating(capsys):
    assert main(["point", BASELINE, "--torque-nm", "-1000", "--speed-rpm", "1500", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mode"] == "generating"
    assert out["dc_power_w"] < 0
    assert 0 < out["drive_efficiency"] < 1


def test_map_png(tmp_path):
    png = tmp_path / "m.png"
    assert main(["map", BASELINE, "--png", str(png)]) == 0
    assert png.stat().st_size > 10000


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


BAD_PROBLEMS = {
    "unknown_key": ("[truck]\nmas_kg = 20000\n", "unknown key 'truck.mas_kg' (did you mean 'mass_kg'?)"),
    "wrong_type": ("[truck]\nmass_kg = \"heavy\"\n", "expected a number"),
    "negative_mass": ("[truck]\nmass_kg = -5\n", "truck.mass_kg': -5 is outside the allowed (0, 100000] kg"),
    "efficiency_above_1": ("[powertrain]\ngearbox_efficiency = 1.2\n", "gearbox_efficiency': 1.2 is outside"),
    "unknown_section": ("[truk]\nmass_kg = 1\n", "unknown section '[truk]' (did you mean 'truck'?)"),
    "unknown_motor": ("[powertrain]\nmotor = \"elfa-20\"\n", "unknown motor 'elfa-20'"),
    "bad_toml": ("[truck\nmass_kg = 1\n", "invalid TOML"),
    "unknown_cycle": ("[problem]\ncycle = \"vecto_urban_delivry\"\n", "did you mean 'vecto_urban_delivery'"),
}


@pytest.mark.parametrize("case", sorted(BAD_PROBLEMS))
def test_bad_problem_exit_2_one_line_nothing_written(case, tmp_path, capsys, _results_in_tmp):
    text, expected = BAD_PROBLEMS[case]
    path = _write(tmp_path, f"{case}.toml", text)
    assert main(["simulate", path]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    assert expected in err
    assert path in err or case == "unknown_cycle"
    assert _results(_results_in_tmp) == []


BAD_CYCLES = {
    "missing_speed": ("time_s,grade_pct\n0,0\n1,0\n", "needs exactly one of the columns"),
    "unknown_column": ("time_s,speed_kmh,slope\n0,0,0\n1,1,0\n", "unknown column 'slope'"),
    "time_not_increasing": ("time_s,speed_kmh\n0,0\n1,5\n1,6\n", "row 4, column 'time_s': 1 s does not increase"),
    "nan": ("time_s,speed_kmh\n0,0\n1,nan\n", "row 3, column 'speed_kmh': nan is not a finite number"),
    "negative_speed": ("time_s,speed_kmh\n0,0\n1,-3\n", "row 3, column 'speed_kmh': -3 is negative"),
    "kmh_in_mps": ("time_s,speed_mps\n0,0\n1,50\n2,50\n", "looks like km/h"),
    "kmh_in_mps_fast": ("time_s,speed_mps\n0,0\n1,80\n", "is it km/h in a speed_mps column?"),
    "too_fast": ("time_s,speed_kmh\n0,0\n1,900\n", "900 exceeds the allowed 200"),
}


@pytest.mark.parametrize("case", sorted(BAD_CYCLES))
def test_bad_cycle_exit_2(case, tmp_path, capsys, _results_in_tmp):
    text, expected = BAD_CYCLES[case]
    path = _write(tmp_path, f"{case}.csv", text)
    assert main(["simulate", BASELINE, "--cycle", path]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err
    assert expected in err and path in err
    assert _results(_results_in_tmp) == []


def test_strict_exit_2_and_nothing_written(capsys, _results_in_tmp):
    assert main(["simulate", BASELINE, "--cycle", "carculator_truck40t_urban_delivery", "--strict"]) == 2
    assert "beyond the truck's envelope" in capsys.readouterr().err
    assert _results(_results_in_tmp) == []


def test_point_out_of_range(capsys):
    assert main(["point", BASELINE, "--torque-nm", "100", "--speed-rpm", "5000"]) == 2
    assert "exceeds the motor's maximum 3500 rpm" in capsys.readouterr().err


def test_env_results_root_respected(_results_in_tmp):
    assert os.environ["OPTIKIT_RESULTS"] == str(_results_in_tmp)
