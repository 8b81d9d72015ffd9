"""Backward-model entry points used by the CLI, the studies and the sweeps."""

from __future__ import annotations

import functools

import casadi as ca
import numpy as np

from optikit.backward.model import BackwardModel
from optikit.backward.result import BackwardResult
from optikit.backward.schema import C, D
from optikit.backward.vecto_controls import vecto_controls
from optikit.components import brakes, motor as motor_c, transmission, vehicle
from optikit.config import Problem
from optikit.data.vecto import read_vacc
from optikit.data.vecto.driver import VectoDriver
from optikit.errors import InfeasibleCycleError
from optikit.nonsmooth import current_eps
from optikit.data.cycle import Cycle
from optikit.controllers import default_shift_map, default_split_map, demand_brakes, problem_controllers
from optikit.data.catalog import load_cycle

__all__ = ["load_problem_cycle", "simulate", "traction_accel_limit_fn", "controls_for", "vecto_driver_forces",
           "problem_driver_settings", "VECTO_DRIVER_RESERVE"]


#: Share of the envelope force the VECTO driver rule keeps in reserve, so that the
#: 1 Hz trace it produces stays inside the envelope after the backward model's
#: step averaging (mean speed and grade of each step; the power-limited envelope
#: is convex in speed).  Measured: with no reserve, 2-8 % of the accelerating
#: steps of the converted VECTO profiles overshoot the envelope by a few N·m.
TRACTION_RESERVE = 0.05


def traction_accel_limit_fn(problem: Problem, reserve: float = TRACTION_RESERVE):
    """Largest acceleration the truck's traction envelope allows, as ``f(speed_mps, grade)``. [m/s²]

    Uses the motor envelope (rear and, for the dual layout, front) through the
    first-gear transmission (:meth:`BackwardModel.envelope_force_n`), less
    ``reserve`` of it, less the road load; used by the VECTO distance-to-time
    driver rule.
    """
    model = BackwardModel(problem)
    p = model.parameter_vector()

    def limit(speed_mps, grade):
        v = np.asarray(speed_mps, dtype=float)
        f = np.asarray(model.envelope_force_n(v, 0.0, p, reserve), dtype=float)
        return np.asarray(model.acceleration_mps2(f, v, np.asarray(grade, dtype=float), p, 0.0), dtype=float)

    # the same physics as a CasADi Function of (speed, grade, p): the simple driver's compiled loop runs it
    limit.casadi_form = functools.partial(_traction_casadi_form, model, float(reserve), p)
    return limit


#: The traction limit as a CasADi Function, by (structure key, reserve, smoothing width): one per truck structure.
_TRACTION_FUNCTIONS: dict = {}


def _traction_casadi_form(model: BackwardModel, reserve: float, p: np.ndarray):
    """``(f, p)``: ``f(speed_mps, grade, p) -> acceleration``, the expressions of :func:`traction_accel_limit_fn`
    built with symbols (``casadi_form`` of :func:`optikit.data.vecto.profile_to_cycle`). [m/s²]"""
    key = (model.structure, reserve, current_eps())
    fn = _TRACTION_FUNCTIONS.get(key)
    if fn is None:
        v, g, ps = ca.SX.sym("speed_mps"), ca.SX.sym("grade"), ca.SX.sym("p", p.size)
        f = model.envelope_force_n(v, 0.0, ps, reserve)
        fn = ca.Function("traction_accel_mps2", [v, g, ps], [model.acceleration_mps2(f, v, g, ps, 0.0)])
        _TRACTION_FUNCTIONS[key] = fn
    return fn, p


#: Share of the full load the VECTO driver's adapter keeps in reserve: the driver interpolates the
#: envelope on a 0.05 m/s speed grid, and the power-limited part is convex in speed, so the table lies a
#: few tenths of a newton above the envelope between grid points; 0.1 % keeps its full-load steps inside
#: the backward model's envelope (the step's mean speed is the driver's and the model's).
VECTO_DRIVER_RESERVE = 1e-3


