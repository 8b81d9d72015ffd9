"""VECTO's AMT shift strategy for battery-electric trucks ("AMT - EffShift (BEV)"): the one implementation.

The regulator's rule (VECTO user manual ``3-simulation-models/GearShift_AMT.md``,
``PEVAMTShiftStrategy.cs``; the rule as read is in ``docs/vecto_models.md``
section 8), for an analytic motor (:mod:`optikit.components.motor`) or a
motor map of a VECTO truck (:mod:`optikit.components.motor_map`), executed by
the backward model (the gear of every step of a cycle, from the model's dry
runs in each gear: :func:`optikit.backward.vecto_controls.rule_controls`) and
compiled into the forward simulator's step (the dry runs from the same
powertrain physics at the reference demand).  One step of the rule is
:func:`vecto_step`, written once for floats, numpy arrays and CasADi symbols;
the backward model runs it over a cycle compiled to C (:func:`run_rule`).

Each moving step, in this order:

1. **drive-off**: the first moving step after a standstill takes the *start
   gear* — the highest gear whose motor speed at ``start_speed_mps`` (2 m/s) is
   within 0.9 of its speed limit, with a torque reserve of at least
   ``start_torque_reserve`` (20 %) at ``start_accel_mps2`` (0.6 m/s²) on the
   step's grade and not below the downshift line (else first gear) — and keeps
   it (no shift) until the truck no longer accelerates, the motor passes
   NP80low or reaches its full load (``DriveOffStandstill``);
2. **emergency upshift**: a gear beyond its speed limit gives way to the lowest
   higher gear within it, whatever the timers;
3. a gear beyond its full load for the demand (the backward model's trace is
   imposed) gives way to the nearest gear that can deliver it;
4. **timers**: no shift within ``time_between_shifts_s`` (2 s) of the last one,
   none while the driver coasts with the motors off;
5. **downshift check** (not within ``downshift_after_upshift_s`` (6 s) of an
   upshift): left of the downshift line, one gear down — or, braking, the
   *braking gear* (of the ``allowed_gear_range`` lower gears the one with the
   lowest motor speed above ``(0.7 (ω_max / ω_rated − 1) + 1) ω_rated`` and
   below ω_max, else the highest motor speed below ω_max); else, when the motor
   torque is not within ``recuperation_stay_share`` (10 %) of its generating
   limit and the speed after a ``shift_time_s`` interruption on the road load
   is above ``min_speed_after_interruption_kmh`` (5 km/h), an efficiency
   downshift;
6. **upshift check** (not while braking, not within
   ``upshift_after_downshift_s`` (6 s) of a downshift): right of the upshift
   line (``upshift_speed_factor`` × ω_max), one gear up; else, with the same
   post-interruption speed, an efficiency upshift;
7. **efficiency ("early") shifts**: of the ``allowed_gear_range`` (2) gears
   below (not right of their upshift line) or above (not left of their
   downshift line), all within their envelope, the one with the least
   electric power at the same gearbox output — the model's electric power less
   the rotors' inertia power, which each gear's equivalent mass puts into its
   wheel demand (VECTO's dry run starts at the current speed) — taken when it
   needs less than ``rating_factor`` (0.97) × the present gear's when driving,
   or recuperates more than the present gear's / 0.97 when braking.

**Shift polygon** (VECTO's ``ComputeElectricMotorShiftPolygon`` on the motor
shaft, docs section 8.2): the downshift polyline runs from ``(n_dsMax,
polygon_torque_top × T_max)`` through the full-load points between NP80low and
``n_dsMin`` scaled by ``polygon_torque_margin`` (0.98) to ``(n_dsMin, 0.98
T_FLD(n_dsMin))`` and mirrored on the generating side; a point is below it
when it is left of the segment whose torque range holds its torque
(``IsBelowDownshiftCurve``).  ``n_dsMax = downshift_speed_factor × ω_rated``,
``n_dsMin = downshift_min_speed_factor × ω_rated``; ω_rated is where the
full-load power reaches its maximum and NP80low where it reaches 80 % of it:
``P_max / T_max`` and 0.8 of it for the analytic envelope (constant torque,
then constant power; NP80low is then a point of the polyline), from the
curve's table (999‰ and 80 % of the largest power on a 4001-point speed grid)
for a motor map, whose table points between NP80low and ``n_dsMin`` are the
polyline's.

After a shift the driveline is disengaged for ``shift_time_s`` (VECTO's
``TracInt``: 1 s for the E2 truck): no traction and no regeneration then
(the backward model's ``regen_enable``, :meth:`VectoAMTShift.regen_enable`; the
forward simulator interrupts the traction).  The start gear is engaged at
standstill: no interruption.

Not reproduced: the look-up table of the post-shift speed (here the road-load
deceleration over the interruption, computed), the de-rated polygon under
thermal de-rating, the skipping of further gears in the downshift and upshift
checks (VECTO's loops over more than two gears) and the re-selection of the
gear at engagement.  Where VECTO's early-downshift code selects the candidate
with the *highest* consumption (``MinBy`` of the negative power, noted as open
in ``docs/vecto_models.md`` 8.4), this takes the documented least consumption;
a two-gear box has one candidate either way.

History (issue 14): this module and the backward model's own copy of the rule
for VECTO trucks were merged; where they differed the copy checked against
``PEVAMTShiftStrategy.cs`` won (the drive-off phase, the full-load fallback,
the polygon from the full-load table with its generating side, the rotor
inertia power out of the rating, the post-interruption speed check of early
downshifts, no shifts while coasting), and this module's analytic-motor
polygon, symbolic form and forward use were kept.
"""

