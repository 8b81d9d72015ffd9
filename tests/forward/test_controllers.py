"""Shift and split maps: numeric and symbolic forms agree, validation names the bad value."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from optikit.backward.api import controls_for, load_problem_cycle, simulate
from optikit.backward.model import BackwardModel
from optikit.backward.schema import C
from optikit.components import motor_map
from optikit.config import load_problem
from optikit.controllers import (MIN_TIME_IN_GEAR_S, MODE_BOTH, MODE_FRONT, MODE_REAR, ShiftMap, SplitMap,
                                 VectoAMTShift, default_shift_map, load_controllers, pwl_interp, pwl_weights,
                                 shift_decision, step_time_to_slowdown_s, time_to_slowdown_s, vecto_amt)
from optikit.controllers.synthesis import MapCosts
from optikit.data.vecto import GENERIC_E2_JOB
from optikit.errors import ConfigError
from optikit.forward.simulator import simulate as fsim

increasing = st.lists(st.floats(-50, 50, allow_nan=False), min_size=1, max_size=6, unique=True).map(sorted).filter(
    lambda b: all(y - x > 1e-3 for x, y in zip(b, b[1:])))


@settings(max_examples=60, deadline=None)
@given(bp=increasing, x=st.lists(st.floats(-80, 80, allow_nan=False), min_size=1, max_size=20), seed=st.integers(0, 99))
def test_pwl_interp_equals_numpy_interp(bp, x, seed):
    y = np.random.default_rng(seed).normal(size=len(bp))
    xs = np.asarray(x)
    w = pwl_weights(xs, bp)
    np.testing.assert_allclose(sum(w), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pwl_interp(xs, bp, y), np.interp(xs, bp, y), rtol=0, atol=1e-9)


def test_pwl_interp_symbolic_equals_numeric():
    bp, y = [-1.0, 0.0, 2.0, 5.0], [3.0, -1.0, 4.0, 4.5]
    x = ca.SX.sym("x")
    f = ca.Function("f", [x], [pwl_interp(x, bp, y)])
    for xv in (-3.0, -1.0, -0.3, 0.0, 1.0, 2.0, 4.9, 9.0):
        assert float(f(xv)) == pytest.approx(np.interp(xv, bp, y), abs=1e-12)


def _reference_gear_sequence(m: ShiftMap, v, a, dt):
    """The rule written out as a plain loop (hand calculation of gear_sequence)."""
    up = np.interp(a, m.accel_breakpoints_mps2, m.upshift_speed_mps[0])
    dn = np.interp(a, m.accel_breakpoints_mps2, m.downshift_speed_mps[0])
    g, t_in, out = 0, math.inf, []
    for k in range(len(v)):
        if t_in >= m.min_time_in_gear_s:
            if g == 0 and v[k] > up[k]:
                g, t_in = 1, 0.0
            elif g == 1 and v[k] < dn[k]:
                g, t_in = 0, 0.0
        out.append(g)
        t_in += dt
    return np.array(out)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), t_min=st.sampled_from([0.0, 1.0, 3.0]))
def test_gear_sequence_follows_the_rule(seed, t_min):
    rng = np.random.default_rng(seed)
    m = ShiftMap(accel_breakpoints_mps2=(-0.5, 0.0, 0.8), upshift_speed_mps=(8.0, 9.0, 12.0),
                 downshift_speed_mps=(7.0, 8.5, 10.0), min_time_in_gear_s=t_min)
    v = np.abs(np.cumsum(rng.normal(0, 0.8, 300))) + 5.0
    a = np.gradient(v)
    np.testing.assert_array_equal(m.gear_sequence(v, a, 1.0), _reference_gear_sequence(m, v, a, 1.0))


def test_shift_decision_symbolic_equals_numeric():
    syms = ca.SX.sym("s", 7)
    f = ca.Function("f", [syms], list(shift_decision(*[syms[i] for i in range(7)])))
    for case in ((0, 5.0, 10.0, 9.7, 9.0, 2.0, 0), (0, 1.0, 10.0, 9.7, 9.0, 2.0, 0), (1, 5.0, 8.0, 9.7, 9.0, 2.0, 0),
                 (1, 5.0, 8.0, 9.7, 9.0, 2.0, 1), (0, math.inf, 9.7, 9.7, 9.7, 0.0, 0)):
        g, s = shift_decision(*case)
        gs, ss = f(case)
        assert float(gs) == pytest.approx(float(g)) and float(ss) == pytest.approx(float(s))
    # hysteresis: speed between the thresholds keeps the gear
    assert float(shift_decision(0, 10, 9.2, 9.7, 9.0, 0)[0]) == 0
    assert float(shift_decision(1, 10, 9.2, 9.7, 9.0, 0)[0]) == 1
    # a shift in progress blocks the next one
    assert float(shift_decision(1, 10, 5.0, 9.7, 9.0, 0, busy=1)[0]) == 1


def test_thresholds_expr_equals_thresholds_and_takes_symbolic_tables():
    m = ShiftMap(accel_breakpoints_mps2=(0.0, 0.5, 1.0), upshift_speed_mps=(8.0, 10.0, 12.0),
                 downshift_speed_mps=(7.0, 9.0, 11.0))
    a = np.linspace(-1, 2, 31)
    up, dn = m.thresholds(a)
    (up2,), (dn2,) = m.thresholds_expr(a)
    np.testing.assert_allclose(up2, up, atol=1e-12)
    np.testing.assert_allclose(dn2, dn, atol=1e-12)
    vec = ca.SX.sym("v", m.parameter_vector().size)
    x = ca.SX.sym("a")
    (u_e,), (d_e,) = m.thresholds_expr(x, vec)
    f = ca.Function("f", [x, vec], [u_e, d_e])
    for av in a:
        u, d = f(av, m.parameter_vector())
        assert float(u) == pytest.approx(np.interp(av, (0, 0.5, 1), (8, 10, 12)), abs=1e-12)
        assert float(d) == pytest.approx(np.interp(av, (0, 0.5, 1), (7, 9, 11)), abs=1e-12)


def test_thesis_shift_map():
    m = ShiftMap.thesis()
    assert m.upshift_speed_mps[0][0] * 3.6 == pytest.approx(35.0)
    assert m.downshift_speed_mps[0][0] * 3.6 == pytest.approx(35.0)
    assert m.shift_time_s == pytest.approx(0.5)
    assert m.min_time_in_gear_s == pytest.approx(MIN_TIME_IN_GEAR_S)


def test_overlapping_thresholds_are_named():
    with pytest.raises(ConfigError, match=r"overlap at breakpoint 1 .*downshift 40.00 km/h > upshift 36.00 km/h"):
        ShiftMap(accel_breakpoints_mps2=(0.0, 1.0), upshift_speed_mps=(10.0, 10.0),
                 downshift_speed_mps=(9.0, 40 / 3.6))


def _random_split(seed: int) -> SplitMap:
    rng = np.random.default_rng(seed)
    return SplitMap(force_breakpoints_n=(-2e4, 0.0, 1e4, 3e4), speed_breakpoints_mps=(0.0, 8.0, 20.0),
                    front_share=rng.uniform(0, 1, (4, 3)), mode=rng.integers(0, 3, (4, 3)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_split_lookup_expr_equals_lookup(seed):
    m = _random_split(seed)
    rng = np.random.default_rng(seed + 10)
    f = np.r_[rng.normal(0, 2e4, 400), [-2e4, 0.0, 5e3, 2e4, 4e4]]  # includes breakpoints and midpoints
    v = np.r_[rng.uniform(-1, 30, 400), [0.0, 4.0, 8.0, 14.0, 20.0]]
    for a, b in zip(m.lookup(f, v), m.lookup_expr(f, v)):
        np.testing.assert_allclose(b, a, atol=1e-12)
    fs, vs, vec = ca.SX.sym("f"), ca.SX.sym("v"), ca.SX.sym("m", m.parameter_vector().size)
    g = ca.Function("g", [fs, vs, vec], list(m.lookup_expr(fs, vs, vec)))
    ref = m.lookup(f[:50], v[:50])
    for i in range(50):
        out = g(f[i], v[i], m.parameter_vector())
        for j in range(3):
            assert float(out[j]) == pytest.approx(float(ref[j][i]), abs=1e-12)


def test_equal_split_and_modes():
    share, on_f, on_r = SplitMap.equal().lookup_expr(np.array([-1e4, 0, 5e4]), np.array([0, 10, 20]))
    np.testing.assert_allclose(share, 0.5)
    np.testing.assert_allclose(on_f, 1.0)
    np.testing.assert_allclose(on_r, 1.0)
    m = SplitMap(force_breakpoints_n=(0.0, 1e4), speed_breakpoints_mps=(0.0,), front_share=((0.3,), (0.7,)),
                 mode=((MODE_REAR,), (MODE_FRONT,)))
    s, f, r = m.lookup_expr(np.array([1e3, 9e3]), np.array([5.0, 5.0]))
    np.testing.assert_allclose(s, [0.0, 1.0])
    np.testing.assert_allclose(f, [0.0, 1.0])
    np.testing.assert_allclose(r, [1.0, 0.0])
    assert MODE_BOTH == 0


def test_split_share_outside_unit_interval_is_named():
    msg = r"front_share 1.2 at row 0, column 1 \(force 0 N, speed 36 km/h\) is outside \[0, 1\]"
    with pytest.raises(ConfigError, match=msg):
        SplitMap(force_breakpoints_n=(0.0,), speed_breakpoints_mps=(0.0, 10.0), front_share=((0.5, 1.2),),
                 mode=((0, 0),))


def test_maps_round_trip_through_dicts():
    m = ShiftMap(accel_breakpoints_mps2=(0.0, 1.0), upshift_speed_mps=(10.0, 12.0), downshift_speed_mps=(9.0, 11.0),
                 min_time_in_gear_s=3.0, shift_time_s=0.4, name="x")
    m2 = ShiftMap.from_dict(m.to_dict())
    np.testing.assert_allclose(m2.parameter_vector(), m.parameter_vector(), rtol=1e-12)
    s = _random_split(4)
    s2 = SplitMap.from_dict(s.to_dict())
    np.testing.assert_allclose(s2.parameter_vector(), s.parameter_vector(), rtol=1e-12)


def test_load_controllers(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[shift_map]\nupshift_speed_kmh = [36.0]\ndownshift_speed_kmh = [30.0]\nmin_time_in_gear_s = 2\n'
                 '[split_map]\nforce_breakpoints_n = [0.0, 20000.0]\nspeed_breakpoints_kmh = [0.0]\n'
                 'front_share = [[0.2], [0.5]]\nmode = [[2], [0]]\n')
    c = load_controllers(p)
    assert c["shift_map"].upshift_speed_mps[0][0] == pytest.approx(10.0)
    assert c["split_map"].shape == (2, 1)
    p.write_text('[shift_map]\nupshift_speed_kmh = [30.0]\ndownshift_speed_kmh = [36.0]\n')
    with pytest.raises(ConfigError, match="overlap"):
        load_controllers(p)
    p.write_text('[shift_map]\nupshift_sped_kmh = [30.0]\n')
    with pytest.raises(ConfigError, match="did you mean 'upshift_speed_kmh'"):
        load_controllers(p)
    p.write_text('[split_mao]\n')
    with pytest.raises(ConfigError, match="did you mean 'split_map'"):
        load_controllers(p)
    with pytest.raises(ConfigError, match="does not exist"):
        load_controllers(tmp_path / "missing.toml")


# --- N gears ------------------------------------------------------------------------------------------

def _reference_n_gears(up, dn, t_min, v, dt, gear0=0):
    """The N-gear rule written out (hand calculation): skip up across every consecutive boundary exceeded,
    else down across every consecutive boundary not reached, only after t_min in gear."""
    B = len(up)
    g, t_in, out = gear0, math.inf, []
    for k in range(len(v)):
        if t_in >= t_min:
            new = g
            while new < B and v[k] > up[new][k]:
                new += 1
            if new == g:
                while new > 0 and v[k] < dn[new - 1][k]:
                    new -= 1
            if new != g:
                g, t_in = new, 0.0
        out.append(g)
        t_in += dt
    return np.array(out)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), t_min=st.sampled_from([0.0, 1.0, 3.0]), nb=st.sampled_from([2, 3]))
def test_n_gear_sequence_follows_the_rule(seed, t_min, nb):
    rng = np.random.default_rng(seed)
    base = np.sort(rng.uniform(4.0, 25.0, nb))
    up = [(base[b] + 1.0, base[b] + 2.0) for b in range(nb)]
    dn = [(base[b] - 1.0, base[b] - 0.5) for b in range(nb)]
    m = ShiftMap(accel_breakpoints_mps2=(-0.5, 0.5), upshift_speed_mps=up, downshift_speed_mps=dn,
                 min_time_in_gear_s=t_min)
    assert m.n_gears == nb + 1
    v = np.abs(np.cumsum(rng.normal(0, 1.5, 400))) + 2.0
    a = np.gradient(v)
    U = [np.interp(a, (-0.5, 0.5), u) for u in up]
    D = [np.interp(a, (-0.5, 0.5), d) for d in dn]
    np.testing.assert_array_equal(m.gear_sequence(v, a, 1.0), _reference_n_gears(U, D, t_min, v, 1.0))


def test_n_gear_shift_decision_symbolic_equals_numeric():
    syms = ca.SX.sym("s", 10)
    f = ca.Function("f", [syms], list(shift_decision(syms[0], syms[1], syms[2], [syms[3], syms[4], syms[5]],
                                                     [syms[6], syms[7], syms[8]], syms[9])))
    rng = np.random.default_rng(5)
    for _ in range(200):
        gear = float(rng.integers(0, 4))
        up = np.sort(rng.uniform(5, 25, 3))
        dn = up - rng.uniform(0, 3, 3)
        case = [gear, float(rng.choice([0.5, 5.0])), float(rng.uniform(0, 30)), *up, *dn, 2.0]
        g, s = shift_decision(case[0], case[1], case[2], list(up), list(dn), 2.0)
        gs, ss = f(case)
        assert float(gs) == pytest.approx(float(g)) and float(ss) == pytest.approx(float(s))
    # skip shifts: first gear at 30 m/s above every upshift speed goes to fourth
    assert float(shift_decision(0, 10, 30.0, [5, 10, 20], [4, 9, 19], 0)[0]) == 3
    assert float(shift_decision(3, 10, 1.0, [5, 10, 20], [4, 9, 19], 0)[0]) == 0
    assert float(shift_decision(3, 1.0, 1.0, [5, 10, 20], [4, 9, 19], 2.0)[0]) == 3  # too soon


def test_n_gear_map_round_trip_and_grade_gain():
    m = ShiftMap(accel_breakpoints_mps2=(0.0, 1.0), upshift_speed_mps=[(8.0, 9.0), (15.0, 16.0)],
                 downshift_speed_mps=[(7.0, 8.0), (14.0, 15.5)], grade_gain_mps=(10.0, 20.0), min_time_in_gear_s=3)
    m2 = ShiftMap.from_dict(m.to_dict())
    np.testing.assert_allclose(m2.parameter_vector(), m.parameter_vector(), rtol=1e-12)
    # 2 % uphill: thresholds + gain × 0.02 (hand calculation)
    up, dn = m.boundary_thresholds(np.array([0.5]), 0.02)
    np.testing.assert_allclose(up[:, 0], [8.5 + 0.2, 15.5 + 0.4], atol=1e-12)
    np.testing.assert_allclose(dn[:, 0], [7.5 + 0.2, 14.75 + 0.4], atol=1e-12)
    vec = ca.SX.sym("v", m.parameter_vector().size)
    x, th = ca.SX.sym("a"), ca.SX.sym("g")
    ue, de = m.thresholds_expr(x, vec, th)
    f = ca.Function("f", [x, th, vec], [ca.vertcat(*ue), ca.vertcat(*de)])
    u2, d2 = f(0.5, 0.02, m.parameter_vector())
    np.testing.assert_allclose(np.asarray(u2).ravel(), up[:, 0], atol=1e-12)
    np.testing.assert_allclose(np.asarray(d2).ravel(), dn[:, 0], atol=1e-12)
    with pytest.raises(ConfigError, match="boundary 2"):
        ShiftMap(accel_breakpoints_mps2=(0.0,), upshift_speed_mps=[(8.0,), (15.0,)],
                 downshift_speed_mps=[(7.0,), (16.0,)])


def test_regen_enable_from_gears_by_hand():
    from optikit.controllers import regen_enable_from_gears

    # 1 s steps, shifts into steps 2 and 6; 0.5 s interruption: half of each of those steps
    g = [0, 0, 1, 1, 1, 1, 0, 0]
    np.testing.assert_allclose(regen_enable_from_gears(g, 1.0, 0.5), [1, 1, 0.5, 1, 1, 1, 0.5, 1])
    # 1.5 s interruption with 1 s steps: the shift step and half of the next
    np.testing.assert_allclose(regen_enable_from_gears(g, 1.0, 1.5), [1, 1, 0, 0.5, 1, 1, 0, 0.5])
    # 0.5 s steps, 1.2 s: two whole steps and 0.2 / 0.5 of the third
    np.testing.assert_allclose(regen_enable_from_gears([0, 1, 1, 1, 1], 0.5, 1.2), [1, 0, 0, 0.6, 1])


def test_map_costs_compiled_equals_a_hand_loop():
    """MapCosts (the compiled rule and cost) against a plain loop over steps for random 3-gear maps."""
    from optikit.controllers.synthesis import MapCosts

    rng = np.random.default_rng(11)
    n = 500
    v = np.abs(np.cumsum(rng.normal(0, 1.2, n))) + 1.0
    a = np.gradient(v)
    grade = rng.normal(0, 0.02, n)
    dt = np.ones(n)
    om = rng.uniform(0.5, 1.5, n)
    bp = (-0.5, 0.0, 0.5)
    mc = MapCosts(v, a, grade, dt, [0, 250], om, bp, 3)
    C = rng.random((3, n)) * 100
    S = rng.random((3, n)) * 10
    C[1, 40] = np.inf
    mc.set_costs(C, S)
    maps = []
    for _ in range(6):
        base = np.sort(rng.uniform(4, 20, 2))
        up = [base[b] + rng.uniform(0.5, 2, 3) for b in range(2)]
        dn = [up[b] - rng.uniform(0, 2, 3) for b in range(2)]
        maps.append(ShiftMap(bp, up, np.clip(dn, 0, None), grade_gain_mps=rng.normal(0, 20, 2),
                             min_time_in_gear_s=float(rng.choice([0.0, 2.0, 4.0]))))
    obj, shifts = mc.evaluate(np.array([mc.vector(m) for m in maps]))
    for m, o, s in zip(maps, obj, shifts):
        total, count = 0.0, 0
        for a_, b_ in ((0, 250), (250, n)):
            g = m.gear_sequence(v[a_:b_], a[a_:b_], 1.0, grade=grade[a_:b_])
            prev = np.concatenate([[0], g[:-1]])
            k = np.arange(a_, b_)
            total += float(np.sum(om[k] * (C[g, k] + (g != prev) * S[g, k])))
            count += int(np.sum(g != prev))
        if np.isinf(total):
            assert np.isinf(o)
        else:
            assert o == pytest.approx(total, rel=1e-12)
        assert s == count


# --- route preview ------------------------------------------------------------------------------------

def test_time_to_slowdown_by_hand():
    """The time to the start of the reference's deceleration to a level, by hand on a short trace: cruise at
    10 m/s, falls from t = 4 s (10, 8, 6, 3, 0 at t = 4..8), stands, drives off and cruises at 4 m/s."""
    t = np.arange(13.0)
    v = np.array([10, 10, 10, 10, 10, 8, 6, 3, 0, 0, 2, 4, 4], float)
    at = np.array([0.0, 2.5, 4.0, 5.5, 7.9, 8.0, 10.0, 12.0])
    out = time_to_slowdown_s(t, v, at, levels_mps=(1e-3, 5.0))
    # to a standstill: the falling run ending at t = 8 starts at t = 4; 0 once it has begun; the standing sample
    # at t = 9 ends a run of its own (t = 9, not falling); no stop after t = 9
    np.testing.assert_allclose(out[0], [4.0, 1.5, 0.0, 0.0, 0.0, 1.0, 1e9, 1e9], atol=1e-12)
    # to 5 m/s: the first sample at or below it after each time is t = 7 (3 m/s) for t < 7, the run starts at
    # t = 4; from t = 7.9: t = 8 (same run); from t = 8 and 10 the next sample (standing, rising: runs of their
    # own), from 12 none
    np.testing.assert_allclose(out[1], [4.0, 1.5, 0.0, 0.0, 0.0, 1.0, 1.0, 1e9], atol=1e-12)


def test_preview_map_downshifts_before_the_deceleration():
    """A map whose thresholds alone stay in second gear (upshift 5, downshift 1 m/s) with a preview of 3 s at
    its braking downshift speed (1 m/s at the lowest breakpoint) raised to 20 m/s: it shifts down 3 s before the
    reference starts falling to 1 m/s, not while it falls; the forward simulator's rule on the same reference
    decides the same (the preview rows of its reference)."""
    m = ShiftMap(accel_breakpoints_mps2=(-1.0, 1.0), upshift_speed_mps=(5.0, 5.0), downshift_speed_mps=(1.0, 1.0),
                 preview_time_s=(3.0,), preview_speed_mps=(20.0,))
    assert m.has_preview and m.preview_levels_mps == pytest.approx((1.0,))
    v_ref = np.r_[np.linspace(0, 10, 11), np.full(20, 10.0), np.linspace(10, 0, 11)[1:], np.zeros(3)]
    t = np.arange(v_ref.size, dtype=float)
    vm, a, dt = 0.5 * (v_ref[1:] + v_ref[:-1]), np.diff(v_ref), np.ones(v_ref.size - 1)
    g = m.gear_sequence(vm, a, dt)
    # the deceleration starts at sample 30 (10 m/s at t = 30, 9 m/s at t = 31); steps start at t = k
    k_dn = int(np.flatnonzero(np.diff(g) < 0)[0]) + 1
    assert g[5] == 1  # up at 5 m/s while accelerating
    assert 30 - 3 < k_dn < 30  # the preview's 3 s before the fall begins (a step starting within it)
    assert np.all(g[k_dn:] == 0)  # no shift while braking
    # the step data's preview times equal the reference's (the backward model sees what the forward one sees)
    np.testing.assert_allclose(step_time_to_slowdown_s(vm, a, dt), time_to_slowdown_s(t, v_ref, t[:-1]), atol=1e-9)
    # symbolic thresholds with the preview rows equal the numeric ones
    tl = step_time_to_slowdown_s(vm, a, dt)
    up, dn = m.boundary_thresholds(a, 0.0, tl)
    vec = ca.SX.sym("m", m.parameter_vector().size)
    xs, rows = ca.SX.sym("a"), ca.SX.sym("t", tl.shape[0])
    ue, de = m.thresholds_expr(xs, vec, 0.0, [rows[j] for j in range(tl.shape[0])])
    f = ca.Function("f", [xs, rows, vec], [ue[0], de[0]])
    for k in range(0, a.size, 3):
        u, d = f(a[k], tl[:, k], m.parameter_vector())
        assert float(u) == pytest.approx(up[0, k], abs=1e-12) and float(d) == pytest.approx(dn[0, k], abs=1e-12)
    m2 = ShiftMap.from_dict(m.to_dict())
    np.testing.assert_allclose(m2.parameter_vector(), m.parameter_vector(), rtol=1e-12)


def test_map_costs_with_preview_equal_a_hand_loop():
    """MapCosts (compiled) with previews on against the shift rule run step by step (gear_sequence)."""
    rng = np.random.default_rng(7)
    v_ref = np.clip(np.r_[0.0, np.cumsum(rng.normal(0, 1.0, 400))], 0, None)
    v_ref[rng.integers(50, 390, 6)] = 0.0  # some stops
    vm, a = 0.5 * (v_ref[1:] + v_ref[:-1]), np.diff(v_ref)
    n = vm.size
    dt, grade, om = np.ones(n), np.zeros(n), rng.uniform(0.5, 1.5, n)
    bp = (-0.5, 0.5)
    mc = MapCosts(vm, a, grade, dt, [0], om, bp, 2)
    C, S = rng.random((2, n)) * 100, rng.random((2, n)) * 10
    mc.set_costs(C, S)
    maps = [ShiftMap(bp, (6.0, 7.0), (3.0 + 0.5 * i, 4.0), min_time_in_gear_s=2.0, preview_time_s=(2.0 * i,),
                     preview_speed_mps=(9.0,)) for i in range(4)]
    obj, _ = mc.evaluate(np.array([mc.vector(m) for m in maps]))
    for m, o in zip(maps, obj):
        g = m.gear_sequence(vm, a, 1.0)
        prev = np.concatenate([[0], g[:-1]])
        k = np.arange(n)
        assert o == pytest.approx(float(np.sum(om * (C[g, k] + (g != prev) * S[g, k]))), rel=1e-12)


def test_time_to_slowdown_counts_the_braking_before_the_fall_by_hand():
    """With the braking intervals given, the falling run starts at the first sample of the braking that leads into
    it: the trace of :func:`test_time_to_slowdown_by_hand` braked at constant speed over t = 2..4 (a descent) and
    while it falls (t = 4..8); braking at t = 0..1 that a non-braking interval separates from the fall, and at the
    end (t = 11..12), change nothing."""
    t = np.arange(13.0)
    v = np.array([10, 10, 10, 10, 10, 8, 6, 3, 0, 0, 2, 4, 4], float)
    at = np.array([0.0, 2.5, 4.0, 5.5, 7.9, 8.0, 10.0, 12.0])
    braking = np.zeros(12)
    braking[[0, 2, 3, 4, 5, 6, 7, 11]] = 1.0  # interval i runs from sample i to sample i + 1
    out = time_to_slowdown_s(t, v, at, levels_mps=(1e-3, 5.0), braking=braking)
    # the run ending at t = 8 now starts at t = 2 (interval 1 does not brake); 0 from t = 2 on
    np.testing.assert_allclose(out[0], [2.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1e9, 1e9], atol=1e-12)
    np.testing.assert_allclose(out[1], [2.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1e9], atol=1e-12)
    # no braking anywhere: the falling runs alone (the figures of test_time_to_slowdown_by_hand)
    np.testing.assert_allclose(time_to_slowdown_s(t, v, at, levels_mps=(1e-3,), braking=np.zeros(12))[0],
                               [4.0, 1.5, 0.0, 0.0, 0.0, 1.0, 1e9, 1e9], atol=1e-12)


def _two_stage_stop():
    """Reference (1 s samples): 0 → 10 m/s in 10 s, 20 s at 10 m/s, braked 10 → 7 m/s (samples 30-33), 2 s at
    7 m/s without braking, braked 7 → 0 (samples 35-42), 3 s standing; the steps' mean speed, acceleration, length
    and braking flag (1 on the braked steps 30-32 and 35-41)."""
    v_ref = np.r_[np.linspace(0, 10, 11), np.full(19, 10.0), [10.0, 9.0, 8.0, 7.0, 7.0, 7.0],
                  np.linspace(7, 0, 8)[1:], np.zeros(3)]
    vm, a = 0.5 * (v_ref[1:] + v_ref[:-1]), np.diff(v_ref)
    braking = np.zeros(vm.size)
    braking[[30, 31, 32, *range(35, 42)]] = 1.0
    return v_ref, vm, a, np.ones(vm.size), braking


def test_braking_hold_keeps_the_gear_while_braking_by_hand():
    """A map that stays in second gear by its thresholds (up 5, down 1 m/s) with a preview of 5 s raising them to
    20 m/s before the final fall to 1 m/s (it begins at sample 35: T = 35 - k < 5 on the steps k = 31..35): without
    the hold it shifts down at step 31, while braking (mean 8.5 m/s); with a floor of 4 m/s it holds second gear on
    the braked steps 31-32 (8.5, 7.5 m/s > 4) and shifts down on step 33, at 7 m/s without braking.  A floor below
    the map's own threshold (0.5 < 1 m/s) leaves that threshold in force while braking (no raise): down on step 33
    too.  The hold's thresholds are the same symbolically."""
    v_ref, vm, a, dt, braking = _two_stage_stop()
    kw = dict(accel_breakpoints_mps2=(-1.0, 1.0), upshift_speed_mps=(5.0, 5.0), downshift_speed_mps=(1.0, 1.0),
              preview_time_s=(5.0,), preview_speed_mps=(20.0,))
    free, held = ShiftMap(**kw), ShiftMap(**kw, brake_floor_speed_mps=(4.0,))
    low = ShiftMap(**kw, brake_floor_speed_mps=(0.5,))
    assert held.has_braking_hold and not free.has_braking_hold
    first_down = [int(np.flatnonzero(np.diff(m.gear_sequence(vm, a, dt, braking=braking)) < 0)[0]) + 1
                  for m in (free, held, low)]
    assert first_down == [31, 33, 33]
    g = held.gear_sequence(vm, a, dt, braking=braking)
    assert g[10] == 1 and np.all(g[33:] == 0)
    # the thresholds by hand: braked step 32 (preview on) capped at the floor, step 33 (not braked) raised
    tl = step_time_to_slowdown_s(vm, a, dt, braking)
    # the backward steps' preview equals the one of the reference samples the forward simulator reads
    t = np.arange(v_ref.size, dtype=float)
    np.testing.assert_allclose(tl, time_to_slowdown_s(t, v_ref, t[:-1], braking=braking), atol=1e-9)
    up, dn = held.boundary_thresholds(a, 0.0, tl, braking)
    assert dn[0, 32] == pytest.approx(4.0, abs=1e-12) and up[0, 32] == pytest.approx(20.0, abs=1e-12)
    assert dn[0, 33] == pytest.approx(20.0, abs=1e-12)  # not braking: the preview's raise
    assert dn[0, 20] == pytest.approx(1.0, abs=1e-12)  # no preview, braking or not: the map's own
    vec = ca.SX.sym("m", held.parameter_vector().size)
    xs, rows, br = ca.SX.sym("a"), ca.SX.sym("t", tl.shape[0]), ca.SX.sym("b")
    ue, de = held.thresholds_expr(xs, vec, 0.0, [rows[j] for j in range(tl.shape[0])], br)
    f = ca.Function("f", [xs, rows, br, vec], [ue[0], de[0]])
    for k in range(a.size):
        u, d = f(a[k], tl[:, k], braking[k], held.parameter_vector())
        assert float(u) == pytest.approx(up[0, k], abs=1e-12) and float(d) == pytest.approx(dn[0, k], abs=1e-12)
    m2 = ShiftMap.from_dict(held.to_dict())
    np.testing.assert_allclose(m2.parameter_vector(), held.parameter_vector(), rtol=1e-12)


