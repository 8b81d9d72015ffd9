"""Per-step costs of a cycle set as functions of one transmission ratio (:class:`RatioEvaluator`).

:class:`RatioEvaluator` runs the backward model's own step function over every
step of the cycle set for many values of one transmission ratio at once
(compiled to C with CasADi's JIT, numbers passed through zero-copy buffers),
with the SoC at the start of each step held at the trajectory of the
problem's own design.  The SoC enters a step only through the 90 %
regeneration cut-off (and, for the 'rint' battery, not at all otherwise), so
the per-step costs are exact as long as no design moves the SoC across
``soc_max``; every study re-evaluates its optimum with the exact model (SoC
carried) and reports the difference.  The objective is the per-step weighted
sum ``J = Σ_k ω_k E_k`` with ``ω_k = w_c / d_c`` for the steps of cycle ``c``.
"""

from __future__ import annotations

import copy

import casadi as ca
import numpy as np

from optikit._codegen import jit_options
from optikit.backward.model import BackwardModel
from optikit.backward.schema import C, CTRL_ROWS, D, DATA_ROWS, Y, structure_key
from optikit.config import Problem
from optikit.methods import ipopt
from optikit.studies.cycles import WeightedCycle
from optikit.units import J_PER_KWH, MPS_PER_KMH

__all__ = ["RatioEvaluator", "ROW_NAMES", "unmeetable_table", "step_label"]


#: Rows of the per-step output of :meth:`RatioEvaluator.rows`.
ROW_NAMES = ("energy_j", "infeasible", "traction_torque_margin_nm", "overspeed_margin_rad_s",
             "regen_battery_power_w")
_NROW = len(ROW_NAMES)

_COMPILED: dict = {}


def _physics_key(problem: Problem, smooth_eps: float, param: str) -> str:
    """What the compiled step depends on besides its inputs (the parameter sets, layout, blending): the
    model's structure key (the parameter vector's fields, e.g. the torque scale of a sizing study, are inputs)."""
    return repr((structure_key(problem), float(smooth_eps), param))


