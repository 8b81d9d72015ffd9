"""The thesis's particle swarm (section 3.2.2), kept as the baseline to beat.

A swarm of 50 particles, each a candidate ``(k_c, k_h, k_ed, k_w)``, moves
for 100 iterations (the thesis's settings) to maximise the cost of section
3.2.1: the share of map points whose model efficiency is within 0.5
percentage points of the map's.  Position and velocity (eqs 3.12, 3.13)::

    v_i(t+1) = w v_i(t) + r1 c1 (pbest_i(t) - x_i(t)) + r2 c2 (gbest(t) - x_i(t))
    x_i(t+1) = x_i(t) + v_i(t+1)

Eq 3.13 of the thesis prints the cognitive term as ``pbest_i(t) + x_i(t)``, a
typo: with ``+`` the term does not point towards the personal best and the
swarm diverges.  The standard ``pbest - x`` is used here.

Settings the thesis does not give, chosen and documented here:

* coefficients: Clerc and Kennedy's constriction values ``w = 0.7298``,
  ``c1 = c2 = 1.49618`` (χ for φ = 4.1; "The particle swarm - explosion,
  stability, and convergence", IEEE TEC 6(1), 2002), the usual default;
* ``r1``, ``r2``: uniform on [0, 1), drawn per particle and per dimension
  from :func:`numpy.random.default_rng` with a fixed seed (0);
* search box: ``0 <= k_j <= 2 max_i L_i / max_i a_ij`` (twice the value at
  which term j alone would explain the largest measured loss), or one given;
  the particles move in the box scaled to the unit cube, start uniformly in
  it with zero velocity, speed clamped to 0.2 box widths per iteration, and
  stop at its walls (that velocity component set to zero);
* personal and global bests replaced only on strict improvement.

All particles are evaluated together, and in loss space: each point's
±0.5-point band is mapped once to an interval of motor loss (an exact
equivalence, :func:`optikit.fitting.report.match_bands_w`), so an iteration
costs one ``(n, 4) @ (4, 50)`` product and two comparisons.  A fast baseline
is a fair one.
"""

from __future__ import annotations

import time

import numpy as np

from optikit.fitting.maps import CONSTANT_NAMES, LossData
from optikit.fitting.report import MATCH_TOLERANCE_PTS, FitResult, make_result, match_bands_w

__all__ = ["SWARM_SIZE", "ITERATIONS", "INERTIA", "C1", "C2", "VELOCITY_CLAMP", "BOX_FACTOR", "search_box",
           "match_share_batch", "fit_pso", "max_match_share"]

#: Particles in the swarm (thesis section 3.2.2). [-]
SWARM_SIZE = 50
#: Iterations (thesis section 3.2.2). [-]
ITERATIONS = 100
#: Inertia coefficient w (Clerc-Kennedy constriction factor χ for φ = 4.1). [-]
INERTIA = 0.7298
#: Cognitive acceleration coefficient c1 = χ φ1, φ1 = 2.05. [-]
C1 = 1.49618
#: Social acceleration coefficient c2 = χ φ2, φ2 = 2.05. [-]
C2 = 1.49618
#: Largest step per iteration, as a share of the box width. [-]
VELOCITY_CLAMP = 0.2
#: Upper end of the default box, relative to the value at which one term explains the largest loss. [-]
BOX_FACTOR = 2.0


def search_box(data: LossData) -> tuple[np.ndarray, np.ndarray]:
    """Default search box ``[0, 2 max L / max a_j]`` for each constant. [SI units of the constants]"""
    l_max = float(np.max(data.motor_loss_w))
    a_max = np.max(data.regressors, axis=0)
    hi = np.where((a_max > 0) & (l_max > 0), BOX_FACTOR * max(l_max, 0.0) / np.where(a_max > 0, a_max, 1.0), 1.0)
    return np.zeros(len(CONSTANT_NAMES)), hi


def match_share_batch(data: LossData, constants: np.ndarray, tolerance_pts: float = MATCH_TOLERANCE_PTS,
                      bands: tuple | None = None):
    """Match share of each candidate; ``constants`` of shape (m, 4) gives (m,). [-]

    Evaluated in loss space (:func:`optikit.fitting.report.match_bands_w`):
    the same count as comparing efficiencies, with one matrix product.
    """
    lo, hi = match_bands_w(data, tolerance_pts) if bands is None else bands
    loss = data.regressors @ np.asarray(constants, dtype=float).T
    return np.mean((loss >= lo[:, None]) & (loss <= hi[:, None]), axis=0)