# Size: about 750 lines, over the 600 of the style guide: VECTO's AMT shift strategy is one rule (polygons, timers,
# efficiency criterion, drive-off) written once for floats, arrays and CasADi, with its compiled pass over a cycle.

from __future__ import annotations

import ctypes
import functools
import math
from dataclasses import dataclass, fields
from types import SimpleNamespace

import casadi as ca
import numpy as np

from optikit._codegen import load_library
from optikit.components import motor as motor_c
from optikit.components import motor_map
from optikit.controllers.common import read_fields
from optikit.controllers.shift import gear_indicator
from optikit.errors import ConfigError
from optikit.units import MPS_PER_KMH

__all__ = ["VectoAMTShift", "vecto_step", "polygon", "below_downshift", "start_gear", "post_shift_speed_mps",
           "gear_inputs", "run_rule", "interruption_regen", "GEAR_INPUTS", "STEP_INPUTS", "STATE", "OUTPUT_NAMES",
           "motor_of", "set_backward_runner"]

#: Per-gear inputs of a step: motor speed [rad/s], motor torque [N·m], rating power (electric power less the
#: rotors' inertia power, > 0 drawn) [W], 1 within the envelope, 1 beyond the speed limit, 1 below full load,
#: generating torque limit (a magnitude) at that speed [N·m].
GEAR_INPUTS = ("omega_rad_s", "torque_nm", "power_w", "feasible", "overspeed", "below_full_load", "t_gen_nm")
#: Inputs of a step shared by the gears: 1 moving, 1 braking (demanded wheel force < 0), 1 coasting with the
#: motors off, 1 accelerating, speed after an interruption [m/s], start gear, step length [s].
STEP_INPUTS = ("moving", "braking", "coasting", "accelerating", "v_post_mps", "gear_start", "dt_s")
#: The rule's state: gear, time since the last upshift and downshift [s], 1 in the drive-off phase, 1 when the
#: previous step moved.
STATE = ("gear", "t_up_s", "t_down_s", "drive_off", "was_moving")
#: The backward model's outputs (names of :data:`optikit.backward.schema.OUTPUTS`) the gear inputs are read from.
OUTPUT_NAMES = ("rear_speed_rad_s", "rear_torque_nm", "rear_electrical_power_w", "traction_torque_margin_nm",
                "overspeed_margin_rad_s", "wheel_force_demand_n")

#: "Never" for the timers. [s]
_BIG_S = 1e9
#: Full-load margin below which a step counts as at full load (drive-off end) and envelope tolerance. [N·m]
_FULL_LOAD_TOL_NM = 1e-3
_ENVELOPE_TOL_NM = 1e-6