class VectoDriverForces:
    """The truck as VECTO's driver sees it (:class:`optikit.data.vecto.driver.PowertrainForces`).

    Built by :func:`vecto_driver_forces` from a backward model and a parameter
    vector; every force is the model's own physics.  The model may provide
    (a VECTO truck's model does): ``road_load_force_n(v, grade, p)``,
    ``coast_drag_force_n(v, gear, p)`` (driveline drag at the wheel with the
    motor off), ``driver_mass_kg(p)`` (Newton's-law mass with the rotating
    masses), ``lac_mass_kg(p)`` (vehicle + wheels), ``max_vehicle_speed_mps(p)``
    (VECTO's ``MaxVehicleSpeed``), ``gear_available(v, gear, p)`` (1 where
    the gear can run at ``v``) and ``driver_shifts(p) -> (upshift_speeds_mps,
    downshift_speeds_mps, traction_interruption_s)`` (the driver then rolls for
    the interruption when it accelerates through an upshift speed); without
    them the thesis truck's physics is used: :func:`vehicle.road_load_force_n`,
    the motors' zero-torque losses (hysteresis, eddy currents, windage: no
    current flows with the motor off) through the gearbox, ``k_rot · m``, and
    the motors' maximum speed (top speed: the fastest gear's, less 1e-6 so that
    a step at the top speed is not an over-speed step of the model).
    """

    def __init__(self, model: BackwardModel, p):
        self.model = model
        self.p = np.asarray(p, dtype=float)
        _, truck, rear, front, mass = model.parameter_sets(self.p)
        self._truck, self._mass = truck, float(mass)
        self._axles = [a for a in (rear, front) if a is not None]
        hook = getattr(model, "driver_mass_kg", None)
        self.mass_kg = float(hook(self.p)) if callable(hook) else float(truck.rotating_mass_factor) * self._mass
        hook = getattr(model, "lac_mass_kg", None)
        if callable(hook):
            self.lac_mass_kg = float(hook(self.p))
        self._gears = range(max(1, int(model.n_gears)))
        self._P = {n: self.p[i] for n, i in model.param_index.items()}
        self._gear_ratios = [self._ratios(g) for g in self._gears]
        hook = getattr(model, "max_vehicle_speed_mps", None)
        self.max_speed_mps = float(hook(self.p)) if callable(hook) else self._top_speed_mps()
        hook = getattr(model, "driver_shifts", None)
        if callable(hook):  # the gearbox's upshift speeds and traction interruption, when the model has them
            up, dn, t_int = hook(self.p)
            self.upshift_speeds_mps, self.downshift_speeds_mps = tuple(up), tuple(dn)
            self.traction_interruption_s = float(t_int)

    def _top_speed_mps(self) -> float:
        """Fastest speed of any gear at which every driven motor is within its maximum speed, less 1e-6. [m/s]"""
        top = 0.0
        for g in self._gears:
            P, ratios = self._P, self._gear_ratios[g]
            top = max(top, min(axle.motor.max_speed_rad_s * P["wheel_radius_m"] / ratio
                               for axle, ratio in zip(self._axles, ratios)))
        return float(top) * (1.0 - 1e-6)

    def _ratios(self, gear) -> list:
        """The rear (and front) ratio of each driven axle in ``gear``."""
        P = self._P
        r = [transmission.ratio_of_gear(gear, self.model.gear_ratios(P))]
        if self.model.dual:
            r.append(P["front_gear_ratio"])
        return r

    def _available(self, v, gear):
        hook = getattr(self.model, "gear_available", None)
        if callable(hook):
            return np.asarray(hook(v, gear, self.p), dtype=float)
        P, ratios = self._P, self._gear_ratios[gear]
        ok = np.ones_like(v)
        for axle, ratio in zip(self._axles, ratios):
            w = transmission.motor_speed_rad_s(v, ratio, P["wheel_radius_m"])
            ok = ok * (w <= axle.motor.max_speed_rad_s * (1.0 + 1e-9))
        return ok

    def _best_gear(self, v):
        """Full-load force and gear index of the strongest available gear at each speed."""
        best = np.full(v.shape, -np.inf)
        gear = np.zeros(v.shape, dtype=int)
        for g in self._gears:
            f = np.asarray(self.model.envelope_force_n(v, g, self.p, VECTO_DRIVER_RESERVE), dtype=float)
            f = f * np.ones_like(v)
            f = np.where(self._available(v, g) > 0, f, -np.inf)
            better = f > best
            best = np.where(better, f, best)
            gear = np.where(better, g, gear)
        return np.where(np.isfinite(best), np.maximum(best, 0.0), 0.0), gear

    def max_traction_n(self, speed_mps, grade):
        """Full-load traction force at the wheels in the best gear (the model's envelope, 0.1 % reserve). [N]"""
        v = np.asarray(speed_mps, dtype=float) * np.ones_like(np.asarray(grade, dtype=float))
        return self._best_gear(v)[0]

    def road_load_n(self, speed_mps, grade):
        """The model's road load (rolling, air, grade). [N]"""
        hook = getattr(self.model, "road_load_force_n", None)
        v, g = np.asarray(speed_mps, dtype=float), np.asarray(grade, dtype=float)
        if callable(hook):
            return np.asarray(hook(v, g, self.p), dtype=float) * np.ones(np.broadcast(v, g).shape)
        return np.asarray(vehicle.road_load_force_n(self._truck, v, g, self._mass), dtype=float) * \
            np.ones(np.broadcast(v, g).shape)

    def coast_drag_n(self, speed_mps):
        """Driveline drag at the wheels with the motor off, in the best gear. [N]"""
        v = np.asarray(speed_mps, dtype=float)
        _, gear = self._best_gear(v)
        hook = getattr(self.model, "coast_drag_force_n", None)
        out = np.zeros(v.shape)
        for g in self._gears:
            if callable(hook):
                f = np.asarray(hook(v, g, self.p), dtype=float) * np.ones_like(v)
            else:
                P, ratios = self._P, self._gear_ratios[g]
                f = np.zeros(v.shape)
                for axle, ratio in zip(self._axles, ratios):
                    w = transmission.motor_speed_rad_s(v, ratio, P["wheel_radius_m"])
                    parts = motor_c.losses_w(axle.motor, 0.0 * w, w)
                    p_drag = parts["hysteresis"] + parts["eddy"] + parts["windage"]
                    # the wheel drives the motor: the gearbox loss adds to the drag
                    f = f + np.where(v > 0, p_drag / (P["gearbox_efficiency"] * np.maximum(v, 1e-9)), 0.0)
            out = np.where(gear == g, f, out)
        return out

    def coast_force_n(self, speed_mps, grade):
        """Resisting force while coasting: road load + driveline drag. [N]"""
        return self.road_load_n(speed_mps, grade) + self.coast_drag_n(np.asarray(speed_mps, dtype=float)
                                                                       * np.ones_like(np.asarray(grade, float)))


