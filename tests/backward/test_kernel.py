"""The compiled cycle kernel (optikit.backward.kernel): against CasADi's mapaccum, closed forms, AD vs FD."""

import os
import subprocess
import sys
import textwrap
import warnings

import casadi as ca
import numpy as np
import pytest

from optikit import _codegen
from optikit.backward import OUTPUTS, BackwardModel
from optikit.backward.kernel import CycleKernel
from optikit.backward.model import DATA_ROWS
from optikit.config import default_problem, problem_from_dict
from optikit.data.catalog import load_cycle
from optikit.errors import ConfigError

DT_ROW = DATA_ROWS.index("dt_s")
INFEASIBLE = OUTPUTS.index("infeasible")
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

needs_cc = pytest.mark.skipif(not _codegen.jit_available(), reason="no C compiler on this machine")


def _x0(model):
    """Initial carried state of the model (SoC first)."""
    if hasattr(model, "initial_state"):
        return np.asarray(model.initial_state(), dtype=float).ravel()
    x0 = np.zeros(model.step_function.numel_in(0))
    x0[0] = model.problem.battery.soc_initial
    return x0


def _case(layout="single", duration_s=None, smooth_eps=0.0):
    pt = {"layout": layout}
    if layout == "dual":
        pt.update(motor="elfa-160", inverter="skim304gd12t4d")
    problem = default_problem() if layout == "single" else problem_from_dict({"powertrain": pt})
    model = BackwardModel(problem, smooth_eps=smooth_eps)
    cycle = load_cycle("carculator_truck40t_urban_delivery")
    if duration_s is not None:
        cycle = cycle.head(duration_s)
    data = model.cycle_data(cycle)
    ctrl = model.default_controls(data.shape[1])
    if model.two_speed:  # use the second gear above 35 km/h, so both ratios are exercised
        ctrl[0] = (data[0] > 35 / 3.6).astype(float)
    return model, cycle, data, ctrl, model.parameter_vector(), _x0(model)


def _kernel(model, **kw):
    return CycleKernel(model.step_function, dt_row=DT_ROW, count_rows=(INFEASIBLE,), name="bwd_test", **kw)


def _mapaccum_reference(model, x0, data, ctrl, p):
    """Today's path, built here: the step under CasADi's mapaccum in the VM, totals Y·dt in numpy."""
    n = data.shape[1]
    xs, Y = model.step_function.mapaccum("ref", n)(x0, data, ctrl, np.tile(p[:, None], (1, n)))
    Y = np.asarray(Y)
    return Y, Y @ data[DT_ROW], np.asarray(xs)[:, -1]