def test_upshift_preview_skips_a_burst_by_hand():
    """An upshift-only horizon of 4 s: a burst 0 → 8 m/s (1 m/s²) straight into a stop shifts up at step 5
    (mean 5.5 m/s > 5) without it and not at all with it (the fall begins at sample 8: steps 5-7 start within 4 s
    of it); the downshift threshold stays the map's own (1 m/s)."""
    v_ref = np.r_[np.linspace(0, 8, 9), np.linspace(8, 0, 9)[1:], np.zeros(3)]
    vm, a, dt = 0.5 * (v_ref[1:] + v_ref[:-1]), np.diff(v_ref), np.ones(v_ref.size - 1)
    kw = dict(accel_breakpoints_mps2=(-1.0, 1.0), upshift_speed_mps=(5.0, 5.0), downshift_speed_mps=(1.0, 1.0),
              preview_speed_mps=(20.0,))
    plain, burst = ShiftMap(**kw), ShiftMap(**kw, preview_up_time_s=(4.0,))
    assert burst.has_preview
    g0 = plain.gear_sequence(vm, a, dt)
    assert int(np.flatnonzero(g0)[0]) == 5
    assert np.all(burst.gear_sequence(vm, a, dt) == 0)
    _, dn = burst.boundary_thresholds(a, 0.0, step_time_to_slowdown_s(vm, a, dt))
    np.testing.assert_allclose(dn[0], 1.0, atol=1e-12)


