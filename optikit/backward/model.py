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

Names and rows (parameters, cycle data, controls, outputs, loss parts) are
defined once in :mod:`optikit.backward.schema`.  The carried state ``x`` is
:attr:`BackwardModel.state_rows` (SoC first).  The controls of a step are
``gear`` (0 = first gear, up to ``n_gears - 1``), ``front_share`` and
``front_regen_share`` (dual), ``front_on`` and ``rear_on`` (1 = motor
engaged; a disengaged motor has no torque and, when ``decouple_idle_motor``,
no losses) and ``regen_enable`` (the share of the step in which the driveline
can regenerate: 0 while a shift interrupts it, and then the friction brakes
take the braking demand).

The step Function depends on the problem only through its
:func:`~optikit.backward.schema.structure_key` and the parameter vector, so
it is built once per structure and process and shared by every model of that
structure (every design of one truck).
"""

# Size: about 950 lines, over the 600 of the style guide: the one step of the backward model: every component kind
# (thesis and map-based), the thermal state, brake blending and the outputs compose in one function that the
# optimisers, the kernel and the forward simulator share.

from __future__ import annotations

import dataclasses
import functools
import weakref
from dataclasses import dataclass

import casadi as ca
import numpy as np

from optikit._codegen import jit_available, jit_options
from optikit.backward import schema
from optikit.backward.kernel import CycleKernel
from optikit.backward.result import BackwardResult
from optikit.backward.schema import C, CTRL_ROWS, D, DATA_ROWS, LOSS_PARTS, OUTPUTS, PARAMETER_NAMES, Y
from optikit.components import auxiliaries, battery as battery_c, battery_map, brakes, inverter as inverter_c
from optikit.components import motor as motor_c, motor_map, thermal as thermal_c, transmission, vecto_truck as vt
from optikit.components import vehicle
from optikit.config import Problem
from optikit.data.vecto.profile import vecto_step_grade
from optikit.errors import ConfigError
from optikit.nonsmooth import fmax, fmin, is_symbolic, smoothing, where_positive
from optikit.units import J_PER_KWH

__all__ = ["BackwardModel", "PARAMETERS", "OUTPUTS", "DATA_ROWS", "CTRL_ROWS", "LOSS_PARTS", "PreparedCycle"]

#: Unit of each differentiable parameter, by name (the parameters themselves: :data:`schema.PARAMETERS`).
PARAMETERS: dict[str, str] = schema.PARAMETER_UNITS

_IDX = {n: i for i, n in enumerate(OUTPUTS)}


def _ones(x):
    return 0.0 * x + 1.0


@dataclass(frozen=True)
class _Axle:
    motor: object
    inverter: object
    role: str = "rear"
    thermal_model: str = "none"   # 'none', 'two-node' or 'overload-buffer'
    thermal: object = None        # TwoNodeParams / OverloadBufferParams (fields may be symbols)


#: Carried thermal state of one motor, by thermal model (rows of the state after the SoC).
THERMAL_STATE = {"two-node": ("winding_c", "housing_c", "winding_peak_c"),
                 "overload-buffer": ("buffer_j", "derated", "buffer_peak_j")}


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
        self.n_gears = pt.n_gears
        self.multi_speed = self.n_gears > 1
        self.two_speed = self.multi_speed  # the historical name: a gearbox that shifts
        self.blending = pt.blending
        self.param_names = PARAMETER_NAMES
        self.param_index = {n: i for i, n in enumerate(self.param_names)}
        motors = (("rear", problem.rear_motor),) + ((("front", problem.front_motor),) if self.dual else ())
        self.thermal_models = {role: m.thermal.model for role, m in motors if m.thermal.model != "none"}
        self.state_rows = schema.BASE_STATE_ROWS + tuple(
            f"{role}_{r}" for role, kind in self.thermal_models.items() for r in THERMAL_STATE[kind])
        self._sidx = {n: i for i, n in enumerate(self.state_rows)}
        self.structure = schema.structure_key(problem)
        #: The truck's VECTO components (a map-based driveline and battery, VECTO's road load), or None.
        self.vecto = getattr(problem, "vecto", None)

    # ------------------------------------------------------------------
    # Parameters and controls
    # ------------------------------------------------------------------
    def default_parameters(self) -> dict[str, float]:
        """Parameter values of the problem as a dict (SI units)."""
        return schema.parameter_values(self.problem)

    def parameter_vector(self, values: dict[str, float] | None = None, **overrides) -> np.ndarray:
        """The parameter vector with defaults from the problem and some values replaced."""
        d = self.default_parameters()
        for src in (values or {}), overrides:
            for k, v in src.items():
                if k not in self.param_index:
                    schema.parameter_field(k)  # raises, with a suggestion
                d[k] = v
        return np.array([float(d[n]) for n in self.param_names])

    def initial_state(self, params: dict | None = None) -> np.ndarray:
        """The carried state at the start of a cycle (rows :attr:`state_rows`).

        SoC ``battery.soc_initial``; a two-node motor starts at its coolant
        temperature (a motor that has stood), an overload buffer empty.
        """
        values = {**self.default_parameters(), **(params or {})}
        return np.array(self.initial_state_expr([values[n] for n in self.param_names]), dtype=float)

    def initial_state_expr(self, p) -> list:
        """:meth:`initial_state` as a list of expressions of the parameter vector ``p`` (symbols allowed; an
        array of parameter rows × designs gives each row for every design)."""
        x = [self.problem.battery.soc_initial + 0.0 * p[0]]
        for role, kind in self.thermal_models.items():
            pre = "" if role == "rear" else "front_"
            if kind == "two-node":
                t = p[self.param_index[f"{pre}thermal_coolant_c"]]
                x += [t, t, t]
            else:
                x += [0.0 * p[0]] * 3
        return x

    def default_controls(self, n: int) -> np.ndarray:
        """Per-step controls for ``n`` steps: first gear, the fixed front share, both motors on, regeneration on."""
        pt = self.problem.powertrain
        ctrl = np.zeros((len(CTRL_ROWS), n))
        if self.dual:
            ctrl[C.front_share] = pt.front_share
            ctrl[C.front_regen_share] = brakes.front_regen_share(1.0, 1.0)
            ctrl[C.front_on] = 1.0
        ctrl[C.rear_on] = 1.0
        ctrl[C.regen_enable] = 1.0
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
        if self.vecto is not None:  # a map-based driveline: the model's ratios and torque scale set into it
            rm = vt.driveline_with_ratios(self.vecto.driveline, self.gear_ratios(P), P["torque_scale"])
            rear = self._map_thermal_axle(_Axle(rm, None, "rear"), P)
        else:
            rm = dataclasses.replace(pr.rear_motor, k_c=P["k_c"], k_h=P["k_h"], k_ed=P["k_ed"], k_w=P["k_w"])
            rm = rm.scaled(P["torque_scale"])
            rear = self._thermal_axle(_Axle(rm, pr.rear_inverter, "rear"), P, "", P["torque_scale"])
        front = None
        mass = P["mass_kg"] + pr.rear_motor.mass_kg * (P["torque_scale"] - 1.0)
        if self.dual:
            fm = dataclasses.replace(pr.front_motor, k_c=P["front_k_c"], k_h=P["front_k_h"], k_ed=P["front_k_ed"],
                                     k_w=P["front_k_w"])
            fm = fm.scaled(P["front_torque_scale"])
            front = self._thermal_axle(_Axle(fm, pr.front_inverter, "front"), P, "front_", P["front_torque_scale"])
            mass = mass + pr.powertrain.dual_extra_mass_kg + pr.front_motor.mass_kg * (P["front_torque_scale"] - 1.0)
        return P, truck, rear, front, mass

    def _thermal_axle(self, axle: _Axle, P: dict, pre: str, s) -> _Axle:
        """The axle with its motor's thermal model, parameters from ``P`` (the unscaled machine's,
        scaled with the torque scale ``s``: heat capacities × s, resistances / s, so that a scaled
        motor at its scaled continuous rating runs at the same temperatures)."""
        kind = self.thermal_models.get(axle.role)
        if kind is None:
            return axle
        th = dataclasses.replace(
            axle.motor.thermal, coolant_temp_c=P[f"{pre}thermal_coolant_c"],
            winding_limit_c=P[f"{pre}thermal_winding_limit_c"],
            winding_capacity_j_per_k=P[f"{pre}thermal_c_winding_j_per_k"] * s,
            housing_capacity_j_per_k=P[f"{pre}thermal_c_housing_j_per_k"] * s,
            r_winding_housing_k_per_w=P[f"{pre}thermal_r_wh_k_per_w"] / s,
            r_housing_coolant_k_per_w=P[f"{pre}thermal_r_hc_k_per_w"] / s,
            overload_time_s=P[f"{pre}thermal_overload_time_s"])
        params = (thermal_c.two_node_from_motor(axle.motor, th) if kind == "two-node"
                  else thermal_c.overload_buffer_from_motor(axle.motor, th))
        return dataclasses.replace(axle, thermal_model=kind, thermal=params)

    def _map_thermal_axle(self, axle: _Axle, P: dict) -> _Axle:
        """A map motor with VECTO's overload buffer from its own ratings (the .vem's continuous and overload
        points, the losses from its map), per motor; the overload time from ``P``."""
        kind = self.thermal_models.get(axle.role)
        if kind is None:
            return axle
        if kind != "overload-buffer":
            raise ConfigError(f"motor thermal model '{kind}' is not available for a VECTO (map) motor; use "
                              "'overload-buffer', VECTO's own rule", self.problem.source or None)
        m = axle.motor.motor.motor
        params = thermal_c.overload_buffer_params(
            m.continuous_torque_nm, m.continuous_torque_speed_rad_s,
            m.overload_torque_nm if m.overload_torque_nm else m.peak_torque_nm,
            m.overload_torque_speed_rad_s if m.overload_torque_speed_rad_s else m.continuous_torque_speed_rad_s,
            P["thermal_overload_time_s"], self.problem.rear_motor.thermal.recovery_factor,
            lambda t, w: motor_map.loss_w(m, t, w))
        return dataclasses.replace(axle, thermal_model=kind, thermal=params)

    def _availability(self, axle: _Axle, x):
        """Share of the peak envelope the motor's thermal state leaves at the start of a step. [-]"""
        if axle.thermal is None:
            return None
        i = self._sidx
        if axle.thermal_model == "two-node":
            return thermal_c.two_node_availability(axle.thermal, x[i[f"{axle.role}_winding_c"]])
        return thermal_c.overload_availability(x[i[f"{axle.role}_derated"]])

    def _limits(self, axle: _Axle, omega, avail):
        """Motoring and generating torque limits at ``omega``, de-rated by the thermal availability. [N·m]

        A map-based motor: its full-load curves (drive, and the generating magnitude), per motor.
        """
        if _is_map(axle):
            m = axle.motor.motor.motor
            t_env, t_reg = motor_map.max_torque_nm(m, omega), -motor_map.min_torque_nm(m, omega)
        else:
            t_env = motor_c.max_torque_nm(axle.motor, omega)
            t_reg = motor_c.regen_torque_limit_nm(axle.motor, omega)
        if avail is None:
            return t_env, t_reg
        t_c = thermal_c.continuous_curve_nm(axle.thermal, omega)
        return thermal_c.torque_limit_nm(t_env, t_c, avail), thermal_c.torque_limit_nm(t_reg, t_c, avail)

    def _thermal_step(self, axle: _Axle, x, parts: dict, dt) -> tuple[list, object, object]:
        """The motor's thermal state after a step of losses ``parts``: (new rows, heat in [W], rejected [W])."""
        i = self._sidx
        r = axle.role
        if axle.thermal_model == "two-node":
            p_w = parts["motor_copper"]
            p_h = parts["motor_hysteresis"] + parts["motor_eddy"] + parts["motor_windage"]
            t_w, t_h, rej = thermal_c.two_node_step(axle.thermal, x[i[f"{r}_winding_c"]], x[i[f"{r}_housing_c"]],
                                                      p_w, p_h, dt)
            peak = fmax(x[i[f"{r}_winding_peak_c"]], t_w)
            return [t_w, t_h, peak], p_w + p_h, rej / fmax(dt, 1e-12)
        loss = parts["motor_copper"] + parts["motor_hysteresis"] + parts["motor_eddy"] + parts["motor_windage"]
        if _is_map(axle):  # the buffer is one motor's: the map loss of the group over its count
            loss = loss + parts["motor_map"] / axle.motor.motor.count
        e, d = thermal_c.overload_buffer_step(axle.thermal, x[i[f"{r}_buffer_j"]], x[i[f"{r}_derated"]], loss, dt)
        return [e, d, fmax(x[i[f"{r}_buffer_peak_j"]], e)], 0.0 * dt, 0.0 * dt

    def battery_with(self, p):
        """The battery with the parameter vector's usable energy (symbols allowed).

        The analytic battery dataclass, or a VECTO truck's map battery with every pack's capacity scaled
        by the usable energy over the job's own.
        """
        e_j = p[self.param_index["usable_energy_j"]]
        if self.vecto is not None:
            return vt.scaled_battery(self.vecto.battery, e_j / (self.problem.battery.usable_energy_kwh * J_PER_KWH))
        return dataclasses.replace(self.problem.battery, usable_energy_kwh=e_j / J_PER_KWH)

    # ------------------------------------------------------------------
    # Road load and Newton's law (the truck's own model: the thesis's or VECTO's)
    # ------------------------------------------------------------------
    def road_load_terms_n(self, v, grade, p, dv=0.0) -> dict:
        """Air drag, rolling and slope forces at speed ``v`` on ``grade`` (``dv``: the interval's speed change). [N]

        Rolling and slope: eqs 2.1 and 2.3 for every truck.  Air drag: eq 2.2 (thesis truck), or a VECTO
        truck's effective drag area and VECTO's interval average of the drag
        (:func:`optikit.components.vecto_truck.air_drag_force_n`).
        """
        P, truck, rear, front, mass = self.parameter_sets(p)
        air = (vehicle.aero_force_n(truck, v) if self.vecto is None
               else vt.air_drag_force_n(self.vecto.road, P["cd_a_m2"], P["air_density_kg_m3"], v, dv))
        return {"air": air, "rolling": vehicle.rolling_force_n(truck, grade, mass),
                "grade": vehicle.grade_force_n(truck, grade, mass)}

    def road_load_force_n(self, v, grade, p, dv=0.0):
        """Sum of :meth:`road_load_terms_n`. [N]"""
        if self.vecto is None:
            P, truck, rear, front, mass = self.parameter_sets(p)
            return vehicle.road_load_force_n(truck, v, grade, mass)
        t = self.road_load_terms_n(v, grade, p, dv)
        return t["rolling"] + t["air"] + t["grade"]

    def equivalent_mass_kg(self, p, gear=0.0):
        """Mass Newton's law accelerates in ``gear``: ``k_rot M`` (thesis), or VECTO's vehicle mass plus the
        wheels', gearbox's and rotors' inertias as translating masses. [kg]"""
        P, truck, rear, front, mass = self.parameter_sets(p)
        if self.vecto is None:
            return truck.rotating_mass_factor * mass
        return truck.rotating_mass_factor * vt.equivalent_mass_kg(rear.motor, self.vecto.road, mass,
                                                                  P["wheel_radius_m"], gear)

    def wheel_force_demand_n(self, v, a, grade, p, gear=0.0, dt=0.0):
        """Force the wheels must deliver to follow (v, a) on ``grade`` in ``gear`` over a step ``dt``. [N]"""
        if self.vecto is None:
            P, truck, rear, front, mass = self.parameter_sets(p)
            return vehicle.wheel_force_demand_n(truck, v, a, grade, mass)
        return self.equivalent_mass_kg(p, gear) * a + self.road_load_force_n(v, grade, p, a * dt)

    def acceleration_mps2(self, wheel_force_n, v, grade, p, gear=0.0):
        """Newton's law solved for the acceleration given the net wheel force. [m/s²]"""
        if self.vecto is None:
            P, truck, rear, front, mass = self.parameter_sets(p)
            return vehicle.acceleration_mps2(truck, wheel_force_n, v, grade, mass)
        return (wheel_force_n - self.road_load_force_n(v, grade, p)) / self.equivalent_mass_kg(p, gear)

    # --- what VECTO's driver needs of a VECTO truck (the hooks of optikit.backward.api.VectoDriverForces)
    def coast_drag_force_n(self, v, gear, p):
        """Driveline drag resisting at the wheels with the motors off (> 0 resists): :meth:`coast_force_n`
        negated. [N]"""
        return -self.coast_force_n(v, gear, p)

    def driver_mass_kg(self, p):
        """Newton's-law mass VECTO's driver takes: the equivalent mass in the top gear. [kg]

        VECTO's full-load acceleration is the current gear's (the rotors' inertia torque counts against the
        motors' full load); the driver's tables take one mass: the top gear's, the gear of the long climbs at
        full load.  A full-load launch in a lower gear then asks for a little more than that gear gives
        (``(m_g - m_top) a``, reported as unmet wheel energy).
        """
        return self.equivalent_mass_kg(p, float(self.n_gears - 1))

    def lac_mass_kg(self, p):
        """Mass of VECTO's look-ahead-coasting energy estimate: vehicle and wheels, no rotor (VECTO). [kg]"""
        P, truck, rear, front, mass = self.parameter_sets(p)
        if self.vecto is None:
            return truck.rotating_mass_factor * mass
        return mass + self.vecto.road.wheel_inertia_kgm2 / (P["wheel_radius_m"] ** 2)

    def gear_available(self, v, gear, p):
        """1 where the motors stay within their speed limit in ``gear`` at ``v``, else 0. [-]"""
        P, truck, rear, front, mass = self.parameter_sets(p)
        ratios = [transmission.ratio_of_gear(gear, self.gear_ratios(P))] + (
            [P["front_gear_ratio"]] if self.dual else [])
        ok = 1.0 + 0.0 * v
        for axle, ratio in zip([a for a in (rear, front) if a is not None], ratios):
            w = transmission.motor_speed_rad_s(v, ratio, P["wheel_radius_m"])
            ok = ok * (w <= self._max_speed(axle, gear) * (1.0 + 1e-9))
        return ok

    def max_vehicle_speed_mps(self, p) -> float:
        """Fastest speed of any gear with every motor within its speed limit, less 1e-6 (VECTO's
        ``MaxVehicleSpeed``). [m/s]"""
        P, truck, rear, front, mass = self.parameter_sets(p)
        top = 0.0
        for g in range(self.n_gears):
            ratios = [self.gear_ratios(P)[g]] + ([P["front_gear_ratio"]] if self.dual else [])
            axles = [a for a in (rear, front) if a is not None]
            top = max(top, min(float(self._max_speed(a, float(g))) * float(P["wheel_radius_m"]) / float(r)
                               for a, r in zip(axles, ratios)))
        return top * (1.0 - 1e-6)

    def coast_force_n(self, v, gear, p):
        """Wheel force of the driveline with the motors not energised (VECTO's coasting: the drag curve
        through the stages), <= 0; 0 for the analytic motor (no drag model). [N]"""
        P, truck, rear, front, mass = self.parameter_sets(p)
        if not _is_map(rear):
            return 0.0 * v
        dl, r_w = rear.motor, P["wheel_radius_m"]
        w = vt.motor_speed_rad_s(dl, v, r_w, gear)
        t_drag = motor_map.drag_torque_nm(dl.motor.motor, w)
        return vt.forward_wheel_torque_nm(dl, t_drag, v / r_w, gear) / r_w

    def gear_ratios(self, P) -> list:
        """The rear ratios of the gearbox, first gear first, from the parameter dict ``P``."""
        return [P[n] for n in schema.GEAR_PARAMETERS[: self.n_gears]]

    def effective_mass_kg(self, p):
        """Vehicle mass including motor scaling and the second motor. [kg]"""
        return self.parameter_sets(p)[4]

    def truck_with(self, p):
        """The truck dataclass with the parameter vector's values (symbols allowed)."""
        return self.parameter_sets(p)[1]

    def envelope_force_n(self, v, gear, p, reserve: float = 0.0, x=None):
        """Largest traction force at the wheels at speed ``v`` in ``gear``, all driven axles. [N]

        The motor envelope T_max(ω) through each transmission (eq 2.4), less
        ``reserve`` of it, de-rated by the thermal state ``x`` when given.  Used
        by the forward simulator's pedal map and the VECTO driver rule's
        traction limit (floats, arrays or symbols).
        """
        P, truck, rear, front, mass = self.parameter_sets(p)
        r_w, eta = P["wheel_radius_m"], P["gearbox_efficiency"]
        axles = [(rear, transmission.ratio_of_gear(gear, self.gear_ratios(P)))]
        if self.dual:
            axles.append((front, P["front_gear_ratio"]))
        f = 0.0
        for axle, ratio in axles:
            avail = None if x is None else self._availability(axle, x)
            t_env, _ = self._limits(axle, transmission.motor_speed_rad_s(v, ratio, r_w), avail)
            f = f + self._wheel_force_of_torque(axle, t_env, v, ratio, r_w, eta, gear)
        return (1.0 - reserve) * f

    def _wheel_force_of_torque(self, axle, torque_nm, v, ratio, r_w, eta, gear):
        """Wheel force when the axle's motor gives ``torque_nm`` (>= 0, driving): eq 2.4, or the map driveline
        forward (each of its motors at ``torque_nm``). [N]"""
        if _is_map(axle):
            return vt.forward_wheel_torque_nm(axle.motor, torque_nm, v / r_w, gear) / r_w
        return transmission.traction_envelope_force_n(axle.motor, v, ratio, r_w, eta, torque_nm=torque_nm)

    def _regen_force_of_torque(self, axle, torque_nm, v, ratio, r_w, eta, gear):
        """Braking force at the wheels when the motor generates ``torque_nm`` (a magnitude, >= 0). [N]"""
        if _is_map(axle):
            return -vt.forward_wheel_torque_nm(axle.motor, -torque_nm, v / r_w, gear) / r_w
        return transmission.regen_capacity_force_n(axle.motor, v, ratio, r_w, eta, torque_nm=torque_nm)

    def _motor_torque_of_force(self, axle, force_n, v, ratio, r_w, eta, gear):
        """Torque of each motor for a wheel force: eq 2.4 inverted, or the map driveline backward. [N·m]"""
        if _is_map(axle):
            return vt.backward_chain(axle.motor, force_n * r_w, v / r_w, gear)["motor_torque_nm"]
        return transmission.motor_torque_nm(force_n, ratio, r_w, eta)

    def _max_speed(self, axle, gear):
        """The motor's speed limit in ``gear``. [rad/s]"""
        if _is_map(axle):
            return vt.max_motor_speed_rad_s(axle.motor, gear)
        return axle.motor.max_speed_rad_s

    def _axle(self, axle, force_n, speed_mps, ratio, r_w, eta, engaged, gear=0.0, motor_off=0.0):
        """Torque, speed, current, losses and electrical power of one axle's motor.

        ``force_n`` is the wheel force this motor produces (traction > 0,
        regeneration < 0).  The analytic motor and transmission (eqs 2.4, 3.9,
        4.6-4.13), or a map-based driveline (:meth:`_map_axle`).
        """
        if _is_map(axle):
            return self._map_axle(axle, force_n, speed_mps, r_w, engaged, gear, motor_off)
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
        parts["gearbox"] = transmission.loss_w(force_n, speed_mps, eta)
        return {"omega": omega, "torque": torque, "current": keep * ml["current_a"], "parts": parts,
                "p_dc": p_dc, "t_env": motor_c.max_torque_nm(axle.motor, omega),
                "t_regen": motor_c.regen_torque_limit_nm(axle.motor, omega),
                "omega_max": axle.motor.max_speed_rad_s}

    def _map_axle(self, axle, force_n, speed_mps, r_w, engaged, gear, motor_off):
        """A map-based driveline (:mod:`optikit.components.vecto_truck`): wheel to motor through the axle,
        gear and motor stage, the motors' electric power from their map.

        ``motor_off`` = 1: the motors are not energised (VECTO: coasting, braking below the recuperation
        speed): no electric power, the motors give their drag torque and its power is the drag loss.  Where
        the driveline would need less braking than the drag (a demand gentler than coasting), the
        difference is wheel energy the truck cannot follow (``unmet_w``).
        """
        dl = axle.motor
        ch = vt.backward_chain(dl, force_n * r_w, speed_mps / r_w, gear)
        m, n = dl.motor.motor, dl.motor.count
        torque, omega = ch["motor_torque_nm"], ch["motor_omega_rad_s"]
        on = engaged * (1.0 - motor_off)
        loss_map = n * motor_map.loss_w(m, torque, omega)
        zero = 0.0 * speed_mps
        parts = {k: zero for k in ("motor_copper", "motor_hysteresis", "motor_eddy", "motor_windage",
                                   "inverter_conduction", "inverter_switching")}
        t_off = fmin(torque, motor_map.drag_torque_nm(m, omega), 10.0)  # the drag, or the braking the chain needs
        parts.update(motor_map=on * loss_map, motor_drag=-engaged * motor_off * n * t_off * omega,
                     motor_stage=ch["loss_stage_w"], gearbox=ch["loss_gearbox_w"], axle=ch["loss_axle_w"])
        p_dc = on * (n * torque * omega + loss_map)
        return {"omega": omega, "torque": torque, "current": zero, "parts": parts, "p_dc": p_dc,
                "omega_max": vt.max_motor_speed_rad_s(dl, gear),
                "unmet_w": engaged * motor_off * n * (torque - t_off) * omega}

    def step_expressions(self, x, data, ctrl, p):
        """Symbolic (or numeric) outputs of one backward step; see :data:`OUTPUTS`.

        The cycle imposes (v, a, grade); the wheel force demand follows from
        Newton's law and the road load, then :meth:`powertrain_response`.

        Returns
        -------
        (x_next, outputs)
        """
        v, a, grade, dt, moving = (data[D[n]] for n in DATA_ROWS)
        gear = ctrl[C.gear]
        f_req = moving * self.wheel_force_demand_n(v, a, grade, p, gear, dt)
        x_next, out = self.powertrain_response(x, v, f_req, dt, moving, ctrl, p)
        out.update(self.road_power_outputs(v, a, grade, moving, p, gear, dt))
        return x_next, out

    def road_power_outputs(self, v, a, grade, moving, p, gear=0.0, dt=0.0) -> dict:
        """The road-load outputs of a step (:data:`OUTPUTS` ``road_*_power_w``, ``wheel_demand_power_w``). [W]"""
        t = self.road_load_terms_n(v, grade, p, a * dt)
        return {"road_air_power_w": moving * t["air"] * v, "road_rolling_power_w": moving * t["rolling"] * v,
                "road_grade_power_w": moving * t["grade"] * v,
                "wheel_demand_power_w": moving * (self.equivalent_mass_kg(p, gear) * a
                                                  + t["rolling"] + t["air"] + t["grade"]) * v}

    def powertrain_response(self, x, v, f_req, dt, moving, ctrl, p):
        """What the powertrain does for a wheel force demand at speed ``v``.

        Shared by the backward model (demand from the cycle) and the forward
        simulator (demand from the driver's pedal).

        Parameters
        ----------
        x
            Carried state at the start of the step (:attr:`state_rows`: SoC, thermal rows).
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
        (x_next, outputs) with outputs as in :data:`OUTPUTS`.
        """
        soc = x[0]
        P, truck, rear, front, mass = self.parameter_sets(p)
        pt = self.problem.powertrain
        bat = self.battery_with(p)
        gear, share_f, regen_share_f, on_f, on_r, regen_enable, ctrl_off = (ctrl[C[n]] for n in CTRL_ROWS)
        if not self.dual:
            share_f, on_f, on_r = 0.0 * v, 0.0 * v, _ones(v)
        r_w, eta = P["wheel_radius_m"], P["gearbox_efficiency"]

        f_trac = fmax(f_req, 0.0, 1000.0)
        f_brake = fmax(-f_req, 0.0, 1000.0)

        ratio_r = transmission.ratio_of_gear(gear, self.gear_ratios(P))
        ratio_f = P["front_gear_ratio"]

        # --- traction demand per axle, clipped at the envelope
        def trac(axle, share, ratio, engaged, g):
            omega = transmission.motor_speed_rad_s(v, ratio, r_w)
            f_share = share * f_trac  # >= 0: the driving branch of the transmission
            t_req = None if _is_map(axle) else self._motor_torque_of_force(axle, f_share, v, ratio, r_w, eta, g)
            avail = self._availability(axle, x)
            t_env, t_reg = self._limits(axle, omega, avail)
            f_env = self._wheel_force_of_torque(axle, t_env, v, ratio, r_w, eta, g)
            f_del = fmin(f_share, f_env, 1000.0)
            if _is_map(axle):
                # the envelope's force margin as a motor torque (over the total ratio): the sign of T_env - T_req
                # without a second map chain; the recuperation capacity follows in the braking section
                margin = where_positive(engaged - 0.5, (f_env - f_share) * r_w / ratio, 1e9 + 0.0 * t_env, 0.1)
                cap = 0.0 * v
            else:
                margin = where_positive(engaged - 0.5, t_env - t_req, 1e9 + 0.0 * t_req, 0.1)
                cap = engaged * self._regen_force_of_torque(axle, t_reg, v, ratio, r_w, eta, g)
            ospd = where_positive(engaged - 0.5, self._max_speed(axle, g) - omega, 1e9 + 0.0 * omega, 0.1)
            if avail is None:
                return f_del, margin, cap, ospd, 1.0 + 0.0 * v, 0.0 * v
            t_peak, _ = self._limits(axle, omega, None)
            f_peak = fmin(f_share, self._wheel_force_of_torque(axle, t_peak, v, ratio, r_w, eta, g), 1000.0)
            return f_del, margin, cap, ospd, avail, (f_peak - f_del) * v

        fr_del, marg_r, cap_r, ospd_r, avail_r, dunmet_r = trac(rear, 1.0 - share_f, ratio_r, on_r, gear)
        if self.dual:
            ff_del, marg_f, cap_f, ospd_f, avail_f, dunmet_f = trac(front, share_f, ratio_f, on_f, 0.0)
        else:
            ff_del, marg_f, cap_f, ospd_f = 0.0 * v, 1e9 + 0.0 * v, 0.0 * v, 1e9 + 0.0 * v
            avail_f, dunmet_f = 1.0 + 0.0 * v, 0.0 * v

        # --- braking
        regen_ok = _regen_allowed(bat, soc) * where_positive(v - P["v_min_regen_mps"], 1.0, 0.0, 0.01)
        f_bmax = vehicle.max_brake_force_n(truck, mass)
        f_brake_del = fmin(f_brake, f_bmax, 1000.0)
        motor_off = 0.0 * v
        if _is_map(rear):
            # VECTO: the motors are not energised while the driver coasts (ctrl motor_off) or brakes where they
            # may not recuperate (below the recuperation speed, full battery): no traction then, and the drag
            # curve through the driveline brakes
            motor_off = fmax(ctrl_off, where_positive(f_brake, 1.0, 0.0, 1000.0) * (1.0 - regen_ok))
            fr_del = (1.0 - ctrl_off) * fr_del
            # one forward chain for what the motors can brake with: their generating limit, or their drag when off
            w_r = transmission.motor_speed_rad_s(v, ratio_r, r_w)
            t_brake = ((1.0 - motor_off) * self._limits(rear, w_r, self._availability(rear, x))[1]
                       - motor_off * motor_map.drag_torque_nm(rear.motor.motor.motor, w_r))
            cap_r = on_r * ((1.0 - motor_off) * regen_ok + motor_off) * self._regen_force_of_torque(
                rear, t_brake, v, ratio_r, r_w, eta, gear)
        else:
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
        bl = brakes.interrupted(bl, regen_enable)

        force_r = fr_del - bl["regen_rear"]
        ax_r = self._axle(rear, force_r, v, ratio_r, r_w, eta, on_r, gear, motor_off)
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
        for k in LOSS_PARTS:  # parts a truck lacks (the thesis truck: the map parts; a map truck: the mechanisms)
            parts.setdefault(k, 0.0 * v)
        parts["friction_brakes"] = friction_force * v
        p_aux = auxiliaries.power_w(truck)
        parts["auxiliaries"] = p_aux + 0.0 * v
        p_term = p_dc + p_aux
        parts["battery"] = _battery_loss_w(bat, soc, p_term)
        soc_new = _soc_next(bat, soc, p_term, dt)

        # --- thermal state of the motors (losses of this step)
        x_new, heat_in, heat_out = [soc_new], 0.0 * v, 0.0 * v
        thermal_out = {}
        for axle, ax in ((rear, ax_r), (front, ax_f if self.dual else None)):
            if axle is None or axle.thermal is None:
                continue
            rows, q_in, q_out = self._thermal_step(axle, x, ax["parts"], dt)
            x_new += rows
            heat_in, heat_out = heat_in + q_in, heat_out + q_out
            thermal_out[f"{axle.role}_winding_c" if axle.thermal_model == "two-node" else
                        f"{axle.role}_buffer_j"] = rows[0]

        unmet = (f_trac - f_trac_del) * v + (f_brake - f_brake_del) * v + ax_r.get("unmet_w", 0.0 * v)
        margin = fmin(marg_r, marg_f, 1.0)
        ospd = fmin(ospd_r, ospd_f, 0.1)
        brake_margin = f_bmax - f_brake
        infeasible = moving * fmax(fmax(where_positive(-margin - 1e-6, 1.0, 0.0, 1.0),
                                        where_positive(-ospd, 1.0, 0.0, 0.1)),
                                   where_positive(-brake_margin, 1.0, 0.0, 1000.0))
        if isinstance(bat, battery_map.MapBattery):  # beyond the battery's discharge power (its current limits)
            infeasible = fmax(infeasible, moving * where_positive(p_term - battery_map.max_discharge_power_w(bat, soc),
                                                                  1.0, 0.0, 1000.0))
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
            "rear_thermal_availability": avail_r,
            "front_thermal_availability": avail_f,
            "rear_winding_c": 0.0 * v, "front_winding_c": 0.0 * v, "rear_buffer_j": 0.0 * v, "front_buffer_j": 0.0 * v,
            "derated": moving * where_positive(1.0 - 1e-9 - fmin(avail_r, avail_f), 1.0, 0.0, 1e-3),
            "derate_unmet_wheel_power_w": dunmet_r + dunmet_f,
            "thermal_heat_in_w": heat_in,
            "thermal_heat_rejected_w": heat_out,
        }
        out.update(thermal_out)
        x_next = x_new[0] if len(x_new) == 1 else ca.vertcat(*x_new) if is_symbolic(*x_new) else np.array(x_new)
        return x_next, out

    # ------------------------------------------------------------------
    # CasADi functions
    # ------------------------------------------------------------------
    @property
    def step_function(self) -> ca.Function:
        """``step(x[nx], data[nd], ctrl[nc], p[np]) -> (x_next[nx], y[ny])``, built once per structure.

        A step with ``dt = 0`` and ``moving = 0`` leaves ``x`` unchanged (the
        padding rule of :mod:`optikit.backward.kernel`).
        """
        key = (self.structure, self.smooth_eps)
        f = _STEPS.get(key)
        if f is None:
            x = ca.SX.sym("x", len(self.state_rows))
            data = ca.SX.sym("data", len(DATA_ROWS))
            ctrl = ca.SX.sym("ctrl", len(CTRL_ROWS))
            p = ca.SX.sym("p", len(self.param_names))
            with smoothing(self.smooth_eps):
                x_new, out = self.step_expressions(x, data, ctrl, p)
            y = ca.vertcat(*[out[n] for n in OUTPUTS])
            # a VECTO truck's step repeats map lookups at equal arguments (the same table read by several
            # components): common-subexpression elimination merges them (the thesis step is built as before)
            opts = {"cse": True} if self.vecto is not None else {}
            f = ca.Function("step", [x, data, ctrl, p], [ca.densify(x_new), ca.densify(y)],
                            ["x", "data", "ctrl", "p"], ["x_next", "y"], opts)
            if len(_STEPS) >= 32:
                _STEPS.pop(next(iter(_STEPS)))
            _STEPS[key] = f
        return f

    @property
    def kernel(self) -> CycleKernel:
        """The compiled cycle kernel of this model's step (one per structure and process)."""
        key = (self.structure, self.smooth_eps)
        k = _KERNELS.get(key)
        if k is None:
            k = CycleKernel(self.step_function, dt_row=D.dt_s, count_rows=(Y.infeasible,), name="backward")
            if len(_KERNELS) >= 32:
                _KERNELS.pop(next(iter(_KERNELS)))
            _KERNELS[key] = k
        return k

    def cycle_function(self, n_steps: int, jit: bool = False, y_rows=None) -> ca.Function:
        """``cycle(x0, data[nd×N], ctrl[nc×N], p) -> (Y[ny×N], totals[ny], x_end[nx])``, for AD.

        ``totals`` are the time integrals of each output (J for powers).  Built
        from one fixed-length chunk Function chained over the cycle
        (:meth:`optikit.backward.kernel.CycleKernel.symbolic`): cheap for any
        length.  ``y_rows`` keeps only some output rows in ``Y`` (``()``: none).
        """
        return self.kernel.symbolic(int(n_steps), jit=jit, y_rows=y_rows)

    def totals_function(self, n_steps: int, jit: bool = False) -> ca.Function:
        """``totals(x0, data, ctrl, p) -> (totals[ny], x_end, n_infeasible)``: the summary only, for AD."""
        f = self.cycle_function(n_steps, jit, y_rows=(Y.infeasible,))
        x0, data, ctrl, p = f.mx_in()
        Yi, totals, x_end = f(x0, data, ctrl, p)
        n_inf = ca.sum2(Yi > 0.5)
        return ca.Function("totals", [x0, data, ctrl, p], [totals, x_end, n_inf],
                           ["x0", "data", "ctrl", "p"], ["totals", "x_end", "n_infeasible"])

    def prepare(self, cycle, ctrl: np.ndarray | None = None) -> "PreparedCycle":
        """Cycle data and controls converted once to CasADi matrices, for repeated evaluation."""
        data = self.cycle_data(cycle)
        n = data.shape[1]
        ctrl = self.default_controls(n) if ctrl is None else np.asarray(ctrl, dtype=float)
        return PreparedCycle(cycle, data, ctrl)

    # ------------------------------------------------------------------
    # Numeric use
    # ------------------------------------------------------------------
    def cycle_data(self, cycle) -> np.ndarray:
        """The data matrix (rows :data:`DATA_ROWS`, one column per step) of a :class:`~optikit.data.cycle.Cycle`.

        Converted once per cycle object and kept (read-only) for every later
        design evaluated on it.  A VECTO truck takes VECTO's gradient of a step,
        ``Δh/Δs`` of the profile's altitude between the step's ends
        (:func:`optikit.data.vecto.profile.vecto_step_grade`), where the cycle comes from a distance-based
        profile; other trucks the mean of the samples' grades.
        """
        vecto = self.vecto is not None
        cache = _CYCLE_DATA_VECTO if vecto else _CYCLE_DATA
        data = cache.get(cycle)
        if data is None:
            st = cycle.steps()
            moving = ((st["speed_mps"] > 1e-9) | (np.abs(st["accel_mps2"]) > 1e-12)).astype(float)
            rows = {**st, "moving": moving}
            if vecto:
                g = vecto_step_grade(cycle)
                if g is not None:
                    rows["grade"] = g
            data = np.asfortranarray(np.vstack([rows[n] for n in DATA_ROWS]))  # one column per step, contiguous
            data.setflags(write=False)
            cache[cycle] = data
        return data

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
        if prepared is None or ctrl is not None:
            prepared = self.prepare(cycle, ctrl)
        p = self.parameter_vector(params or {})
        r = self.kernel.run(self.initial_state(params), prepared.data, prepared.ctrl, p, timeseries=timeseries)
        if timeseries:
            return BackwardResult.from_arrays(self, cycle, r.Y.T, r.totals, r.x_end, p, prepared.ctrl)
        return BackwardResult.from_totals(self, cycle, r.totals, r.x_end, int(r.counts[0]), p)

    def evaluate_batch(self, cycle, P: np.ndarray, ctrl: np.ndarray | None = None, threads: int = 1):
        """Summaries of many designs on one cycle in one compiled call.

        Parameters
        ----------
        P
            Parameter vectors, one row per design (see :meth:`parameter_vector`).
        ctrl
            Controls shared by every design (default the model's).
        threads
            Python threads sharing the batch (ctypes releases the GIL).

        Returns
        -------
        list of :class:`BackwardResult` (summary only), one per row of ``P``.
        """
        prepared = self.prepare(cycle, ctrl)
        P = np.atleast_2d(np.asarray(P, dtype=float))
        x0 = np.asarray(self.initial_state_expr(P.T), dtype=float).T  # every design's start state at once
        b = self.kernel.run_batch(x0, prepared.data, prepared.ctrl, P, threads=threads)
        return [BackwardResult.from_totals(self, cycle, b.totals[i], b.x_end[i], int(b.counts[i, 0]), P[i])
                for i in range(P.shape[0])]