def vecto_driver_forces(model: BackwardModel, p) -> VectoDriverForces:
    """The truck of ``model`` with parameters ``p`` as VECTO's driver needs it (see :class:`VectoDriverForces`).

    Parameters
    ----------
    model
        The backward model (thesis truck or a VECTO truck).
    p
        Its parameter vector (:meth:`BackwardModel.parameter_vector`).
    """
    return VectoDriverForces(model, p)


def problem_driver_settings(problem: Problem) -> VectoDriver:
    """The VECTO driver settings of a problem: ``problem.driver_settings`` when set (a VECTO job's), else
    VECTO's generic ``Truck.vacc`` (or ``[problem] driver_vacc``) with ``look_ahead_coasting``."""
    if problem.driver_settings is not None:
        return problem.driver_settings
    return _settings_cached(problem.driver_vacc, bool(problem.look_ahead_coasting))


_SETTINGS: dict = {}


def _settings_cached(vacc: str, lac: bool) -> VectoDriver:
    key = (vacc, lac)
    if key not in _SETTINGS:
        _SETTINGS[key] = (VectoDriver.from_vacc(read_vacc(vacc), None, look_ahead=lac) if vacc
                          else VectoDriver.default(look_ahead=lac))
    return _SETTINGS[key]


def load_problem_cycle(problem: Problem, cycle: str | None = None):
    """The cycle named by ``cycle`` (or the problem's first), a built-in name or a path.

    Distance-based VECTO profiles are converted with this truck: by the simple
    driver rule with its traction envelope (``[problem] driver = "simple"``,
    the default), or by VECTO's driver with :func:`vecto_driver_forces`
    (``driver = "vecto"``).
    """

    name = cycle or problem.cycles[0]
    if problem.driver == "vecto":
        model = BackwardModel(problem)
        return load_cycle(name, driver="vecto", powertrain_forces=vecto_driver_forces(model, model.parameter_vector()),
                          driver_settings=problem_driver_settings(problem))
    return load_cycle(name, traction_accel_mps2=traction_accel_limit_fn(problem))