def fit_pso(data: LossData, swarm_size: int = SWARM_SIZE, iterations: int = ITERATIONS, inertia: float = INERTIA,
            c1: float = C1, c2: float = C2, seed: int = 0, box: tuple | None = None,
            velocity_clamp: float = VELOCITY_CLAMP) -> FitResult:
    """Maximise the match share with the thesis's particle swarm.

    Parameters
    ----------
    data
        The map's regression (:func:`optikit.fitting.maps.loss_data`).
    swarm_size
        Particles. [-]
    iterations
        Velocity/position updates after the initial evaluation. [-]
    inertia, c1, c2
        Coefficients w, c1, c2 of eq 3.13. [-]
    seed
        Seed of the random numbers. [-]
    box
        ``(lo, hi)`` arrays of the four constants; :func:`search_box` by default. [SI]
    velocity_clamp
        Largest step per iteration as a share of the box width. [-]

    Returns
    -------
    FitResult
        Status ``"max_iterations"``: a swarm has no optimality certificate.
        ``stats["history"]`` is the best match share after each iteration
        (thesis fig 3.2).
    """
    t0 = time.perf_counter()
    lo, hi = search_box(data) if box is None else (np.asarray(box[0], float), np.asarray(box[1], float))
    width = hi - lo
    rng = np.random.default_rng(seed)
    n_dim = len(CONSTANT_NAMES)

    bands = match_bands_w(data)

    def cost(x_unit):
        return match_share_batch(data, lo + x_unit * width, bands=bands)

    x = rng.uniform(size=(swarm_size, n_dim))
    v = np.zeros_like(x)
    f = cost(x)
    p_best, f_best = x.copy(), f.copy()
    g = int(np.argmax(f_best))
    g_best, g_cost = p_best[g].copy(), float(f_best[g])
    history = [g_cost]
    for _ in range(iterations):
        r1 = rng.uniform(size=x.shape)
        r2 = rng.uniform(size=x.shape)
        v = inertia * v + c1 * r1 * (p_best - x) + c2 * r2 * (g_best - x)
        v = np.clip(v, -velocity_clamp, velocity_clamp)
        x = x + v
        wall = (x < 0.0) | (x > 1.0)
        x = np.clip(x, 0.0, 1.0)
        v[wall] = 0.0
        f = cost(x)
        better = f > f_best
        p_best[better], f_best[better] = x[better], f[better]
        g = int(np.argmax(f_best))
        if f_best[g] > g_cost:
            g_best, g_cost = p_best[g].copy(), float(f_best[g])
        history.append(g_cost)
    k = lo + g_best * width
    runtime = time.perf_counter() - t0
    settings = {"swarm_size": swarm_size, "iterations": iterations, "inertia": inertia, "c1": c1, "c2": c2,
                "seed": seed, "velocity_clamp": velocity_clamp,
                "box_lo": dict(zip(CONSTANT_NAMES, map(float, lo))),
                "box_hi": dict(zip(CONSTANT_NAMES, map(float, hi)))}
    return make_result(
        data, k, method="pso", status="max_iterations", success=True, runtime_s=runtime,
        objective="max share of points with |Δη| <= 0.5 pt over the search box (thesis cost, particle swarm); "
                  "value = match share [-]",
        objective_value=g_cost, settings=settings, standard_errors=None,
        stats={"evaluations": swarm_size * (iterations + 1), "history": history},
    )



# --------------------------------------------------------------------------
# The thesis cost, maximised exactly: branch and bound
# --------------------------------------------------------------------------

def _max_depth(a: np.ndarray, b: np.ndarray):
    """Deepest point of the closed intervals ``[a_ij, b_ij]`` of each row (``a > b``: empty).

    Returns the depth (m,) and a ``t`` of that depth (m,), the middle of the deepest stretch.
    """
    m = a.shape[0]
    empty = a > b
    a = np.where(empty, np.inf, a)
    b = np.where(empty, np.inf, b)
    ev = np.concatenate([a, b], axis=1)
    step = np.concatenate([np.where(empty, 0, 1), np.where(empty, 0, -1)], axis=1)
    order = np.argsort(ev, axis=1, kind="stable")  # stable: at equal t, openings (first half) before closings
    ev = np.take_along_axis(ev, order, 1)
    depth = np.cumsum(np.take_along_axis(step, order, 1), axis=1)
    j = np.argmax(depth, axis=1)
    r = np.arange(m)
    t = ev[r, j]
    t_next = ev[r, np.minimum(j + 1, ev.shape[1] - 1)]
    t = np.where(np.isfinite(t_next), 0.5 * (t + t_next), t)
    return depth[r, j], np.where(np.isfinite(t), t, 0.0)