def _is_map(axle) -> bool:
    """True for an axle driven through a map-based driveline (a VECTO truck's)."""
    return isinstance(axle.motor, vt.VectoDriveline)


def _regen_allowed(bat, soc):
    """1 while the battery takes charge (SoC below its window's top), else 0 (analytic or map battery). [-]"""
    if isinstance(bat, battery_map.MapBattery):
        return where_positive(bat.soc_max - soc, 1.0, 0.0, 1e-3)
    return battery_c.regen_allowed(bat, soc)


def _battery_loss_w(bat, soc, p_term):
    """Loss inside the battery at terminal power ``p_term`` (analytic or map battery). [W]"""
    if isinstance(bat, battery_map.MapBattery):
        return battery_map.loss_w(bat, soc, p_term)
    return battery_c.loss_w(bat, p_term)


def _soc_next(bat, soc, p_term, dt):
    """SoC after ``dt`` at terminal power ``p_term`` (analytic or map battery). [-]"""
    if isinstance(bat, battery_map.MapBattery):
        return battery_map.soc_next(bat, soc, p_term, dt)
    return battery_c.soc_next(bat, soc, p_term, dt)


#: Step Functions and kernels by (structure key, smoothing), shared by every model of one structure.
_STEPS: dict = {}
_KERNELS: dict = {}
#: Data matrices by cycle object (kept while the cycle lives); VECTO trucks' (their step grade) apart.
_CYCLE_DATA: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_CYCLE_DATA_VECTO: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


@dataclass(frozen=True, eq=False)
class PreparedCycle:
    """A cycle's data and controls as numpy arrays (and, on demand, CasADi matrices)."""

    cycle: object
    data: np.ndarray
    ctrl: np.ndarray

    @property
    def n_steps(self) -> int:
        return self.data.shape[1]

    @functools.cached_property
    def data_dm(self) -> ca.DM:
        return ca.DM(self.data)

    @functools.cached_property
    def ctrl_dm(self) -> ca.DM:
        return ca.DM(self.ctrl)


def output_index(name: str) -> int:
    """Row of ``name`` in the per-step output matrix."""
    return _IDX[name]
