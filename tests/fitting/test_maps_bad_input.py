"""Bad efficiency maps: one line on stderr naming the row or column, exit code 2; exclusions are counted."""

import json

import numpy as np
import pytest

from optikit.cli import main
from optikit.config import load_param_set
from optikit.errors import MapError
from optikit.fitting import read_efficiency_map, read_long_map
from optikit.fitting.maps import synthetic_map

HEADER = "speed_rpm,torque_nm,efficiency"


@pytest.fixture(scope="module")
def good_rows():
    motor = load_param_set("motor", "elfa-200")
    m = synthetic_map(motor, speeds_rpm=[500, 1000, 2000, 3000], torque_fractions=[0.2, 0.5, 1.0])
    return [f"{s!r},{t!r},{e!r}" for s, t, e in zip(m.speed_rpm.tolist(), m.torque_nm.tolist(),
                                                      m.efficiency.tolist())]


def _run(tmp_path, capsys, text, *extra):
    p = tmp_path / "map.csv"
    p.write_text(text)
    rc = main(["fit-losses", str(p), *extra])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _bad(tmp_path, capsys, text, *needles, extra=()):
    rc, _, err = _run(tmp_path, capsys, text, *extra)
    assert rc == 2, err
    assert err.count("\n") == 1, err  # one line
    assert "Traceback" not in err
    for needle in needles:
        assert needle in err, err
    return err


def _with(rows, i, line):
    rows = list(rows)
    rows[i] = line
    return "\n".join([HEADER, *rows]) + "\n"


@pytest.mark.parametrize("value", ["1.5", "0", "-0.2"])
def test_efficiency_outside_fraction_range(tmp_path, capsys, good_rows, value):
    text = _with(good_rows, 4, f"1000,500,{value}")
    _bad(tmp_path, capsys, text, "row 6", "column 'efficiency'", f"{float(value):g}", "(0, 1]")


def test_efficiency_outside_percent_range(tmp_path, capsys, good_rows):
    pct = [f"{r.rsplit(',', 1)[0]},{100 * float(r.rsplit(',', 1)[1])!r}" for r in good_rows]
    text = _with(pct, 2, "1000,500,120")
    _bad(tmp_path, capsys, text, "row 4", "column 'efficiency'", "120", "(0, 100] %")


def test_nan_and_text_cells(tmp_path, capsys, good_rows):
    _bad(tmp_path, capsys, _with(good_rows, 0, "1000,500,nan"), "row 2", "column 'efficiency'", "not a finite")
    _bad(tmp_path, capsys, _with(good_rows, 3, "abc,500,0.9"), "row 5", "column 'speed_rpm'", "not a number")
    _bad(tmp_path, capsys, _with(good_rows, 1, "1000,500"), "row 3", "2 fields, expected 3")


def test_duplicate_point(tmp_path, capsys, good_rows):
    rows = list(good_rows) + [good_rows[5]]
    text = "\n".join([HEADER, *rows]) + "\n"
    _bad(tmp_path, capsys, text, f"row {len(rows) + 1}", "duplicate point", "first given in row 7")


def test_negative_speed(tmp_path, capsys, good_rows):
    _bad(tmp_path, capsys, _with(good_rows, 2, "-100,500,0.9"), "row 4", "column 'speed_rpm'", "negative")


def test_unknown_and_missing_column(tmp_path, capsys, good_rows):
    text = "\n".join(["speed_rpm,torque_nm,efficency", *good_rows]) + "\n"
    _bad(tmp_path, capsys, text, "unknown column 'efficency'", "did you mean 'efficiency'")
    text = "\n".join(["speed_rpm,efficiency", "1000,0.9", "2000,0.9"]) + "\n"
    _bad(tmp_path, capsys, text, "missing column", "'torque_nm'")
    text = "\n".join(["speed_rpm;torque_nm;efficiency", "1000;500;0.9"]) + "\n"
    _bad(tmp_path, capsys, text, "wrong delimiter")


def test_empty_and_header_only(tmp_path, capsys):
    _bad(tmp_path, capsys, "", "file is empty")
    _bad(tmp_path, capsys, HEADER + "\n", "header only")


def test_fewer_points_than_constants(tmp_path, capsys, good_rows):
    text = "\n".join([HEADER, *good_rows[:3], "0,500,0.5", "1000,0,0.5"]) + "\n"
    _bad(tmp_path, capsys, text, "only 3 usable point(s)", "need at least 4", "zero speed or torque")