def max_match_share(data: LossData, box: tuple | None = None, incumbent=None, time_limit_s: float = 600.0,
                    batch: int = 256) -> FitResult:
    """The largest match share over the search box, certified by branch and bound.

    Not a fast method, a yardstick: it tells how far the swarm (or a polish)
    is from the best any set of constants in the box can do on this map.

    Branching is over ``(k_h, k_ed, k_w)``; ``k_c`` is solved exactly inside
    each node.  Point i matches when its motor loss ``c_i k_c + s_i·k'`` lies
    in ``[lo_i, hi_i]`` (:func:`optikit.fitting.report.match_bands_w`), an
    interval of ``k_c`` for fixed ``k'``.  Over a box of ``k'`` the speed
    loss ``s_i·k'`` lies in ``[s_i·k'_lo, s_i·k'_hi]`` (every regressor is
    >= 0), so the deepest point of the widened ``k_c`` intervals bounds the
    count from above, and the deepest point at the box centre is a feasible
    count from below; both by one sort.  Best-first; a node is pruned when its
    bound is not above the best count found.

    Parameters
    ----------
    data
        The map's regression.
    box
        ``(lo, hi)`` of the four constants; :func:`search_box` by default (the swarm's). [SI]
    incumbent
        Constants to start the best count from (e.g. the swarm's result). [SI]
    time_limit_s
        Stop after this time with the gap reported. [s]
    batch
        Nodes split per step. [-]

    Returns
    -------
    FitResult
        Status ``"optimal"`` when the bound met the best count (the match
        share is then the maximum over the box), ``"time_limit"`` otherwise;
        ``stats`` holds ``upper_bound_share``, ``nodes``.
    """
    t0 = time.perf_counter()
    lo_b, hi_b = search_box(data) if box is None else (np.asarray(box[0], float), np.asarray(box[1], float))
    lo, hi = match_bands_w(data)
    c = data.regressors[:, 0]
    s = data.regressors[:, 1:]
    usable = c > 0  # T != 0 always, so every point has a copper regressor
    kc_lo, kc_hi = float(lo_b[0]), float(hi_b[0])
    n = data.n_points

    def bounds(nl, nh):
        s_lo, s_hi = nl @ s.T, nh @ s.T
        with np.errstate(divide="ignore", invalid="ignore"):
            a = np.where(usable, np.maximum((lo - s_hi) / c, kc_lo), np.inf)
            b = np.where(usable, np.minimum((hi - s_lo) / c, kc_hi), -np.inf)
            ub, _ = _max_depth(a, b)
            mid = 0.5 * (nl + nh)
            s_m = mid @ s.T
            a = np.where(usable, np.maximum((lo - s_m) / c, kc_lo), np.inf)
            b = np.where(usable, np.minimum((hi - s_m) / c, kc_hi), -np.inf)
        lb, t = _max_depth(a, b)
        return ub, lb, np.column_stack([t, mid])

    front_lo, front_hi = lo_b[None, 1:].copy(), hi_b[None, 1:].copy()
    ub, lb, pts = bounds(front_lo, front_hi)
    best, best_k = int(lb[0]), pts[0]
    if incumbent is not None:
        k0 = np.asarray(incumbent, dtype=float)
        loss0 = data.regressors @ k0
        c0 = int(np.sum((loss0 >= lo) & (loss0 <= hi)))
        if c0 > best:
            best, best_k = c0, k0
    front_ub = ub
    nodes = 1
    width = np.where(hi_b[1:] > lo_b[1:], hi_b[1:] - lo_b[1:], 1.0)
    status = "optimal"
    while True:
        keep = front_ub > best
        front_lo, front_hi, front_ub = front_lo[keep], front_hi[keep], front_ub[keep]
        if front_ub.size == 0:
            break
        if time.perf_counter() - t0 > time_limit_s:
            status = "time_limit"
            break
        order = np.argsort(-front_ub, kind="stable")
        take, rest = order[:batch], order[batch:]
        nl, nh = front_lo[take], front_hi[take]
        front_lo, front_hi, front_ub = front_lo[rest], front_hi[rest], front_ub[rest]
        dim = np.argmax((nh - nl) / width, axis=1)
        r = np.arange(dim.size)
        mid = 0.5 * (nl[r, dim] + nh[r, dim])
        h1, l2 = nh.copy(), nl.copy()
        h1[r, dim] = mid
        l2[r, dim] = mid
        cl, ch = np.vstack([nl, l2]), np.vstack([h1, nh])
        ub, lb, pts = bounds(cl, ch)
        nodes += cl.shape[0]
        j = int(np.argmax(lb))
        if lb[j] > best:
            best, best_k = int(lb[j]), pts[j]
        grow = ub > best
        front_lo = np.vstack([front_lo, cl[grow]])
        front_hi = np.vstack([front_hi, ch[grow]])
        front_ub = np.concatenate([front_ub, ub[grow]])
    upper = int(front_ub.max()) if front_ub.size else best
    runtime = time.perf_counter() - t0
    return make_result(
        data, best_k, method="bnb", status=status, success=True, runtime_s=runtime,
        objective="max share of points with |Δη| <= 0.5 pt over the search box (branch and bound, certified); "
                  "value = match share [-]",
        objective_value=best / n,
        settings={"box_lo": dict(zip(CONSTANT_NAMES, map(float, lo_b))),
                  "box_hi": dict(zip(CONSTANT_NAMES, map(float, hi_b))), "time_limit_s": time_limit_s},
        stats={"nodes": nodes, "upper_bound_share": upper / n, "best_count": best},
    )