@dataclass(frozen=True)
class VectoAMTShift:
    """VECTO's AMT shift strategy for battery-electric trucks (module docstring); defaults of VECTO's
    generic E2 truck (``.vgbx``, ``GearboxTCU``, ``ShiftStrategyParameters``: ``docs/vecto_models.md`` 8.1).

    Attributes
    ----------
    time_between_shifts_s
        No shift within this long of the last (``ShiftTime``). [s]
    downshift_after_upshift_s, upshift_after_downshift_s
        Delays between opposite shifts. [s]
    shift_time_s
        Traction interruption per shift (``TracInt``). [s]
    rating_factor
        Efficiency shifts need less than this share of the present gear's power. [-]
    allowed_gear_range
        Gears above / below considered by the efficiency and braking-gear rules. [-]
    downshift_speed_factor, downshift_min_speed_factor
        n_dsMax and n_dsMin of the downshift line, × rated speed. [-]
    upshift_speed_factor
        Upshift line, × maximum motor speed. [-]
    polygon_torque_margin, polygon_torque_top
        Full-load torque share of the downshift line's lower part; torque of its upper end, × T_max. [-]
    target_speed_brake_norm
        Braking-gear target speed: (norm (ω_max/ω_rated − 1) + 1) ω_rated. [-]
    min_speed_after_interruption_kmh
        Efficiency shifts need a speed above this after the interruption. [km/h]
    recuperation_stay_share
        No efficiency downshift when the motor torque is within this share of its generating limit. [-]
    start_speed_mps, start_accel_mps2, start_torque_reserve
        The start-gear rule. [m/s], [m/s²], [-]
    """

    time_between_shifts_s: float = 2.0
    downshift_after_upshift_s: float = 6.0
    upshift_after_downshift_s: float = 6.0
    shift_time_s: float = 1.0
    rating_factor: float = 0.97
    allowed_gear_range: int = 2
    downshift_speed_factor: float = 1.0
    downshift_min_speed_factor: float = 0.1
    upshift_speed_factor: float = 0.9
    polygon_torque_margin: float = 0.98
    polygon_torque_top: float = 1.1
    target_speed_brake_norm: float = 0.7
    min_speed_after_interruption_kmh: float = 5.0
    recuperation_stay_share: float = 0.1
    start_speed_mps: float = 2.0
    start_accel_mps2: float = 0.6
    start_torque_reserve: float = 0.2
    name: str = "vecto-amt"

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "name":
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"VECTO shift strategy '{self.name}': {f.name} = {v!r} must be a finite number >= 0")
        if int(self.allowed_gear_range) != self.allowed_gear_range or self.allowed_gear_range < 1:
            raise ConfigError(f"VECTO shift strategy '{self.name}': allowed_gear_range must be a whole number >= 1, "
                              f"got {self.allowed_gear_range!r}")
        if not 0.0 < self.rating_factor <= 1.0:
            raise ConfigError(f"VECTO shift strategy '{self.name}': rating_factor {self.rating_factor:g} is outside "
                              "the allowed (0, 1]")

    @classmethod
    def for_vecto_truck(cls, vecto, name: str = "vecto-pev") -> "VectoAMTShift":
        """The rule with the timers and start settings of a VECTO truck's gearbox file (``.vgbx``: ShiftTime,
        DownshiftAfterUpshiftDelay, UpshiftAfterDownshiftDelay, TracInt, StartSpeed, StartAcc,
        StartTqReserve); VECTO's defaults without one."""
        g = vecto.job.gearbox if getattr(vecto, "job", None) is not None else None
        if g is None:
            return cls(name=name)
        return cls(time_between_shifts_s=g.min_time_between_shifts_s,
                   downshift_after_upshift_s=g.downshift_after_upshift_delay_s,
                   upshift_after_downshift_s=g.upshift_after_downshift_delay_s, shift_time_s=g.traction_interruption_s,
                   start_speed_mps=g.start_speed_mps, start_accel_mps2=g.start_acceleration_mps2,
                   start_torque_reserve=g.start_torque_reserve, name=name)

    # the attributes every shift controller has
    @property
    def min_time_in_gear_s(self) -> float:
        """No shift within this long of the last (the map's minimum time in gear). [s]"""
        return self.time_between_shifts_s

    @property
    def kind(self) -> str:
        return "vecto-amt"

    def regen_enable(self, gears, dt_s, gear0: int | None = None) -> np.ndarray:
        """The backward model's ``regen_enable`` for a gear sequence this rule drives: each gear change
        disengages the driveline for ``shift_time_s`` from the start of its step (:func:`interruption_regen`). [-]"""
        return interruption_regen(gears, dt_s, self.shift_time_s, gear0)

    def parameter_vector(self) -> np.ndarray:
        """The strategy's numbers as one vector (the forward simulator's compiled step takes it as an input)."""
        return np.array([float(getattr(self, f.name)) for f in fields(self) if f.name != "name"])

    # --- backward use --------------------------------------------------------------------------------
    def gears_for(self, model, cycle, params: dict | None = None, ctrl: np.ndarray | None = None) -> np.ndarray:
        """Gear of every step of a backward cycle when this rule drives the gearbox (0 = first).

        The backward model's dry runs in each gear give the per-gear operating
        points (:func:`optikit.backward.vecto_controls.rule_controls`, the
        backward layer's part); the rule then runs step after step
        (:func:`run_rule`).

        Parameters
        ----------
        model
            The :class:`~optikit.backward.model.BackwardModel` of the truck (analytic motor or motor map).
        cycle
            The cycle.
        params
            Model parameters (ratios, ...).
        ctrl
            The other controls (their ``gear`` and ``regen_enable`` rows are ignored; ``motor_off`` marks
            coasting); default the model's.
        """
        if _BACKWARD_RUNNER[0] is None:
            raise RuntimeError("the backward model's runner of VECTO's shift rule is not registered "
                               "(import optikit.backward first)")
        return _BACKWARD_RUNNER[0](model, cycle, self, params, ctrl)[0]

    # --- TOML ----------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict, source: str | None = None) -> "VectoAMTShift":
        """Build from a ``[shift_map]`` table with ``kind = 'vecto-amt'`` and any of the fields."""
        spec = {f.name: (f.name, str if f.name == "name" else float, None) for f in fields(cls)}
        spec["kind"] = ("kind", str, None)
        kw = read_fields(data, source, "shift_map", spec)
        kw.pop("kind", None)
        if "allowed_gear_range" in kw:
            kw["allowed_gear_range"] = int(kw["allowed_gear_range"]) if float(kw["allowed_gear_range"]).is_integer() \
                else kw["allowed_gear_range"]
        try:
            return cls(**kw)
        except ConfigError as exc:
            raise ConfigError(exc.bare_message, source) from None

    def to_dict(self) -> dict:
        return {"kind": "vecto-amt", **{f.name: getattr(self, f.name) for f in fields(self)}}


