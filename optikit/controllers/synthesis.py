"""Shift maps from optimal decisions: where to start, and the compiled energy of many candidate maps.

* :func:`initial_thresholds` — for each boundary and acceleration breakpoint,
  the speed that splits the optimal (DP) gears of the moving steps nearest
  to the breakpoint with the fewest misclassified steps: the map that imitates
  the optimal decisions, a start for the map optimiser.
* :class:`MapCosts` — the objective of candidate maps when they drive the
  gearbox: the shift rule (:func:`~optikit.controllers.shift.shift_decision`,
  the same expression the forward simulator compiles) run over every step of
  a cycle set, and the per-step cost of the gear it picks plus the cost of
  each shift (``Σ_k ω_k (c[g_k, k] + shifted_k s[g_k, k])``, the DP's cost
  model), with the maps' preview of the route (the times from each step's
  start until its cycle's reference falls to each preview level).  The step
  is generated as C by CasADi and run for ``M`` maps × ``N`` steps in one C
  loop (:mod:`optikit._codegen`); without a compiler, the numpy loop of
  :func:`~optikit.controllers.shift.gear_sequences` gives the same numbers.
  Cycles of a set are concatenated with a reset row (the gearbox starts in
  first gear with unlimited time in gear at each cycle start).
"""

from __future__ import annotations

import ctypes
import functools

import casadi as ca
import numpy as np

from optikit._codegen import load_library
from optikit.controllers.common import pwl_weights
from optikit.controllers.shift import (NO_STOP_S, PREVIEW_LEVELS_MPS, ShiftMap, braking_hold, gear_indicator,
                                       gear_sequences, preview_thresholds, preview_time_to_level, shift_decision,
                                       step_time_to_slowdown_s)

__all__ = ["initial_thresholds", "MapCosts", "INFEASIBLE_COST"]

#: Per-step cost standing for "beyond the envelope in that gear" inside the compiled loop (inf would make
#: 0 × inf = NaN in the gear selection); a total above half of it is reported as inf. [J]
INFEASIBLE_COST = 1e15

_BIG_S = 1e9
#: Rows of the compiled step's data before the breakpoint weights: speed, grade, dt, reset, weight, braking, and
#: the times to the preview levels.
_ND0 = 6 + len(PREVIEW_LEVELS_MPS)
#: Map entries of :meth:`MapCosts.vector` per boundary besides the thresholds: grade gain, preview time, preview
#: speed, upshift preview time, braking floor (and one minimum time in gear for the map).
_NPB = 5


def initial_thresholds(speed_mps, accel_mps2, gears, moving, breakpoints, n_gears: int) -> np.ndarray:
    """Per boundary and breakpoint, the speed splitting the optimal gears with the fewest errors. [m/s]

    Step ``k`` counts for the breakpoint nearest to its demanded acceleration;
    for boundary ``b`` a step driven in gear ``<= b`` should be below the
    threshold, one in gear ``> b`` above it.  Breakpoints without steps take
    the neighbours' values (linear), a boundary without steps 35 km/h × (b + 1).

    Returns
    -------
    array (n_gears - 1, n_breakpoints). [m/s]
    """
    v = np.asarray(speed_mps, float)
    a = np.asarray(accel_mps2, float)
    g = np.asarray(gears)
    mv = np.asarray(moving, bool)
    bp = np.asarray(breakpoints, float)
    cell = np.abs(a[:, None] - bp[None, :]).argmin(axis=1)
    out = np.full((n_gears - 1, bp.size), np.nan)
    for b in range(n_gears - 1):
        for i in range(bp.size):
            sel = mv & (cell == i)
            if not sel.any():
                continue
            order = np.argsort(v[sel])
            vs, hi = v[sel][order], g[sel][order] > b
            # errors with the threshold just below vs[j]: high-gear steps below + low-gear steps at or above
            err = np.concatenate([[0], np.cumsum(hi)]) + np.concatenate([np.cumsum((~hi)[::-1])[::-1], [0]])
            j = int(np.argmin(err))
            out[b, i] = vs[j] - 1e-3 if j < vs.size else vs[-1] + 1e-3
        ok = ~np.isnan(out[b])
        idx = np.arange(bp.size)
        out[b] = np.interp(idx, idx[ok], out[b, ok]) if ok.any() else 35.0 / 3.6 * (b + 1)
    # thresholds of higher boundaries at least those of the lower ones
    return np.maximum.accumulate(np.clip(out, 0.0, None), axis=0)


