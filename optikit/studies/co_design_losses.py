"""The loss model of the convex co-design (issue 16), one axle at a time, as numbers per step.

For fixed speeds (the cycle and the ratio fix them) the motor-plus-inverter
loss of the thesis models is, in the motoring and generating torques
``T± >= 0`` and the scale ``s``, ``copper (T⁺ − T⁻)² / s + lin± T± + quad± T±²
+ speed_loss s``: the perspective ``s ℓ(T / s, ω)`` of a convex quadratic
``ℓ`` per speed.  :func:`axle_coefficients` is the one place that reads the
physics (the component functions of :mod:`optikit.components` at probe
points); :func:`fit_switching_loss` replaces the inverter's switching loss
(concave in the current for the diode, ``K_i = 0.6``) by a convex fit.
:func:`map_axle_coefficients` is the same for a map-based driveline (a VECTO
truck): the motor map's loss per speed fitted by a convex quadratic per torque
sign, the drivetrain's loss maps by lines in the wheel force (see its
docstring for why each term stays convex).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls

from optikit.components import inverter as inverter_c, motor as motor_c, motor_map as mm, transmission
from optikit.components import vecto_truck as vt

__all__ = ["SwitchingFit", "fit_switching_loss", "AxleCoefficients", "axle_coefficients", "MapAxleCoefficients",
           "map_axle_coefficients"]


@dataclass(frozen=True)
class SwitchingFit:
    """Convex fit ``P_sw(I) ≈ a I + b I²`` (a, b >= 0) of the inverter's switching loss (eq 4.11).

    Attributes
    ----------
    linear_w_per_a, quadratic_w_per_a2
        The coefficients. [W/A], [W/A²]
    fit_current_a
        The fit is least squares over ``(0, fit_current_a]``. [A]
    envelope_current_a
        Largest current of the design box, where the worst error is sought. [A]
    worst_error_w, worst_error_current_a
        Largest ``|fit − exact|`` of the switching loss over ``(0, envelope_current_a]`` and where. [W], [A]
    worst_relative_error
        Largest ``|fit − exact| / exact total inverter loss`` over the envelope (speeds 0 to the motor's
        maximum, both torque signs, currents above 5 % of ``fit_current_a``). [-]
    """

    linear_w_per_a: float
    quadratic_w_per_a2: float
    fit_current_a: float
    envelope_current_a: float
    worst_error_w: float
    worst_error_current_a: float
    worst_relative_error: float

    def __call__(self, current_a):
        """The fitted switching loss. [W]"""
        return self.linear_w_per_a * current_a + self.quadratic_w_per_a2 * current_a ** 2


def fit_switching_loss(inverter, motor, fit_current_a: float, envelope_current_a: float,
                       n_points: int = 400) -> SwitchingFit:
    """Fit the switching loss of :func:`optikit.components.inverter.losses_w` by ``a I + b I²``.

    Parameters
    ----------
    inverter, motor
        The inverter and the (unscaled) motor it drives.
    fit_current_a
        Least squares on a uniform grid over ``(0, fit_current_a]``. [A]
    envelope_current_a
        The worst error is reported over ``(0, envelope_current_a]``. [A]
    """
    i = np.linspace(0.0, fit_current_a, n_points + 1)[1:]
    w = np.full_like(i, 0.5 * motor_c.corner_speed_rad_s(motor))  # switching does not depend on ω or the sign
    exact = np.asarray(inverter_c.losses_w(inverter, motor, i, w, np.ones_like(i))["switching"], dtype=float)
    (a, b), _ = nnls(np.column_stack([i, i * i]), exact)
    fit = SwitchingFit(float(a), float(b), float(fit_current_a), float(envelope_current_a), 0.0, 0.0, 0.0)
    ie = np.linspace(0.0, max(envelope_current_a, fit_current_a), 2 * n_points + 1)[1:]
    ex_e = np.asarray(inverter_c.losses_w(inverter, motor, ie, np.full_like(ie, w[0]), np.ones_like(ie))
                      ["switching"], dtype=float)
    err = np.abs(fit(ie) - ex_e)
    k = int(np.argmax(err))
    # relative to the whole inverter loss, over speeds and both signs
    rel = 0.0
    big = ie >= 0.05 * fit_current_a
    for omega in np.linspace(0.0, motor.max_speed_rad_s, 9):
        for sign in (1.0, -1.0):
            tot = np.asarray(inverter_c.losses_w(inverter, motor, ie, np.full_like(ie, omega), sign * np.ones_like(ie))
                             ["total"], dtype=float)
            rel = max(rel, float(np.max(err[big] / tot[big])))
    return SwitchingFit(float(a), float(b), float(fit_current_a), float(envelope_current_a), float(err[k]),
                        float(ie[k]), rel)


@dataclass(frozen=True)
class AxleCoefficients:
    """Per-step coefficients of one axle's motor and inverter for fixed speeds (unscaled motor, s = 1).

    With ``T⁺, T⁻ >= 0`` the motoring and generating torque [N·m] and ``s`` the
    scale, the electrical power of the axle is ``ω (T⁺ − T⁻) + copper (T⁺² +
    T⁻²) / s + lin± T± + quad± T±² + speed_loss s`` [W], its wheel force
    ``wheel_motoring T⁺ − wheel_generating T⁻`` [N], with ``T⁺ <= s
    torque_max`` and ``T⁻ <= s regen_torque_max``.
    """

    omega_rad_s: np.ndarray
    wheel_motoring_n_per_nm: np.ndarray
    wheel_generating_n_per_nm: np.ndarray
    copper_w_per_nm2: np.ndarray
    linear_motoring_w_per_nm: np.ndarray
    linear_generating_w_per_nm: np.ndarray
    quadratic_motoring_w_per_nm2: np.ndarray
    quadratic_generating_w_per_nm2: np.ndarray
    speed_loss_w: np.ndarray
    torque_max_nm: np.ndarray
    regen_torque_max_nm: np.ndarray


def axle_coefficients(motor, inverter, fit: SwitchingFit, speed_mps, ratio, wheel_radius_m: float,
                      efficiency: float, regen_enable) -> AxleCoefficients:
    """The loss model of one axle as coefficients per step (the one place the convex model reads the physics).

    Each coefficient is a component function evaluated at a probe point: the
    copper loss at 1 N·m (it is ``∝ T²``), the speed losses at 0 N·m, the
    conduction loss at two currents (it is ``A I + B I²``), the envelope, and
    the transmission at ±1 N·m.

    Parameters
    ----------
    motor, inverter
        The unscaled motor and its inverter.
    fit
        The convex switching-loss fit.
    speed_mps, ratio
        Mean speed and ratio of each step. [m/s], [-]
    wheel_radius_m, efficiency
        Transmission. [m], [-]
    regen_enable
        1 where the motor may regenerate in the step, else 0. [-]
    """
    v = np.asarray(speed_mps, dtype=float)
    g = np.broadcast_to(np.asarray(ratio, dtype=float), v.shape)
    omega = np.asarray(transmission.motor_speed_rad_s(v, g, wheel_radius_m), dtype=float)
    one = np.ones_like(v)
    copper = np.asarray(motor_c.losses_w(motor, one, omega)["copper"], dtype=float)
    speed = np.asarray(motor_c.losses_w(motor, 0.0 * one, omega)["total"], dtype=float)
    t_probe = motor.max_torque_nm
    i1 = np.asarray(motor_c.current_a(motor, t_probe * one, omega), dtype=float)
    lin, quad = {}, {}
    for name, sign in (("m", 1.0), ("g", -1.0)):
        c1 = np.asarray(inverter_c.losses_w(inverter, motor, i1, omega, sign * one)["conduction"], dtype=float)
        c2 = np.asarray(inverter_c.losses_w(inverter, motor, 2.0 * i1, omega, sign * one)["conduction"], dtype=float)
        b_i2 = 0.5 * (c2 - 2.0 * c1)  # B I1²
        lin[name] = (c1 - b_i2 + fit.linear_w_per_a * i1) / t_probe
        quad[name] = (b_i2 + fit.quadratic_w_per_a2 * i1 ** 2) / t_probe ** 2
    regen = np.asarray(regen_enable, dtype=float) * np.asarray(motor_c.regen_torque_limit_nm(motor, omega), dtype=float)
    return AxleCoefficients(
        omega_rad_s=omega,
        wheel_motoring_n_per_nm=np.asarray(transmission.wheel_force_n(one, g, wheel_radius_m, efficiency), dtype=float),
        wheel_generating_n_per_nm=-np.asarray(transmission.wheel_force_n(-one, g, wheel_radius_m, efficiency),
                                              dtype=float),
        copper_w_per_nm2=copper,
        linear_motoring_w_per_nm=lin["m"], linear_generating_w_per_nm=lin["g"],
        quadratic_motoring_w_per_nm2=np.maximum(quad["m"], 0.0),
        quadratic_generating_w_per_nm2=np.maximum(quad["g"], 0.0),
        speed_loss_w=speed,
        torque_max_nm=np.asarray(motor_c.max_torque_nm(motor, omega), dtype=float),
        regen_torque_max_nm=regen,
    )


# ----------------------------------------------------------------------------------------------------------
# A map-based driveline (a VECTO truck): the same kind of coefficients from its maps
# ----------------------------------------------------------------------------------------------------------

#: Fit points per branch of each row's motor-map fit and of its drivetrain (chain) fit.
_MAP_FIT_POINTS = 25


@dataclass(frozen=True)
class MapAxleCoefficients:
    """Per-row convex surrogate of a map-based driveline (motors at count ``n s``, stages fixed).

    With ``T⁺, T⁻ >= 0`` the motoring and generating torque of all motors together [N·m] and ``s`` the
    torque scale (the motor count's multiplier), the electric power of the motors is
    ``ω (T⁺ − T⁻) + no_load s + lin± T± + quad± T±² / s`` [W]: ``s n ℓ(T / (n s))`` with ``ℓ`` the
    per-branch convex quadratic fitted to one motor's map loss ``ω T_loss(ω, t)`` at the row's speed
    (``quad± = d₂± / n``, ``no_load = n d₀``).  The drivetrain (axle gear, gear, motor stage, each
    from its loss map or efficiency) needs the motor torque ``τ(F) = max_j (chain_offset_j +
    chain_slope_j F)`` for the wheel force ``F`` [N] (one piece, or two split at F = 0 when the row's
    demand changes sign over the design box); the motors must give ``T⁺ − T⁻ >= τ(F_demand)``.
    Limits: ``T⁺ <= s torque_max``, ``T⁻ <= s regen_torque_max``.

    Attributes ending in ``_error_*`` are the worst ``|fit − map|`` over the fit's domain, per row.
    """

    omega_rad_s: np.ndarray
    count: float
    no_load_w: np.ndarray
    linear_motoring_w_per_nm: np.ndarray
    linear_generating_w_per_nm: np.ndarray
    quadratic_motoring_w_per_nm2: np.ndarray
    quadratic_generating_w_per_nm2: np.ndarray
    torque_max_nm: np.ndarray
    regen_torque_max_nm: np.ndarray
    chain_offset_nm: np.ndarray
    chain_slope_nm_per_n: np.ndarray
    motor_fit_error_w: np.ndarray
    motor_fit_error_rel: np.ndarray
    chain_fit_error_nm: np.ndarray
    chain_fit_error_rel: np.ndarray
    motor_torque_lo_nm: np.ndarray
    motor_torque_hi_nm: np.ndarray


def _fit_branch(x_lo, x_hi, values_fn, n_points: int):
    """Least squares ``e0 + e1 x + e2 x²`` with ``e2 >= 0`` over ``[x_lo, x_hi]`` per row (vectorised).

    ``values_fn(x)`` gives the data at the points ``x`` (rows × points).  Returns (d0, d1, d2, worst error,
    the data) with the coefficients in ``x``.
    """
    u = np.linspace(0.0, 1.0, n_points)
    span = np.maximum(x_hi - x_lo, 1e-9)
    x = x_lo[:, None] + span[:, None] * u[None, :]
    y = values_fn(x)
    full = np.linalg.pinv(np.column_stack([np.ones_like(u), u, u * u]))  # 3 × K, the same for every row
    e = y @ full.T
    lin = np.linalg.pinv(np.column_stack([np.ones_like(u), u]))
    e_lin = y @ lin.T
    neg = e[:, 2] < 0.0  # the curvature bound active: the best line (the bound-constrained least squares)
    e[neg, :2], e[neg, 2] = e_lin[neg], 0.0
    fit = e[:, :1] + e[:, 1:2] * u + e[:, 2:3] * u * u
    err = np.max(np.abs(fit - y), axis=1)
    # back to x: e(u) with u = (x − x_lo) / span
    d2 = e[:, 2] / span ** 2
    d1 = e[:, 1] / span - 2.0 * d2 * x_lo
    d0 = e[:, 0] - e[:, 1] * x_lo / span + d2 * x_lo ** 2
    return d0, d1, d2, err, y


def _fit_both(x_pos, x_neg, values_fn, n_points: int):
    """Least squares ``d0 + d1⁺ t⁺ + d2⁺ t⁺² + d1⁻ t⁻ + d2⁻ t⁻²`` over ``[−x_neg, x_pos]``
    (``t± = max(±t, 0)``), curvatures >= 0 (every active set tried, the best feasible kept), per row.  Returns the five
    coefficients in ``t``, the worst error and the data."""
    u = np.linspace(0.0, 1.0, n_points)[1:]
    t = np.concatenate([-(x_neg[:, None] * u[::-1]), np.zeros((x_pos.size, 1)), x_pos[:, None] * u], axis=1)
    y = values_fn(t)
    z = np.zeros_like(u)
    up = np.concatenate([z, [0.0], u])
    um = np.concatenate([u[::-1], [0.0], z])
    cols = [np.ones_like(up), up, up * up, um, um * um]  # in the scaled branches u± = t± / x±
    best = np.full(x_pos.size, np.inf)
    coef = np.zeros((x_pos.size, 5))
    for drop in ((), (2,), (4,), (2, 4)):
        keep = [c for c in range(5) if c not in drop]
        e = np.zeros((x_pos.size, 5))
        e[:, keep] = y @ np.linalg.pinv(np.column_stack([cols[c] for c in keep])).T
        res = np.sum((e @ np.vstack(cols) - y) ** 2, axis=1)
        ok = (e[:, 2] >= 0.0) & (e[:, 4] >= 0.0) & (res < best)
        best[ok], coef[ok] = res[ok], e[ok]
    err = np.max(np.abs(coef @ np.vstack(cols) - y), axis=1)
    sp, sn = np.maximum(x_pos, 1e-9), np.maximum(x_neg, 1e-9)
    return (coef[:, 0], coef[:, 1] / sp, coef[:, 2] / sp ** 2, coef[:, 3] / sn, coef[:, 4] / sn ** 2, err, y)


def map_axle_coefficients(driveline, speed_mps, gear, wheel_radius_m: float, regen_enable, force_lo_n, force_hi_n,
                          scale_min: float, scale_max: float) -> MapAxleCoefficients:
    """The convex surrogate of a VECTO truck's map-based driveline, per row (the rows' speeds and gears fixed).

    Why each term stays convex (and how it is fitted):

    * **motors**: at the row's fixed motor speed ``ω`` one motor's map loss ``ℓ(t) = ω T_loss(ω, t)``
      (:func:`optikit.components.motor_map.loss_w`: motor and inverter) is fitted by a quadratic per
      torque sign, least squares with a non-negative curvature (every active set of the bounds tried,
      the best feasible kept), over the per-motor torques the row can reach: ``τ(F_demand) / (n s)``
      over the design box, clipped to the motor's envelope at ``ω`` (braking rows: from 0 to the
      generating limit).  The ``n s`` motors share the torque equally (VECTO's count law), so the group
      loses ``n s ℓ(T / (n s)) = n d₀ s + d₁ T + d₂ T² / (n s)``: the perspective of a convex
      function, jointly convex in ``(T, s)`` (``quad_over_lin``).  Motoring and generating are two
      non-negative torques, so the power is a sum of convex terms in them; using both at once costs
      ``ω + d₁⁺ − ω + d₁⁻ > 0`` per N·m (the map's loss grows with ``|t|``), so it never pays.
    * **drivetrain** (axle gear, gear, motor stage: loss maps or efficiencies, not scaled by ``s``): the
      motor torque the wheels need, ``τ(F)`` (:func:`optikit.components.vecto_truck.backward_chain`), is
      only ever read at the row's demand ``F = F₀ + M f₁ + s f₂``, affine in the design; ``τ`` is fitted
      by a line over the demand's range in the box (two lines split at ``F = 0`` when it changes sign,
      their maximum: convex because the loss maps lose more the more torque they carry).  The
      constraint ``T⁺ − T⁻ >= τ(F)`` is then linear (max of lines: one linear constraint per line);
      with the power increasing in the torque it holds with equality at the optimum, and a smaller
      generating torque than the demand needs means friction braking.
    * **limits**: ``T⁺ <= n s T_max(ω)``, ``T⁻ <= n s |T_gen(ω)|`` × regeneration share: linear.

    Parameters
    ----------
    driveline
        :class:`~optikit.components.vecto_truck.VectoDriveline` at the design's ratios and count ``n``.
    speed_mps, gear
        Mean speed and gear (0 = first) of each row. [m/s], [-]
    wheel_radius_m
        Dynamic wheel radius. [m]
    regen_enable
        Share of each row in which the motors may regenerate. [-]
    force_lo_n, force_hi_n
        Smallest and largest wheel-force demand of each row over the design box. [N]
    scale_min, scale_max
        Bounds of ``s``. [-]
    """
    v = np.asarray(speed_mps, dtype=float)
    g = np.asarray(gear, dtype=float)
    share = np.asarray(regen_enable, dtype=float) * np.ones_like(v)
    n = float(driveline.motor.count)
    m = driveline.motor.motor
    omega = np.asarray(vt.motor_speed_rad_s(driveline, v, wheel_radius_m, g), dtype=float)
    t_max = np.asarray(mm.max_torque_nm(m, omega), dtype=float)
    t_gen = -np.asarray(mm.min_torque_nm(m, omega), dtype=float)
    k = _MAP_FIT_POINTS
    rows = v.size
    lo, hi = np.asarray(force_lo_n, dtype=float), np.asarray(force_hi_n, dtype=float)

    # --- the drivetrain: tau(F) by a line over the demand's range (two lines split at 0 when it changes sign)
    off, slope = np.zeros((rows, 2)), np.zeros((rows, 2))
    c_err, c_ref = np.zeros(rows), np.ones(rows)
    mixed = (lo < 0.0) & (hi > 0.0)
    pieces = [(np.flatnonzero(~mixed), lo, hi, (0, 1)), (np.flatnonzero(mixed), lo, 0.0 * hi, (0,)),
              (np.flatnonzero(mixed), 0.0 * lo, hi, (1,))]
    for idx, a_all, b_all, cols in pieces:
        if not idx.size:
            continue
        a, b = a_all[idx], b_all[idx]
        f = a[:, None] + (b - a)[:, None] * np.linspace(0.0, 1.0, k)
        y = np.asarray(vt.backward_chain(driveline, f * wheel_radius_m, (v[idx] / wheel_radius_m)[:, None],
                                         g[idx][:, None])["motor_torque_nm"], dtype=float) * n
        b1, a1 = _line_fit(f, y)
        for q in cols:
            off[idx, q], slope[idx, q] = a1, b1
        c_err[idx] = np.maximum(c_err[idx], np.max(np.abs(a1[:, None] + b1[:, None] * f - y), axis=1))
        c_ref[idx] = np.maximum(c_ref[idx], np.max(np.abs(y), axis=1))

    # --- the per-motor torques each row can reach: tau(F) / (n s) over the box, within the envelope
    tau = np.max([off[:, q][:, None] + slope[:, q][:, None] * np.column_stack([lo, hi]) for q in range(2)], axis=0)
    per = np.concatenate([tau / (n * scale_min), tau / (n * scale_max)], axis=1)
    regen = (share > 0.0) & (lo < 0.0)
    t_lo = np.where(regen, -t_gen, np.clip(np.min(per, axis=1), 0.0, t_max))  # braking: down to the limit
    t_hi = np.clip(np.max(per, axis=1), 0.0, t_max)

    def loss_of(i):
        return lambda t: np.asarray(mm.loss_w(m, t, np.broadcast_to(omega[i][:, None], t.shape)), dtype=float)

    d0, d1p, d2p, d1m, d2m = (np.zeros(rows) for _ in range(5))
    m_err, m_ref = np.zeros(rows), np.ones(rows)
    motoring = t_lo >= 0.0                      # traction side only: [t_lo, t_hi]
    generating = (t_lo < 0.0) & (t_hi <= 1e-6)  # generating side only: t in [t_lo, 0]
    both = (t_lo < 0.0) & ~generating
    for sel, kind in ((motoring, "m"), (generating, "g"), (both, "b")):
        i = np.flatnonzero(sel)
        if not i.size:
            continue
        f = loss_of(i)
        if kind == "m":
            a0, a1, a2, err, y = _fit_branch(t_lo[i], np.maximum(t_hi[i], t_lo[i] + 1.0), f, k)
            d0[i], d1p[i], d2p[i] = a0, a1, a2
            d1m[i], d2m[i] = a1, a2  # unused (no generating torque): the mirror keeps the kink convex
        elif kind == "g":
            a0, a1, a2, err, y = _fit_branch(np.zeros(i.size), -t_lo[i], lambda x, f=f: f(-x), k)
            d0[i], d1m[i], d2m[i] = a0, a1, a2
            d1p[i], d2p[i] = a1, a2  # unused (no motoring torque)
        else:
            d0[i], d1p[i], d2p[i], d1m[i], d2m[i], err, y = _fit_both(t_hi[i], -t_lo[i], f, k)
        m_err[i] = err
        m_ref[i] = np.maximum(1.0, np.max(np.abs(y), axis=1))
    return MapAxleCoefficients(
        omega_rad_s=omega, count=n, no_load_w=n * d0, linear_motoring_w_per_nm=d1p, linear_generating_w_per_nm=d1m,
        quadratic_motoring_w_per_nm2=d2p / n, quadratic_generating_w_per_nm2=d2m / n,
        torque_max_nm=n * t_max, regen_torque_max_nm=n * t_gen * share * regen,
        chain_offset_nm=off, chain_slope_nm_per_n=slope, motor_fit_error_w=n * m_err, motor_fit_error_rel=m_err / m_ref,
        chain_fit_error_nm=c_err, chain_fit_error_rel=c_err / c_ref,
        motor_torque_lo_nm=n * t_lo, motor_torque_hi_nm=n * t_hi)


def _line_fit(x, y):
    """Least-squares line ``y ≈ a + b x`` per row of ``x, y`` (rows × points): (b, a)."""
    xm, ym = x.mean(axis=1), y.mean(axis=1)
    sxx = np.sum((x - xm[:, None]) ** 2, axis=1)
    b = np.where(sxx > 0, np.sum((x - xm[:, None]) * (y - ym[:, None]), axis=1) / np.maximum(sxx, 1e-300), 0.0)
    return b, ym - b * xm
