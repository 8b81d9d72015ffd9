"""Traction battery: ideal (the thesis) or internal resistance; SoC bookkeeping.

Ideal: the battery delivers exactly the electrical demand ``P`` (> 0 discharge).
Internal resistance: terminal power ``P = V_oc I - R I²`` so the chemical power
is ``V_oc I = (V_oc² - V_oc sqrt(V_oc² - 4 R P)) / (2R)``; the difference is
the resistive loss ``R I²``.  SoC moves with the chemical power over the
nominal content ``usable_energy / (soc_max - soc_min)``.
"""

from __future__ import annotations

from optikit.nonsmooth import fmax, sqrt, where_positive


def internal_power_w(battery, terminal_power_w):
    """Chemical (internal) power for a terminal power demand. [W]

    Equals the terminal power for the ideal model.  For ``rint`` the demand is
    capped at the maximum transferable power ``V_oc² / (4R)``.
    """
    if battery.model == "ideal":
        return terminal_power_w
    r = battery.r_int_ohm
    v = battery.ocv_v
    disc = fmax(v * v - 4.0 * r * terminal_power_w, 0.0, 1e3)
    return (v * v - v * sqrt(disc)) / (2.0 * r)


def current_a(battery, terminal_power_w):
    """Battery current (> 0 discharge). [A]"""
    return internal_power_w(battery, terminal_power_w) / battery.ocv_v


def loss_w(battery, terminal_power_w):
    """Resistive loss inside the battery (0 for the ideal model). [W]"""
    return internal_power_w(battery, terminal_power_w) - terminal_power_w


def soc_next(battery, soc, terminal_power_w, dt_s):
    """SoC after ``dt_s`` at constant terminal power. [-]"""
    return soc - internal_power_w(battery, terminal_power_w) * dt_s / battery.capacity_j


def regen_allowed(battery, soc):
    """1 while SoC is below ``soc_max`` (no regeneration at or above it), else 0. [-]"""
    return where_positive(battery.soc_max - soc, 1.0, 0.0, 1e-3)