#: ``fn(model, cycle, rule, params, ctrl) -> (gears, regen_enable)``: the backward model's part of the rule
#: (its dry runs), registered by :mod:`optikit.backward.vecto_controls` when the backward layer is imported
#: (the controllers layer does not import it).
_BACKWARD_RUNNER: list = [None]


def set_backward_runner(fn) -> None:
    """Register the backward model's runner of the rule (:func:`optikit.backward.vecto_controls.rule_controls`)."""
    _BACKWARD_RUNNER[0] = fn


# ------------------------------------------------------------------------------------------------------
# The motor's full load and the shift polygon
# ------------------------------------------------------------------------------------------------------

def motor_of(axle_motor):
    """The motor whose full-load curve sets the polygon: a map driveline's motor map (one motor of its
    count), else the analytic motor itself."""
    m = getattr(getattr(axle_motor, "motor", None), "motor", None)
    return m if isinstance(m, motor_map.MotorMap) else axle_motor


def _is_map(m) -> bool:
    return isinstance(m, motor_map.MotorMap)


def drive_limit_nm(m, omega_rad_s):
    """Full-load motoring torque at ``ω`` (analytic envelope or map curve). [N·m]"""
    return motor_map.max_torque_nm(m, omega_rad_s) if _is_map(m) else motor_c.max_torque_nm(m, omega_rad_s)


def generating_limit_nm(m, omega_rad_s):
    """Full-load generating torque at ``ω``, as a magnitude (>= 0). [N·m]"""
    return -motor_map.min_torque_nm(m, omega_rad_s) if _is_map(m) else motor_c.regen_torque_limit_nm(m, omega_rad_s)


def _map_fld_speeds(m: motor_map.MotorMap) -> tuple[float, float, float]:
    """Rated speed, NP80low and max speed of a motor map's full-load curve (``ElectricMotorFullLoadCurve``): the
    first speeds of a 4001-point grid where the power reaches 99.9 % and 80 % of its largest value. [rad/s]"""
    w = np.linspace(0.0, m.max_speed_rad_s, 4001)
    p = w * np.asarray(motor_map.max_torque_nm(m, w), dtype=float)
    return float(w[np.argmax(p >= 0.999 * p.max())]), float(w[np.argmax(p >= 0.8 * p.max())]), float(m.max_speed_rad_s)


def polygon(s: VectoAMTShift, axle_motor) -> dict:
    """The shift polygon of the motor on its shaft (module docstring; numbers, or CasADi symbols for an
    analytic motor whose parameters are symbols).

    Returns
    -------
    dict with ``w`` and ``t``, the downshift polyline's speeds [rad/s] and torques [N·m] (drive side from
    ``n_dsMax`` down to ``n_dsMin``, then the generating side back up); ``n_up`` (upshift line),
    ``omega_max``, ``omega_rated``, ``np80``, ``n_target`` (the braking gear's target) [rad/s].
    """
    m = motor_of(axle_motor)
    if _is_map(m):
        rated, np80, w_max = _map_fld_speeds(m)
        n_max, n_min = s.downshift_speed_factor * rated, s.downshift_min_speed_factor * rated
        inner = [float(w) for w in m.drive_torque.x[::-1] if n_min < w <= np80]  # descending speed
        top_d = s.polygon_torque_top * float(np.max(m.drive_torque.y))
        top_g = -s.polygon_torque_top * float(-np.min(m.generation_torque.y))
    else:
        t_max = m.max_torque_nm
        rated = m.peak_power_w / t_max
        np80 = 0.8 * rated
        w_max = m.max_speed_rad_s
        n_max, n_min = s.downshift_speed_factor * rated, s.downshift_min_speed_factor * rated
        inner = [np80]  # the constant-torque part: the polyline's corner at NP80low
        top_d = s.polygon_torque_top * t_max
        top_g = -s.polygon_torque_top * t_max  # the generating limit at low speed is T_max
    ws_d = [n_max] + inner + [n_min]
    td = [top_d] + [s.polygon_torque_margin * drive_limit_nm(m, w) for w in ws_d[1:]]
    ws_g = ws_d[::-1]
    tg = [-s.polygon_torque_margin * generating_limit_nm(m, w) for w in ws_g[:-1]] + [top_g]
    n_target = (s.target_speed_brake_norm * (w_max / rated - 1.0) + 1.0) * rated
    return {"w": ws_d + ws_g, "t": td + tg, "n_up": s.upshift_speed_factor * w_max, "omega_max": w_max,
            "omega_rated": rated, "np80": np80, "n_target": n_target}


