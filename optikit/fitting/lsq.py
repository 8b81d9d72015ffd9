"""Loss constants by non-negative least squares: a convex problem, its global optimum in microseconds.

The losses of eq 3.9 (with the current-based copper term of section 4.4) are
linear in ``k = (k_c, k_h, k_ed, k_w)``: ``L(T, ω) = a(T, ω) · k`` with
``a = ((k_T I)², ω, ω², ω³)``.  The map gives a measured loss ``L_i`` at each
point (:class:`optikit.fitting.maps.LossData`), so

    minimise  Σ_i (w_i (a_i · k - L_i))²   subject to  k >= 0

is a non-negative least-squares problem: convex, with a global optimum that
:func:`scipy.optimize.nnls` (Lawson-Hanson active set) finds exactly in a few
iterations.  The columns of the weighted design matrix are scaled to unit
2-norm first (raw, ``ω`` is ~1e2 rad/s where ``ω³`` and ``(k_T I)²`` reach
~1e7, and the constants range from ``k_w`` ~ 1e-5 to ``k_h`` ~ 10), which
makes the problem well conditioned; the condition number after scaling is
reported.

Weights (``weights=``):

``"efficiency"`` (default)
    ``w_i = η_i² / P_i`` motoring, ``1 / P_i`` generating (×100, so the
    residual is in percentage points).  Since ``1/η = 1 + L/P`` motoring and
    ``η = 1 - L/P`` generating, ``w_i (a_i·k - L_i)`` is the first-order
    efficiency error ``-Δη_i`` (exact when generating): least squares on the
    losses with these weights is least squares on the efficiency, the
    quantity the map gives and the match share measures.  It is the
    maximum-likelihood estimate for Gaussian noise on the map's efficiency.
``"uniform"``
    ``w_i = 1``: absolute loss error in watts; dominated by the
    high-power points, where a watt matters least for the efficiency.
``"inverse-loss"``
    ``w_i = 1 / L_tot,i`` (measured total loss, floored at 1e-3 of its
    largest value): relative loss error.

Polish (``polish=``), optional and local, started from the convex optimum:

``"none"`` (default)
    The global optimum above, status ``"optimal"``.
``"rms"``
    Exact (not linearised) least squares on the efficiency error,
    ``min Σ Δη_i²`` over ``k >= 0`` with :func:`scipy.optimize.least_squares`
    (trust-region reflective, analytic Jacobian).  Non-convex in general but
    close to the convex problem; status ``"local"``.
``"match"``
    Maximise the match share itself (the thesis's cost).  Each point matches
    when its motor loss lies in an interval ``[lo_i, hi_i]`` (the ±0.5-point
    band mapped to watts, exactly), so along any line ``k + t d`` the match
    count is a step function whose maximum a sort of the 2n interval ends
    finds exactly.  The polish is a coordinate/random-direction ascent with
    these exact line searches (fixed seed), stopped after three rounds
    without gain.  A local, heuristic maximum: status ``"local"``.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import least_squares, nnls

from optikit.errors import MapError, did_you_mean
from optikit.fitting.maps import CONSTANT_NAMES, LossData
from optikit.fitting.report import FitResult, make_result, match_bands_w

__all__ = ["WEIGHTS", "POLISH", "loss_weights", "fit_lsq"]

#: Accepted values of ``weights``, the default first.
WEIGHTS = ("efficiency", "uniform", "inverse-loss")
#: Accepted values of ``polish``, the default first.
POLISH = ("none", "rms", "match")

_OBJECTIVES = {
    "efficiency": ("min Σ (w_i (a_i·k - L_i))² s.t. k >= 0, w_i = 100 η_i²/P_i motoring, 100/P_i generating "
                   "(linearised efficiency error; convex NNLS); value = weighted RMS residual [pt]"),
    "uniform": "min Σ (a_i·k - L_i)² s.t. k >= 0 (absolute loss error; convex NNLS); value = RMS residual [W]",
    "inverse-loss": ("min Σ ((a_i·k - L_i)/L_tot,i)² s.t. k >= 0 (relative loss error; convex NNLS); "
                     "value = RMS relative residual [-]"),
}


def loss_weights(data: LossData, weights: str = "efficiency") -> np.ndarray:
    """Weight of each point's loss residual (see the module docstring).

    Returns
    -------
    numpy.ndarray
        ``efficiency``: [pt/W]; ``uniform``: [-]; ``inverse-loss``: [1/W].
    """
    if weights not in WEIGHTS:
        raise MapError(f"weights '{weights}' is not one of {', '.join(WEIGHTS)}{did_you_mean(weights, WEIGHTS)}")
    p = data.power_w
    if weights == "uniform":
        return np.ones_like(p)
    if weights == "inverse-loss":
        tot = data.total_loss_w
        floor = 1e-3 * max(float(np.max(np.abs(tot))), 1e-12)
        return 1.0 / np.maximum(tot, floor)
    return 100.0 * np.where(data.motoring, data.efficiency**2 / p, 1.0 / p)


def _standard_errors(jac: np.ndarray, resid: np.ndarray) -> tuple[np.ndarray, float]:
    """Standard errors from ``σ² (JᵀJ)⁻¹``, ``σ² = RSS / (n - p)``, and the condition number of J.

    One thin SVD ``J = U S Vᵀ`` gives both: ``(JᵀJ)⁻¹ = V S⁻² Vᵀ`` (a zero
    singular value makes the affected errors infinite).  NaN errors when n <= p.
    """
    n, p = jac.shape
    _, sv, vt = np.linalg.svd(jac, full_matrices=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    if n <= p:
        return np.full(p, np.nan), cond
    s2 = float(resid @ resid) / (n - p)
    with np.errstate(divide="ignore"):
        inv_s2 = np.where(sv > 0, 1.0 / sv**2, np.inf)
    var = s2 * np.einsum("ij,i->j", vt**2, inv_s2)
    return np.sqrt(var), cond


def _line_max(a_s: np.ndarray, lo: np.ndarray, hi: np.ndarray, u: np.ndarray, d: np.ndarray):
    """Best step ``t`` along ``u + t d`` (``u + t d >= 0``) for the match count, and that count.

    The count is the depth of the interval arrangement ``{t : lo_i <= a_i·(u + t d) <= hi_i}``;
    the returned ``t`` is the middle of the deepest stretch.
    """
    au = a_s @ u
    ad = a_s @ d
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.min(np.where(d < 0, -u / d, np.inf))
        t_lo = np.max(np.where(d > 0, -u / d, -np.inf))
    moving = ad != 0
    const = int(np.sum(~moving & (au >= lo) & (au <= hi)))
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo[moving] - au[moving]) / ad[moving]
        t2 = (hi[moving] - au[moving]) / ad[moving]
    a = np.maximum(np.minimum(t1, t2), t_lo)
    b = np.minimum(np.maximum(t1, t2), t_hi)
    ok = a <= b
    a, b = a[ok], b[ok]
    if a.size == 0:
        return 0.0, const
    ev = np.concatenate([a, b])
    step = np.concatenate([np.ones(a.size), -np.ones(b.size)])
    order = np.lexsort((-step, ev))  # at equal t, openings before closings (closed intervals)
    ev, step = ev[order], step[order]
    depth = np.cumsum(step)
    j = int(np.argmax(depth))
    nxt = ev[j + 1] if j + 1 < ev.size else ev[j]
    t = 0.5 * (ev[j] + nxt)
    if not np.isfinite(t):
        t = ev[j] if np.isfinite(ev[j]) else 0.0
    return float(t), int(depth[j]) + const


def _match_ascent(a_s, lo, hi, u0, seed=0, n_random=8, patience=3, max_rounds=50):
    """Coordinate/random-direction ascent of the match count with exact line searches."""
    rng = np.random.default_rng(seed)
    u = np.maximum(np.asarray(u0, dtype=float), 0.0)

    def count(x):
        v = a_s @ x
        return int(np.sum((v >= lo) & (v <= hi)))

    best = count(u)
    prev = u.copy()
    stall = 0
    n_lines = 0
    rounds = 0
    for rounds in range(1, max_rounds + 1):
        gained = False
        dirs = list(np.eye(u.size)) + list(rng.normal(size=(n_random, u.size)))
        if np.any(u != prev):
            dirs.insert(0, u - prev)
        prev = u.copy()
        for d in dirs:
            d = np.asarray(d) * np.maximum(u, 1e-3 * max(float(np.max(u)), 1e-12))
            t, c = _line_max(a_s, lo, hi, u, d)
            n_lines += 1
            if c > best:
                cand = np.maximum(u + t * d, 0.0)
                cc = count(cand)
                if cc > best:
                    u, best, gained = cand, cc, True
        stall = 0 if gained else stall + 1
        if stall >= patience:
            break
    return u, best, {"rounds": rounds, "line_searches": n_lines}


def fit_lsq(data: LossData, weights: str = "efficiency", polish: str = "none", seed: int = 0) -> FitResult:
    """Fit the loss constants by (weighted) non-negative least squares.

    Parameters
    ----------
    data
        The map's regression (:func:`optikit.fitting.maps.loss_data`).
    weights
        ``"efficiency"`` (default), ``"uniform"`` or ``"inverse-loss"``; see the module docstring.
    polish
        ``"none"`` (default: the global optimum of the convex problem),
        ``"rms"`` or ``"match"`` (local refinements; see the module docstring).
    seed
        Seed of the random directions of the ``"match"`` polish.

    Returns
    -------
    FitResult
        ``runtime_s`` covers weighting, scaling, the NNLS solve, the
        standard errors and the polish.
    """
    if polish not in POLISH:
        raise MapError(f"polish '{polish}' is not one of {', '.join(POLISH)}{did_you_mean(polish, POLISH)}")
    t0 = time.perf_counter()
    w = loss_weights(data, weights)
    a_w = data.regressors * w[:, None]
    y_w = data.motor_loss_w * w
    scale = np.linalg.norm(a_w, axis=0)
    notes = []
    dead = scale == 0
    if dead.any():
        notes.append("no information on " + ", ".join(n for n, z in zip(CONSTANT_NAMES, dead) if z)
                     + " in this map: set to 0")
        scale = np.where(dead, 1.0, scale)
    j = a_w / scale
    try:
        u, _ = nnls(j, y_w)
        status, success = "optimal", True
    except RuntimeError as exc:  # iteration limit of the active-set method
        u = np.zeros(j.shape[1])
        status, success = "failed", False
        notes.append(f"nnls: {exc}")
    resid = j @ u - y_w
    se, cond = _standard_errors(j, resid)
    se = se / scale
    stats = {"solver": "scipy.optimize.nnls", "condition_number": cond, "rss": float(resid @ resid)}
    objective = _OBJECTIVES[weights]
    objective_value = float(np.sqrt(np.mean(resid**2)))

    if polish == "rms" and success:
        p, l_inv, mot = data.power_w, data.inverter_loss_w, data.motoring
        a_s = data.regressors / scale

        def fun(x):
            return 100.0 * (data.model_efficiency(x / scale) - data.efficiency)

        def jac(x):
            tot = a_s @ x + l_inv
            de = np.where(mot, -p / (p + tot) ** 2, -1.0 / p)
            return 100.0 * de[:, None] * a_s

        sol = least_squares(fun, u, jac=jac, bounds=(0.0, np.inf), x_scale="jac", method="trf")
        u = sol.x
        status, success = "local", bool(sol.success)
        se = _standard_errors(sol.jac, sol.fun)[0] / scale
        stats.update({"polish_solver": "scipy.optimize.least_squares (trf)", "polish_nfev": int(sol.nfev),
                      "polish_message": sol.message})
        objective = "min Σ Δη_i² s.t. k >= 0 (exact efficiency error; local, from the NNLS optimum); value = RMS [pt]"
        objective_value = float(np.sqrt(np.mean(sol.fun**2)))
    elif polish == "match" and success:
        lo, hi = match_bands_w(data)
        a_s = data.regressors / scale
        u, best, info = _match_ascent(a_s, lo, hi, u, seed=seed)
        status = "local"
        se = None
        stats.update({"polish_solver": "exact line-search ascent of the match count", **info})
        objective = ("max share of points with |Δη| <= 0.5 pt s.t. k >= 0 (local ascent with exact line searches, "
                     "from the NNLS optimum); value = match share [-]")
        objective_value = best / data.n_points
    k = np.where(dead, 0.0, u / scale)
    runtime = time.perf_counter() - t0
    return make_result(
        data, k, method="lsq", status=status, success=success, runtime_s=runtime, objective=objective,
        objective_value=objective_value, settings={"weights": weights, "polish": polish, "seed": seed,
                                                    "column_scaling": "unit 2-norm of the weighted regressors"},
        standard_errors=se, stats=stats, notes=tuple(notes),
    )