def test_map_costs_with_braking_hold_equal_a_hand_loop():
    """MapCosts (compiled) with previews, upshift horizons and braking holds against the shift rule run step by
    step (gear_sequence with the same braking flags)."""
    rng = np.random.default_rng(8)
    v_ref = np.clip(np.r_[0.0, np.cumsum(rng.normal(0, 1.0, 400))], 0, None)
    v_ref[rng.integers(50, 390, 6)] = 0.0
    vm, a = 0.5 * (v_ref[1:] + v_ref[:-1]), np.diff(v_ref)
    n = vm.size
    braking = (a < -0.3).astype(float)
    dt, grade, om = np.ones(n), np.zeros(n), rng.uniform(0.5, 1.5, n)
    bp = (-0.5, 0.5)
    mc = MapCosts(vm, a, grade, dt, [0, 200], om, bp, 2, braking=braking)
    C, S = rng.random((2, n)) * 100, rng.random((2, n)) * 10
    mc.set_costs(C, S)
    maps = [ShiftMap(bp, (6.0, 7.0), (3.0 + 0.5 * i, 4.0), min_time_in_gear_s=2.0, preview_time_s=(2.0 * i,),
                     preview_speed_mps=(9.0,), preview_up_time_s=(3.0 * (i % 2),),
                     brake_floor_speed_mps=(1.5 * i,)) for i in range(4)]
    obj, _ = mc.evaluate(np.array([mc.vector(m) for m in maps]))
    for m, o in zip(maps, obj):
        total = 0.0
        for a_, b_ in ((0, 200), (200, n)):
            g = m.gear_sequence(vm[a_:b_], a[a_:b_], 1.0, braking=braking[a_:b_])
            prev = np.concatenate([[0], g[:-1]])
            k = np.arange(a_, b_)
            total += float(np.sum(om[k] * (C[g, k] + (g != prev) * S[g, k])))
        assert o == pytest.approx(total, rel=1e-12)