def below_downshift(poly: dict, omega, torque):
    """1 where ``(ω, T)`` is left of the downshift polyline segment whose torque range holds ``T`` (the first
    such segment; 0 where none does), for floats, arrays or CasADi symbols."""
    ws, ts = poly["w"], poly["t"]
    out = 0.0 * omega + 0.0 * torque
    found = 0.0 * out
    for i in range(len(ws) - 1):
        t0, t1, w0, w1 = ts[i], ts[i + 1], ws[i], ws[i + 1]
        a = 1.0 * (torque >= t0) * (torque <= t1)
        b = 1.0 * (torque >= t1) * (torque <= t0)
        inside = (a + b - a * b) * (1.0 - found)
        d = t1 - t0
        w_line = w0 + (w1 - w0) * (torque - t0) / (d + (d == 0))  # a level segment: its first speed
        out = out + inside * (omega < w_line)
        found = found + inside
    return out


def _above_upshift(poly: dict, omega):
    return omega > poly["n_up"]


# ------------------------------------------------------------------------------------------------------
# Inputs from the powertrain
# ------------------------------------------------------------------------------------------------------

def gear_inputs(axle_motor, outs: list, rotor_mass_kg: list, accel_mps2, speed_mps, moving) -> dict:
    """The per-gear inputs (:data:`GEAR_INPUTS`) from the powertrain's outputs in each gear.

    Parameters
    ----------
    axle_motor
        The rear axle's motor (analytic) or map driveline.
    outs
        Per gear, a mapping of :data:`OUTPUT_NAMES` to values (arrays over a cycle, or symbols of one step):
        the backward model's outputs with the step's demand in that gear.
    rotor_mass_kg
        Per gear, the rotors' equivalent mass (each gear's equivalent mass less the look-ahead mass). [kg]
    accel_mps2, speed_mps, moving
        The demanded acceleration [m/s²], speed [m/s] and the moving flag of the step.
    """
    m = motor_of(axle_motor)
    inp = {k: [] for k in GEAR_INPUTS}
    for o, m_rot in zip(outs, rotor_mass_kg):
        w = o["rear_speed_rad_s"]
        margin, ospd = o["traction_torque_margin_nm"], o["overspeed_margin_rad_s"]
        inp["omega_rad_s"].append(w)
        inp["torque_nm"].append(o["rear_torque_nm"])
        inp["power_w"].append(o["rear_electrical_power_w"] - m_rot * accel_mps2 * speed_mps * moving)
        inp["feasible"].append((margin >= -_ENVELOPE_TOL_NM) * (ospd >= 0.0))
        inp["overspeed"].append(ospd < 0.0)
        inp["below_full_load"].append(margin > _FULL_LOAD_TOL_NM)
        inp["t_gen_nm"].append(generating_limit_nm(m, w))
    return inp


def rotor_masses_kg(model, p, n_gears: int) -> list:
    """Per gear, the equivalent mass of the rotors: the gear's equivalent mass less the look-ahead mass
    (zero for the thesis truck, whose rotating-mass factor does not depend on the gear). [kg]"""
    return [model.equivalent_mass_kg(p, float(g)) - model.lac_mass_kg(p) for g in range(n_gears)]


def post_shift_speed_mps(s: VectoAMTShift, model, speed_mps, grade, p, n_gears: int):
    """Speed after a traction interruption of ``shift_time_s``: the road load decelerating the truck, with the
    lightest gear's equivalent mass (VelocityDropFactor 1). [m/s]"""
    f_road = model.road_load_force_n(speed_mps, grade, p)
    a = None
    for g in range(n_gears):
        ag = -f_road / model.equivalent_mass_kg(p, float(g))
        a = ag if a is None else a + (ag - a) * (ag < a)
    return speed_mps + a * s.shift_time_s


def start_gear(s: VectoAMTShift, model, poly: dict, grade, p):
    """The start gear on ``grade`` (module docstring, ``InitStartGear``): the highest gear meeting the rule,
    else 0 (floats, numpy arrays or CasADi symbols)."""
    P, truck, rear, front, mass = model.parameter_sets(p)
    m = motor_of(rear.motor)
    r_w = P["wheel_radius_m"]
    ratios = model.gear_ratios(P)
    v0 = s.start_speed_mps + 0.0 * grade
    out = 0.0 * grade
    found = 0.0 * grade
    for g in range(len(ratios) - 1, -1, -1):  # the highest qualifying gear wins
        w_em = s.start_speed_mps / r_w * ratios[g]
        w_lim = model._max_speed(rear, float(g))
        w_lim = w_lim + (poly["omega_max"] - w_lim) * (poly["omega_max"] < w_lim)
        f = model.wheel_force_demand_n(v0, s.start_accel_mps2, grade, p, float(g))
        t_req = model._motor_torque_of_force(rear, f, v0, ratios[g], r_w, P["gearbox_efficiency"], float(g))
        ok = (w_em <= 0.9 * w_lim) * (1.0 - t_req / drive_limit_nm(m, w_em) >= s.start_torque_reserve) * \
            (1.0 - below_downshift(poly, w_em + 0.0 * grade, t_req))
        take = ok * (1.0 - found)
        out = out + (g - out) * take
        found = found + take
    return out


# ------------------------------------------------------------------------------------------------------
# One step of the rule
# ------------------------------------------------------------------------------------------------------

def _pick(idx, values, G: int):
    """``values[idx]`` for a whole-number ``idx`` (float, array or symbol)."""
    return sum(gear_indicator(idx, c) * values[c] for c in range(G))


