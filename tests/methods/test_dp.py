"""The G-gear DP against brute force (every gear sequence enumerated, the shift rule's timing by hand)."""


import numpy as np
import pytest

from optikit.backward.api import load_problem_cycle
from optikit.backward.model import BackwardModel
from optikit.config import load_problem
from optikit.methods.dp import GearDP, gear_dp_n

from pathlib import Path
from brute_force import best_gear_sequence  # tests/brute_force.py

ROOT = Path(__file__).resolve().parents[2]




@pytest.mark.parametrize("G,seed", [(2, s) for s in range(12)] + [(3, s) for s in range(16)])
def test_dp_equals_brute_force(G, seed):
    rng = np.random.default_rng(100 * G + seed)
    n = int(rng.integers(1, 8 if G == 3 else 11))
    c = [rng.random(n) for _ in range(G)]
    s = [rng.random(n) * 0.3 for _ in range(G)]
    if seed % 3 == 0:
        c[int(rng.integers(0, G))][rng.integers(0, n)] = np.inf
    dt = rng.choice([0.5, 1.0, 2.0], n) if seed % 2 else np.ones(n)
    e_s, t_min = float(rng.choice([0.0, 0.1, 0.5])), float(rng.choice([0.0, 1.0, 2.0, 3.0]))
    gear0 = int(rng.integers(0, G))
    ref = best_gear_sequence(c, s, dt, e_s, t_min, gear0)
    dp = GearDP(dt, t_min, e_s, gear0=gear0, n_gears=G)
    r = dp.solve_n(c, s)
    v = dp.values_n([np.vstack([x, x]) for x in c], s)
    if np.isinf(ref[0]):
        assert not r.feasible and np.all(np.isinf(v))
        return
    assert r.cost_j == pytest.approx(ref[0], rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(v, [ref[0]] * 2, rtol=1e-12, atol=1e-12)
    # the returned gears cost what the DP says, by hand, and respect the minimum time in gear
    g_prev, t_in, cost, shift_cost = gear0, np.inf, 0.0, 0.0
    for k, g in enumerate(r.gears):
        if g != g_prev:
            assert t_in >= t_min - 1e-9
            shift_cost += e_s + s[g][k]
            g_prev, t_in = g, 0.0
        cost += c[g][k]
        t_in += dt[k]
    assert cost + shift_cost == pytest.approx(ref[0], rel=1e-12, abs=1e-12)
    assert r.shift_cost_j == pytest.approx(shift_cost, rel=1e-12, abs=1e-12)


def test_dp_on_backward_costs_of_a_short_cycle():
    """Per-step energies of a 3-speed truck from the plain backward run, 7 moving steps: DP = brute force."""
    p = load_problem(ROOT / "problems" / "two_speed.toml")
    cyc = load_problem_cycle(p, "vecto2015_urban_delivery").head(60)
    pr = p.replace(powertrain=p.powertrain.updated(layout="single", gear_ratios=(11.0, 7.2, 5.3)))
    m = BackwardModel(pr)
    n = cyc.steps()["dt_s"].size
    rows = []
    for g in range(3):
        ctrl = m.default_controls(n)
        ctrl[0] = g
        ts = m.evaluate(cyc, ctrl=ctrl).timeseries
        e = (ts["battery_power_w"] * ts["dt_s"]).to_numpy()
        rows.append(np.where(ts["infeasible"].to_numpy(bool), np.inf, e))
    sl = slice(20, 27)
    c = [r[sl] for r in rows]
    dt = cyc.steps()["dt_s"][sl]
    s = [np.zeros(7)] * 3
    ref = best_gear_sequence(c, s, dt, 5000.0, 2.0)
    r = gear_dp_n(c, dt, shift_energy_j=5000.0, min_time_in_gear_s=2.0)
    assert np.isfinite(ref[0])
    assert r.cost_j == pytest.approx(ref[0], rel=1e-12)
    assert tuple(r.gears) == ref[1] or sum(c[g][k] for k, g in enumerate(r.gears)) + 5000.0 * r.n_shifts == \
        pytest.approx(ref[0], rel=1e-12)


def test_more_gears_never_cost_more():
    """Adding a gear (with its own costs) can only lower the optimum: G = 3 <= G = 2 on the same two gears."""
    rng = np.random.default_rng(7)
    n = 300
    c = [rng.random(n) for _ in range(3)]
    dt = np.ones(n)
    v2 = GearDP(dt, 2.0, 0.2, n_gears=2).values_n(c[:2])[0]
    v3 = GearDP(dt, 2.0, 0.2, n_gears=3).values_n(c)[0]
    v1 = float(np.sum(c[0]))
    assert v3 <= v2 + 1e-12 <= v1 + 1e-12


def test_bad_inputs():
    with pytest.raises(ValueError, match="n_gears must be 2 to 4"):
        GearDP(np.ones(3), 1.0, n_gears=5)
    with pytest.raises(ValueError, match="expected cost rows of 3 gears"):
        GearDP(np.ones(3), 1.0, n_gears=3).values_n([np.ones(3)] * 2)
