"""Backward-model entry points used by the CLI, the studies and the sweeps."""

from __future__ import annotations

import numpy as np

from optikit.backward.model import BackwardModel
from optikit.backward.result import BackwardResult
from optikit.components import motor as motor_c, transmission, vehicle
from optikit.config import Problem
from optikit.errors import InfeasibleCycleError

__all__ = ["load_problem_cycle", "simulate", "traction_accel_limit_fn", "controls_for"]


#: Share of the envelope force the VECTO driver rule keeps in reserve, so that the
#: 1 Hz trace it produces stays inside the envelope after the backward model's
#: step averaging (mean speed and grade of each step; the power-limited envelope
#: is convex in speed).  Measured: with no reserve, 2-8 % of the accelerating
#: steps of the converted VECTO profiles overshoot the envelope by a few N·m.
TRACTION_RESERVE = 0.05


def traction_accel_limit_fn(problem: Problem, reserve: float = TRACTION_RESERVE):
    """Largest acceleration the truck's traction envelope allows, as ``f(speed_mps, grade)``. [m/s²]

    Uses the motor envelope (rear and, for the dual layout, front) through the
    first-gear transmission, less ``reserve`` of it, less the road load; used by
    the VECTO distance-to-time driver rule.
    """
    model = BackwardModel(problem)
    truck = problem.truck
    pt = problem.powertrain
    mass = model.effective_mass_kg(model.parameter_vector())
    r_w, eta = truck.wheel_radius_m, pt.gearbox_efficiency
    axles = [(problem.rear_motor.scaled(pt.torque_scale), pt.gear_ratio)]
    if pt.layout == "dual":
        axles.append((problem.front_motor.scaled(pt.torque_scale), pt.front_gear_ratio))

    def limit(speed_mps, grade):
        v = np.asarray(speed_mps, dtype=float)
        f = 0.0
        for m, gr in axles:
            w = transmission.motor_speed_rad_s(v, gr, r_w)
            f = f + (1.0 - reserve) * np.asarray(motor_c.max_torque_nm(m, w)) * gr * eta / r_w
        f_road = vehicle.road_load_force_n(truck, v, np.asarray(grade, dtype=float), mass)
        return (f - f_road) / (truck.rotating_mass_factor * mass)

    return limit


def load_problem_cycle(problem: Problem, cycle: str | None = None):
    """The cycle named by ``cycle`` (or the problem's first), a built-in name or a path.

    Distance-based VECTO profiles are converted with this truck's traction envelope.
    """
    from optikit.data.catalog import load_cycle

    name = cycle or problem.cycles[0]
    return load_cycle(name, traction_accel_mps2=traction_accel_limit_fn(problem))


def controls_for(model: BackwardModel, cycle, shift_map=None, split_map=None, params: dict | None = None) -> np.ndarray:
    """Per-step controls of the backward model when controllers run the powertrain.

    Two-speed: the gear from ``shift_map`` (default: the thesis's rule, shift at
    the problem's ``shift_speed_kmh`` both ways, with a minimum time in gear).  Dual: share and modes from
    ``split_map`` (default: the fixed ``front_share`` with both motors on),
    looked up at the wheel-force demand of the model with ``params``.
    """
    from optikit.controllers import default_shift_map

    data = model.cycle_data(cycle)
    n = data.shape[1]
    ctrl = model.default_controls(n)
    if model.two_speed:
        if shift_map is None:  # the forward simulator's default too
            shift_map = default_shift_map(model.problem)
        ctrl[0] = shift_map.gear_sequence(data[0], data[1], data[3])
    if model.dual and split_map is not None:
        p = model.parameter_vector(params or {})
        truck, mass = model.truck_with(p), model.effective_mass_kg(p)
        f_req = data[4] * vehicle.wheel_force_demand_n(truck, data[0], data[1], data[2], mass)
        share, on_f, on_r = split_map.lookup(f_req, data[0])
        ctrl[1] = share
        ctrl[2] = np.where(on_f * on_r > 0, 0.5, np.where(on_f > 0, 1.0, 0.0))
        ctrl[3] = on_f
        ctrl[4] = on_r
    return ctrl


def simulate(problem: Problem, cycle=None, *, params: dict | None = None, strict: bool = False,
             shift_map=None, split_map=None) -> BackwardResult:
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
    """
    from optikit.data.cycle import Cycle

    if not isinstance(cycle, Cycle):
        cycle = load_problem_cycle(problem, cycle)
    model = BackwardModel(problem)
    ctrl = controls_for(model, cycle, shift_map, split_map, params)
    res = model.evaluate(cycle, params=params, ctrl=ctrl)
    if strict and res.summary["infeasible_steps"]:
        ts = res.timeseries
        first = ts.loc[ts["infeasible"], "time_s"].iloc[0]
        raise InfeasibleCycleError(
            f"--strict: {res.summary['infeasible_steps']} step(s) of cycle '{cycle.name}' are beyond the truck's "
            f"envelope (first at t = {first:g} s; unmet wheel energy {res.summary['unmet_wheel_kwh']:.3f} kWh)",
            problem.source or None)
    return res
