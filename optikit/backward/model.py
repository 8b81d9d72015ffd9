"""Backward-facing quasi-static model of the truck over a drive cycle, in CasADi.

Step ``k`` covers ``[t(k-1), t(k)]`` with the mean speed, the acceleration
``(v(k) - v(k-1)) / Δt`` and the mean grade of the step.  From these:

1. wheel force demand (Newton's law + road load, eqs 2.1-2.3), zero while
   standing still (the brakes hold the truck);
2. traction: the demand is split between the axles (rear only for one motor;
   ``front_share`` for two), turned into motor torque and speed through each
   transmission (eqs 2.4, 2.5) and clipped at the motor envelope; what the
   envelope cannot deliver is *unmet* wheel energy and the step is counted
   infeasible (also when a motor over-speeds or the braking demand exceeds
   the tyre-road limit);
3. braking: the demand is split between regeneration and friction by the
   blending strategy (:mod:`optikit.components.brakes`), the regenerative
   capacity being the motor's generating limit (eq 3.14) through the
   transmission, zero below the minimum regeneration speed or at full battery;
4. losses by part for each motor (eq 3.9 with the current model of section
   4.4) and inverter (eqs 4.6-4.13), the transmission loss, the auxiliaries,
   then battery power and SoC.

The step is one CasADi ``Function`` of (SoC, cycle data, per-step controls,
parameter vector); it is run over the cycle with ``mapaccum`` (SoC is the
carried state, for the 90 % regeneration cut-off), so the whole cycle is one
``Function`` of the parameters with exact derivatives.  Numeric evaluation
calls the same ``Function``.

Per-step controls (rows of ``ctrl``): ``gear`` (0 = first/only ratio, 1 =
second ratio), ``front_share`` (front share of the traction force, dual),
``front_regen_share`` (front share of the braking demand offered to the
motors, dual), ``front_on`` and ``rear_on`` (1 = motor engaged; a disengaged
motor has no torque and, when ``decouple_idle_motor``, no losses).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np

from optikit.components import auxiliaries, battery as battery_c, brakes, inverter as inverter_c
from optikit.components import motor as motor_c, transmission, vehicle
from optikit.config import Problem
from optikit.nonsmooth import fmax, fmin, smoothing, where_positive

__all__ = ["BackwardModel", "PARAMETERS", "OUTPUTS", "DATA_ROWS", "CTRL_ROWS", "LOSS_PARTS"]

#: Differentiable parameters of the model, with their unit.
PARAMETERS: dict[str, str] = {
    "mass_kg": "kg",
    "rolling_resistance": "-",
    "cd_a_m2": "m²",
    "wheel_radius_m": "m",
    "gearbox_efficiency": "-",
    "aux_power_w": "W",
    "v_min_regen_mps": "m/s",
    "gear_ratio": "-",
    "gear_ratio_2": "-",
    "front_gear_ratio": "-",
    "torque_scale": "-",
    "front_torque_scale": "-",
    "k_c": "W/(N·m)²",
    "k_h": "W·s/rad",
    "k_ed": "W·s²/rad²",
    "k_w": "W·s³/rad³",
    "front_k_c": "W/(N·m)²",
    "front_k_h": "W·s/rad",
    "front_k_ed": "W·s²/rad²",
    "front_k_w": "W·s³/rad³",
    "air_density_kg_m3": "kg/m³",
    "rotating_mass_factor": "-",
}

DATA_ROWS = ("speed_mps", "accel_mps2", "grade", "dt_s", "moving")
CTRL_ROWS = ("gear", "front_share", "front_regen_share", "front_on", "rear_on")

#: Loss parts reported, in the order of the summary.
LOSS_PARTS = (
    "motor_copper", "motor_hysteresis", "motor_eddy", "motor_windage",
    "inverter_conduction", "inverter_switching", "gearbox", "friction_brakes",
    "auxiliaries", "battery",
)

#: Per-step outputs of the step function (powers in W, forces in N, ...).
OUTPUTS = (
    "battery_power_w",           # terminal, > 0 discharge
    *(f"loss_{p}_w" for p in LOSS_PARTS),
    "traction_wheel_power_w",    # wheel power delivered for traction, >= 0
    "regen_wheel_power_w",       # braking power taken by the motors at the wheels, >= 0
    "regen_battery_power_w",     # power returned to the battery, >= 0
    "unmet_wheel_power_w",       # demanded but not delivered (traction or braking), >= 0
    "infeasible",                # 1 when the step is beyond an envelope
    "rear_torque_nm", "rear_speed_rad_s", "rear_current_a",
    "front_torque_nm", "front_speed_rad_s", "front_current_a",
    "rear_electrical_power_w", "front_electrical_power_w",
    "wheel_force_demand_n", "wheel_force_delivered_n", "regen_force_n", "friction_force_n",
    "traction_torque_margin_nm",  # min over engaged motors of T_env - T_req (< 0 infeasible)
    "overspeed_margin_rad_s",     # min over engaged motors of ω_max - ω
    "soc",                        # SoC at the end of the step
    "gear_ratio_used",
)
_IDX = {n: i for i, n in enumerate(OUTPUTS)}


def _ones(x):
    return 0.0 * x + 1.0


@dataclass(frozen=True)
class _Axle:
    motor: object
    inverter: object


class BackwardModel:
    """The backward quasi-static model of one problem's truck and powertrain.

    Parameters
    ----------
    problem
        Truck, powertrain, battery and parameter sets.
    smooth_eps
        Relative smoothing width of the non-smooth physics (0 = exact, the
        default; optimisers may ask for a smoothed model).
    """

    def __init__(self, problem: Problem, smooth_eps: float = 0.0):
        self.problem = problem
        self.smooth_eps = float(smooth_eps)
        pt = problem.powertrain
        self.layout = pt.layout
        self.dual = pt.layout == "dual"
        self.two_speed = pt.layout == "two-speed"
        self.blending = pt.blending
        self.param_names = tuple(PARAMETERS)
        self.param_index = {n: i for i, n in enumerate(self.param_names)}

    # ------------------------------------------------------------------
    # Parameters
    # ------------------------------------------------------------------
    def default_parameters(self) -> dict[str, float]:
        """Parameter values of the problem as a dict (SI units)."""
        pr = self.problem
        t, pt = pr.truck, pr.powertrain
        rm, fm = pr.rear_motor, pr.front_motor
        return {
            "mass_kg": t.mass_kg,
            "rolling_resistance": t.rolling_resistance,
            "cd_a_m2": t.cd_a_m2,
            "wheel_radius_m": t.wheel_radius_m,
            "gearbox_efficiency": pt.gearbox_efficiency,
            "aux_power_w": t.aux_power_w,
            "v_min_regen_mps": pt.v_min_regen_mps,
            "gear_ratio": pt.gear_ratio,
            "gear_ratio_2": pt.gear_ratio_2,
            "front_gear_ratio": pt.front_gear_ratio,
            "torque_scale": pt.torque_scale,
            "front_torque_scale": pt.torque_scale,
            "k_c": rm.k_c,
            "k_h": rm.k_h,
            "k_ed": rm.k_ed,
            "k_w": rm.k_w,
            "front_k_c": fm.k_c,
            "front_k_h": fm.k_h,
            "front_k_ed": fm.k_ed,
            "front_k_w": fm.k_w,
            "air_density_kg_m3": t.air_density_kg_m3,
            "rotating_mass_factor": t.rotating_mass_factor,
        }

    def parameter_vector(self, values: dict[str, float] | None = None, **overrides) -> np.ndarray:
        """The parameter vector with defaults from the problem and some values replaced."""
        d = self.default_parameters()
        for src in (values or {}), overrides:
            for k, v in src.items():
                if k not in self.param_index:
                    from optikit.errors import ConfigError, did_you_mean

                    raise ConfigError(f"unknown model parameter '{k}'{did_you_mean(k, self.param_names)}")
                d[k] = v
        return np.array([float(d[n]) for n in self.param_names])

    def default_controls(self, n: int) -> np.ndarray:
        """Per-step controls for ``n`` steps: first gear, the fixed front share, both motors on."""
        pt = self.problem.powertrain
        ctrl = np.zeros((len(CTRL_ROWS), n))
        ctrl[1, :] = pt.front_share if self.dual else 0.0
        ctrl[2, :] = 0.5 if self.dual else 0.0
        ctrl[3, :] = 1.0 if self.dual else 0.0
        ctrl[4, :] = 1.0
        return ctrl

    # ------------------------------------------------------------------
    # Physics of one step
    # ------------------------------------------------------------------
    def parameter_sets(self, p):
        """Parameter dataclasses with symbols from the parameter vector ``p``."""
        P = {n: p[i] for n, i in self.param_index.items()}
        pr = self.problem
        truck = dataclasses.replace(
            pr.truck,
            mass_kg=P["mass_kg"],
            rolling_resistance=P["rolling_resistance"],
            drag_coefficient=P["cd_a_m2"],
            frontal_area_m2=1.0,
            wheel_radius_m=P["wheel_radius_m"],
            aux_power_w=P["aux_power_w"],
            air_density_kg_m3=P["air_density_kg_m3"],
            rotating_mass_factor=P["rotating_mass_factor"],
        )
        rm = dataclasses.replace(pr.rear_motor, k_c=P["k_c"], k_h=P["k_h"], k_ed=P["k_ed"], k_w=P["k_w"])
        rm = rm.scaled(P["torque_scale"])
        rear = _Axle(rm, pr.rear_inverter)
        front = None
        mass = P["mass_kg"] + pr.rear_motor.mass_kg * (P["torque_scale"] - 1.0)
        if self.dual:
            fm = dataclasses.replace(pr.front_motor, k_c=P["front_k_c"], k_h=P["front_k_h"], k_ed=P["front_k_ed"],
                                     k_w=P["front_k_w"])
            fm = fm.scaled(P["front_torque_scale"])
            front = _Axle(fm, pr.front_inverter)
            mass = mass + pr.powertrain.dual_extra_mass_kg + pr.front_motor.mass_kg * (P["front_torque_scale"] - 1.0)
        return P, truck, rear, front, mass

    def effective_mass_kg(self, p):
        """Vehicle mass including motor scaling and the second motor. [kg]"""
        return self.parameter_sets(p)[4]

    def truck_with(self, p):
        """The truck dataclass with the parameter vector's values (symbols allowed)."""
        return self.parameter_sets(p)[1]

    def _axle(self, axle, force_n, speed_mps, ratio, r_w, eta, engaged):
        """Torque, speed, current, losses and electrical power of one axle's motor.

        ``force_n`` is the wheel force this motor produces (traction > 0,
        regeneration < 0).
        """
        pt = self.problem.powertrain
        omega = transmission.motor_speed_rad_s(speed_mps, ratio, r_w)
        torque = transmission.motor_torque_nm(force_n, ratio, r_w, eta)
        ml = motor_c.losses_w(axle.motor, torque, omega)
        il = inverter_c.losses_w(axle.inverter, axle.motor, ml["current_a"], omega, torque)
        # a disengaged motor: no torque (force_n is 0) and, if decoupled, no losses
        keep = engaged if pt.decouple_idle_motor else _ones(engaged)
        parts = {
            "motor_copper": keep * ml["copper"],
            "motor_hysteresis": keep * ml["hysteresis"],
            "motor_eddy": keep * ml["eddy"],
            "motor_windage": keep * ml["windage"],
            "inverter_conduction": keep * il["conduction"],
            "inverter_switching": keep * il["switching"],
        }
        p_el = motor_c.electrical_power_w(axle.motor, torque, omega, loss_w=keep * ml["total"])
        p_dc = p_el + parts["inverter_conduction"] + parts["inverter_switching"]
        return {"omega": omega, "torque": torque, "current": keep * ml["current_a"], "parts": parts,
                "p_dc": p_dc, "t_env": motor_c.max_torque_nm(axle.motor, omega),
                "t_regen": motor_c.regen_torque_limit_nm(axle.motor, omega),
                "omega_max": axle.motor.max_speed_rad_s}

    def step_expressions(self, soc, data, ctrl, p):
        """Symbolic (or numeric) outputs of one backward step; see :data:`OUTPUTS`.

        The cycle imposes (v, a, grade); the wheel force demand follows from
        Newton's law and the road load, then :meth:`powertrain_response`.
        """
        P, truck, rear, front, mass = self.parameter_sets(p)
        v, a, grade, dt, moving = (data[i] for i in range(5))
        f_req = moving * vehicle.wheel_force_demand_n(truck, v, a, grade, mass)
        return self.powertrain_response(soc, v, f_req, dt, moving, ctrl, p)

    def powertrain_response(self, soc, v, f_req, dt, moving, ctrl, p):
        """What the powertrain does for a wheel force demand at speed ``v``.

        Shared by the backward model (demand from the cycle) and the forward
        simulator (demand from the driver's pedal).

        Parameters
        ----------
        soc
            State of charge at the start of the step. [-]
        v
            Vehicle speed. [m/s]
        f_req
            Wheel force demand, traction > 0, braking < 0. [N]
        dt
            Step length. [s]
        moving
            1 when the truck moves during the step, else 0 (brakes hold it). [-]
        ctrl
            Per-step controls, see :data:`CTRL_ROWS`.
        p
            Parameter vector, see :data:`PARAMETERS`.

        Returns
        -------
        (soc_next, outputs) with outputs as in :data:`OUTPUTS`.
        """
        P, truck, rear, front, mass = self.parameter_sets(p)
        pt = self.problem.powertrain
        bat = self.problem.battery
        gear, share_f, regen_share_f, on_f, on_r = (ctrl[i] for i in range(5))
        if not self.dual:
            share_f, on_f, on_r = 0.0 * v, 0.0 * v, _ones(v)
        r_w, eta = P["wheel_radius_m"], P["gearbox_efficiency"]

        f_trac = fmax(f_req, 0.0, 1000.0)
        f_brake = fmax(-f_req, 0.0, 1000.0)

        ratio_r = P["gear_ratio"] + (P["gear_ratio_2"] - P["gear_ratio"]) * gear if self.two_speed else P["gear_ratio"]
        ratio_f = P["front_gear_ratio"]

        # --- traction demand per axle, clipped at the envelope
        def trac(axle, share, ratio, engaged):
            omega = transmission.motor_speed_rad_s(v, ratio, r_w)
            f_share = share * f_trac  # >= 0: the driving branch of the transmission
            t_req = transmission.motor_torque_nm(f_share, ratio, r_w, eta)
            t_env = motor_c.max_torque_nm(axle.motor, omega)
            f_del = fmin(f_share, transmission.traction_envelope_force_n(axle.motor, v, ratio, r_w, eta), 1000.0)
            margin = where_positive(engaged - 0.5, t_env - t_req, 1e9 + 0.0 * t_req, 0.1)
            cap = engaged * transmission.regen_capacity_force_n(axle.motor, v, ratio, r_w, eta)
            ospd = where_positive(engaged - 0.5, axle.motor.max_speed_rad_s - omega, 1e9 + 0.0 * omega, 0.1)
            return f_del, margin, cap, ospd

        fr_del, marg_r, cap_r, ospd_r = trac(rear, 1.0 - share_f, ratio_r, on_r)
        if self.dual:
            ff_del, marg_f, cap_f, ospd_f = trac(front, share_f, ratio_f, on_f)
        else:
            ff_del, marg_f, cap_f, ospd_f = 0.0 * v, 1e9 + 0.0 * v, 0.0 * v, 1e9 + 0.0 * v

        # --- braking
        regen_ok = battery_c.regen_allowed(bat, soc) * where_positive(v - P["v_min_regen_mps"], 1.0, 0.0, 0.01)
        f_bmax = vehicle.max_brake_force_n(truck, mass)
        f_brake_del = fmin(f_brake, f_bmax, 1000.0)
        cap_r = regen_ok * cap_r
        cap_f = regen_ok * cap_f
        if self.blending == "serial":
            bl = brakes.serial(f_brake_del, cap_r, truck.front_brake_share)
        elif self.blending == "parallel":
            if self.dual:
                bl = brakes.parallel_dual(f_brake_del, cap_f, cap_r, pt.parallel_regen_share, regen_share_f,
                                          truck.front_brake_share)
            else:
                bl = brakes.parallel(f_brake_del, cap_r, pt.parallel_regen_share, truck.front_brake_share)
        else:  # dual
            bl = brakes.dual(f_brake_del, cap_f, cap_r, regen_share_f)

        force_r = fr_del - bl["regen_rear"]
        ax_r = self._axle(rear, force_r, v, ratio_r, r_w, eta, on_r)
        parts = dict(ax_r["parts"])
        p_dc = ax_r["p_dc"]
        if self.dual:
            force_f = ff_del - bl["regen_front"]
            ax_f = self._axle(front, force_f, v, ratio_f, r_w, eta, on_f)
            for k in parts:
                parts[k] = parts[k] + ax_f["parts"][k]
            p_dc = p_dc + ax_f["p_dc"]
            front_out = (ax_f["torque"], ax_f["omega"], ax_f["current"], ax_f["p_dc"])
        else:
            force_f = 0.0 * v
            front_out = (0.0 * v, 0.0 * v, 0.0 * v, 0.0 * v)

        f_trac_del = fr_del + ff_del
        regen_force = bl["regen_rear"] + bl["regen_front"]
        friction_force = bl["friction_front"] + bl["friction_rear"]
        parts["gearbox"] = transmission.loss_w(fr_del - bl["regen_rear"], v, eta) + (
            transmission.loss_w(force_f, v, eta) if self.dual else 0.0 * v)
        parts["friction_brakes"] = friction_force * v
        p_aux = auxiliaries.power_w(truck)
        parts["auxiliaries"] = p_aux + 0.0 * v
        p_term = p_dc + p_aux
        parts["battery"] = battery_c.loss_w(bat, p_term)
        soc_new = battery_c.soc_next(bat, soc, p_term, dt)

        unmet = (f_trac - f_trac_del) * v + (f_brake - f_brake_del) * v
        margin = fmin(marg_r, marg_f, 1.0)
        ospd = fmin(ospd_r, ospd_f, 0.1)
        brake_margin = f_bmax - f_brake
        infeasible = moving * fmax(fmax(where_positive(-margin - 1e-6, 1.0, 0.0, 1.0),
                                        where_positive(-ospd, 1.0, 0.0, 0.1)),
                                   where_positive(-brake_margin, 1.0, 0.0, 1000.0))
        regen_batt = fmax(-p_dc, 0.0, 100.0)
        out = {
            "battery_power_w": p_term,
            **{f"loss_{k}_w": parts[k] for k in LOSS_PARTS},
            "traction_wheel_power_w": f_trac_del * v,
            "regen_wheel_power_w": regen_force * v,
            "regen_battery_power_w": regen_batt,
            "unmet_wheel_power_w": unmet,
            "infeasible": infeasible,
            "rear_torque_nm": ax_r["torque"],
            "rear_speed_rad_s": ax_r["omega"],
            "rear_current_a": ax_r["current"],
            "front_torque_nm": front_out[0],
            "front_speed_rad_s": front_out[1],
            "front_current_a": front_out[2],
            "rear_electrical_power_w": ax_r["p_dc"],
            "front_electrical_power_w": front_out[3],
            "wheel_force_demand_n": f_req,
            "wheel_force_delivered_n": f_trac_del - regen_force - friction_force,
            "regen_force_n": regen_force,
            "friction_force_n": friction_force,
            "traction_torque_margin_nm": margin,
            "overspeed_margin_rad_s": ospd,
            "soc": soc_new,
            "gear_ratio_used": ratio_r + 0.0 * v,
        }
        return soc_new, out

    # ------------------------------------------------------------------
    # CasADi functions
    # ------------------------------------------------------------------
    @functools.cached_property
    def step_function(self) -> ca.Function:
        """``step(soc, data[5], ctrl[5], p[np]) -> (soc_next, y[ny])``."""
        soc = ca.SX.sym("soc")
        data = ca.SX.sym("data", len(DATA_ROWS))
        ctrl = ca.SX.sym("ctrl", len(CTRL_ROWS))
        p = ca.SX.sym("p", len(self.param_names))
        with smoothing(self.smooth_eps):
            soc_new, out = self.step_expressions(soc, data, ctrl, p)
        y = ca.vertcat(*[out[n] for n in OUTPUTS])
        return ca.Function("step", [soc, data, ctrl, p], [soc_new, y], ["soc", "data", "ctrl", "p"],
                           ["soc_next", "y"])

    @functools.lru_cache(maxsize=16)
    def cycle_function(self, n_steps: int, jit: bool = False) -> ca.Function:
        """``cycle(soc0, data[5×N], ctrl[5×N], p) -> (Y[ny×N], totals[ny], soc_end)``.

        ``totals`` are the time integrals of each output (J for powers).
        """
        step = self.step_function
        if jit:
            ins = step.sx_in()
            step = ca.Function("step_jit", ins, step.call(ins), jit_options())
        acc = step.mapaccum("steps", n_steps)
        soc0 = ca.MX.sym("soc0")
        data = ca.MX.sym("data", len(DATA_ROWS), n_steps)
        ctrl = ca.MX.sym("ctrl", len(CTRL_ROWS), n_steps)
        p = ca.MX.sym("p", len(self.param_names))
        socs, Y = acc(soc0, data, ctrl, ca.repmat(p, 1, n_steps))
        totals = ca.mtimes(Y, data[3, :].T)
        return ca.Function("cycle", [soc0, data, ctrl, p], [Y, totals, socs[-1]],
                           ["soc0", "data", "ctrl", "p"], ["Y", "totals", "soc_end"],
                           jit_options() if jit else {})

    @functools.lru_cache(maxsize=16)
    def totals_function(self, n_steps: int, jit: bool = False) -> ca.Function:
        """``totals(soc0, data, ctrl, p) -> (totals[ny], soc_end, n_infeasible)``: the summary only."""
        f = self.cycle_function(n_steps, False)
        soc0, data, ctrl, p = f.mx_in()
        Y, totals, soc_end = f(soc0, data, ctrl, p)
        n_inf = ca.sum2(Y[_IDX["infeasible"], :] > 0.5)
        return ca.Function("totals", [soc0, data, ctrl, p], [totals, soc_end, n_inf],
                           ["soc0", "data", "ctrl", "p"], ["totals", "soc_end", "n_infeasible"],
                           jit_options() if jit else {})

    def prepare(self, cycle, ctrl: np.ndarray | None = None) -> "PreparedCycle":
        """Cycle data and controls converted once to CasADi matrices, for repeated evaluation."""
        data = self.cycle_data(cycle)
        n = data.shape[1]
        ctrl = self.default_controls(n) if ctrl is None else np.asarray(ctrl, dtype=float)
        return PreparedCycle(cycle, data, ctrl, ca.DM(data), ca.DM(ctrl))

    # ------------------------------------------------------------------
    # Numeric use
    # ------------------------------------------------------------------
    @staticmethod
    def cycle_data(cycle) -> np.ndarray:
        """The 5×N data matrix of a :class:`~optikit.data.cycle.Cycle`."""
        st = cycle.steps()
        moving = ((st["speed_mps"] > 1e-9) | (np.abs(st["accel_mps2"]) > 1e-12)).astype(float)
        return np.vstack([st["speed_mps"], st["accel_mps2"], st["grade"], st["dt_s"], moving])

    def evaluate(self, cycle, params: dict[str, float] | None = None, ctrl: np.ndarray | None = None,
                 timeseries: bool = True, prepared: "PreparedCycle | None" = None):
        """Run the model over ``cycle`` numerically.

        Parameters
        ----------
        timeseries
            Also return the per-step table (False: the summary only, about
            twice as fast, for sweeps).
        prepared
            The cycle already converted by :meth:`prepare` (its controls are used
            unless ``ctrl`` is given).

        Returns
        -------
        BackwardResult
        """
        from optikit.backward.result import BackwardResult

        if prepared is None or ctrl is not None:
            prepared = self.prepare(cycle, ctrl)
        n = prepared.n_steps
        p = self.parameter_vector(params or {})
        soc0 = self.problem.battery.soc_initial
        if timeseries:
            Y, totals, soc_end = self.cycle_function(n)(soc0, prepared.data_dm, prepared.ctrl_dm, p)
            return BackwardResult.from_arrays(self, cycle, Y.full(), totals.full().ravel(), float(soc_end), p,
                                              prepared.ctrl)
        totals, soc_end, n_inf = self.totals_function(n)(soc0, prepared.data_dm, prepared.ctrl_dm, p)
        return BackwardResult.from_totals(self, cycle, totals.full().ravel(), float(soc_end), int(n_inf), p)