class RatioEvaluator:
    """Per-step battery energy and envelope margins of a cycle set, for any value of one ratio.

    Parameters
    ----------
    problem
        The problem; its ``layout`` should be 'single' (or 'two-speed' in first
        gear): the ratio ``param`` is the one of the rear motor.
    cycles
        The cycle set (:func:`resolve_cycles`).
    param
        The model parameter varied (:data:`optikit.backward.PARAMETERS`). [-]
    params
        Other parameter values (defaults: the problem's).
    smooth_eps
        Smoothing of the model used by :meth:`nlp_objective` (the costs are exact).
    block
        Steps per compiled block.

    Notes
    -----
    The SoC at the start of every step is that of the exact run of the
    problem's own design (see the module docstring for why this is exact
    unless the SoC crosses ``soc_max``).
    """

    def __init__(self, problem: Problem, cycles: list[WeightedCycle], *, param: str = "gear_ratio",
                 params: dict | None = None, smooth_eps: float = 1e-3, block: int = 512):
        self.problem = problem
        self.cycles = list(cycles)
        self.param = param
        self.smooth_eps = float(smooth_eps)
        self.model = BackwardModel(problem)
        self.p = self.model.parameter_vector(params or {})
        self._ip = self.model.param_names.index(param)
        self.B = int(block)
        datas, ctrls, socs, omegas, offsets = [], [], [], [], [0]
        self.results0 = []
        for wc in self.cycles:
            data = self.model.cycle_data(wc.cycle)
            ctrl = self.model.default_controls(data.shape[1])
            r0 = self.model.evaluate(wc.cycle, params=dict(zip(self.model.param_names, self.p)), ctrl=ctrl)
            soc = np.concatenate([[problem.battery.soc_initial], r0.timeseries["soc"].to_numpy()[:-1]])
            self.results0.append(r0)
            datas.append(data)
            ctrls.append(ctrl)
            socs.append(soc)
            omegas.append(np.full(data.shape[1], wc.weight / (J_PER_KWH * wc.distance_km)))
            offsets.append(offsets[-1] + data.shape[1])
        self.offsets = offsets
        self.n = offsets[-1]
        self.nb = -(-self.n // self.B)
        self.n_pad = self.nb * self.B
        pad = self.n_pad - self.n
        self.data = np.hstack(datas + [np.zeros((len(DATA_ROWS), pad))])  # padded steps: standing, dt = 0
        self.ctrl = np.hstack(ctrls + [np.tile(ctrls[0][:, :1], (1, pad))])
        self.soc = np.concatenate(socs + [np.full(pad, problem.battery.soc_initial)])
        self.omega = np.concatenate(omegas + [np.zeros(pad)])  # objective weight of each step [kWh/km per J]
        self.dt = self.data[D.dt_s]
        self.exempt = np.zeros(self.n_pad)
        self._rows_idx = [Y[n] for n in ("battery_power_w", "infeasible", "traction_torque_margin_nm",
                                         "overspeed_margin_rad_s", "regen_battery_power_w")]
        self._blocks = self._make_blocks()
        self._pvec = np.ascontiguousarray(self.p)
        self._row_bufs = None

    def _make_blocks(self) -> list:
        """The compiled row function's inputs per block of steps: (SoC, data, controls), contiguous."""
        out = []
        for b in range(self.nb):
            sl = slice(b * self.B, (b + 1) * self.B)
            out.append((np.ascontiguousarray(self.soc[sl]), self.data[:, sl].ravel(order="F"),
                        self.ctrl[:, sl].ravel(order="F")))
        return out

    def with_controls(self, **rows) -> "RatioEvaluator":
        """A copy whose control rows ``rows`` (name → one value per step of the set, length n) replace the
        defaults, e.g. ``regen_enable`` for steps a shift interrupts; the SoC trajectory is kept."""
        out = copy.copy(self)
        out.ctrl = self.ctrl.copy()
        for name, values in rows.items():
            out.ctrl[C[name], : self.n] = np.asarray(values, dtype=float)
        out._blocks = out._make_blocks()
        out._row_bufs = None
        for attr in ("_nlp_key", "_nlp_slots"):
            out.__dict__.pop(attr, None)
        out.exempt = self.exempt.copy()
        return out

    # --- the cycle set ------------------------------------------------------------------------------
    def cycle_slice(self, i: int) -> slice:
        """Steps of cycle ``i`` in the concatenated arrays."""
        return slice(self.offsets[i], self.offsets[i + 1])

    def objective(self, energy_j: np.ndarray) -> float:
        """Weighted energy per km of per-step energies (length n or n_pad). [kWh/km]"""
        e = np.asarray(energy_j, dtype=float)
        return float(np.dot(self.omega[: e.size], e))

    # --- compiled functions ------------------------------------------------------------------------
    def _step_sx(self, smooth_eps: float):
        m = BackwardModel(self.problem, smooth_eps=smooth_eps)
        step = m.step_function
        soc, d, c, p = step.sx_in()
        r = ca.SX.sym("r")
        p2 = ca.vertcat(p[: self._ip], r, p[self._ip + 1:])
        _, y = step(soc, d, c, p2)
        return soc, d, c, p, r, y

    def _compiled(self, kind: str):
        key = (_physics_key(self.problem, self.smooth_eps if kind == "nlp" else 0.0, self.param), kind, self.B)
        if key in _COMPILED:
            return _COMPILED[key]
        B = self.B
        if kind == "nlp":
            soc, d, c, p, r, y = self._step_sx(self.smooth_eps)
            w = ca.SX.sym("w")
            e = w * y[self._rows_idx[0]] * d[3]
            de = ca.jacobian(e, r)
            fs = ca.Function("step_weighted_energy", [soc, d, c, p, r, w], [ca.vertcat(e, de, ca.jacobian(de, r))])
        else:
            soc, d, c, p, r, y = self._step_sx(0.0)
            iE, iI, iT, iO, iR = self._rows_idx
            if kind == "rows":
                fs = ca.Function("step_rows", [soc, d, c, p, r],
                                 [ca.vertcat(y[iE] * d[3], y[iI], y[iT], y[iO], y[iR])])
        S = ca.MX.sym("soc", 1, B)
        D = ca.MX.sym("data", len(DATA_ROWS), B)
        C = ca.MX.sym("ctrl", len(CTRL_ROWS), B)
        P = ca.MX.sym("p", self.p.size)
        if kind == "rows":
            R = ca.MX.sym("r", 1, B)
            f = ca.Function("block_rows", [S, D, C, P, R], [fs.map(B)(S, D, C, P, R)], jit_options())
        else:
            R = ca.MX.sym("r")
            W = ca.MX.sym("w", 1, B)
            f = ca.Function("block_nlp", [S, D, C, P, R, W], [ca.sum2(fs.map(B)(S, D, C, P, R, W))], jit_options())
        _COMPILED[key] = f
        return f

    def _row_buffers(self):
        if self._row_bufs is None:
            f = self._compiled("rows")
            self._r_rows = np.zeros(self.n_pad)
            self._y_rows = np.zeros(_NROW * self.n_pad)
            bufs = []
            for b, (s_b, d_b, c_b) in enumerate(self._blocks):
                buf, ev = f.buffer()
                buf.set_arg(0, memoryview(s_b))
                buf.set_arg(1, memoryview(d_b))
                buf.set_arg(2, memoryview(c_b))
                buf.set_arg(3, memoryview(self._pvec))
                buf.set_arg(4, memoryview(self._r_rows[b * self.B:(b + 1) * self.B]))
                buf.set_res(0, memoryview(self._y_rows[_NROW * b * self.B:_NROW * (b + 1) * self.B]))
                bufs.append((buf, ev))
            self._row_bufs = bufs
        return self._row_bufs

    # --- numeric evaluation ------------------------------------------------------------------------
    def rows(self, ratio) -> np.ndarray:
        """Per-step rows :data:`ROW_NAMES` at ``ratio`` (a number or one value per step), shape (5, n)."""
        bufs = self._row_buffers()
        self._r_rows[: self.n] = ratio
        self._r_rows[self.n:] = self._r_rows[0]
        for _, ev in bufs:
            ev()
        return self._y_rows.reshape(self.n_pad, _NROW).T[:, : self.n].copy()

    def costs(self, ratios, regen: bool = False):
        """Per-step energy [J] of every step for each ratio, ``inf`` where the step is beyond the
        envelope (except exempt steps), shape (len(ratios), n); with ``regen`` also the
        regenerated battery power of every step [W]."""
        r = np.atleast_1d(np.asarray(ratios, dtype=float))
        out = np.empty((r.size, self.n))
        reg = np.empty((r.size, self.n)) if regen else None
        ex = self.exempt[: self.n] > 0
        for i, x in enumerate(r):
            y = self.rows(float(x))
            out[i] = np.where((y[1] > 0.5) & ~ex, np.inf, y[0])
            if regen:
                reg[i] = y[4]
        return (out, reg) if regen else out

    def set_exempt(self, mask) -> None:
        """Mark steps (bool, length n) whose infeasibility no design can avoid: their costs stay finite."""
        self.exempt[:] = 0.0
        self.exempt[: self.n] = np.asarray(mask, dtype=float)

    def intervals(self, lo: float, hi: float, iterations: int = 34) -> dict:
        """Per-step feasible range of the ratio within ``[lo, hi]``, from the model's own margins.

        The torque-envelope margin ``T_env(ω) − T_req`` changes sign at most
        once as the ratio grows (from infeasible to feasible: the torque a
        step needs falls as 1/ratio while the envelope's power branch falls
        as 1/ratio too, so there its sign is fixed) and the speed margin
        ``ω_max − ω`` falls with it; both ends are found by bisection on all
        steps at once (``iterations`` halvings, the feasible end kept).

        Returns
        -------
        dict of arrays of length n: ``lo``, ``hi`` (NaN where empty) and
        ``reason`` (0 feasible somewhere; 1 torque/power envelope; 2 motor
        speed; 3 braking beyond the tyre-road friction, for every ratio).
        """
        tol_t = -1e-6  # the model's own threshold on the torque margin
        r_lo = np.full(self.n, float(lo))
        r_hi = np.full(self.n, float(hi))
        y_lo, y_hi = self.rows(lo), self.rows(hi)
        t_ok_lo, t_ok_hi = y_lo[2] >= tol_t, y_hi[2] >= tol_t
        o_ok_lo, o_ok_hi = y_lo[3] >= 0.0, y_hi[3] >= 0.0
        lo_k = np.where(t_ok_lo, lo, np.nan)
        hi_k = np.where(o_ok_hi, hi, np.nan)
        # torque: smallest feasible ratio, bracket [a infeasible, b feasible]
        need_t = ~t_ok_lo & t_ok_hi
        a, b = r_lo.copy(), r_hi.copy()
        need_o = o_ok_lo & ~o_ok_hi
        c, d = r_lo.copy(), r_hi.copy()  # [c feasible, d infeasible]
        if need_t.any() or need_o.any():
            for _ in range(iterations):
                m_t = 0.5 * (a + b)
                m_o = 0.5 * (c + d)
                y_t = self.rows(np.where(need_t, m_t, lo))
                ok_t = y_t[2] >= tol_t
                a = np.where(need_t & ~ok_t, m_t, a)
                b = np.where(need_t & ok_t, m_t, b)
                y_o = self.rows(np.where(need_o, m_o, lo))
                ok_o = y_o[3] >= 0.0
                c = np.where(need_o & ok_o, m_o, c)
                d = np.where(need_o & ~ok_o, m_o, d)
        lo_k = np.where(need_t, b, lo_k)
        hi_k = np.where(need_o, c, hi_k)
        reason = np.zeros(self.n, dtype=np.int8)
        reason[~t_ok_hi] = 1
        reason[(reason == 0) & ~o_ok_lo] = 2
        empty = np.isnan(lo_k) | np.isnan(hi_k) | (lo_k > hi_k)
        reason[(reason == 0) & empty] = 1  # torque needs more ratio than the speed limit allows
        # braking beyond the tyre-road limit: infeasible inside its own range
        mid = np.where(empty, lo, 0.5 * (np.nan_to_num(lo_k, nan=lo) + np.nan_to_num(hi_k, nan=hi)))
        y_mid = self.rows(mid)
        reason[(reason == 0) & (y_mid[1] > 0.5)] = 3
        moving = self.data[D.moving, : self.n] > 0
        reason[~moving] = 0
        bad = reason > 0
        lo_k = np.where(bad, np.nan, np.where(moving, lo_k, lo))
        hi_k = np.where(bad, np.nan, np.where(moving, hi_k, hi))
        return {"lo": lo_k, "hi": hi_k, "reason": reason}

    # --- the smoothed objective for IPOPT ---------------------------------------------------------
    def smooth_derivatives(self, x, weights: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Smoothed objective ``Σ_i Σ_k W[i, k] E_k(x_i)`` with its gradient and (diagonal) Hessian.

        One pass of a compiled block computes each ratio's sum and its first
        and second derivatives (CasADi forward AD of the smoothed step in the
        ratio); the objective is separable in the ratios, so the Hessian is
        diagonal.  Only the steps with a non-zero weight for a ratio are
        evaluated for it (gathered into scratch blocks).

        Returns
        -------
        (f [kWh/km], gradient (k,), Hessian diagonal (k,))
        """
        x = np.atleast_1d(np.asarray(x, dtype=float))
        slots = self._nlp_gather(np.atleast_2d(np.asarray(weights, dtype=float)))
        val, grad, hess = 0.0, np.zeros(x.size), np.zeros(x.size)
        for i, slot in enumerate(slots):
            slot["r"][0] = x[i]
            tot = np.zeros(3)
            for b in range(slot["nb"]):
                slot["bufs"][b][1]()
                tot += slot["y"][b]
            val += tot[0]
            grad[i] = tot[1]
            hess[i] = tot[2]
        return float(val), grad, hess

    def _nlp_gather(self, W: np.ndarray) -> list:
        """Scratch blocks holding, for each ratio, the steps it is weighted on (cached for the last ``W``)."""
        key = W.tobytes()
        if getattr(self, "_nlp_key", None) == key:
            return self._nlp_slots[: W.shape[0]]
        f = self._compiled("nlp")
        slots = getattr(self, "_nlp_slots", None) or []
        B = self.B
        for i in range(W.shape[0]):
            if i >= len(slots):
                slot = {"r": np.zeros(1), "y": np.zeros((self.nb, 3)),
                        "soc": [np.zeros(B) for _ in range(self.nb)],
                        "d": [np.zeros(len(DATA_ROWS) * B) for _ in range(self.nb)],
                        "c": [np.zeros(len(CTRL_ROWS) * B) for _ in range(self.nb)],
                        "w": [np.zeros(B) for _ in range(self.nb)]}
                slot["bufs"] = []
                for b in range(self.nb):
                    buf, ev = f.buffer()
                    for j, arr in enumerate((slot["soc"][b], slot["d"][b], slot["c"][b], self._pvec, slot["r"],
                                             slot["w"][b])):
                        buf.set_arg(j, memoryview(arr))
                    buf.set_res(0, memoryview(slot["y"][b]))
                    slot["bufs"].append((buf, ev))  # the buffer must outlive its evaluator
                slots.append(slot)
            slot = slots[i]
            idx = np.flatnonzero(W[i, : self.n] != 0.0)
            slot["nb"] = -(-idx.size // B)
            for b in range(slot["nb"]):
                sel = idx[b * B:(b + 1) * B]
                m = sel.size
                d = np.zeros((len(DATA_ROWS), B))
                c = np.tile(self.ctrl[:, :1], (1, B))
                d[:, :m] = self.data[:, sel]
                c[:, :m] = self.ctrl[:, sel]
                slot["soc"][b][:] = self.problem.battery.soc_initial
                slot["soc"][b][:m] = self.soc[sel]
                slot["d"][b][:] = d.ravel(order="F")
                slot["c"][b][:] = c.ravel(order="F")
                slot["w"][b][:] = 0.0
                slot["w"][b][:m] = W[i, sel]
        self._nlp_slots = slots
        self._nlp_key = key
        return slots[: W.shape[0]]

    def solve_nlp(self, weights: np.ndarray, x0, lbx, ubx, tol: float = 1e-10, max_iter: int = 100) -> dict:
        """IPOPT on the smoothed model: min over ratios ``x_i`` in ``[lbx_i, ubx_i]`` of
        ``Σ_i Σ_k W[i, k] E_k(x_i)``.

        ``weights`` (k × n) carries the objective weight of each step for each
        ratio (e.g. ω_k for the steps driven in that gear, 0 elsewhere).  The
        per-step envelope constraints enter as the bounds of each ratio (the
        intersection of :meth:`intervals` over its steps, exact by
        monotonicity), the requirements likewise.  IPOPT calls the compiled
        model through a CasADi ``Callback`` with exact first and second
        derivatives (:meth:`smooth_derivatives`).

        Returns
        -------
        dict with ``x`` (the ratios), ``f`` (smoothed objective, kWh/km), ``status``
        (IPOPT's return status), ``iterations``, ``success``, ``evaluations``.
        """
        W = np.atleast_2d(np.asarray(weights, dtype=float))
        k = W.shape[0]
        cache = {}
        count = [0]

        def fun(xv):
            key = tuple(np.round(xv, 15))
            if key not in cache:
                count[0] += 1
                cache.clear()
                cache[key] = self.smooth_derivatives(xv, W)
            return cache[key]

        obj = ipopt.black_box(f"ratio_objective_{k}", k, fun)
        x = ca.MX.sym("x", k)
        r = ipopt.solve(x, obj(x), x0, lbx, ubx, name="ratio_nlp", tol=tol, max_iter=max_iter)
        return {"x": r.x, "f": r.f, "status": r.return_status, "iterations": r.iterations, "success": r.success,
                "evaluations": count[0]}


def unmeetable_table(evaluator: RatioEvaluator, reason: np.ndarray) -> list[dict]:
    """The steps no design can follow, by cycle, time and reason (for reports)."""
    names = {1: "beyond the torque/power envelope for every ratio in bounds",
             2: "motor over-speed for every ratio in bounds",
             3: "braking demand beyond the tyre-road friction"}
    rows = []
    for i, wc in enumerate(evaluator.cycles):
        sl = evaluator.cycle_slice(i)
        t_end = wc.cycle.time_s[1:]
        v = evaluator.data[D.speed_mps, sl]
        for k in np.flatnonzero(reason[sl] > 0):
            rows.append({"cycle": wc.name, "step": int(k), "time_s": float(t_end[k]),
                         "speed_kmh": float(v[k] / MPS_PER_KMH), "reason": names[int(reason[sl][k])]})
    return rows



def step_label(evaluator: RatioEvaluator, k: int) -> str:
    """'cycle NAME step k (t = .. s, .. km/h)' for a step index of the concatenated set."""
    for i, wc in enumerate(evaluator.cycles):
        sl = evaluator.cycle_slice(i)
        if sl.start <= k < sl.stop:
            j = k - sl.start
            return (f"cycle '{wc.name}' step {j} (t = {wc.cycle.time_s[j + 1]:g} s, "
                    f"{evaluator.data[D.speed_mps, k] / MPS_PER_KMH:.1f} km/h)")
    return f"step {k}"
