"""The headline study (make run) end to end on a short cycle."""

import json
from pathlib import Path

import numpy as np
import pytest

from optikit.backward.api import load_problem_cycle, simulate
from optikit.cli import main
from optikit.config import load_problem

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def short_cycle(tmp_path_factory):
    """The first 900 s of the default mission as a time-based CSV."""
    prob = load_problem(ROOT / "problems" / "baseline.toml")
    cyc = load_problem_cycle(prob).head(900)
    path = tmp_path_factory.mktemp("cyc") / "ud900.csv"
    rows = ["time_s,speed_mps,grade"] + [f"{float(t)!r},{float(v)!r},{float(g)!r}"
                                         for t, v, g in zip(cyc.time_s, cyc.speed_mps, cyc.grade)]
    path.write_text("\n".join(rows) + "\n")
    return str(path)


@pytest.mark.slow
def test_headline_study_short_cycle(short_cycle, capsys, _results_in_tmp):
    code = main(["study", str(ROOT / "problems" / "baseline.toml"), "--cycle", short_cycle, "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0, out["status"]
    rows = {r["design"]: r for r in out["rows"]}
    assert list(rows) == ["baseline", "single-speed optimum", "two-speed, thesis", "two-speed optimum",
                          "dual, thesis", "dual optimum"]
    # wiring: the baseline row is the plain backward simulation of the problem (whose physics the component
    # and backward tests check against hand calculations); the checks below are relations between designs
    # and the forward simulator's independent replay
    prob = load_problem(ROOT / "problems" / "baseline.toml")
    ref = simulate(prob, short_cycle)
    assert rows["baseline"]["backward_kwh_per_km"] == pytest.approx(ref.kwh_per_km, rel=1e-9)
    # an optimum is never worse than the design it started from (the baseline ratio is feasible)
    assert rows["single-speed optimum"]["backward_kwh_per_km"] <= ref.kwh_per_km * (1 + 1e-9)
    assert rows["dual optimum"]["backward_kwh_per_km"] <= rows["dual, thesis"]["backward_kwh_per_km"] * (1 + 1e-9)
    # every optimum is confirmed by the forward simulator within 1 %
    for name in ("single-speed optimum", "two-speed optimum", "dual optimum"):
        r = rows[name]
        assert r["optimiser_status"] == "optimal"
        assert abs(r["gap_pct"]) <= 1.0, (name, r["gap_pct"])
        assert np.isfinite(r["forward_kwh_per_km"])
    run = Path(out["run_dir"])
    assert (run / "comparison.png").stat().st_size > 5000
    assert (run / "comparison.parquet").is_file() and (run / "meta.json").is_file()