def _best(cands, valid, key, ref):
    """(the candidate with the smallest ``key`` among the valid ones (ties: the first), its key, 1 if any)."""
    b = 0.0 * ref
    kb = 0.0 * ref + 1e30
    anyv = 0.0 * ref
    for c in cands:
        take = valid[c] * (key[c] < kb)
        b = b + (c - b) * take
        kb = key[c] * take + kb * (1.0 - take)  # a select: (key - kb) would cancel against 1e30
        anyv = anyv + valid[c] - anyv * valid[c]
    return b, kb, anyv


def _decide(s: VectoAMTShift, poly: dict, b: int, t_up, t_down, x: dict, inp: dict, G: int, v_min_mps):
    """Steps 5-7 of the module docstring in gear ``b``: the target gear."""
    om, tq, pw, ok, t_gen = (inp[k] for k in ("omega_rad_s", "torque_nm", "power_w", "feasible", "t_gen_nm"))
    brk = x["braking"]
    rng = int(s.allowed_gear_range)
    f = (1.0 - brk) * s.rating_factor + brk / s.rating_factor
    lower = list(range(max(0, b - rng), b))
    higher = list(range(b + 1, min(G, b + 1 + rng)))
    below = {c: below_downshift(poly, om[c], tq[c]) for c in range(G)}
    above = {c: _above_upshift(poly, om[c]) for c in range(G)}
    v_ok = x["v_post_mps"] > v_min_mps
    w_max = poly["omega_max"]
    # downshift check
    may_down = (1.0 if b > 0 else 0.0) * (t_up >= s.downshift_after_upshift_s)
    d_poly = may_down * below[b]
    under = {c: om[c] < w_max for c in range(G)}
    hit = {c: under[c] * (om[c] >= poly["n_target"]) for c in range(G)}
    g_hit, _, any_hit = _best(lower, hit, om, om[b])  # the lowest motor speed above the target
    g_fb, _, any_fb = _best(lower, under, {c: -om[c] for c in range(G)}, om[b])  # else the highest below ω_max
    g_brake = any_hit * g_hit + (1.0 - any_hit) * (any_fb * g_fb + (1.0 - any_fb) * b)
    d_target = brk * g_brake + (1.0 - brk) * (b - 1.0)
    near = (tq[b] < 0.0) * ((tq[b] + t_gen[b]) * ((tq[b] + t_gen[b] >= 0.0) * 2.0 - 1.0)
                            <= s.recuperation_stay_share * t_gen[b])
    b_dn, p_dn, any_dn = _best(lower, {c: ok[c] * (1.0 - above[c]) for c in range(G)}, pw, om[b])
    d_eff = may_down * (1.0 - below[b]) * (1.0 - near) * v_ok * any_dn * (p_dn < pw[b] * f)
    # upshift check
    may_up = (1.0 if b < G - 1 else 0.0) * (1.0 - brk) * (t_down >= s.upshift_after_downshift_s)
    u_poly = may_up * above[b]
    b_up, p_up, any_up = _best(higher, {c: ok[c] * (1.0 - below[c]) for c in range(G)}, pw, om[b])
    u_eff = may_up * (1.0 - above[b]) * v_ok * any_up * (p_up < pw[b] * f)
    return (d_poly * d_target + (1.0 - d_poly) * (d_eff * b_dn + (1.0 - d_eff) * (
        u_poly * (b + 1.0) + (1.0 - u_poly) * (u_eff * b_up + (1.0 - u_eff) * b))))


