"""``optikit.forward.validate`` and ``optikit validate``: the gap, its decomposition, exit codes."""

from __future__ import annotations

import json

import pytest

from optikit.backward.model import LOSS_PARTS
from optikit.cli import main
from optikit.config import load_problem
from optikit.errors import ConfigError
from optikit.forward import DriverSettings, validate

PROBLEM = "problems/baseline.toml"


@pytest.fixture(scope="module")
def baseline():
    return load_problem(PROBLEM)


@pytest.fixture(scope="module")
def result(baseline):
    return validate(baseline)  # the problem's own cycle, full length


def test_baseline_validates_within_tolerance(result):
    assert result.passed and result.status == "passed"
    assert abs(result.energy_gap_pct) < 1.0
    assert result.tolerance_pct == 1.0
    assert result.tracking["status"] == "ok"
    assert result.tracking["speed_error_max_off_limit_kmh"] < 2.0


def test_gap_is_per_km_and_decomposes_by_part(result):
    b, f = result.backward.summary, result.forward.summary
    assert result.energy_gap_pct == pytest.approx(100 * (f["kwh_per_km"] / b["kwh_per_km"] - 1), rel=1e-12)
    assert result.energy_gap_total_pct == pytest.approx(100 * (f["energy_kwh"] / b["energy_kwh"] - 1), rel=1e-12)
    g = result.gap_by_part_kwh
    assert set(g) == set(LOSS_PARTS) | {"traction_wheel", "regen_wheel"}
    d_energy = f["energy_kwh"] * b["distance_km"] / f["distance_km"] - b["energy_kwh"]
    recomposed = g["traction_wheel"] - g["regen_wheel"] + sum(
        g[k] for k in LOSS_PARTS if k not in ("friction_brakes", "battery"))
    assert recomposed == pytest.approx(d_energy, rel=1e-9, abs=1e-12)
    d = result.to_dict()
    assert d["passed"] is True and d["forward"]["kwh_per_km"] == f["kwh_per_km"]
    json.dumps(d)  # plain data


def test_tolerance_and_options_are_checked(baseline):
    cyc = "vecto2015_urban_delivery"
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ConfigError, match="tolerance_pct"):
            validate(baseline, cyc, tolerance_pct=bad)
    with pytest.raises(ConfigError, match="unknown forward option"):
        validate(baseline, cyc, drivr=DriverSettings())


def test_diverged_forward_run_fails_validation(baseline):
    from optikit.backward.api import load_problem_cycle

    cyc = load_problem_cycle(baseline, "vecto2015_urban_delivery").head(300)
    v = validate(baseline, cyc, driver=DriverSettings(kp_per_mps=5.0, check_stability=False))
    assert not v.passed and v.status == "diverged" and v.tracking["diverged_at_s"] > 0


# ----------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------
def test_cli_passes_with_exit_0(capsys):
    assert main(["validate", PROBLEM]) == 0
    out = capsys.readouterr().out
    assert "PASSED" in out and "gap by part" in out and "speed error max" in out


def test_cli_json_and_exit_1_beyond_tolerance(capsys):
    rc = main(["validate", PROBLEM, "--cycle", "carculator_truck40t_urban_delivery", "--tolerance-pct", "0.001",
               "--json"])
    assert rc == 1
    d = json.loads(capsys.readouterr().out)
    assert d["passed"] is False and d["results"][0]["status"] == "failed"
    r = d["results"][0]
    assert abs(r["energy_gap_pct"]) > 0.001
    assert r["tracking"]["limit_stretches"]  # the truck is at its limits on this cycle at 25 t


def test_cli_several_cycles_and_pure_pi(capsys):
    rc = main(["validate", PROBLEM, "--cycle", "vecto2015_regional_delivery", "--cycle", "vecto_municipal_utility",
               "--pure-pi", "--json"])
    d = json.loads(capsys.readouterr().out)
    assert rc == 0 and len(d["results"]) == 2 and d["driver"]["feedforward"] is False


@pytest.mark.parametrize("args,message", [
    (["--kp", "-1"], "kp_per_mps"),
    (["--kp", "5"], "unstable in braking"),
    (["--dt", "0"], "dt_s"),
    (["--tolerance-pct", "0"], "tolerance_pct"),
    (["--cycle", "no_such_cycle"], "no_such_cycle"),
])
def test_cli_bad_input_exit_2(capsys, args, message):
    assert main(["validate", PROBLEM, *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("text,message", [
    ("[shift_map]\nupshift_speed_kmh = [30.0]\ndownshift_speed_kmh = [36.0]\n", "overlap"),
    ("[split_map]\nforce_breakpoints_n = [0.0]\nspeed_breakpoints_kmh = [0.0]\nfront_share = [[1.5]]\n"
     "mode = [[0]]\n", "outside [0, 1]"),
])
def test_cli_bad_controllers_exit_2(tmp_path, capsys, text, message):
    p = tmp_path / "controllers.toml"
    p.write_text(text)
    assert main(["validate", PROBLEM, "--controllers", str(p)]) == 2
    assert message in capsys.readouterr().err