@dataclass(frozen=True, eq=False)
class PreparedCycle:
    """A cycle's data and controls as numpy arrays and CasADi matrices."""

    cycle: object
    data: np.ndarray
    ctrl: np.ndarray
    data_dm: ca.DM
    ctrl_dm: ca.DM

    @property
    def n_steps(self) -> int:
        return self.data.shape[1]


def jit_available() -> bool:
    """True when a C compiler is on the PATH for CasADi's JIT ('shell' compiler)."""
    import shutil

    return shutil.which("gcc") is not None or shutil.which("cc") is not None


_JIT_DIR: str | None = None


def _jit_dir() -> str:
    """A private temporary folder for the C files of CasADi's JIT, removed at exit."""
    import atexit
    import os
    import shutil
    import tempfile

    global _JIT_DIR
    if _JIT_DIR is None or not os.path.isdir(_JIT_DIR):
        _JIT_DIR = tempfile.mkdtemp(prefix=f"optikit-jit-{os.getpid()}-")
        atexit.register(shutil.rmtree, _JIT_DIR, True)
    return _JIT_DIR


def jit_options() -> dict:
    """Options compiling a CasADi Function to C with the system compiler ({} when there is none).

    Sources and objects go to a per-process temporary folder removed at exit
    (CasADi's own clean-up would run after that and warn, so it is off).
    """
    import os

    if not jit_available():
        return {}
    return {"jit": True, "compiler": "shell", "jit_cleanup": False,
            "jit_options": {"flags": ["-O3"], "verbose": False, "cleanup": False, "directory": _jit_dir() + os.sep}}


def output_index(name: str) -> int:
    """Row of ``name`` in the per-step output matrix."""
    return _IDX[name]