def test_vecto_rule_on_a_vecto_truck_backward_and_forward():
    """The one VECTO rule on the E2 truck's motor maps: its polygon from the full-load table by hand, the
    backward model's default controls of a VECTO truck are the rule's gears, and the forward simulator runs the
    same rule (a VECTO truck's default) with the energy within 0.5 % of the backward model's."""
    pr = load_problem(GENERIC_E2_JOB)
    rule = default_shift_map(pr)
    assert isinstance(rule, VectoAMTShift) and rule.shift_time_s == pytest.approx(1.0)  # the .vgbx's TracInt
    m = BackwardModel(pr)
    P, truck, rear, front, mass = m.parameter_sets(m.parameter_vector())
    poly = vecto_amt.polygon(rule, rear.motor)
    mm = rear.motor.motor.motor
    # by hand from the table: 1.1 × the largest drive torque at n_dsMax, 0.98 × the curve down to n_dsMin
    assert poly["t"][0] == pytest.approx(1.1 * float(np.max(mm.drive_torque.y)), rel=1e-12)
    assert poly["w"][0] == pytest.approx(poly["omega_rated"], rel=1e-12)
    w_min = poly["w"][len(poly["w"]) // 2 - 1]
    assert w_min == pytest.approx(0.1 * poly["omega_rated"], rel=1e-12)
    assert poly["t"][len(poly["w"]) // 2 - 1] == pytest.approx(0.98 * float(motor_map.max_torque_nm(mm, w_min)),
                                                                rel=1e-12)
    assert poly["n_up"] == pytest.approx(0.9 * mm.max_speed_rad_s, rel=1e-12)
    cyc = load_problem_cycle(pr, "vecto_urban_delivery").head(900)
    ctrl = controls_for(m, cyc)
    np.testing.assert_array_equal(ctrl[C.gear], rule.gears_for(m, cyc, ctrl=ctrl))
    b = simulate(pr, cyc, timeseries=False)
    f = fsim(pr, cyc, timeseries=False)
    assert abs(f.summary["kwh_per_km"] / b.summary["kwh_per_km"] - 1.0) < 0.005