def _close(a, b, rtol):
    """|a - b| <= rtol |b|, elementwise, with the scale of each row for entries near zero."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    scale = np.max(np.abs(b), axis=-1, keepdims=True) if b.ndim > 1 else np.abs(b)
    np.testing.assert_array_less(np.abs(a - b), rtol * np.maximum(np.abs(b), 1e-3 * scale) + 1e-300)


# ----------------------------------------------------------------------
# A toy step with closed-form results
# ----------------------------------------------------------------------
def _toy_step():
    """x_next = x + dt u; y = (x_next, p0 d0, [d0 > 1.5], x_next - x); data (d0, dt), ctrl (u), p (p0)."""
    x = ca.SX.sym("x")
    d = ca.SX.sym("data", 2)
    u = ca.SX.sym("ctrl", 1)
    p = ca.SX.sym("p", 1)
    xn = x + d[1] * u
    y = ca.vertcat(xn, p * d[0], ca.if_else(d[0] > 1.5, 1.0, 0.0), xn - x)
    return ca.Function("toy", [x, d, u, p], [xn, y])


def _toy_data(n):
    return np.vstack([np.arange(n, dtype=float), np.ones(n)]), np.ones((1, n))


def _toy_expected(n, x0, p0):
    """Closed form with dt = 1, u = 1: x_k = x0 + k + 1, so Σ x_k = n x0 + n(n+1)/2; Σ p0 k = p0 n(n-1)/2."""
    return (np.array([n * x0 + n * (n + 1) / 2, p0 * n * (n - 1) / 2, max(n - 2, 0), n]), x0 + n, max(n - 2, 0))


@pytest.mark.parametrize("n", [1, 2, 3, 10, 13])
@pytest.mark.parametrize("jit", [True, False])
def test_toy_step_closed_form(n, jit):
    """Cycles of 1 step and of N not a multiple of the chunk length, compiled and in the VM."""
    if jit and not _codegen.jit_available():
        pytest.skip("no C compiler")
    k = CycleKernel(_toy_step(), dt_row=1, count_rows=(2,), name="toy_test", chunk_steps=4, jit=jit)
    data, ctrl = _toy_data(n)
    tot, x_end, cnt = _toy_expected(n, 0.25, 3.0)
    for ts in (True, False):
        r = k.run([0.25], data, ctrl, [3.0], timeseries=ts)
        np.testing.assert_allclose(r.totals, tot, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(r.x_end, [x_end], rtol=1e-15)
        assert r.counts.tolist() == [cnt]
        if ts:
            np.testing.assert_allclose(r.Y[:, 0], 0.25 + np.arange(1, n + 1), rtol=1e-15)
        else:
            assert r.Y is None
    Ys, ts_, xe = k.symbolic(n)(0.25, data, ctrl, 3.0)
    assert Ys.shape == (4, n)
    np.testing.assert_allclose(np.asarray(ts_).ravel(), tot, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(float(xe), x_end, rtol=1e-15)


def test_padding_rule():
    """The backward step leaves the state unchanged at dt = 0 (any state, controls); a bad step is caught."""
    model, _, data, ctrl, p, x0 = _case(duration_s=60)
    k = _kernel(model)
    for soc in (0.2, 0.5, 0.899, 0.95):
        x = x0.copy()
        x[0] = soc
        for c in (ctrl[:, 0], ctrl[:, -1], np.ones(ctrl.shape[0])):
            assert k.padding_error(x, p, c) == 0.0
    x = ca.SX.sym("x")
    d = ca.SX.sym("data", 2)
    bad = ca.Function("bad", [x, d, ca.SX.sym("u"), ca.SX.sym("p")], [x + 1.0, x])
    kb = CycleKernel(bad, dt_row=1, name="bad_test", jit=False)
    assert kb.padding_error([0.0], [0.0]) == pytest.approx(1.0, abs=0)


def test_padding_in_the_symbolic_cycle_changes_nothing():
    """N = L + 1: the last chunk is one real step and L - 1 padding steps; x_end and totals as the C loop."""
    model, _, data, ctrl, p, x0 = _case(duration_s=40)
    k = CycleKernel(model.step_function, dt_row=DT_ROW, name="bwd_pad_test", chunk_steps=data.shape[1] - 1)
    r = k.run(x0, data, ctrl, p)
    Y, tot, xe = k.symbolic(data.shape[1])(x0, data, ctrl, p)
    np.testing.assert_allclose(np.asarray(xe).ravel(), r.x_end, rtol=1e-15)
    _close(np.asarray(tot).ravel(), r.totals, 1e-13)


# ----------------------------------------------------------------------
# The backward model's step on a real cycle
# ----------------------------------------------------------------------
@needs_cc
@pytest.mark.parametrize("layout", ["single", "two-speed", "dual"])
def test_kernel_equals_mapaccum_on_real_cycle(layout):
    """Every output of every step, every total, SoC and the infeasible count to 1e-12 (3 412 steps)."""
    model, cycle, data, ctrl, p, x0 = _case(layout)
    k = _kernel(model)
    assert k.backend == "c-loop"
    r = k.run(x0, data, ctrl, p)
    Y, tot, x_end = _mapaccum_reference(model, x0, data, ctrl, p)
    assert r.Y.shape == (data.shape[1], len(OUTPUTS)) and r.Y.flags.c_contiguous
    _close(r.Y.T, Y, 1e-12)
    _close(r.totals, tot, 1e-12)
    _close(r.x_end, x_end, 1e-12)
    assert r.counts.tolist() == [int(np.count_nonzero(Y[INFEASIBLE] > 0.5))]
    # the model's own evaluate: the same per-step table and energy
    res = model.evaluate(cycle, ctrl=ctrl)
    for i, name in enumerate(OUTPUTS):
        col = res.timeseries[name].to_numpy(dtype=float)
        _close(r.Y[:, i], col, 1e-12)
    assert res.summary["energy_kwh"] == pytest.approx(r.totals[OUTPUTS.index("battery_power_w")] / 3.6e6, rel=1e-12)
    assert res.summary["infeasible_steps"] == r.counts[0]


@needs_cc
def test_summary_equals_full_and_vm_equals_compiled():
    model, _, data, ctrl, p, x0 = _case()
    k = _kernel(model)
    full, lean = k.run(x0, data, ctrl, p, True), k.run(x0, data, ctrl, p, False)
    assert lean.Y is None
    np.testing.assert_array_equal(lean.totals, full.totals)  # same loop, same order: bit for bit
    np.testing.assert_array_equal(lean.x_end, full.x_end)
    np.testing.assert_array_equal(lean.counts, full.counts)
    vm = _kernel(model, jit=False).run(x0, data, ctrl, p, True)
    assert vm.backend == "casadi-vm"
    _close(vm.Y, full.Y, 1e-12)
    _close(vm.totals, full.totals, 1e-12)
    _close(vm.x_end, full.x_end, 1e-12)
    np.testing.assert_array_equal(vm.counts, full.counts)


@needs_cc
@pytest.mark.parametrize("threads", [1, 2])
def test_batch_equals_one_by_one(threads):
    model, _, data, ctrl, p, x0 = _case(duration_s=900)
    k = _kernel(model)
    ip = model.param_index
    P = np.tile(p, (7, 1))
    P[:, ip["mass_kg"]] *= np.linspace(0.7, 1.6, 7)
    P[:, ip["gear_ratio"]] *= np.linspace(1.3, 0.6, 7)
    X0 = np.tile(x0, (7, 1))
    X0[:, 0] = np.linspace(0.3, 0.95, 7)
    for x0_arg in (x0, X0):
        b = k.run_batch(x0_arg, data, ctrl, P, threads=threads)
        assert b.totals.shape == (7, len(OUTPUTS)) and b.counts.shape == (7, 1)
        for j in range(7):
            r = k.run(X0[j] if x0_arg is X0 else x0, data, ctrl, P[j], timeseries=False)
            np.testing.assert_array_equal(b.totals[j], r.totals)
            np.testing.assert_array_equal(b.x_end[j], r.x_end)
            np.testing.assert_array_equal(b.counts[j], r.counts)
    assert np.unique(b.totals[:, 0]).size == 7  # the designs differ


def test_symbolic_equals_numeric():
    """600 steps (not a multiple of 256) and 1 step; Y, totals, x_end as the numeric run."""
    model, _, data, ctrl, p, x0 = _case(duration_s=600)
    k = _kernel(model)
    for n in (1, data.shape[1]):
        d, c = data[:, :n], ctrl[:, :n]
        r = k.run(x0, d, c, p)
        f = k.symbolic(n)
        assert f.size_out(0) == (len(OUTPUTS), n)
        Y, tot, xe = f(x0, d, c, p)
        _close(np.asarray(Y), r.Y.T, 1e-12)
        _close(np.asarray(tot).ravel(), r.totals, 1e-12)
        _close(np.asarray(xe).ravel(), r.x_end, 1e-12)
    ib = OUTPUTS.index("battery_power_w")
    Y1, tot1, _ = k.symbolic(n, y_rows=(ib, INFEASIBLE))(x0, d, c, p)
    _close(np.asarray(Y1), r.Y.T[[ib, INFEASIBLE]], 1e-12)
    f0 = k.symbolic(n, y_rows=())
    assert f0.size_out(0) == (0, n)
    _close(np.asarray(f0(x0, d, c, p)[1]).ravel(), r.totals, 1e-12)


def test_ad_gradient_equals_central_differences():
    """d(battery energy)/dp by AD through the chunked graph against central differences of the C loop."""
    model, _, data, ctrl, p, x0 = _case(duration_s=300, smooth_eps=1e-3)
    k = CycleKernel(model.step_function, dt_row=DT_ROW, name="bwd_smooth_test")
    n = data.shape[1]
    f = k.symbolic(n)
    xs, D, C, P = f.mx_in()
    _, tot, xe = f(xs, D, C, P)
    ib = OUTPUTS.index("battery_power_w")
    g = ca.Function("g", [xs, D, C, P], [ca.gradient(tot[ib], P), ca.gradient(xe[0], xs)])
    grad, dsoc = g(x0, data, ctrl, p)
    grad = np.asarray(grad).ravel()
    for name in ("mass_kg", "gear_ratio", "cd_a_m2", "k_c", "aux_power_w", "gearbox_efficiency"):
        i = model.param_index[name]
        h = 1e-5 * abs(p[i])
        pp, pm = p.copy(), p.copy()
        pp[i] += h
        pm[i] -= h
        fd = (k.run(x0, data, ctrl, pp, False).totals[ib] - k.run(x0, data, ctrl, pm, False).totals[ib]) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=1e-6), name
    assert abs(grad[model.param_index["mass_kg"]]) > 0
    h = 1e-6
    xp, xm = x0.copy(), x0.copy()
    xp[0] += h
    xm[0] -= h
    fd = (k.run(xp, data, ctrl, p, False).x_end[0] - k.run(xm, data, ctrl, p, False).x_end[0]) / (2 * h)
    assert np.asarray(dsoc).ravel()[0] == pytest.approx(fd, rel=1e-6)


def test_bad_arguments_raise():
    k = CycleKernel(_toy_step(), dt_row=1, name="toy_bad", jit=False)
    data, ctrl = _toy_data(5)
    with pytest.raises(ConfigError, match="data must have shape"):
        k.run([0.0], data[:1], ctrl, [1.0])
    with pytest.raises(ConfigError, match="ctrl must have shape"):
        k.run([0.0], data, ctrl[:, :3], [1.0])
    with pytest.raises(ConfigError, match="p has 2 values"):
        k.run([0.0], data, ctrl, [1.0, 2.0])
    with pytest.raises(ConfigError, match="P must have shape"):
        k.run_batch([0.0], data, ctrl, np.ones((3, 2)))
    with pytest.raises(ConfigError, match="dt_row"):
        CycleKernel(_toy_step(), dt_row=2)
    with pytest.raises(ConfigError, match="count row"):
        CycleKernel(_toy_step(), dt_row=1, count_rows=(4,))
    with pytest.raises(ConfigError, match="pad_data"):
        CycleKernel(_toy_step(), dt_row=1, pad_data=[0.0, 1.0])


def test_no_compiler_warns_and_falls_back(monkeypatch):
    monkeypatch.setattr(_codegen, "compiler", lambda: None)
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        k = CycleKernel(_toy_step(), dt_row=1, count_rows=(2,), name="toy_nocc", chunk_steps=4, jit=True)
    assert k.backend == "casadi-vm"
    data, ctrl = _toy_data(9)
    tot, x_end, cnt = _toy_expected(9, 0.0, 2.0)
    r = k.run([0.0], data, ctrl, [2.0])
    np.testing.assert_allclose(r.totals, tot, rtol=1e-14)
    b = k.run_batch([0.0], data, ctrl, np.array([[2.0], [2.0]]))
    np.testing.assert_allclose(b.totals[1], tot, rtol=1e-14)
    assert b.counts[:, 0].tolist() == [cnt, cnt]


def test_process_cache_shares_the_library():
    model, *_ = _case(duration_s=30)
    k1, k2 = _kernel(model), _kernel(BackwardModel(model.problem))
    assert k1.digest == k2.digest and k1._lib is k2._lib
    assert k1.chunk_function() is k2.chunk_function()


@needs_cc
def test_disk_cache_reused_in_fresh_process(tmp_path):
    """A second process with the same cache folder loads the library without running the compiler."""
    script = textwrap.dedent(f"""
        import subprocess, sys, warnings
        warnings.simplefilter("error", RuntimeWarning)
        if sys.argv[1] == "forbid":
            def _no(*a, **k):
                raise AssertionError("the compiler was called")
            subprocess.run = _no
        from optikit.backward import OUTPUTS, BackwardModel
        from optikit.backward.kernel import CycleKernel
        from optikit.config import default_problem
        from optikit.data.catalog import load_cycle
        m = BackwardModel(default_problem())
        c = load_cycle("carculator_truck40t_urban_delivery").head(120)
        d = m.cycle_data(c)
        k = CycleKernel(m.step_function, dt_row={DT_ROW}, count_rows=({INFEASIBLE},), name="bwd_disk_test")
        x0 = [m.problem.battery.soc_initial] + [0.0] * (m.step_function.numel_in(0) - 1)
        r = k.run(x0, d, m.default_controls(d.shape[1]), m.parameter_vector(), False)
        print(k.backend, repr(float(r.totals[0])))
    """)
    env = {**os.environ, "OPTIKIT_CACHE_DIR": str(tmp_path)}

    def run(mode):
        out = subprocess.run([sys.executable, "-c", script, mode], capture_output=True, text=True, env=env,
                             timeout=300, cwd=ROOT)
        assert out.returncode == 0, out.stderr
        return out.stdout.split()

    first = run("allow")
    libs = sorted(os.listdir(tmp_path))
    assert first[0] == "c-loop" and len(libs) == 1 and libs[0].endswith(".so")
    mtime = os.path.getmtime(tmp_path / libs[0])
    second = run("forbid")
    assert second == first
    assert sorted(os.listdir(tmp_path)) == libs and os.path.getmtime(tmp_path / libs[0]) == mtime


def test_compile_shared_is_keyed_by_code(tmp_path, monkeypatch):
    """Same code: same file, compiled once; other code: another file; a broken source warns and gives None."""
    if not _codegen.jit_available():
        pytest.skip("no C compiler")
    monkeypatch.setenv("OPTIKIT_CACHE_DIR", str(tmp_path))
    a = _codegen.compile_shared("int f(void) { return 1; }\n", "unit")
    b = _codegen.compile_shared("int f(void) { return 1; }\n", "unit")
    c = _codegen.compile_shared("int f(void) { return 2; }\n", "unit")
    assert a == b != c and os.path.dirname(a) == str(tmp_path)
    assert sorted(os.listdir(tmp_path)) == sorted(os.path.basename(x) for x in (a, c))  # no temporary left
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        assert _codegen.compile_shared("this is not C", "unit") is None
    assert any("compiling 'unit' failed" in str(x.message) for x in w)
    assert _codegen.load_library("int f(void) { return 2; }\n", "unit").f() == 2


def test_compile_shared_links_translation_units(tmp_path, monkeypatch):
    """Several units compile side by side into one library (a function defined in one, called from the
    other: 3 × 7 + 1 = 22), keyed apart from the joined source; a broken unit names the failure, leaves no
    object behind and gives None."""
    if not _codegen.jit_available():
        pytest.skip("no C compiler")
    monkeypatch.setenv("OPTIKIT_CACHE_DIR", str(tmp_path))
    units = ("int g(int x) { return 3 * x; }\n", "int g(int x);\nint h(int x) { return g(x) + 1; }\n")
    lib = _codegen.load_library(units, "units")
    assert lib.h(7) == 22 and lib.g(7) == 21
    joined = _codegen.compile_shared("".join(units), "units")
    assert joined != _codegen.compile_shared(list(units), "units")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        assert _codegen.compile_shared((units[0], "this is not C"), "units") is None
    assert any("compiling 'units' failed" in str(x.message) for x in w)
    assert all(name.endswith(".so") for name in os.listdir(tmp_path))  # no source or object left
