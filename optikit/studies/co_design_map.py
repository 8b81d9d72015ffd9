"""The convex co-design (issue 16) for a truck of map-based components: a VECTO job (the generic E2).

:class:`MapConvexModel` is :class:`~optikit.studies.convex_model.ConvexModel` with the physics of
:mod:`optikit.components.vecto_truck` in place of the thesis truck's:

* **wheel force demand** from the backward model's own :meth:`~optikit.backward.model.BackwardModel.
  wheel_force_demand_n` (VECTO's road load: cross-wind drag area, the interval's drag average, the
  rotating masses in the step's gear).  It is affine in the design: ``F = F₀ + M f₁ + s f₂``, the mass
  ``M`` affine in ``(s, E)`` and ``f₂`` the motors' rotor inertia (``n s`` rotors, VECTO's count law);
  the three coefficients come from three evaluations of that function (exact: it is affine);
* **motors and drivetrain** from :func:`~optikit.studies.co_design_losses.map_axle_coefficients`
  (why each term is convex is stated there): the motors' electric power is the perspective of a
  convex quadratic per torque sign, the drivetrain a linear constraint ``T⁺ − T⁻ >= τ(F)``;
* **braking** as VECTO's (the problem's parallel rule with every braking demand offered to the
  motors): the motors regenerate up to their generating limit, friction takes the rest; no
  regeneration below the recuperation speed or while a shift interrupts the driveline; the driver's
  coasting steps (``motor_off``) and braking steps below the recuperation speed have no motor power
  (motors not energised, as in the exact model);
* **battery**: the map battery's internal loss ``Σ R_i I_i²`` is convex in the terminal power (the
  current ``I(P) = (U − √(U² − 4 R P)) / 2R`` is convex); it is fitted by ``k P²`` (least squares, at
  a stated SoC, see :func:`battery_loss_fit`) and enters the range constraint as a sum of squares of
  each row's power with its affine part (the quadratic motor-loss terms left out: a few % of a term
  that is itself below 1 % of the energy).  The backward model scales the packs' capacity with the
  usable energy but not their resistance, so this loss does not depend on ``E``.

The program keeps the thesis model's structure: traction rows (demand > 0 for every design) have no
variable (the motor torque is the demand through the drivetrain, affine in ``(s, E)``), steps far
from a C-rate limit enter only through summed cones, the others get their own (constraint
generation, :meth:`ConvexModel.solve`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from optikit.backward.model import BackwardModel
from optikit.components import battery_map, vecto_truck as vt
from optikit.studies.co_design_exact import ratio_keys, requirement_function
from optikit.studies.co_design_losses import map_axle_coefficients
from optikit.studies.convex_model import FAMILIES, KW, ConvexModel, DesignSpace, _scatter
from optikit.studies.requirements import Requirements

__all__ = ["BatteryLossFit", "battery_loss_fit", "MapConvexModel", "demand_coefficients", "build_map_model"]

#: Electric-to-mechanical efficiency bound of the largest power the design box can ask of the battery (the
#: battery-loss fit's domain only). [-]
_POWER_DOMAIN_EFFICIENCY = 0.9


@dataclass(frozen=True)
class BatteryLossFit:
    """``loss ≈ k P²`` of a map battery at one SoC (least squares over its power limits).

    Attributes
    ----------
    k_per_w
        The coefficient. [1/W]
    soc
        The SoC it is taken at. [-]
    power_lo_w, power_hi_w
        The fitted terminal powers: the charge and discharge limits at ``soc``. [W]
    worst_error_w, worst_error_rel
        Largest ``|k P² − loss|`` over the fitted powers and SoCs in the window ``[soc_min, soc_max]``,
        and relative to the largest loss. [W], [-]
    """

    k_per_w: float
    soc: float
    power_lo_w: float
    power_hi_w: float
    worst_error_w: float
    worst_error_rel: float


def battery_loss_fit(battery: battery_map.MapBattery, soc: float, power_max_w: float = np.inf,
                     n_points: int = 201) -> BatteryLossFit:
    """Fit ``k P²`` to :func:`optikit.components.battery_map.loss_w` at ``soc`` over ``[P_min, P_max]``.

    ``P_min, P_max`` are the battery's power limits at ``soc`` within ``±power_max_w`` (the largest power
    the design box can ask: the motors at the largest scale and the auxiliaries).  The error is reported
    over the whole SoC window (the fit is taken at one SoC).
    """
    p_lo, p_hi = (float(x) for x in battery_map.terminal_power_limits_w(battery, soc))
    p_lo, p_hi = max(p_lo, -power_max_w), min(p_hi, power_max_w)
    p = np.linspace(p_lo, p_hi, n_points)
    loss = np.asarray(battery_map.loss_w(battery, soc, p), dtype=float)
    k = float(np.sum(loss * p * p) / np.sum(p ** 4))
    worst, ref = 0.0, 1e-9
    for s in np.linspace(battery.soc_min, battery.soc_max, 9):
        lo, hi = (float(x) for x in battery_map.terminal_power_limits_w(battery, s))
        q = np.linspace(max(lo, p_lo), min(hi, p_hi), n_points)
        ls = np.asarray(battery_map.loss_w(battery, s, q), dtype=float)
        worst, ref = max(worst, float(np.max(np.abs(k * q * q - ls)))), max(ref, float(np.max(ls)))
    return BatteryLossFit(k, float(soc), p_lo, p_hi, worst, worst / ref)


def demand_coefficients(model: BackwardModel, st: dict, motor_mass_kg: float) -> tuple[np.ndarray, ...]:
    """(F₀, f₁, f₂): the backward model's wheel force demand as ``F₀ + M f₁ + s f₂`` per step.

    [N], [N/kg], [N].

    ``M`` is the vehicle's mass incl. the scaled motors (the model adds ``motor_mass_kg (s − 1)`` to its
    ``mass_kg`` parameter), ``s`` the torque scale; three evaluations (the function is affine in both).
    """
    v, a, grade, gear, dt, moving = (st[k] for k in ("speed_mps", "accel_mps2", "grade", "gear", "dt_s", "moving"))

    def demand(total_kg, s):
        p = model.parameter_vector({"mass_kg": total_kg - motor_mass_kg * (s - 1.0), "torque_scale": s})
        return moving * np.asarray(model.wheel_force_demand_n(v, a, grade, p, gear.astype(float), dt), dtype=float)

    m1, m2 = 10000.0, 20000.0
    fa, fb, fc = demand(m1, 1.0), demand(m2, 1.0), demand(m1, 2.0)
    f1 = (fb - fa) / (m2 - m1)
    f2 = fc - fa
    return fa - m1 * f1 - f2, f1, f2


class MapConvexModel(ConvexModel):
    """The co-design SOCP of a VECTO truck (map-based driveline and battery) over a set of cycles.

    Parameters
    ----------
    model
        The exact backward model of the problem (its demand function and VECTO components are read).
    ratio_keys
        The model's parameter names of the gearbox's total ratios, first gear first.
    cycles, space, requirement_fn
        As :class:`~optikit.studies.convex_model.ConvexModel`.
    battery_fit
        The map battery's loss fit (None: the battery's loss is left out of the range constraint).
    """

    ROW_KEYS = ("speed_mps", "accel_mps2", "grade", "gear", "regen_enable", "dt_s", "motor_off")

    def __init__(self, model: BackwardModel, ratio_keys, cycles, space, requirement_fn,
                 battery_fit: BatteryLossFit | None = None):
        self.backward = model
        self.truck_map = model.vecto
        self.ratio_keys = tuple(ratio_keys)
        self.motor_mass_kg = float(model.problem.rear_motor.mass_kg)
        self.v_min_regen_mps = float(model.default_parameters()["v_min_regen_mps"])
        self.battery_fit = battery_fit
        super().__init__([], model.problem.truck, 1.0, cycles, space, requirement_fn, regen_share=1.0)
        self.axles = [(model.problem.rear_motor, None, None, None)]  # the stand-in: its peak torque scales slacks

    def _demand(self, truck, st):
        return demand_coefficients(self.backward, st, self.motor_mass_kg)

    # ------------------------------------------------------------------
    def build(self, ratios: dict, energy_weight: float = 1.0, cost_weight: float = 0.0, *, fix: tuple | None = None,
              phase_one: bool = False) -> list[str]:
        """As :meth:`ConvexModel.build`: the map coefficients at the ratios, then the program."""
        st, a = self.steps, self.rows
        self.ratios = dict(ratios)
        self._weights, self._fix, self._phase_one = (float(energy_weight), float(cost_weight)), fix, phase_one
        dl = vt.driveline_with_ratios(self.truck_map.driveline, [float(ratios[k]) for k in self.ratio_keys], 1.0)
        v, gear = st["speed_mps"][a], st["gear"][a].astype(float)
        on = st["motor_off"][a] < 0.5
        share = st["regen_enable"][a] * (v > self.v_min_regen_mps) * on
        sp = self.space
        r_w = float(self.backward.default_parameters()["wheel_radius_m"])
        self.coef = k = map_axle_coefficients(dl, v, gear, r_w, share, self.force_lo_n[a], self.force_hi_n[a],
                                              sp.scale_min, sp.scale_max)
        # the motors are not energised (no power): the driver's coasting, braking where they may not recuperate
        self._on = on & ~((self.force_hi_n[a] <= 0.0) & (share <= 0.0))
        bad = []
        w_max = np.asarray(vt.max_motor_speed_rad_s(dl, gear), dtype=float) * (1.0 + 1e-9)
        if a.size and np.any(self._on & (k.omega_rad_s > w_max)):
            bad.append(f"motor '{self.truck_map.driveline.motor.motor.name}' over its maximum speed on the cycle")
        return self._finish_build(ratios, bad, phase_one)

    def _assemble(self) -> None:
        """The cvxpy problem for the current ratios, weights and set of limited rows."""
        sp, a, k = self.space, self.rows, self.coef
        na = a.size
        s, e, z, mass_t = self._design_variables()
        demand_kn = self.f0_n[a] / KW + mass_t * self.f1_n_per_kg[a] + s * (self.f2_n[a] / KW)
        on = self._on
        lo, hi = self.force_lo_n[a], self.force_hi_n[a]
        trac = on & (lo > 0.0)
        gen = on & (k.regen_torque_max_nm > 0.0)
        mot = on & ~trac & (k.motor_torque_hi_nm > 1e-6)  # other rows where the motors may have to push
        fam = {f: [] for f in FAMILIES}
        # the motor torque the drivetrain needs at the demand, per chain line [kN·m]: affine in the design
        need = [k.chain_offset_nm[:, q] / KW + cp.multiply(k.chain_slope_nm_per_n[:, q], demand_kn) for q in range(2)]
        tp = _scatter(mot, cp.Variable(int(mot.sum()), nonneg=True, name="motoring_knm"), na)
        if trac.any():  # one line (the demand keeps its sign): the torque is that line
            tp = tp + _scatter(trac, need[1][np.flatnonzero(trac)], na)
        tn = _scatter(gen, cp.Variable(int(gen.sum()), nonneg=True, name="generating_knm"), na)
        free_rows = np.flatnonzero(on & ~trac)
        if free_rows.size:
            for q in range(2):
                fam["wheel force"].append(tp[free_rows] - tn[free_rows] >= need[q][free_rows])
        self.t_net = [tp - tn]
        onf = on.astype(float)
        self._terms = [("lin", k.omega_rad_s * onf, tp - tn),
                       ("lin", k.linear_motoring_w_per_nm * onf, tp), ("lin", k.linear_generating_w_per_nm * onf, tn),
                       ("qol", k.quadratic_motoring_w_per_nm2 * KW * onf, tp),
                       ("qol", k.quadratic_generating_w_per_nm2 * KW * onf, tn),
                       ("scale", k.no_load_w / KW * onf, None)]
        env = np.flatnonzero(trac | mot)
        if env.size:
            fam["traction envelope"].append(tp[env] <= s * (k.torque_max_nm[env] / KW)
                                            + z.get("traction envelope", 0.0) * self._t_ref)
        if gen.any():
            ig = np.flatnonzero(gen)
            fam["generating limit"].append(tn[ig] <= s * (k.regen_torque_max_nm[ig] / KW))
        lim, free, wj = self._battery_power(fam, z, e)
        chem = self.kwh_per_km
        if self.battery_fit is not None and self.battery_fit.k_per_w > 0:
            c = self.battery_fit.k_per_w * KW  # loss [kW] per kW² of terminal power
            parts = []
            if lim.size:
                parts.append(cp.multiply(np.sqrt(c * wj[lim]), self.p))
            if free.size:  # the power's affine part: auxiliaries, no-load loss, the torques' linear terms
                aff = (self.aux_w / KW + s * (k.no_load_w[free] * onf[free] / KW)
                       + cp.multiply((k.omega_rad_s + k.linear_motoring_w_per_nm)[free] * onf[free], tp[free])
                       + cp.multiply((k.linear_generating_w_per_nm - k.omega_rad_s)[free] * onf[free], tn[free]))
                parts.append(cp.multiply(np.sqrt(c * wj[free]), aff))
            chem = chem + cp.sum_squares(cp.hstack(parts))
        self._close_program(fam, z, s, e, chem)

    @property
    def fit_report(self) -> dict:
        """The worst fit errors of the surrogate at the current ratios (rows where the motors are energised)."""
        k, on = self.coef, self._on
        i = int(np.argmax(np.where(on, k.motor_fit_error_w, -1.0)))
        j = int(np.argmax(np.where(on, k.chain_fit_error_nm, -1.0)))
        out = {"rows_energised": int(on.sum()),
               "motor_worst_error_w": float(k.motor_fit_error_w[i]),
               "motor_worst_error_rel": float(np.max(np.where(on, k.motor_fit_error_rel, 0.0))),
               "motor_worst_at_speed_rad_s": float(k.omega_rad_s[i]),
               "motor_mean_error_w": float(np.mean(k.motor_fit_error_w[on])) if on.any() else 0.0,
               "chain_worst_error_nm": float(k.chain_fit_error_nm[j]),
               "chain_worst_error_rel": float(np.max(np.where(on, k.chain_fit_error_rel, 0.0)))}
        if self.battery_fit is not None:
            out.update(battery_worst_error_w=self.battery_fit.worst_error_w,
                       battery_worst_error_rel=self.battery_fit.worst_error_rel)
        return out


def build_map_model(problem, steps, space: DesignSpace, scale_max: float) -> MapConvexModel:
    """The convex model of a VECTO truck's problem over the cycle steps ``steps``.

    The battery loss is fitted at the middle of the SoC range a mission uses (between the initial SoC and
    the window's bottom: an assumption), over the powers the box can ask (the motors' peak at ``scale_max``
    over a 90 % efficiency, plus the auxiliaries).
    """
    model = BackwardModel(problem)
    dl = problem.vecto.driveline
    p_max = (scale_max * dl.motor.count * dl.motor.motor.peak_power_w / _POWER_DOMAIN_EFFICIENCY
             + problem.truck.aux_power_w)
    fit = battery_loss_fit(problem.vecto.battery, 0.5 * (problem.battery.soc_initial + problem.battery.soc_min), p_max)
    req = Requirements.from_study(problem.study, problem.source or None)
    return MapConvexModel(model, ratio_keys(problem), steps, space, requirement_function(problem, req), fit)
