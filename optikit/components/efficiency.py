"""Efficiency of a power conversion from the power it carries and its loss (thesis eqs 3.10, 3.11, 4.17, 4.18).

One rule for every converter: with ``P`` the magnitude of the power on the
wheel side of the converter and ``L`` its loss, the efficiency is ``P / (P + L)``
when power flows from the battery to the wheels (motoring) and ``(P - L) / P``
when it flows back (generating).  The motor (eqs 3.10, 3.11), the inverter
(eqs 4.17, 4.18) and the drive as a whole follow.  Numeric (numpy) only: used
for maps, reports and fits, never inside the CasADi model.
"""

from __future__ import annotations

import numpy as np

__all__ = ["conversion_efficiency", "drive_efficiencies"]


def conversion_efficiency(power_w, loss_w, motoring):
    """``P / (P + L)`` where ``motoring``, else ``(P - L) / P``; NaN where P = 0. [-]

    Parameters
    ----------
    power_w
        Magnitude of the power on the wheel side of the converter. [W]
    loss_w
        Loss of the converter. [W]
    motoring
        True where power flows towards the wheels.
    """
    p = np.asarray(power_w, dtype=float)
    loss = np.asarray(loss_w, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(motoring, p / (p + loss), (p - loss) / p)


def drive_efficiencies(mechanical_power_w, motor_loss_w, inverter_loss_w):
    """Motor, inverter and drive (motor + inverter) efficiency at an operating point. [-]

    Parameters
    ----------
    mechanical_power_w
        Shaft power T ω, > 0 motoring, < 0 generating. [W]
    motor_loss_w, inverter_loss_w
        The losses. [W]

    Returns
    -------
    (motor, inverter, drive) efficiencies, arrays like the inputs.
    """
    p = np.asarray(mechanical_power_w, dtype=float)
    mot = p > 0
    p_abs = np.abs(p)
    p_el = np.abs(p + np.asarray(motor_loss_w, dtype=float))  # power at the motor terminals, magnitude
    eta_m = conversion_efficiency(p_abs, motor_loss_w, mot)
    eta_i = conversion_efficiency(p_el, inverter_loss_w, mot)
    eta_d = conversion_efficiency(p_abs, np.asarray(motor_loss_w) + np.asarray(inverter_loss_w), mot)
    return eta_m, eta_i, eta_d
