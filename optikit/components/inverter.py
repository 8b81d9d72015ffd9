"""Two-level three-phase IGBT inverter with sinusoidal PWM (thesis chapter 4).

Per IGBT/diode pair, with I_m the phase-current amplitude of the motor:

* conduction, eqs 4.6 and 4.9:
  ``P_T = (1/2π + m_a cosφ/8) V_CE0 I_m + (1/8 + m_a cosφ/(3π)) r_CE I_m²``,
  ``P_D = (1/2π - m_a cosφ/8) V_F0 I_m + (1/8 - m_a cosφ/(3π)) r_F I_m²``;
* switching, eq 4.11 with the temperature term neglected (as the thesis):
  ``P_sw,x = f_sw E_x √2/π (I_m / (√2 I_ref))^K_i (V_DC / V_ref)^K_v`` for
  x = IGBT turn-on, IGBT turn-off (K_i = 1, K_v = 1.35) and diode recovery
  (K_i = K_v = 0.6), E_x the datasheet energy at the reference current (table
  4.1 read at ``I_ref``: the table's current dependence is what the K_i law
  describes, so it is not applied twice);
* total, eq 4.13: ``P_inv = 6 (P_T + P_D + P_sw)``.

Modulation index ``m_a = min(1, ω/ω_c)`` with ω_c the motor's corner speed;
``cos φ = +0.9`` motoring and ``-0.9`` generating (parameters).
"""

from __future__ import annotations

import math

from optikit.components.motor import corner_speed_rad_s
from optikit.nonsmooth import fabs, fmax, fmin, where_positive

#: Current floor for the fractional power I^K (keeps its derivative finite at I = 0). [A]
CURRENT_FLOOR_A = 1e-6


def modulation_index(motor, omega_rad_s):
    """m_a = min(1, |ω| / ω_c). [-]"""
    return fmin(1.0, fabs(omega_rad_s, 0.1) / corner_speed_rad_s(motor), 1e-3)


def losses_w(inverter, motor, current_a, omega_rad_s, torque_nm):
    """Inverter losses by part for the motor operating point. [W]

    Parameters
    ----------
    inverter : Inverter
    motor : Motor
        For the corner speed of the modulation index.
    current_a
        Phase-current amplitude I_m. [A]
    omega_rad_s
        Motor speed. [rad/s]
    torque_nm
        Motor torque; its sign selects the power factor. [N·m]

    Returns
    -------
    dict with ``conduction``, ``switching``, ``total``.
    """
    i = current_a
    m_a = modulation_index(motor, omega_rad_s)
    cos_phi = where_positive(torque_nm, inverter.cos_phi_motoring, inverter.cos_phi_generating, 1.0)
    pi = math.pi
    p_igbt = (1.0 / (2 * pi) + m_a * cos_phi / 8.0) * inverter.igbt_v0_v * i + (
        1.0 / 8.0 + m_a * cos_phi / (3 * pi)
    ) * inverter.igbt_r_ohm * i**2
    p_diode = (1.0 / (2 * pi) - m_a * cos_phi / 8.0) * inverter.diode_v0_v * i + (
        1.0 / 8.0 - m_a * cos_phi / (3 * pi)
    ) * inverter.diode_r_ohm * i**2
    e_on, e_off, e_rr = inverter.reference_energies_j()
    i_rel = fmax(i, CURRENT_FLOOR_A, 1e-3) / (math.sqrt(2.0) * inverter.i_ref_a)
    v_rel = inverter.dc_voltage_v / inverter.v_ref_v
    k = inverter.switching_frequency_hz * math.sqrt(2.0) / pi
    p_sw_igbt = k * (e_on + e_off) * i_rel**inverter.k_i_igbt * v_rel**inverter.k_v_igbt
    p_sw_diode = k * e_rr * i_rel**inverter.k_i_diode * v_rel**inverter.k_v_diode
    n = inverter.n_switches
    conduction = n * (p_igbt + p_diode)
    switching = n * (p_sw_igbt + p_sw_diode)
    # No current, no switching loss: the floor above only guards the derivative.
    switching = where_positive(i - CURRENT_FLOOR_A, switching, 0.0 * switching, 1e-3)
    return {"conduction": conduction, "switching": switching, "total": conduction + switching}
