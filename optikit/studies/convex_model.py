"""Convex surrogate of the backward model for co-design (issue 16): one second-order cone program.

The design (motor torque scale ``s``, battery nominal energy ``E`` [kWh]) and
the control (motor torque at every step of every cycle) are decided together,
for fixed gear ratio(s) and gear sequence (searched outside, see
:mod:`optikit.studies.co_design`).  Every coefficient comes from the component
functions of :mod:`optikit.components` evaluated at probe points, on the
problem's own parameter dataclasses; there is no second set of constants.

Why the program is convex
-------------------------
With the ratio and the gear sequence fixed, the motor speed of each step
``ω_k = v_k g_k / r_w`` is a *constant*: the cycle imposes the speed.  Hence

* **copper loss** ``k_c (k_T I)²`` of the scaled motor: the thesis current
  model ``I = max(|T| / k_T, |T| ω / V)`` (section 4.4) gives
  ``k_c (k_T I)² = k_c c_k T²`` with the field-weakening factor
  ``c_k = max(1, (ω_k / ω_c)²)``, ``ω_c = V / k_T``.  The scaling law
  (:meth:`optikit.config.Motor.scaled`) keeps ``k_T`` and ``ω_c`` and divides
  ``k_c`` by ``s``, so the loss is ``k_c c_k T_k² / s``: a constant times
  ``quad_over_lin(T_k, s)``, jointly convex in ``(T_k, s)`` for ``s > 0``.
  Were ω a variable, ``c`` would couple it to ``T`` non-convexly; fixed by the
  cycle and the ratio it is a number per step;
* **iron and windage** ``(k_h ω + k_ed ω² + k_w ω³) s``: linear in ``s``;
* **inverter** (thesis eqs 4.6-4.13, not scaled by the sizing law, so its
  loss depends on the phase current only, ``I_k = |T_k| √c_k / k_T``):
  conduction ``A(ω, sign) I + B(ω, sign) I²`` is exact and convex (``A, B >=
  0``, the modulation index and the power factor's sign fixed per step and
  per torque sign); switching ``∝ I^K_i`` (``K_i = 0.6`` for the diode is
  concave) is replaced by the non-negative least-squares fit ``a I + b I²``
  (:func:`~optikit.studies.co_design_losses.fit_switching_loss`, worst error over the envelope reported);
* **torque** is split ``T = T⁺ − T⁻`` (``T± >= 0``; motoring and generating),
  so that the transmission (``F = T⁺ g η / r_w − T⁻ g / (r_w η)``, eq 2.4
  both ways) and the sign-dependent inverter terms stay linear and convex;
  using both at once only adds losses, so it never pays;
* **limits** ``T⁺ <= s T_max(ω_k)``, ``T⁻ <= s T_regen(ω_k)`` (eq 3.14): linear;
* **mass** affine in ``(s, E)``, so the wheel force demand ``F_k = F0_k + M
  f1_k`` (eqs 2.1-2.3 with Newton's law, affine in the mass) is affine;
* **braking** is relaxed: the motors regenerate what they choose within their
  generating limits, the friction brakes (>= 0) take the rest
  (``Σ wheel force of the motors >= F_k``).  This is the convex hull of the
  serial rule (all-regenerative once the motor can take the whole demand, else
  70 %, else its limit: not concave in ``s``), and exact for the dual rule with
  a free front share; for parallel blending the share bound makes it exact;
* **battery**: terminal power ``p_k >=`` the electrical demand (an epigraph
  variable), ``-C_ch E <= p_k <= C_dis E`` (C-rates); for the 'rint' battery
  the internal loss ``R(E) p² / V²`` with ``R ∝ 1/E`` is
  ``quad_over_lin(p_k, E)``; usable energy ``window × E >= (1 + reserve) ×
  range × J``.

The objective ``w_E J + w_C C`` (``J`` battery energy per km weighted over the
cycles, ``C`` component cost in k€) is linear in those.  All of this is DCP.
The program is rebuilt for each ratio with its coefficients as numbers
(compiling takes about 0.1 s for a 3200-step cycle); cvxpy Parameters for the
per-step coefficients (DPP) would compile once, but that compile took about
40 s on the same cycle.

The loss model is isolated in :func:`optikit.studies.co_design_losses.axle_coefficients`:
the motor-plus-inverter loss of one axle as the perspective ``s ℓ(T / s, ω)``
of a convex quadratic ``ℓ`` per speed.  A map-based truck (a VECTO job such as
the generic E2) is :class:`optikit.studies.co_design_map.MapConvexModel`: the
same program, its coefficients from per-speed convex fits of the maps
(:func:`optikit.studies.co_design_losses.map_axle_coefficients`).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
import scipy.sparse as sps

from optikit.components import auxiliaries, vehicle
from optikit.studies.co_design_losses import axle_coefficients
from optikit.units import J_PER_KWH

__all__ = ["CycleSteps", "DesignSpace", "ConvexSolution", "ConvexModel", "FAMILIES", "RELAXABLE", "solver_gap"]

#: Constraint families of the model, by name (the names the infeasibility report uses).
FAMILIES = ("traction envelope", "battery discharge power", "range", "gradeability", "top speed force",
            "wheel force", "generating limit", "battery charge power", "power balance", "bounds")
#: Families a phase-one problem may relax (the others are always satisfiable or define the model).
RELAXABLE = ("traction envelope", "battery discharge power", "range", "gradeability", "top speed force")

KW = 1000.0  # W per kW, N·m per kN·m, N per kN


# ----------------------------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class CycleSteps:
    """The steps of one cycle as the backward model sees them (mean speed, acceleration, grade, length).

    Attributes
    ----------
    name
        Cycle name.
    weight
        Share of the objective (the weights of a set sum to 1). [-]
    speed_mps, accel_mps2, grade, dt_s, moving
        Rows of :meth:`optikit.backward.model.BackwardModel.cycle_data`.
    gear
        Rear gear of each step (0 = first), from the problem's shift map. [-]
    regen_enable
        Share of each step in which the driveline can regenerate. [-]
    motor_off
        1 where the motors are not energised (VECTO's coasting), else 0; None: never. [-]
    """

    name: str
    weight: float
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    grade: np.ndarray
    dt_s: np.ndarray
    moving: np.ndarray
    gear: np.ndarray
    regen_enable: np.ndarray
    #: 1 where the driver does not energise the motors (VECTO's coasting), else 0; None: never. [-]
    motor_off: np.ndarray | None = None

    @property
    def distance_km(self) -> float:
        """Σ v̄ Δt as :class:`~optikit.backward.result.BackwardResult`. [km]"""
        return float(self.speed_mps @ self.dt_s) / 1000.0

    @property
    def n_steps(self) -> int:
        return int(self.speed_mps.size)


@dataclass(frozen=True)
class DesignSpace:
    """Bounds, battery and mass laws and costs of the co-design, in the model's units.

    Mass ``M = mass_at_zero_kg + mass_per_scale_kg s + mass_per_kwh_kg E``;
    component cost ``cost_per_kw × rated_kw_per_scale × s + cost_per_kwh × E``.
    """

    scale_min: float
    scale_max: float
    battery_min_kwh: float
    battery_max_kwh: float
    c_rate_discharge_per_h: float
    c_rate_charge_per_h: float
    soc_window: float
    range_km: float
    reserve_fraction: float
    mass_at_zero_kg: float
    mass_per_scale_kg: float
    mass_per_kwh_kg: float
    rated_kw_per_scale: float
    cost_per_kw: float
    cost_per_kwh: float
    #: Internal resistance times nominal energy (rint battery: R = this / E), 0 for the ideal battery. [Ω·kWh]
    resistance_ohm_kwh: float = 0.0
    ocv_v: float = 650.0

    def mass_kg(self, s, e_kwh):
        """Vehicle mass. [kg]"""
        return self.mass_at_zero_kg + self.mass_per_scale_kg * s + self.mass_per_kwh_kg * e_kwh

    def component_cost_eur(self, s, e_kwh):
        """Motor(s) + inverter(s) + battery cost. [€]"""
        return self.cost_per_kw * self.rated_kw_per_scale * s + self.cost_per_kwh * e_kwh


@dataclass
class ConvexSolution:
    """What one solve of the convex model returned (design and controls only when solved)."""

    status: str
    solver: str
    solver_status: str
    objective: float | None = None
    dual_objective: float | None = None
    duality_gap: float | None = None
    solve_time_s: float = 0.0
    wall_time_s: float = 0.0
    iterations: int | None = None
    scale: float | None = None
    battery_kwh: float | None = None
    kwh_per_km: float | None = None
    per_cycle_kwh_per_km: list = field(default_factory=list)
    component_cost_eur: float | None = None
    mass_kg: float | None = None
    torque_nm: dict = field(default_factory=dict)
    battery_power_w: np.ndarray | None = None
    range_dual: float | None = None
    binding: str | None = None
    slacks: dict = field(default_factory=dict)
    rounds: int = 0
    limited_steps: int = 0


def solver_gap(raw) -> tuple[float | None, float | None]:
    """(primal, dual) objective of the canonical problem as the solver reported them, when it does."""
    for p, d in (("obj_val", "obj_val_dual"),):  # Clarabel's solution object
        if hasattr(raw, p) and hasattr(raw, d):
            return float(getattr(raw, p)), float(getattr(raw, d))
    if isinstance(raw, dict) and isinstance(raw.get("info"), dict):
        info = raw["info"]
        for p, d in (("pobj", "dobj"), ("pcost", "dcost")):  # SCS, ECOS
            if p in info and d in info:
                return float(info[p]), float(info[d])
    return None, None


# ----------------------------------------------------------------------------------------------------------
# The model
# ----------------------------------------------------------------------------------------------------------

class ConvexModel:
    """The co-design SOCP of one problem over a set of cycles; built for given ratios and weights, then solved.

    Steps are classified once, over the whole design box (the demand is affine in the mass, so its sign at
    the lightest and heaviest design decides): *standstill* (no variables, auxiliaries only), *traction*
    (demand > 0 for every design: with one driven axle the torque is the demand through the transmission,
    an affine function of (s, E), no variable), *braking* (demand <= 0: the generating torque is a variable
    between 0 and the smaller of the generating limit and the demand) and *mixed* (the sign depends on the
    design: both torques are variables).  Per moving step the program has two 3-dimensional cones (copper,
    inverter conduction), a battery-power epigraph variable and a few linear constraints.

    Parameters
    ----------
    axles
        ``[(motor, inverter, fit, ratio_of_step), ...]``: the unscaled motor and inverter of each driven
        axle, its switching fit, and ``ratio_of_step(ratios, gear) -> per-step ratio`` (the gear sequence).
    truck, efficiency
        Road load; transmission efficiency. [-]
    cycles
        The cycle set.
    space
        Bounds, laws, costs.
    requirement_fn
        ``ratios -> {"gradeability": (a, b), "top speed force": (a, b), "top speed overspeed": (a, 0)}``:
        margins ``a + b s`` [N] (and [rad/s] for the overspeed, which does not depend on s).
    regen_share
        Largest share of a braking demand the motors may take: 1 for the serial and dual rules (the
        relaxation: free within the generating limits, the convex hull of the serial rule), the
        regenerative share for parallel blending (then the model is the rule itself:
        ``min(share × demand, capacity)`` is concave).
    """

    #: The step rows that make two moving steps one program row when they are equal.
    ROW_KEYS = ("speed_mps", "accel_mps2", "grade", "gear", "regen_enable")

    def __init__(self, axles, truck, efficiency: float, cycles: list[CycleSteps], space: DesignSpace,
                 requirement_fn, regen_share: float = 1.0):
        self.axles, self.truck, self.efficiency = axles, truck, float(efficiency)
        self.regen_share = float(regen_share)
        self.cycles, self.space, self.requirement_fn = cycles, space, requirement_fn
        st = {k: np.concatenate([getattr(c, k) for c in cycles]) for k in
              ("speed_mps", "accel_mps2", "grade", "dt_s", "moving", "gear", "regen_enable")}
        st["motor_off"] = np.concatenate([np.zeros(c.n_steps) if c.motor_off is None else c.motor_off
                                          for c in cycles])
        self.steps = st
        self.n = st["speed_mps"].size
        self.bounds = np.cumsum([0] + [c.n_steps for c in cycles])
        # wheel force demand, affine in the design: F = F0 + M f1 + s f2 (zero while standing)
        self.f0_n, self.f1_n_per_kg, self.f2_n = self._demand(truck, st)
        self.wj = np.concatenate([c.weight * c.dt_s / 3600.0 / c.distance_km for c in cycles])  # kWh/km per kW
        self.aux_w = float(auxiliaries.power_w(truck))
        corners = [(s_, e_) for s_ in (space.scale_min, space.scale_max) for e_ in (space.battery_min_kwh,
                                                                                  space.battery_max_kwh)]
        f_c = [self.f0_n + space.mass_kg(s_, e_) * self.f1_n_per_kg + s_ * self.f2_n for s_, e_ in corners]
        f_lo, f_hi = np.min(f_c, axis=0), np.max(f_c, axis=0)
        self.force_lo_n, self.force_hi_n = f_lo, f_hi
        act = st["moving"] > 0
        self.active = np.flatnonzero(act)
        # moving steps with the same speed, acceleration, grade, gear and regeneration share (and whatever
        # else :attr:`ROW_KEYS` lists) are the same program rows (only their energy weights differ): one row
        # each, weights summed (exact)
        keys = np.column_stack([st[k][self.active] for k in self.ROW_KEYS])
        _, first, inv = np.unique(keys, axis=0, return_index=True, return_inverse=True)
        self.rows = self.active[first]  # a representative step of each row
        self.row_of_active = inv.ravel()
        self.w_rows = np.bincount(self.row_of_active, weights=self.wj[self.active], minlength=first.size)
        a = self.rows
        self.traction = (np.minimum(f_lo, f_hi) > 0)[a]
        self.braking = (np.maximum(f_lo, f_hi) <= 0)[a]
        self.mixed = ~self.traction & ~self.braking
        self.standstill_kwh_per_km = float(self.wj[~act] @ np.full((~act).sum(), self.aux_w / KW))
        self.problem: cp.Problem | None = None
        self.ratios: dict = {}

    def _demand(self, truck, st: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(F0, f1, f2) of the wheel force demand ``F0 + M f1 + s f2`` per step (eqs 2.1-2.3: f2 = 0).

        [N], [N/kg], [N]."""
        dem = [st["moving"] * np.asarray(vehicle.wheel_force_demand_n(truck, st["speed_mps"], st["accel_mps2"],
                                                                       st["grade"], m), dtype=float)
               for m in (0.0, 1.0)]
        return dem[0], dem[1] - dem[0], np.zeros_like(dem[0])

    @property
    def step_classes(self) -> dict:
        """Number of steps standing and moving, of program rows (distinct moving steps) and of rows by class."""
        return {"standstill": int(self.n - self.active.size), "moving": int(self.active.size),
                "rows": int(self.rows.size), "traction": int(self.traction.sum()), "braking": int(self.braking.sum()),
                "mixed": int(self.mixed.sum())}

    # ------------------------------------------------------------------
    def build(self, ratios: dict, energy_weight: float = 1.0, cost_weight: float = 0.0, *, fix: tuple | None = None,
              phase_one: bool = False) -> list[str]:
        """Set the ratios and objective weights (and assemble the program); the ratio-only violations found.

        Parameters
        ----------
        ratios
            Gear ratios by exact-model parameter name.
        energy_weight, cost_weight
            Objective ``energy_weight × J [kWh/km] + cost_weight × C [k€]``.
        fix
            ``(s, E)`` to hold the design fixed (the control is still optimised).
        phase_one
            Assemble the phase-one problem instead (:meth:`diagnose`).
        """
        st, a = self.steps, self.rows
        self.ratios = dict(ratios)
        self._weights, self._fix, self._phase_one = (float(energy_weight), float(cost_weight)), fix, phase_one
        bad, self._coef = [], []
        for motor, inverter, fit, ratio_of in self.axles:
            g = ratio_of(ratios, st["gear"])
            k = axle_coefficients(motor, inverter, fit, st["speed_mps"][a], g[a], self.truck.wheel_radius_m,
                                  self.efficiency, st["regen_enable"][a])
            if a.size and np.max(k.omega_rad_s) > motor.max_speed_rad_s * (1 + 1e-9):
                bad.append(f"motor '{motor.name}' over its maximum speed on the cycle")
            self._coef.append(k)
        return self._finish_build(ratios, bad, phase_one)

    def _finish_build(self, ratios, bad: list, phase_one: bool) -> list:
        """The requirements at ``ratios``, the screen of the limited rows and the program; returns ``bad``
        (what cannot be met at these ratios whatever the design) with the top-speed check added."""
        self._req = self.requirement_fn(ratios)
        if self._req["top speed overspeed"][0] < 0:
            bad.append("top speed overspeed")
        self._limited = self._screen() if not phase_one else np.ones(self.rows.size, bool)
        self._assemble()
        return bad

    def _screen(self) -> np.ndarray:
        """Steps whose battery power may reach a C-rate limit: their power gets its own cones and bounds.

        A first guess (mechanical power at the problem's mass above half the limit of the smallest battery
        the range needs at 1 kWh/km, or of the lower bound); :meth:`solve` adds every step found beyond a
        limit and solves again, so the guess changes the work, not the answer.
        """
        sp, a = self.space, self.rows
        e_guess = max(sp.battery_min_kwh, min(sp.battery_max_kwh, (1 + sp.reserve_fraction) * sp.range_km
                                              / max(sp.soc_window, 1e-9)))
        f_ref = self.f0_n[a] + sp.mass_kg(1.0, e_guess) * self.f1_n_per_kg[a] + self.f2_n[a]
        p_mech = f_ref * self.steps["speed_mps"][a] / KW
        return (p_mech > 0.5 * sp.c_rate_discharge_per_h * e_guess) | (p_mech < -0.5 * sp.c_rate_charge_per_h * e_guess)

    def _design_variables(self):
        """The design variables ``s`` and ``E`` [kWh], the phase-one slacks and the mass [t] (affine in both)."""
        self.s = s = cp.Variable(name="scale", pos=True)
        self.e = e = cp.Variable(name="battery_kwh", pos=True)
        z = {f: cp.Variable(nonneg=True, name=f"slack {f}") for f in RELAXABLE} if self._phase_one else {}
        self._slack = z
        return s, e, z, self.space.mass_kg(s, e) / KW

    def _assemble(self) -> None:
        """The cvxpy problem for the current ratios, weights and set of limited steps."""
        sp, a = self.space, self.rows
        na = a.size
        s, e, z, mass_t = self._design_variables()
        f0, f1 = self.f0_n[a] / KW, self.f1_n_per_kg[a]
        demand_kn = f0 + mass_t * f1
        single = len(self.axles) == 1
        trac, brk, mix = self.traction, self.braking, self.mixed
        fam = {f: [] for f in FAMILIES}
        terms = []  # (kind, coefficient per step, expression per step): the electrical power, written once
        wheel = 0
        self.t_net = []
        for i, k in enumerate(self._coef):
            gen = (brk | mix) & (k.regen_torque_max_nm > 0)
            mot = mix if single else (trac | mix)
            vn = cp.Variable(int(gen.sum()), nonneg=True, name=f"generating_knm_{i}")
            tp = _scatter(mot, cp.Variable(int(mot.sum()), nonneg=True, name=f"motoring_knm_{i}"), na)
            if single and trac.any():  # the demand through the transmission: affine in (s, E)
                wm = k.wheel_motoring_n_per_nm[trac]
                tp = tp + _scatter(trac, f0[trac] / wm + mass_t * (f1[trac] / wm), na)
            tn = _scatter(gen, vn, na)
            t = tp - tn
            self.t_net.append(t)
            q = np.where(trac, k.quadratic_motoring_w_per_nm2, np.where(brk, k.quadratic_generating_w_per_nm2, 0.0))
            terms += [("lin", k.omega_rad_s, t), ("qol", k.copper_w_per_nm2 * KW, t), ("sq", q * KW, t),
                      ("lin", k.linear_motoring_w_per_nm, tp), ("lin", k.linear_generating_w_per_nm, tn),
                      ("scale", k.speed_loss_w / KW, None),
                      ("sq", np.where(mix, k.quadratic_motoring_w_per_nm2 * KW, 0.0), tp),  # both signs possible
                      ("sq", np.where(mix, k.quadratic_generating_w_per_nm2 * KW, 0.0), tn)]
            wheel = wheel + cp.multiply(k.wheel_motoring_n_per_nm, tp) - cp.multiply(k.wheel_generating_n_per_nm, tn)
            mot_all = np.flatnonzero(trac | mix)
            if mot_all.size:
                fam["traction envelope"].append(tp[mot_all] <= s * (k.torque_max_nm[mot_all] / KW)
                                                + z.get("traction envelope", 0.0) * self._t_ref)
            if gen.any():
                fam["generating limit"].append(vn <= s * (k.regen_torque_max_nm[gen] / KW))
        self._terms = terms
        if self.regen_share < 1.0 and brk.any():  # parallel blending: the motors take at most this share
            ib = np.flatnonzero(brk)
            fam["wheel force"].append(-wheel[ib] <= self.regen_share * (-demand_kn[ib]))
        need = np.flatnonzero(~trac if single else np.ones(na, bool))
        if need.size:
            fam["wheel force"].append(wheel[need] >= demand_kn[need])
        lim, free, wj = self._battery_power(fam, z, e)
        chem = self.kwh_per_km
        if sp.resistance_ohm_kwh > 0:  # rint: R(E) p² / V², R = R0 E0 / E (p in kW: R0 E0 1000 p² / (V² E) kW)
            x = cp.hstack([cp.multiply(np.sqrt(sp.resistance_ohm_kwh * KW * wj[lim]) / sp.ocv_v, self.p),
                           cp.multiply(np.sqrt(sp.resistance_ohm_kwh * KW * wj[free]) / sp.ocv_v,
                                       self._power(free))]) if free.size else \
                cp.multiply(np.sqrt(sp.resistance_ohm_kwh * KW * wj[lim]) / sp.ocv_v, self.p)
            chem = chem + cp.quad_over_lin(x, e)
        self._close_program(fam, z, s, e, chem)

    def _battery_power(self, fam: dict, z: dict, e):
        """The battery power [kW]: an epigraph variable :attr:`p` for the rows near a C-rate limit, the
        others summed (:meth:`_power_sum`); sets :attr:`kwh_per_km`.  Returns (limited rows, free rows, row
        energy weights)."""
        sp = self.space
        lim, free = np.flatnonzero(self._limited), np.flatnonzero(~self._limited)
        self.p = cp.Variable(lim.size, name="battery_power_kw")  # epigraph of the limited steps' power
        wj = self.w_rows
        if lim.size:
            fam["power balance"].append(self.p >= self._power(lim))
            fam["battery discharge power"].append(self.p <= sp.c_rate_discharge_per_h * e
                                                  + z.get("battery discharge power", 0.0) * sp.rated_kw_per_scale)
            fam["battery charge power"].append(self.p >= -sp.c_rate_charge_per_h * e)
        self.kwh_per_km = wj[lim] @ self.p + self._power_sum(free, wj) + self.standstill_kwh_per_km
        return lim, free, wj

    def _close_program(self, fam: dict, z: dict, s, e, chem) -> None:
        """The constraints every truck kind shares (range on the chemical energy ``chem`` [kWh/km], the
        requirements, the bounds, a fixed design) and the objective; sets :attr:`problem`."""
        sp = self.space
        self._range_con = (sp.range_km * (1.0 + sp.reserve_fraction) * chem
                           <= sp.soc_window * e + z.get("range", 0.0) * sp.soc_window * sp.battery_max_kwh)
        fam["range"].append(self._range_con)
        for name in ("gradeability", "top speed force"):
            ra, rb = self._req[name]
            ref = max(abs(ra), 1.0) / KW
            fam[name].append(ra / KW + (max(rb, 0.0) / KW) * s + z.get(name, 0.0) * ref >= 0)
        fam["bounds"] += [s >= sp.scale_min, s <= sp.scale_max, e >= sp.battery_min_kwh, e <= sp.battery_max_kwh]
        if self._fix is not None:
            fam["bounds"] += [s == float(self._fix[0]), e == float(self._fix[1])]
        self.cost_keur = sp.component_cost_eur(s, e) / KW
        self.families = fam
        cons = [c for f in fam.values() for c in f]
        ew, cw = self._weights
        obj = sum(z.values()) if self._phase_one else ew * self.kwh_per_km + cw * self.cost_keur
        self.problem = cp.Problem(cp.Minimize(obj), cons)

    def _power(self, idx: np.ndarray):
        """Battery power of the rows ``idx`` (indices into :attr:`rows`), one expression each. [kW]"""
        out = self.aux_w / KW + np.zeros(idx.size)
        for kind, c, x in self._terms:
            c = c[idx]
            if kind == "scale":
                out = out + self.s * c
            elif kind == "lin":
                out = out + cp.multiply(c, x[idx])
            elif kind == "qol":
                out = out + cp.multiply(c, cp.quad_over_lin(cp.reshape(x[idx], (1, idx.size), order="C"), self.s,
                                                             axis=0))
            else:  # "sq": only where the coefficient is not zero
                nz = np.flatnonzero(c > 0)
                if nz.size:
                    out = out + _scatter(c > 0, cp.multiply(c[nz], cp.square(x[idx[nz]])), idx.size)
        return out

    def _power_sum(self, idx: np.ndarray, w: np.ndarray):
        """``Σ_k w_k × power_k`` over the rows ``idx``, with one cone per quadratic term (not one per row)."""
        if idx.size == 0:
            return 0.0
        w = w[idx]
        out = float(w.sum()) * self.aux_w / KW
        for kind, c, x in self._terms:
            wc = w * c[idx]
            if kind == "scale":
                out = out + float(wc.sum()) * self.s
            elif kind == "lin":
                out = out + wc @ x[idx]
            elif kind == "qol":
                out = out + cp.quad_over_lin(cp.multiply(np.sqrt(wc), x[idx]), self.s)
            else:
                nz = np.flatnonzero(wc > 0)
                if nz.size:
                    out = out + cp.sum_squares(cp.multiply(np.sqrt(wc[nz]), x[idx[nz]]))
        return out

    @property
    def _t_ref(self) -> float:
        return float(self.axles[0][0].max_torque_nm) / KW

    # ------------------------------------------------------------------
    def solve(self, solver: str = "CLARABEL", max_rounds: int = 8, **opts) -> ConvexSolution:
        """Solve the assembled program; the solution with status, duality gap and timings.

        Constraint generation: the steps not screened as limited enter only through sums; after each
        solve their battery power is evaluated, any beyond a C-rate limit (or within 1 % of it) joins the
        limited steps and the program is solved again.  The last solve meets every step's limits, so it is
        the optimum of the full program and its certificate holds for it.
        """
        t0 = time.perf_counter()
        solve_s, iters, rounds = 0.0, 0, 0
        sp = self.space
        while True:
            rounds += 1
            try:
                primal, dual, status, stats = _solve(self.problem, solver, opts)
            except cp.error.SolverError as exc:
                return ConvexSolution("failed", solver, f"solver error: {exc}", wall_time_s=time.perf_counter() - t0)
            solve_s += float(stats.solve_time or 0.0)
            iters += int(stats.num_iters or 0)
            if status not in ("optimal", "optimal_inaccurate") or self._phase_one or rounds >= max_rounds:
                break
            free = np.flatnonzero(~self._limited)
            if free.size == 0:
                break
            pw = np.asarray(self._power(free).value, dtype=float)
            e = float(self.e.value)
            over = (pw > 0.99 * sp.c_rate_discharge_per_h * e) | (pw < -0.99 * sp.c_rate_charge_per_h * e)
            if not over.any():
                break
            self._limited[free[over]] = True
            self._assemble()
        out = ConvexSolution(_status(status), solver, status, wall_time_s=time.perf_counter() - t0,
                             solve_time_s=solve_s, iterations=iters, rounds=rounds,
                             limited_steps=int(self._limited.sum()))
        if out.status not in ("optimal", "optimal-inaccurate"):
            return out
        if self._phase_one:
            out.status = "infeasible"
            out.slacks = {f: float(v.value) for f, v in self._slack.items() if float(v.value) > 1e-6}
            out.binding = max(out.slacks, key=out.slacks.get) if out.slacks else None
            out.scale, out.battery_kwh = float(self.s.value), float(self.e.value)
            return out
        out.objective = float(self.problem.value)
        if primal is not None and dual is not None:
            out.dual_objective = float(dual) + (out.objective - float(primal))  # the primal's constant offset
            out.duality_gap = float(primal) - float(dual)
        s, e = float(self.s.value), float(self.e.value)
        out.scale, out.battery_kwh = s, e
        out.kwh_per_km = float(self.kwh_per_km.value)
        out.component_cost_eur = float(self.space.component_cost_eur(s, e))
        out.mass_kg = float(self.space.mass_kg(s, e))
        a, r = self.active, self.row_of_active
        for i, t in enumerate(self.t_net):
            full = np.zeros(self.n)
            full[a] = KW * np.asarray(t.value, dtype=float)[r]
            out.torque_nm[i] = full
        pw = np.full(self.n, self.aux_w)
        pa = np.asarray(self._power(np.arange(self.rows.size)).value, dtype=float)
        lim = np.flatnonzero(self._limited)
        pa[lim] = np.asarray(self.p.value, dtype=float)  # the limited rows' power, charge cap applied
        pw[a] = KW * pa[r]
        out.battery_power_w = pw
        out.per_cycle_kwh_per_km = [float(self.wj[lo:hi] @ pw[lo:hi]) / KW / c.weight if c.weight > 0 else
                                    float(np.sum(c.dt_s * pw[lo:hi])) / J_PER_KWH / c.distance_km
                                    for c, lo, hi in zip(self.cycles, self.bounds[:-1], self.bounds[1:])]
        dv = self._range_con.dual_value
        out.range_dual = None if dv is None else float(np.asarray(dv).ravel()[0])
        return out

    def diagnose(self, solver: str = "CLARABEL") -> ConvexSolution:
        """Phase one at the current ratios: the families that cannot be met inside the bounds, the largest first.

        Each relaxable family (:data:`RELAXABLE`) gets one slack normalised by a natural scale (the unscaled
        motor's peak torque, its rated power, the largest usable energy, the road load of the requirement)
        and their sum is minimised, every step with its own battery-power bounds; families left with a
        positive slack cannot be met.
        """
        self.build(self.ratios, *self._weights, fix=self._fix, phase_one=True)
        return self.solve(solver)


def _scatter(mask: np.ndarray, x, n: int):
    """The length-``n`` expression equal to ``x`` on ``mask`` and 0 elsewhere."""
    rows = np.flatnonzero(mask)
    if rows.size == 0:
        return np.zeros(n)
    m = sps.csr_matrix((np.ones(rows.size), (rows, np.arange(rows.size))), shape=(n, rows.size))
    return m @ x


def _status(cvx_status: str) -> str:
    return {"optimal": "optimal", "optimal_inaccurate": "optimal-inaccurate", "infeasible": "infeasible",
            "infeasible_inaccurate": "infeasible", "unbounded": "unbounded",
            "unbounded_inaccurate": "unbounded"}.get(cvx_status, "failed")


def _solve(problem: cp.Problem, solver: str, opts: dict):
    """``problem.solve`` split as cvxpy does it, to keep the solver's raw result (for the duality gap).

    Returns (primal, dual, cvxpy status, solver_stats) with primal/dual the canonical objective values
    the solver reported (None when it does not report a dual objective).
    """
    opts = dict(opts)
    # conic form for every term: Clarabel's quadratic-objective path stopped after two iterations with
    # 'infeasible_inaccurate' on programs the conic form solves (and SCS agrees with)
    opts.setdefault("use_quad_obj", False)
    data, chain, inverse = problem.get_problem_data(solver, solver_opts=opts)
    raw = chain.solve_via_data(problem, data, False, False, opts)
    with warnings.catch_warnings():  # an inaccurate solution is the status 'optimal-inaccurate' of the result
        warnings.filterwarnings("ignore", message="Solution may be inaccurate", category=UserWarning)
        problem.unpack_results(raw, chain, inverse)
    primal, dual = solver_gap(raw)
    return primal, dual, problem.status, problem.solver_stats