@functools.lru_cache(maxsize=16)
def _step_function(n_gears: int, n_bp: int) -> ca.Function:
    """``step(x[4], d[6 + n_levels + n_bp + 2G], p[2 B n_bp + 5 B + 1 + B n_levels]) -> x_next``: one step of the
    rule and its cost (the last entries of ``p``: per boundary the interpolation weights of its preview level, which
    are the map's, computed once per map by :meth:`MapCosts.evaluate`)."""
    G, B = n_gears, n_gears - 1
    n_lev = len(PREVIEW_LEVELS_MPS)
    x = ca.SX.sym("x", 4)
    d = ca.SX.sym("d", _ND0 + n_bp + 2 * G)
    p = ca.SX.sym("p", 2 * B * n_bp + _NPB * B + 1 + B * n_lev)
    v, grade, dt, reset, omega, braking = d[0], d[1], d[2], d[3], d[4], d[5]
    t_lev = [d[6 + j] for j in range(len(PREVIEW_LEVELS_MPS))]
    w = [d[_ND0 + i] for i in range(n_bp)]
    c = [d[_ND0 + n_bp + g] for g in range(G)]
    s = [d[_ND0 + n_bp + G + g] for g in range(G)]
    up = [sum(w[i] * p[b * n_bp + i] for i in range(n_bp)) + p[2 * B * n_bp + b] * grade for b in range(B)]
    dn = [sum(w[i] * p[B * n_bp + b * n_bp + i] for i in range(n_bp)) + p[2 * B * n_bp + b] * grade
          for b in range(B)]
    t_min = p[2 * B * n_bp + B]
    o_pv = 2 * B * n_bp + B + 1
    for b in range(B):
        wl = [p[o_pv + 4 * B + b * n_lev + j] for j in range(n_lev)]  # the weights of its braking downshift speed
        t_b = sum(w * t for w, t in zip(wl, t_lev))
        own = dn[b]
        up[b], dn[b] = preview_thresholds(up[b], dn[b], t_b, p[o_pv + b], p[o_pv + B + b], p[o_pv + 2 * B + b])
        dn[b] = braking_hold(dn[b], own, braking, p[o_pv + 3 * B + b])
    gear = (1.0 - reset) * x[0]
    t_in = (1.0 - reset) * x[1] + reset * _BIG_S
    g_new, shifted = shift_decision(gear, t_in, v, up, dn, t_min)
    step_cost = 0.0
    for g in range(G):
        step_cost = step_cost + gear_indicator(g_new, g) * (c[g] + shifted * s[g])
    x_next = ca.vertcat(g_new, (1.0 - shifted) * t_in + dt, x[2] + omega * step_cost, x[3] + shifted)
    return ca.Function("shift_map_step", [x, d, p], [x_next], ["x", "d", "p"], ["x_next"])


_C_LOOP = """
#define MC_NX 4
#define MC_ND {nd}
#define MC_NP {np}
#define MC_SZ_ARG {sz_arg}
#define MC_SZ_RES {sz_res}
#define MC_SZ_IW {sz_iw}
#define MC_SZ_W {sz_w}

CASADI_SYMBOL_EXPORT int map_costs(const casadi_real* d, long long n, const casadi_real* P, long long m,
                                   casadi_real* out, casadi_real* gears) {{
  casadi_real xa[MC_NX], xb[MC_NX];
  casadi_real *x, *xn, *tmp;
  const casadi_real* arg[MC_SZ_ARG];
  casadi_real* res[MC_SZ_RES];
  casadi_int iw[MC_SZ_IW + 1];
  casadi_real w[MC_SZ_W + 1];
  long long j, k;
  for (j = 0; j < m; ++j) {{
    x = xa; xn = xb;
    x[0] = 0.0; x[1] = 1e9; x[2] = 0.0; x[3] = 0.0;
    arg[2] = P + MC_NP * j;
    for (k = 0; k < n; ++k) {{
      arg[0] = x;
      arg[1] = d + MC_ND * k;
      res[0] = xn;
      shift_map_step(arg, res, iw, w, 0);
      if (gears) gears[n * j + k] = xn[0];
      tmp = x; x = xn; xn = tmp;
    }}
    out[2 * j] = x[2];
    out[2 * j + 1] = x[3];
  }}
  return 0;
}}
"""