def vecto_step(s: VectoAMTShift, poly: dict, state: dict, x: dict, inp: dict, n_gears: int):
    """One step of the rule (module docstring), for floats, numpy arrays or CasADi symbols.

    Parameters
    ----------
    s
        The strategy (its numbers may be symbols, ``allowed_gear_range`` not).
    poly
        :func:`polygon` of the motor.
    state
        :data:`STATE` at the start of the step.
    x
        :data:`STEP_INPUTS` of the step.
    inp
        :data:`GEAR_INPUTS`, one list entry per gear.
    n_gears
        Number of gears.

    Returns
    -------
    (state after the step, changed) with ``changed`` 1 where the gear changed: a shift when the previous
    step moved, else the engagement of the start gear.
    """
    G = n_gears
    g, t_up, t_dn, drv, was = (state[k] for k in STATE)
    mv, coast, acc, gstart, dt = (x[k] for k in ("moving", "coasting", "accelerating", "gear_start", "dt_s"))
    om, ok, osp, nfl = (inp[k] for k in ("omega_rad_s", "feasible", "overspeed", "below_full_load"))
    # 1. drive-off: the start gear, kept until no longer accelerating, past NP80low or at full load
    new0 = was * g + (1.0 - was) * gstart
    drv1 = was * drv + (1.0 - was)
    end = 1.0 - (1.0 - (1.0 - acc)) * (1.0 - (_pick(new0, om, G) > poly["np80"])) * _pick(new0, nfl, G)
    drv1 = drv1 * (1.0 - end)
    # 2. emergency upshift: the lowest higher gear within the speed limit, else the top gear
    g_em = 0.0 * new0
    for b in range(G):
        e = G - 1.0
        for c in range(G - 2, b, -1):
            e = e + (c - e) * (1.0 - osp[c])
        g_em = g_em + gear_indicator(new0, b) * e
    emergency = _pick(new0, osp, G) * (new0 < G - 1.5)
    # 3. beyond the full load: the nearest gear that can deliver the demand (ties: the lower)
    any_ok = 0.0 * new0
    for c in range(G):
        any_ok = any_ok + ok[c] - any_ok * ok[c]
    g_near = 0.0 * new0
    for b in range(G):
        best, found = b + 0.0 * new0, 0.0 * new0
        for d in range(G):
            for c in sorted({b - d, b + d}):
                if 0 <= c < G:
                    take = ok[c] * (1.0 - found)
                    best = best + (c - best) * take
                    found = found + take
        g_near = g_near + gear_indicator(new0, b) * best
    infeasible = (1.0 - _pick(new0, ok, G)) * any_ok
    # 4.-7. the timers and the checks
    t_since = t_up + (t_dn - t_up) * (t_dn < t_up)
    can = was * (1.0 - drv1) * (1.0 - coast) * (t_since >= s.time_between_shifts_s)
    v_min = s.min_speed_after_interruption_kmh * MPS_PER_KMH
    dec = 0.0 * new0
    for b in range(G):
        dec = dec + gear_indicator(g, b) * _decide(s, poly, b, t_up, t_dn, x, inp, G, v_min)
    new = emergency * g_em + (1.0 - emergency) * (infeasible * g_near + (1.0 - infeasible) * (
        can * dec + (1.0 - can) * new0))
    new = mv * new + (1.0 - mv) * g
    up = new > g + 0.5
    down = new < g - 0.5
    out = {"gear": new, "t_up_s": (1.0 - up) * t_up + dt, "t_down_s": (1.0 - down) * t_dn + dt,
           "drive_off": mv * drv1 + (1.0 - mv) * drv, "was_moving": mv + 0.0 * was}
    return out, up + down


# ------------------------------------------------------------------------------------------------------
# Over a cycle: the step compiled and run in C
# ------------------------------------------------------------------------------------------------------

_STRATEGY_NUMBERS = tuple(f.name for f in fields(VectoAMTShift) if f.name not in ("name", "allowed_gear_range"))
_POLY_SCALARS = ("n_up", "omega_max", "omega_rated", "np80", "n_target")


def _poly_vector(poly: dict) -> np.ndarray:
    return np.array([*poly["w"], *poly["t"], *(poly[k] for k in _POLY_SCALARS)], dtype=float)


@functools.lru_cache(maxsize=16)
def _step_function(n_gears: int, n_poly: int, gear_range: int) -> ca.Function:
    """``step(x[5], d[7 G + 7], q) -> x_next[5]``: :func:`vecto_step` with the strategy's numbers and the
    polygon as the inputs ``q``."""
    G = n_gears
    x = ca.SX.sym("x", len(STATE))
    d = ca.SX.sym("d", len(GEAR_INPUTS) * G + len(STEP_INPUTS))
    q = ca.SX.sym("q", len(_STRATEGY_NUMBERS) + 2 * n_poly + len(_POLY_SCALARS))
    vals = {n: q[i] for i, n in enumerate(_STRATEGY_NUMBERS)}
    s = SimpleNamespace(allowed_gear_range=gear_range, **vals)  # the strategy's numbers as symbols
    o = len(_STRATEGY_NUMBERS)
    poly = {"w": [q[o + i] for i in range(n_poly)], "t": [q[o + n_poly + i] for i in range(n_poly)],
            **{k: q[o + 2 * n_poly + j] for j, k in enumerate(_POLY_SCALARS)}}
    inp = {k: [d[i * G + g] for g in range(G)] for i, k in enumerate(GEAR_INPUTS)}
    o = len(GEAR_INPUTS) * G
    xs = {k: d[o + i] for i, k in enumerate(STEP_INPUTS)}
    st = {k: x[i] for i, k in enumerate(STATE)}
    new, _ = vecto_step(s, poly, st, xs, inp, G)
    return ca.Function("vecto_rule_step", [x, d, q], [ca.vertcat(*[new[k] for k in STATE])], ["x", "d", "q"],
                       ["x_next"])