def test_all_points_beyond_envelope(tmp_path, capsys):
    text = "\n".join([HEADER, "4000,100,0.9", "1000,5000,0.9", "3000,3000,0.9", "2000,-3000,0.9",
                      "1000,500,0.95"]) + "\n"
    err = _bad(tmp_path, capsys, text, "only 1 usable point(s)", "beyond the envelope of motor 'elfa-200': 4")
    assert "excluded 4" in err


def test_envelope_exclusions_are_counted_not_fatal(tmp_path, capsys, good_rows):
    text = "\n".join([HEADER, *good_rows, "4000,100,0.9", "3000,3000,0.9", "0,100,0.5"]) + "\n"
    rc, out, err = _run(tmp_path, capsys, text, "--json")
    assert rc == 0, err
    res = json.loads(out)
    assert res["n_points"] == len(good_rows)
    assert res["excluded"] == {"zero speed or torque (efficiency undefined)": 1,
                               "beyond the envelope of motor 'elfa-200'": 2}
    assert res["n_excluded"] == 3


def test_percent_detection(tmp_path, good_rows):
    pct = [f"{r.rsplit(',', 1)[0]},{100 * float(r.rsplit(',', 1)[1])!r}" for r in good_rows]
    p = tmp_path / "pct.csv"
    p.write_text("\n".join([HEADER, *pct]) + "\n")
    m = read_long_map(p)
    assert m.efficiency_unit == "percent"
    assert 0.9 < np.median(m.efficiency) <= 1.0
    assert any("percent" in n for n in m.notes)
    # a lone percentage among fractions is an error in that row, not a unit switch
    bad = tmp_path / "mixed.csv"
    bad.write_text(_with(good_rows, 3, "1000,500,95"))
    with pytest.raises(MapError, match=r"row 5, column 'efficiency': 95 is outside the allowed \(0, 1\]"):
        read_long_map(bad)


def test_vecto_efficiency_above_one(tmp_path, capsys):
    text = "speed_norm,torque_norm,pel_norm\n1.0,0.5,0.6\n1.0,0.4,0.3\n1.0,-0.5,-0.45\n"
    _bad(tmp_path, capsys, text, "row 3", "column 'pel_norm'", "motoring efficiency", "(0, 1]")
    text = "speed_norm,torque_norm,pel_norm\n1.0,0.5,0.6\n1.0,-0.5,-0.55\n"
    _bad(tmp_path, capsys, text, "row 3", "generating efficiency")


def test_vecto_needs_rating_and_blank_derived_is_fine(tmp_path):
    p = tmp_path / "v.csv"
    p.write_text("speed_norm,torque_norm,pel_norm,efficiency_derived\n1.0,0.5,0.6,\n1.0,-0.01,0.0,\n")
    with pytest.raises(MapError, match="rated speed and torque"):
        read_efficiency_map(p)
    m = read_efficiency_map(p, rated_speed_rpm=600.0, rated_torque_nm=3800.0)
    assert m.n_points == 1 and m.excluded == {"generating with no net electrical output (efficiency <= 0)": 1}
    assert m.torque_nm[0] == pytest.approx(1900.0) and m.efficiency[0] == pytest.approx(0.5 / 0.6)


def test_bad_arguments(tmp_path, capsys, good_rows):
    text = "\n".join([HEADER, *good_rows]) + "\n"
    _bad(tmp_path, capsys, text, "--rated-torque-nm", extra=("--rated-torque-nm", "-5"))
    _bad(tmp_path, capsys, text, "unknown motor 'elfa-20'", extra=("--motor", "elfa-20"))
    _bad(tmp_path, capsys, text, "--iterations", extra=("--method", "pso", "--iterations", "0"))
    rc, _, err = _run(tmp_path, capsys, text, "--weights", "unifrom")
    assert rc == 2 and "invalid choice" in err


def test_missing_file(tmp_path, capsys):
    rc = main(["fit-losses", str(tmp_path / "nope.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and "file does not exist" in err


def test_lsq_options_with_pso_rejected(tmp_path, capsys, good_rows):
    text = "\n".join([HEADER, *good_rows]) + "\n"
    _bad(tmp_path, capsys, text, "--polish apply to --method lsq", extra=("--method", "pso", "--polish", "rms"))
