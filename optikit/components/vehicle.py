"""Longitudinal vehicle dynamics: road load (thesis eqs 2.1-2.3) and Newton's law."""

from __future__ import annotations

from optikit.nonsmooth import fabs, sqrt


def _cos_sin(grade):
    """cos and sin of the road angle θ for a grade given as rise over run (tan θ)."""
    r = sqrt(1.0 + grade * grade)
    return 1.0 / r, grade / r


def rolling_force_n(truck, grade, mass_kg=None):
    """Rolling resistance F_r = c_r M g cos θ (eq 2.1). [N]

    Parameters
    ----------
    truck : Truck
    grade
        Road gradient, rise over run. [-]
    mass_kg
        Mass; defaults to ``truck.mass_kg``. [kg]
    """
    m = truck.mass_kg if mass_kg is None else mass_kg
    cos, _ = _cos_sin(grade)
    return truck.rolling_resistance * m * truck.gravity_mps2 * cos


def aero_force_n(truck, speed_mps):
    """Aerodynamic drag F_aero = ρ/2 C_d A (v - v_wind)|v - v_wind| (eq 2.2). [N]

    Written with ``|v_rel|`` so that it opposes the relative air speed; for the
    default still air and ``v >= 0`` it equals eq 2.2.
    """
    v_rel = speed_mps - truck.wind_speed_mps
    return 0.5 * truck.air_density_kg_m3 * truck.cd_a_m2 * v_rel * fabs(v_rel)


def grade_force_n(truck, grade, mass_kg=None):
    """Gradient resistance F_g = M g sin θ (eq 2.3). [N]"""
    m = truck.mass_kg if mass_kg is None else mass_kg
    _, sin = _cos_sin(grade)
    return m * truck.gravity_mps2 * sin


def road_load_force_n(truck, speed_mps, grade, mass_kg=None):
    """Sum of rolling, aerodynamic and gradient resistance. [N]"""
    return rolling_force_n(truck, grade, mass_kg) + aero_force_n(truck, speed_mps) + grade_force_n(truck, grade, mass_kg)


def inertial_force_n(truck, accel_mps2, mass_kg=None):
    """Newton's law with the rotating-mass factor: k_rot M a. [N]"""
    m = truck.mass_kg if mass_kg is None else mass_kg
    return truck.rotating_mass_factor * m * accel_mps2


def wheel_force_demand_n(truck, speed_mps, accel_mps2, grade, mass_kg=None):
    """Force the wheels must deliver to follow (v, a) on ``grade``: traction > 0, braking < 0. [N]"""
    return inertial_force_n(truck, accel_mps2, mass_kg) + road_load_force_n(truck, speed_mps, grade, mass_kg)


def acceleration_mps2(truck, wheel_force_n, speed_mps, grade, mass_kg=None):
    """Newton's law solved for the acceleration given the net wheel force. [m/s²]"""
    m = truck.mass_kg if mass_kg is None else mass_kg
    return (wheel_force_n - road_load_force_n(truck, speed_mps, grade, mass_kg)) / (truck.rotating_mass_factor * m)


def max_brake_force_n(truck, mass_kg=None):
    """Maximum braking force F_b,max = μ M g (eq 3.15, μ = tyre-road friction). [N]"""
    m = truck.mass_kg if mass_kg is None else mass_kg
    return truck.tyre_road_friction * m * truck.gravity_mps2