_C_LOOP = """
#define VR_NX {nx}
#define VR_ND {nd}
#define VR_SZ_ARG {sz_arg}
#define VR_SZ_RES {sz_res}
#define VR_SZ_IW {sz_iw}
#define VR_SZ_W {sz_w}

CASADI_SYMBOL_EXPORT int vecto_rule_run(const casadi_real* x0, const casadi_real* d, long long n,
                                        const casadi_real* q, casadi_real* gears) {{
  casadi_real xa[VR_NX], xb[VR_NX];
  casadi_real *x = xa, *xn = xb, *tmp;
  const casadi_real* arg[VR_SZ_ARG];
  casadi_real* res[VR_SZ_RES];
  casadi_int iw[VR_SZ_IW + 1];
  casadi_real w[VR_SZ_W + 1];
  long long k;
  int i;
  for (i = 0; i < VR_NX; ++i) x[i] = x0[i];
  arg[2] = q;
  for (k = 0; k < n; ++k) {{
    arg[0] = x;
    arg[1] = d + VR_ND * k;
    res[0] = xn;
    vecto_rule_step(arg, res, iw, w, 0);
    gears[k] = xn[0];
    tmp = x; x = xn; xn = tmp;
  }}
  return 0;
}}
"""


@functools.lru_cache(maxsize=16)
def _library(n_gears: int, n_poly: int, gear_range: int):
    f = _step_function(n_gears, n_poly, gear_range)
    cg = ca.CodeGenerator("optikit_vecto_rule.c", {"with_header": False})
    cg.add(f)
    code = cg.dump() + _C_LOOP.format(nx=len(STATE), nd=f.numel_in(1), sz_arg=f.sz_arg(), sz_res=f.sz_res(),
                                      sz_iw=f.sz_iw(), sz_w=f.sz_w())
    lib = load_library(code, "vectorule")
    if lib is None:
        return None
    fn = lib.vecto_rule_run
    dp = ctypes.POINTER(ctypes.c_double)
    fn.argtypes = [dp, dp, ctypes.c_longlong, dp, dp]
    fn.restype = ctypes.c_int
    return lib, fn


def run_rule(s: VectoAMTShift, poly: dict, inp: dict, x: dict, n_gears: int, gear0: int | None = None,
             compiled: bool = True) -> np.ndarray:
    """The gear of every step of a cycle: :func:`vecto_step` step after step (compiled to C when a compiler
    is available, else the same step with Python floats).

    Parameters
    ----------
    s, poly
        The strategy and its :func:`polygon` (numbers).
    inp
        :data:`GEAR_INPUTS`, each a list of ``n_gears`` arrays over the steps.
    x
        :data:`STEP_INPUTS`, each an array over the steps.
    gear0
        Gear before the first step (default the top gear: a truck standing until the start gear is chosen).

    Returns
    -------
    float array of the gears (0 = first).
    """
    G = n_gears
    g0 = G - 1 if gear0 is None else int(gear0)
    n = np.asarray(x["dt_s"]).size
    cols = [np.asarray(inp[k][g], dtype=float) for k in GEAR_INPUTS for g in range(G)] + \
        [np.broadcast_to(np.asarray(x[k], dtype=float), (n,)) for k in STEP_INPUTS]
    D = np.ascontiguousarray(np.column_stack(cols))
    state0 = np.array([g0, _BIG_S, _BIG_S, 0.0, 0.0])
    lib = _library(G, len(poly["w"]), int(s.allowed_gear_range)) if compiled else None
    if lib is not None:
        q = np.ascontiguousarray(np.concatenate([[float(getattr(s, k)) for k in _STRATEGY_NUMBERS],
                                                 _poly_vector(poly)]))
        out = np.empty(n)
        dp = ctypes.POINTER(ctypes.c_double)
        lib[1](state0.ctypes.data_as(dp), D.ctypes.data_as(dp), n, q.ctypes.data_as(dp), out.ctypes.data_as(dp))
        return out
    st = dict(zip(STATE, state0.tolist()))
    out = np.empty(n)
    for k in range(n):
        row = D[k]
        ik = {key: [float(row[i * G + g]) for g in range(G)] for i, key in enumerate(GEAR_INPUTS)}
        xk = {key: float(row[len(GEAR_INPUTS) * G + i]) for i, key in enumerate(STEP_INPUTS)}
        st, _ = vecto_step(s, poly, st, xk, ik, G)
        st = {key: float(v) for key, v in st.items()}
        out[k] = st["gear"]
    return out


def interruption_regen(gears, dt_s, shift_time_s: float, gear0: int | None = None) -> np.ndarray:
    """Share of each step outside the driveline's disengagement (the backward model's ``regen_enable``).

    Each gear change (from the previous step's gear; ``gear0`` before the
    first step, default none) disengages the driveline from the start of its
    step until ``shift_time_s`` later, the latest change's engagement winning:
    a step that starts before the engagement keeps the share of it after
    the engagement. [-]
    """
    g = np.asarray(gears, dtype=float)
    n = g.size
    dt = np.broadcast_to(np.asarray(dt_s, dtype=float), (n,))
    t_end = np.cumsum(dt)
    prev = np.concatenate([[g[0] if gear0 is None else gear0], g[:-1]]) if n else g
    out = np.ones(n)
    engaged_at = -np.inf
    for k in range(n):
        t0 = t_end[k] - dt[k]
        if g[k] != prev[k]:
            engaged_at = t0 + shift_time_s
        if t0 < engaged_at - 1e-9:
            out[k] = max(0.0, min(1.0, (t_end[k] - engaged_at) / dt[k])) if t_end[k] > engaged_at else 0.0
    return out
