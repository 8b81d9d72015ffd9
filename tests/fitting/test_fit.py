"""Loss-model identification (issue 4): round trips, a hand calculation, lsq vs pso, the CLI end to end."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from optikit.cli import main
from optikit.components import inverter as inverter_c, motor as motor_c
from optikit.config import load_param_set
from optikit.fitting import (
    CONSTANT_NAMES,
    THESIS_PSO_CONSTANTS,
    evaluate,
    fit_losses,
    fit_lsq,
    fit_pso,
    loss_data,
    plot_error_map,
    read_efficiency_map,
)
from optikit.fitting.maps import synthetic_map
from optikit.fitting.report import match_bands_w

ROOT = Path(__file__).resolve().parents[2]
VECTO = ROOT / "optikit" / "data" / "maps" / "vecto_generic_psm_normalized_effmap.csv"


@pytest.fixture(scope="module")
def motor():
    return load_param_set("motor", "elfa-200")


@pytest.fixture(scope="module")
def inverter():
    return load_param_set("inverter", "skim600gd126dlm")


def _truth(motor):
    return np.array([getattr(motor, n) for n in CONSTANT_NAMES])


def _write_long(path, emap, percent=False):
    scale = 100.0 if percent else 1.0
    lines = ["speed_rpm,torque_nm,efficiency"]
    lines += [f"{s!r},{t!r},{e * scale!r}" for s, t, e in
              zip(emap.speed_rpm.tolist(), emap.torque_nm.tolist(), emap.efficiency.tolist())]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


# --------------------------------------------------------------------------
# Hand calculation
# --------------------------------------------------------------------------

def test_model_efficiency_by_hand(motor, inverter):
    """500 rpm, 2000 N·m (below the corner speed, so copper = k_c T², eq 3.2), thesis constants."""
    w = 500 * 2 * math.pi / 60  # 52.3599 rad/s
    p = 2000 * w  # 104 719.8 W
    copper = 0.001882 * 2000**2  # 7528 W
    hyst = 14.7255 * w  # 771.03 W
    eddy = 0.003641 * w**2  # 9.982 W
    wind = 1.7761e-5 * w**3  # 2.550 W
    eta_m = p / (p + copper + hyst + eddy + wind)
    assert eta_m == pytest.approx(0.926467, abs=1e-6)  # eq 3.10: 104 719.8 / 113 031.3
    grid = {"speeds_rpm": [500.0, 1500.0], "torque_fractions": [2000 / 3800, 0.25]}  # 8 points, >= 4 needed
    d = loss_data(synthetic_map(motor, **grid), motor)
    k = np.array([THESIS_PSO_CONSTANTS[n] for n in CONSTANT_NAMES])
    at = np.isclose(d.emap.speed_rpm, 500.0) & np.isclose(np.abs(d.torque_nm), 2000.0)
    assert at.sum() == 2
    eta = d.model_efficiency(k)
    assert eta[at & d.motoring][0] == pytest.approx(eta_m, rel=1e-12)
    # generating at the same point, eq 3.11
    assert eta[at & ~d.motoring][0] == pytest.approx((p - (copper + hyst + eddy + wind)) / p, rel=1e-12)
    # a drive map adds the inverter loss of chapter 4 at I = T / k_T = 2000 / 6.3333 A
    dd = loss_data(synthetic_map(motor, inverter, **grid), motor, inverter, "drive")
    l_inv = inverter_c.losses_w(inverter, motor, 2000 / (3800 / 600), w, 2000.0)["total"]
    assert dd.model_efficiency(k)[at & dd.motoring][0] == pytest.approx(
        p / (p + copper + hyst + eddy + wind + l_inv), rel=1e-12)


def test_regressors_are_the_motor_model(motor):
    """regressors @ k equals motor.losses_w and the model efficiency motor.efficiency, flux weakening included."""
    emap = synthetic_map(motor)
    d = loss_data(emap, motor)
    k = _truth(motor)
    t, w = d.torque_nm, d.omega_rad_s
    np.testing.assert_allclose(d.model_motor_loss_w(k), motor_c.losses_w(motor, t, w)["total"], rtol=1e-12)
    np.testing.assert_allclose(d.model_efficiency(k), motor_c.efficiency(motor, t, w), rtol=1e-12)
    assert (w > motor_c.corner_speed_rad_s(motor)).any()  # the flux-weakening copper term is exercised


# --------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["motor", "drive"])
def test_round_trip_noise_free(motor, inverter, kind):
    inv = inverter if kind == "drive" else None
    emap = synthetic_map(motor, inv)
    res = fit_losses(emap, motor, inv, kind=kind)
    assert res.status == "optimal" and res.success
    np.testing.assert_allclose(res.constants_array, _truth(motor), rtol=1e-6)
    assert res.match_share == 1.0
    assert res.rms_error_pts < 1e-9
    assert res.r2_losses == pytest.approx(1.0, abs=1e-12)
    assert res.stats["condition_number"] < 1e3  # columns scaled: well conditioned


@pytest.mark.parametrize("kind", ["motor", "drive"])
def test_round_trip_noise_free_every_weighting(motor, inverter, kind):
    inv = inverter if kind == "drive" else None
    d = loss_data(synthetic_map(motor, inv), motor, inv, kind)
    for weights in ("uniform", "inverse-loss", "efficiency"):
        res = fit_lsq(d, weights=weights)
        np.testing.assert_allclose(res.constants_array, _truth(motor), rtol=1e-6)


@pytest.mark.parametrize("kind", ["motor", "drive"])
def test_round_trip_with_noise(motor, inverter, kind):
    """0.2-point Gaussian noise on efficiency: every constant within 2 %.

    k_ed and k_w are the hard ones: at 3500 rpm they are ~0.5 and ~0.9 kW
    against ~5.4 kW of k_h ω, with ω, ω², ω³ nearly collinear.  The
    standard error of k_ed is ~6 % on a 1 000-point map and falls as 1/√n,
    so this map is dense (150 speeds × 80 log-spaced torque fractions ×
    motoring/generating ≈ 20 600 points, s.e. ≈ 1 %); the log spacing puts
    points at low torque, where the efficiency says most about the speed
    losses.  The weighting matters more than the density: uniform weights
    miss k_ed by ~15 % on this very map.
    """
    inv = inverter if kind == "drive" else None
    emap = synthetic_map(motor, inv, speeds_rpm=np.linspace(3500 / 150, 3500, 150),
                         torque_fractions=np.geomspace(0.002, 1.0, 80), noise_pts=0.2, seed=1)
    res = fit_losses(emap, motor, inv, kind=kind)
    truth = _truth(motor)
    np.testing.assert_allclose(res.constants_array, truth, rtol=0.02)
    se = np.array([res.standard_errors[n] for n in CONSTANT_NAMES])
    assert np.all(np.abs(res.constants_array - truth) < 4 * se)  # the reported errors are honest
    assert np.all(se / truth < 0.02 / 1.5)
    assert res.rms_error_pts == pytest.approx(0.2, rel=0.05)  # residual = the noise
    # 0.2-pt noise: P(|N| <= 0.5 pt) = 98.76 %
    assert res.match_share == pytest.approx(0.9876, abs=0.005)


# --------------------------------------------------------------------------
# Methods
# --------------------------------------------------------------------------

def test_match_bands_are_exact(motor, inverter):
    """The loss interval of each point gives the same match count as comparing efficiencies."""
    emap = synthetic_map(motor, inverter, noise_pts=0.5, seed=3)
    d = loss_data(emap, motor, inverter, "drive")
    lo, hi = match_bands_w(d)
    rng = np.random.default_rng(0)
    for _ in range(20):
        k = _truth(motor) * rng.uniform(0.5, 1.5, 4)
        loss = d.model_motor_loss_w(k)
        assert np.mean((loss >= lo) & (loss <= hi)) == evaluate(d, k)["match_share"]


def test_pso_short_run_and_lsq_beats_it(motor, inverter):
    emap = synthetic_map(motor, inverter, noise_pts=0.2, seed=2)
    d = loss_data(emap, motor, inverter, "drive")
    pso = fit_pso(d, iterations=10, seed=0)
    assert pso.status == "max_iterations" and pso.success
    assert len(pso.stats["history"]) == 11
    assert np.all(np.diff(pso.stats["history"]) >= 0)
    assert pso.objective_value == pytest.approx(pso.match_share)
    assert pso.settings["inertia"] == 0.7298 and pso.settings["c1"] == 1.49618
    again = fit_pso(d, iterations=10, seed=0)
    np.testing.assert_array_equal(again.constants_array, pso.constants_array)  # fixed seed
    lsq = fit_lsq(d)
    assert lsq.match_share >= pso.match_share
    assert lsq.rms_error_pts <= pso.rms_error_pts


@pytest.mark.parametrize("polish", ["rms", "match"])
def test_polish_improves_its_objective(motor, inverter, polish):
    emap = read_efficiency_map(VECTO, rated_speed_rpm=240000 / 3800 * 30 / math.pi, rated_torque_nm=3800)
    d = loss_data(emap, motor, inverter, "drive")
    base = fit_lsq(d)
    pol = fit_lsq(d, polish=polish)
    assert pol.status == "local" and pol.success
    if polish == "rms":
        assert pol.rms_error_pts <= base.rms_error_pts + 1e-12
    else:
        assert pol.match_share > base.match_share
        assert pol.objective_value == pytest.approx(pol.match_share)


def test_vecto_map_fits(motor, inverter):
    """The VECTO generic PMSM map at the elfa-200 corner: points counted, a global optimum, figures in range."""
    emap = read_efficiency_map(VECTO, rated_speed_rpm=240000 / 3800 * 30 / math.pi, rated_torque_nm=3800)
    d = loss_data(emap, motor, inverter, "drive")
    assert d.n_points == 509
    assert d.emap.excluded == {
        "zero speed or torque (efficiency undefined)": 46,
        "generating with no net electrical output (efficiency <= 0)": 27,
        "beyond the envelope of motor 'elfa-200'": 430,
    }
    res = fit_lsq(d)
    assert res.status == "optimal" and all(v >= 0 for v in res.constants.values())
    # optimality of NNLS (KKT): the weighted gradient vanishes on free constants, is >= 0 on those at zero
    from optikit.fitting.lsq import loss_weights

    w = loss_weights(d)
    a = d.regressors * w[:, None]
    grad = a.T @ (a @ res.constants_array - d.motor_loss_w * w)
    scale = np.linalg.norm(a, axis=0)
    g = grad / scale / np.linalg.norm(d.motor_loss_w * w)
    free = res.constants_array > 0
    assert np.all(np.abs(g[free]) < 1e-8) and np.all(g[~free] > -1e-8)
    assert 0.0 < res.match_share < 1.0 and res.rms_error_pts > 0


def test_error_map_plot(motor, tmp_path):
    d = loss_data(synthetic_map(motor, noise_pts=0.3), motor)
    png = tmp_path / "err.png"
    fig = plot_error_map(d, _truth(motor), png)
    assert png.stat().st_size > 10000
    assert "within" in fig.axes[0].get_title()


# --------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------

def test_cli_end_to_end_json_out_png(motor, tmp_path, capsys):
    path = _write_long(tmp_path / "map.csv", synthetic_map(motor, noise_pts=0.1, seed=5))
    out_toml, png = tmp_path / "fit.toml", tmp_path / "err.png"
    assert main(["fit-losses", path, "--json", "--out", str(out_toml), "--png", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "lsq" and out["status"] == "optimal" and out["kind"] == "motor"
    assert out["efficiency_unit"] == "fraction"
    for key in ("match_share", "rms_error_pts", "max_error_pts", "r2_losses", "runtime_s", "n_points",
                "n_excluded", "standard_errors", "reference_constants"):
        assert key in out
    np.testing.assert_allclose([out["constants"][n] for n in CONSTANT_NAMES], _truth(motor), rtol=0.05)
    fitted = load_param_set("motor", str(out_toml))
    assert fitted.k_c == pytest.approx(out["constants"]["k_c"], rel=1e-15)
    assert fitted.k_w == pytest.approx(out["constants"]["k_w"], rel=1e-15)
    assert fitted.max_torque_nm == motor.max_torque_nm and fitted.name == "elfa-200-fit"
    assert png.stat().st_size > 10000


def test_cli_text_percent_detected(motor, tmp_path, capsys):
    path = _write_long(tmp_path / "pct.csv", synthetic_map(motor, speeds_rpm=[1000, 2000],
                                                           torque_fractions=[0.3, 0.6, 1.0]), percent=True)
    assert main(["fit-losses", path]) == 0
    out = capsys.readouterr().out
    assert "efficiency given as percent" in out
    assert "match share" in out and "k_ed" in out


def test_cli_vecto_drive_default_and_pso(capsys):
    assert main(["fit-losses", str(VECTO), "--method", "pso", "--iterations", "5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["kind"] == "drive" and out["map_format"] == "vecto" and out["method"] == "pso"
    assert out["n_points"] == 509 and out["n_excluded"] == 503
    assert out["stats"]["evaluations"] == 50 * 6


def test_certified_match_maximum_beats_brute_force_and_pso(motor, inverter):
    """Branch and bound on a 32-point map with 1-point noise: no sampled constants and no swarm does better."""
    from optikit.fitting.pso import match_share_batch, max_match_share, search_box

    emap = synthetic_map(motor, inverter, speeds_rpm=[500, 1500, 2500, 3500],
                         torque_fractions=[0.05, 0.2, 0.5, 1.0], noise_pts=1.0, seed=0)
    d = loss_data(emap, motor, inverter, "drive")
    res = max_match_share(d, time_limit_s=60)
    assert res.status == "optimal"
    assert res.stats["upper_bound_share"] == res.match_share == res.objective_value
    lo, hi = search_box(d)
    rng = np.random.default_rng(0)
    samples = lo + rng.uniform(size=(20000, 4)) * (hi - lo)
    samples = np.vstack([samples, _truth(motor) * rng.uniform(0.8, 1.2, size=(5000, 4))])
    assert match_share_batch(d, samples).max() <= res.match_share
    assert fit_pso(d, seed=0).match_share <= res.match_share
    assert fit_lsq(d).match_share <= res.match_share