@functools.lru_cache(maxsize=16)
def _library(n_gears: int, n_bp: int):
    f = _step_function(n_gears, n_bp)
    cg = ca.CodeGenerator("optikit_shift_map.c", {"with_header": False})
    cg.add(f)
    code = cg.dump() + _C_LOOP.format(nd=f.numel_in(1), np=f.numel_in(2), sz_arg=f.sz_arg(), sz_res=f.sz_res(),
                                      sz_iw=f.sz_iw(), sz_w=f.sz_w())
    lib = load_library(code, "shiftmap")
    if lib is None:
        return None
    fn = lib.map_costs
    dp = ctypes.POINTER(ctypes.c_double)
    fn.argtypes = [dp, ctypes.c_longlong, dp, ctypes.c_longlong, dp, dp]
    fn.restype = ctypes.c_int
    return lib, fn


class MapCosts:
    """The objective of candidate shift maps over a cycle set (module docstring).

    Parameters
    ----------
    speed_mps, accel_mps2, grade, dt_s
        Per step of the concatenated cycle set: mean speed [m/s], demanded
        acceleration [m/s²], grade [-] and length [s] (the backward model's step data).
    starts
        Index of the first step of each cycle (the gearbox is reset there).
    omega
        Objective weight of each step (e.g. ``w_c / (J_PER_KWH d_c)``: kWh/km per J).
    breakpoints
        The maps' acceleration breakpoints. [m/s²]
    n_gears
        Number of gears.
    speed_views, view_delays_s
        Further speeds the rule decides on (the objective is the mean over the views) and how much later than
        the step's start each decides. [m/s], [s]
    braking
        1 where the step's demand brakes (:func:`~optikit.controllers.shift.demand_brakes`): the braking hold,
        and the preview's braking phase; default none.
    """

    def __init__(self, speed_mps, accel_mps2, grade, dt_s, starts, omega, breakpoints, n_gears: int,
                 speed_views=None, view_delays_s=None, braking=None):
        self.v = np.asarray(speed_mps, float)
        self.views = [np.asarray(x, float) for x in speed_views] if speed_views else [self.v]
        #: Per view, how much later than the step's start it decides (its preview times that much shorter). [s]
        self.view_delays = [np.broadcast_to(np.asarray(x, float), self.v.shape) for x in view_delays_s] \
            if view_delays_s else [np.zeros(self.v.shape)] * len(self.views)
        self.n = self.v.size
        self.a = np.asarray(accel_mps2, float)
        self.grade = np.asarray(grade, float)
        self.dt = np.asarray(dt_s, float)
        #: 1 where the step's demand brakes (the maps' braking hold), else 0.
        self.braking = np.zeros(self.n) if braking is None else np.asarray(braking, float)
        self.reset = np.zeros(self.n)
        self.reset[np.asarray(starts, int)] = 1.0
        self.starts = np.asarray(starts, int)
        self.omega = np.asarray(omega, float)
        self.bp = tuple(float(b) for b in breakpoints)
        self.G = int(n_gears)
        self.B = self.G - 1
        self.W = np.asarray(np.broadcast_to(np.asarray(pwl_weights(self.a, self.bp), float), (len(self.bp), self.n)))
        # the preview: times from each step's start until its own cycle's reference begins the braking that takes
        # it down to each level
        ends = np.r_[self.starts[1:], self.n]
        self.t_levels = np.hstack([step_time_to_slowdown_s(self.v[a_:b_], self.a[a_:b_], self.dt[a_:b_],
                                                           self.braking[a_:b_])
                                   for a_, b_ in zip(self.starts, ends)]) if self.n else \
            np.zeros((len(PREVIEW_LEVELS_MPS), 0))
        self._d = None
        self.evaluations = 0

    def with_breakpoints(self, breakpoints) -> "MapCosts":
        """The same steps and costs for maps with other acceleration breakpoints."""
        out = MapCosts(self.v, self.a, self.grade, self.dt, self.starts, self.omega, breakpoints, self.G, self.views,
                       self.view_delays, self.braking)
        if self._d is not None:
            out.set_costs(self.c, self.s)
        return out

    def value(self, smap: ShiftMap) -> float:
        """The objective of one map, whatever its breakpoints."""
        mc = self if tuple(smap.accel_breakpoints_mps2) == self.bp else self.with_breakpoints(
            smap.accel_breakpoints_mps2)
        val = float(mc.evaluate(mc.vector(smap)[None])[0][0])
        if mc is not self:
            self.evaluations += 1
        return val

    @property
    def n_params(self) -> int:
        return 2 * self.B * len(self.bp) + _NPB * self.B + 1

    def set_costs(self, costs, shifts) -> None:
        """Per-step costs of each gear (G × N) and of a shift into each gear (G × N). [J]"""
        c = np.asarray(costs, float)
        s = np.asarray(shifts, float)
        if c.shape != (self.G, self.n) or s.shape != (self.G, self.n):
            raise ValueError(f"map costs: expected costs and shift costs of shape ({self.G}, {self.n}), got "
                             f"{c.shape} and {s.shape}")
        self.c = np.where(np.isfinite(c), c, INFEASIBLE_COST)
        self.s = np.where(np.isfinite(s), s, INFEASIBLE_COST)
        self._d = [np.ascontiguousarray(np.vstack([v, self.grade, self.dt, self.reset, self.omega, self.braking,
                                                   self._view_levels(delay), self.W, self.c, self.s]).T)
                   for v, delay in zip(self.views, self.view_delays)]

    def _view_levels(self, delay) -> np.ndarray:
        """The preview times of a view deciding ``delay`` after each step's start (0 at the least). [s]"""
        t = self.t_levels
        return np.where(t >= 0.5 * NO_STOP_S, t, np.maximum(t - delay[None, :], 0.0))

    def vector(self, smap: ShiftMap) -> np.ndarray:
        """A map's entries in the order of the compiled step: up, down (boundary by boundary), grade gains,
        minimum time in gear, preview times, preview speeds, upshift preview times, braking floors (SI)."""
        return np.array([*np.ravel(smap.upshift_speed_mps), *np.ravel(smap.downshift_speed_mps),
                         *smap.grade_gain_mps, smap.min_time_in_gear_s, *smap.preview_time_s,
                         *smap.preview_speed_mps, *smap.preview_up_time_s, *smap.brake_floor_speed_mps])

    def evaluate(self, P, gears: bool = False):
        """Objective [sum of ω c] and shift count of each map (rows of ``P``, :meth:`vector` layout).

        Returns
        -------
        (objective (M,), shifts (M,)) and, with ``gears``, the gears (M, N).
        """
        if self._d is None:
            raise RuntimeError("map costs: call set_costs first")
        P = np.ascontiguousarray(np.atleast_2d(np.asarray(P, float)))
        m = P.shape[0]
        self.evaluations += m
        lib = _library(self.G, len(self.bp))
        if lib is None:
            return self._evaluate_numpy(P, gears)
        P = np.ascontiguousarray(np.hstack([P, self._level_weights(P)]))
        dp = ctypes.POINTER(ctypes.c_double)
        objs, cnts = [], []
        g = np.empty(m * self.n) if gears else None
        for i, d in enumerate(self._d):  # the mean over the speed views (the first gives the gears)
            out = np.empty(2 * m)
            lib[1](d.ctypes.data_as(dp), self.n, P.ctypes.data_as(dp), m, out.ctypes.data_as(dp),
                   g.ctypes.data_as(dp) if gears and i == 0 else None)
            objs.append(out[0::2])
            cnts.append(out[1::2])
        obj = np.mean(objs, axis=0)
        obj = np.where(obj > 0.5 * INFEASIBLE_COST * float(np.max(self.omega, initial=0.0)), np.inf, obj)
        res = (obj, cnts[0])  # the shift count of the first view (the one that gives the gears)
        return (*res, g.reshape(m, self.n).round().astype(np.int8)) if gears else res

    def _level_weights(self, P) -> np.ndarray:
        """Per map (rows of ``P``) and boundary, the interpolation weights of its preview level (the downshift speed
        at the lowest breakpoint) over :data:`PREVIEW_LEVELS_MPS`, shape (M, B n_levels)."""
        B, nb = self.B, len(self.bp)
        lev = P[:, B * nb: 2 * B * nb].reshape(-1, B, nb)[:, :, 0]
        w = np.stack(pwl_weights(lev, PREVIEW_LEVELS_MPS), axis=-1)  # (M, B, n_levels)
        return w.reshape(P.shape[0], -1)

    def _evaluate_numpy(self, P, gears: bool):
        """The same numbers by :func:`gear_sequences` (no compiler)."""
        res = [self._evaluate_numpy_view(P, gears, v, self._view_levels(dl)) for v, dl in zip(self.views,
                                                                                            self.view_delays)]
        obj = np.mean([r[0] for r in res], axis=0)
        return (obj, *res[0][1:])

    def _evaluate_numpy_view(self, P, gears: bool, speed, t_levels):
        B, nb = self.B, len(self.bp)
        obj, cnt, gs = np.zeros(P.shape[0]), np.zeros(P.shape[0]), []
        for a_, b_ in zip(np.r_[self.starts], np.r_[self.starts[1:], self.n]):
            sl = slice(a_, b_)
            up = np.einsum("mbi,in->mbn", P[:, : B * nb].reshape(-1, B, nb), self.W[:, sl]) + \
                P[:, 2 * B * nb: 2 * B * nb + B][:, :, None] * self.grade[None, None, sl]
            dn = np.einsum("mbi,in->mbn", P[:, B * nb: 2 * B * nb].reshape(-1, B, nb), self.W[:, sl]) + \
                P[:, 2 * B * nb: 2 * B * nb + B][:, :, None] * self.grade[None, None, sl]
            o = 2 * B * nb + B + 1
            lev = P[:, B * nb: 2 * B * nb].reshape(-1, B, nb)[:, :, 0]  # the braking downshift speeds (M, B)
            t_b = preview_time_to_level(lev[:, :, None], t_levels[:, None, None, sl])
            own = dn
            up, dn = preview_thresholds(up, dn, t_b, P[:, o: o + B][:, :, None], P[:, o + B: o + 2 * B][:, :, None],
                                        P[:, o + 2 * B: o + 3 * B][:, :, None])
            dn = braking_hold(dn, own, self.braking[None, None, sl], P[:, o + 3 * B: o + 4 * B][:, :, None])
            g = gear_sequences(speed[sl], self.dt[sl], up, dn, P[:, 2 * B * nb + B])
            prev = np.concatenate([np.zeros((g.shape[0], 1), np.int8), g[:, :-1]], axis=1)
            sh = g != prev
            cg = np.take_along_axis(self.c[:, sl].T[None].repeat(g.shape[0], 0), g[..., None].astype(int), 2)[..., 0]
            sg = np.take_along_axis(self.s[:, sl].T[None].repeat(g.shape[0], 0), g[..., None].astype(int), 2)[..., 0]
            obj += ((cg + sh * sg) * self.omega[sl]).sum(axis=1)
            cnt += sh.sum(axis=1)
            gs.append(g)
        obj = np.where(obj > 0.5 * INFEASIBLE_COST * float(np.max(self.omega, initial=0.0)), np.inf, obj)
        return (obj, cnt, np.hstack(gs)) if gears else (obj, cnt)