def controls_for(model: BackwardModel, cycle, shift_map=None, split_map=None, params: dict | None = None) -> np.ndarray:
    """Per-step controls of the backward model when controllers run the powertrain.

    A VECTO truck without a shift map given (its own or ``shift_map``): VECTO's
    driver modes and shift strategy (:func:`optikit.backward.vecto_controls.vecto_controls`).
    Several gears: the gear from ``shift_map`` (default: the problem's own,
    :func:`optikit.controllers.default_shift_map`), and ``regen_enable`` the
    share of each step outside a shift's traction interruption (the
    regeneration the forward simulator loses while the gearbox shifts).  Dual: share and modes from
    ``split_map`` (default: the problem's own ``[split_map]``, else the fixed
    ``front_share`` with both motors on), looked up at the wheel-force demand
    of the model with ``params``.
    """

    if model.vecto is not None and shift_map is None and problem_controllers(model.problem)["shift_map"] is None:
        return vecto_controls(model, cycle, params)  # VECTO's driver modes and BEV shift strategy
    data = model.cycle_data(cycle)
    n = data.shape[1]
    ctrl = model.default_controls(n)
    if model.multi_speed:
        if shift_map is None:  # the forward simulator's default too
            shift_map = default_shift_map(model.problem)
        if hasattr(shift_map, "gears_for"):  # a rule that reads the powertrain (VECTO's AMT strategy)
            ctrl[C.gear] = shift_map.gears_for(model, cycle, params)
        else:  # the braking hold and the preview read whether each step's demand brakes
            braking = demand_brakes(model, data[D.speed_mps], data[D.accel_mps2], data[D.grade], data[D.moving],
                                    model.parameter_vector(params or {}))
            ctrl[C.gear] = shift_map.gear_sequence(data[D.speed_mps], data[D.accel_mps2], data[D.dt_s],
                                                   grade=data[D.grade], braking=braking)
        # the regeneration each shift's traction interruption forfeits, as in the forward simulator
        ctrl[C.regen_enable] = shift_map.regen_enable(ctrl[C.gear], data[D.dt_s])
    if model.dual and split_map is None:
        split_map = default_split_map(model.problem)
    if model.dual and split_map is not None:
        p = model.parameter_vector(params or {})
        f_req = data[D.moving] * model.wheel_force_demand_n(data[D.speed_mps], data[D.accel_mps2], data[D.grade], p)
        share, on_f, on_r = split_map.lookup(f_req, data[D.speed_mps])
        ctrl[C.front_share] = share
        ctrl[C.front_regen_share] = brakes.front_regen_share(on_f, on_r)
        ctrl[C.front_on] = on_f
        ctrl[C.rear_on] = on_r
    return ctrl


def simulate(problem: Problem, cycle=None, *, params: dict | None = None, strict: bool = False,
             shift_map=None, split_map=None, timeseries: bool = True) -> BackwardResult:
    """Backward simulation of the problem's truck over a cycle.

    Parameters
    ----------
    problem
        The problem.
    cycle
        A :class:`~optikit.data.cycle.Cycle`, a built-in name or a path; default the problem's first cycle.
    params
        Overrides of model parameters (see :data:`optikit.backward.PARAMETERS`).
    strict
        Raise :class:`~optikit.errors.InfeasibleCycleError` if any step is beyond the envelope.
    timeseries
        Keep the per-step table (False: the summary only, for sweeps and long cycles).
    """

    if not isinstance(cycle, Cycle):
        cycle = load_problem_cycle(problem, cycle)
    model = BackwardModel(problem)
    ctrl = controls_for(model, cycle, shift_map, split_map, params)
    res = model.evaluate(cycle, params=params, ctrl=ctrl, timeseries=timeseries)
    if strict and res.summary["infeasible_steps"]:
        if timeseries:
            ts = res.timeseries
            first = ts.loc[ts["infeasible"], "time_s"].iloc[0]
        else:
            first = float(cycle.time_s[1:][model.evaluate(cycle, params=params, ctrl=ctrl).timeseries["infeasible"]
                                           .to_numpy()][0])
        raise InfeasibleCycleError(
            f"--strict: {res.summary['infeasible_steps']} step(s) of cycle '{cycle.name}' are beyond the truck's "
            f"envelope (first at t = {first:g} s; unmet wheel energy {res.summary['unmet_wheel_kwh']:.3f} kWh)",
            problem.source or None)
    return res
