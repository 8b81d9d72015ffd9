"""VECTO's driver on distance-based mission profiles: the time trace VECTO itself would drive.

:func:`drive` turns a :class:`~optikit.data.vecto.profile.VectoProfile` into a
time trace the way VECTO's distance-based driver does (``DistanceRun``,
``DistanceBasedDrivingCycle``, ``DefaultDriverStrategy``, ``DriverModes``,
``Driver`` and ``AccelerationCurve`` of VECTO's source; the manual's
``Driver_AccLimit.md`` and ``Driver_LAC.md``; the algorithm as written down in
``docs/vecto_models.md`` section 4).  The simple driver rule of
:func:`optikit.data.vecto.profile_to_cycle` stays the default of
:func:`optikit.data.catalog.load_cycle`; this one is chosen with
``driver="vecto"``.

What the driver does
--------------------
* **Steps.** Distance-driven: each step asks for ``ds = 0.5 s · v`` (0.25 m
  from standstill) at a constant acceleration ``a``; its time follows from
  ``ds = v·Δt + a·Δt²/2``.  A step ends exactly at the next row where the
  target speed changes (or a stop); a step that would end less than 0.25 s or
  2.5 m before such a row is stretched to it.  The returned trace has one
  sample per step: VECTO's own (variable) sampling, about 0.5 s while driving.
* **Stops.** Rows with target 0 km/h (or a standing time) are stops: the
  truck arrives there at rest and stands the row's ``stop_s`` in steps of 1 s
  (the last shorter), then drives off.  A first row at rest without a standing
  time stands 1 s (VECTO's reader rule).  The stretch after a stop is driven
  towards the next positive target (VECTO's reader duplicates a stop row with
  the next row's target).
* **Accelerate / cruise** (mode DRIVE): towards the current target,
  ``a = (v_t² − v²)/(2·ds)`` clipped to the ``.vacc`` limits ``[a_min(v),
  a_max(v)]`` at the step's start speed, and to the powertrain's full load:
  when ``m·a + F_road`` exceeds ``max_traction_n`` at the step's mean speed,
  ``a`` is the acceleration at full load (negative on a climb the truck cannot
  hold).  Overspeed / eco-roll are off (the E2 job has them off).
* **Look-ahead** (every DRIVE step): target-speed drops within the preview
  distance ``max(2·ds, PDF·v[km/h] m, 1.2·d_stop + ds)`` (stopping at the first
  stop) each give a braking start ``s_trig − D_vacc(v → v_t) − 0.1 m`` and,
  with look-ahead coasting (LAC) on and ``v`` above its minimum speed, a
  coasting start ``s_trig − d_c`` with the decision-factor distance
  ``d_c = ΔE / (DF · F_c)`` (``ΔE`` kinetic + potential energy drop with the
  wheel-reduced mass, ``F_c`` air drag at the interval speed, rolling
  resistance and the driveline's coasting loss, ``DF = DF_offset − DF_scaling ·
  DF_vel(v_t) · DF_vdrop(v − v_t)``).  The action whose start comes first
  (VECTO's choice between the earliest braking and earliest coasting entry) is
  kept and updated every step; reaching it switches to mode BRAKE.
* **Coast** (mode BRAKE, phase COAST): motor off, decelerate by the coasting
  force ``coast_force_n`` (road load + driveline drag); harder than
  ``a_min(v)`` is braked at ``a_min``, speeding up beyond the target is braked
  to hold the speed; below 5 km/h or at the braking start the phase BRAKE
  begins.
* **Roll** (optional): when the forces object gives the gearbox's upshift
  speeds and traction interruption, an accelerating step ends at an upshift
  speed and the truck rolls for the interruption (no driveline force: road load
  only, braked to ``a_min`` or to hold a speed above the target), as VECTO
  does during a gear shift; then it accelerates on in the next gear.
* **Brake** (mode BRAKE, phase BRAKE): decelerate towards the trigger's
  target at ``a_min(v)`` (the larger deceleration when ``a_min`` changes in the
  step), gentler when the remaining distance allows (to a stop 0.1 m before it,
  to the trigger itself below 5 km/h); once at the target speed, cruise to the
  trigger, then mode DRIVE again.

What each step is
-----------------
``Cycle.meta['driver_action']`` holds one code per step (see
:data:`DRIVER_ACTIONS`): ``halt`` (standing), ``accelerate`` (traction towards
a higher speed, or at full load), ``cruise`` (holding or approaching the
target in DRIVE, regenerating downhill), ``coast`` (motor off: drag curve
only, no electric power), ``brake`` (VECTO's braking driver: the motor
recuperates up to its limits, the friction brakes take the rest) and ``roll``
(a shift's traction interruption: gear disengaged, no motor torque or drag).
``meta['motor_off']`` marks the steps whose motor is not energised: coasting,
rolling, and braking that starts below ``no_recuperation_below_mps`` (10 km/h:
VECTO's ``CannotProvideRecuperationAtLowSpeed``, the AMT's
disengage-when-halting speed); ``meta['motor_disengaged']`` the rolling steps.
:func:`driver_actions` returns the actions and ``motor_off`` aligned with a
(possibly shortened) cycle.  ``meta['step_grade']`` is VECTO's gradient of each step,
``Δh/Δs`` from the altitude interpolated between the rows.

The powertrain
--------------
The driver sees the truck only through a small object (:class:`PowertrainForces`)
with ``max_traction_n(v, grade)``, ``coast_force_n(v, grade)``,
``road_load_n(v, grade)`` and ``mass_kg`` (optionally ``lac_mass_kg``,
``lac_loss_force_n(v)`` and ``max_speed_mps``, the top speed that caps every
target as VECTO's ``MaxVehicleSpeed`` does), so this data layer never imports the physics
(:func:`optikit.backward.api.vecto_driver_forces` builds it from a backward
model).  The callbacks are evaluated vectorised once per call on a speed grid
(and a grade grid), and the loop interpolates these tables; this needs the
road load to split as ``F(v, g) = F(v, 0) + F(0, g) − F(0, 0)`` and the full
load and the driveline drag not to depend on the grade, which :func:`drive`
checks.  :func:`force_tables` exposes the tables and their digest: a sweep
converts a profile once per distinct digest.

Differences from VECTO (all below the per-cent level on cycle time)
------------------------------------------------------------------
Gear shifts are the backward model's: the driver's full load is the best
gear's, and shifts interrupt the traction only when the forces object gives
the upshift speeds (VECTO's 254 shifts on UrbanDelivery cost it about 0.4 %
of its cycle time); the battery's and the motor's
recuperation limits are not seen by the driver (VECTO brakes with friction
beyond them, which changes energy, not the trace); rolling resistance in the
coasting force is taken at grade 0 (cos α ≈ 1); ``F_c``'s driveline part is
the coasting drag unless the forces object gives ``lac_loss_force_n``
(VECTO takes the current step's gearbox and axle losses); a truck that halts
before a stop creeps the rest in two short steps.  A step is one constant
acceleration, as in VECTO.

The loop is compiled C (through :func:`optikit._codegen.load_library`); without
a compiler the same algorithm runs in Python (same numbers, slower).
"""

# Size: about 1350 lines, over the 600 of the style guide: VECTO's driver is one algorithm (acceleration limits,
# full load, look-ahead coasting with its decision factor, braking, stops) with its Python form beside the compiled
# loop it must equal step for step.

from __future__ import annotations

import collections
import ctypes
import dataclasses
import hashlib
import math
import warnings
import weakref
from dataclasses import asdict, dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from optikit import _codegen
from optikit.data.cycle import Cycle
from optikit.data.vecto._driver_c import C_SOURCE
from optikit.data.vecto.cycles import VectoAccelerationLimits, read_vacc
from optikit.data.vecto.job import GENERIC_E2_JOB, GRAVITY_MPS2, VectoJob, VectoLookAhead
from optikit.data.vecto.profile import VectoProfile, profile_altitude_m
from optikit.errors import ConfigError, CycleError
from optikit.units import MPS_PER_KMH, KMH_PER_MPS

__all__ = [
    "DRIVER_ACTIONS", "HALT", "ACCELERATE", "CRUISE", "COAST", "BRAKE", "ROLL",
    "PowertrainForces", "VectoDriver", "ForceTables", "force_tables", "drive", "drive_tables",
    "driver_actions", "deceleration_distance_m", "acceleration_limits_mps2", "coasting_distance_m",
    "TRUCK_VACC_FILE",
]

#: Names of the per-step driver actions, by code (``Cycle.meta['driver_action']``).
DRIVER_ACTIONS = ("halt", "accelerate", "cruise", "coast", "brake", "roll")
HALT, ACCELERATE, CRUISE, COAST, BRAKE, ROLL = range(6)

#: VECTO's generic truck acceleration limits (``Truck.vacc``, shipped with the E2 job; EUPL-1.2).
TRUCK_VACC_FILE = GENERIC_E2_JOB.parent / "Truck.vacc"

# Look-ahead-coasting decision-factor defaults (Driver_LAC.md, "Example (default values)"). [km/h], [-]
_DF_TARGET_KMH = ((0.0, 48.0, 52.0, 100.0), (0.0, 0.0, 1.0, 1.0))
_DF_DROP_KMH = ((-100.0, 9.0, 11.0, 100.0), (1.0, 1.0, 0.0, 0.0))


@runtime_checkable
class PowertrainForces(Protocol):
    """What the driver needs to know of the truck (floats or numpy arrays in, same shape out).

    Attributes
    ----------
    mass_kg
        Mass in Newton's law, including the rotating masses reduced to the wheel. [kg]
    lac_mass_kg
        Optional: mass of the look-ahead-coasting energy estimate (VECTO: vehicle
        + wheels, no rotor); default ``mass_kg``. [kg]
    max_speed_mps
        Optional: the truck's top speed (VECTO's ``MaxVehicleSpeed``, the motor's
        maximum speed in the top gear); targets above it are driven at it. [m/s]
    upshift_speeds_mps, downshift_speeds_mps, traction_interruption_s
        Optional, the gearbox: accelerating through ``upshift_speeds_mps[i]`` in
        gear ``i`` shifts up and interrupts the traction for
        ``traction_interruption_s`` (VECTO's ``TracInt``; the driver rolls);
        below ``downshift_speeds_mps[i]`` (default the upshift speed) the gear is
        ``i`` again.  None: no interruptions. [m/s], [s]
    """

    mass_kg: float

    def max_traction_n(self, speed_mps, grade):
        """Full-load traction force at the wheels in the best gear (grade-independent). [N]"""

    def coast_force_n(self, speed_mps, grade):
        """Resisting force while coasting, motor off: road load + driveline drag, > 0 resists. [N]"""

    def road_load_n(self, speed_mps, grade):
        """Road load (rolling, air, grade) at a speed on a grade (rise over run). [N]"""


def _pairs(x, y, what: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    xs = tuple(float(v) for v in np.asarray(x, dtype=float).ravel())
    ys = tuple(float(v) for v in np.asarray(y, dtype=float).ravel())
    if len(xs) != len(ys) or len(xs) < 2:
        raise ConfigError(f"driver setting '{what}': needs at least 2 (speed, value) pairs of equal length, got "
                          f"{len(xs)} and {len(ys)}")
    if not all(math.isfinite(v) for v in xs + ys):
        raise ConfigError(f"driver setting '{what}': values must be finite numbers")
    if any(b <= a for a, b in zip(xs, xs[1:])):
        raise ConfigError(f"driver setting '{what}': speeds must be strictly increasing, got {xs}")
    return xs, ys


@dataclass(frozen=True)
class VectoDriver:
    """Settings of VECTO's driver (SI units; VECTO's defaults unless noted).

    Attributes
    ----------
    acc_speed_mps, acc_max_mps2, dec_max_mps2
        The ``.vacc`` table: speed [m/s], largest acceleration (> 0) [m/s²] and
        largest deceleration (< 0) [m/s²]; linear in speed, extrapolated.
    look_ahead
        Look-ahead coasting on.
    preview_distance_factor
        Preview distance per km/h of speed (``PreviewDistanceFactor``, 10). [m/(km/h)]
    df_offset, df_scaling
        Decision-factor offset (2.5) and scaling (1.5). [-]
    df_target_speed, df_velocity_drop
        ``DF_vel`` over the target speed and ``DF_vdrop`` over the speed drop:
        ``((speed_mps, ...), (factor, ...))``, linear, held at the ends. [m/s], [-]
    lac_min_speed_mps
        Coasting is considered only above this speed (50 km/h). [m/s]
    time_step_s
        ``TargetTimeInterval``: a step drives ``time_step_s · v`` (0.5 s). [s]
    drive_off_distance_m
        First step from standstill (0.25 m). [m]
    stop_time_step_s
        Step while standing at a stop (1 s). [s]
    braking_safety_margin_m
        Added to every braking distance (0.1 m). [m]
    min_coast_speed_mps
        Coasting turns to braking below this speed (5 km/h). [m/s]
    no_recuperation_below_mps
        A braking step starting below this speed has the motor off (10 km/h,
        the AMT's disengage-when-halting speed; 15 km/h in older VECTO). [m/s]
    speed_grid_step_mps
        Step of the speed grid the powertrain callbacks are tabulated on (optikit's,
        not VECTO's). [m/s]
    source
        Where the acceleration limits came from.
    """

    acc_speed_mps: tuple[float, ...]
    acc_max_mps2: tuple[float, ...]
    dec_max_mps2: tuple[float, ...]
    look_ahead: bool = True
    preview_distance_factor: float = 10.0
    df_offset: float = 2.5
    df_scaling: float = 1.5
    df_target_speed: tuple = (tuple(v * MPS_PER_KMH for v in _DF_TARGET_KMH[0]), _DF_TARGET_KMH[1])
    df_velocity_drop: tuple = (tuple(v * MPS_PER_KMH for v in _DF_DROP_KMH[0]), _DF_DROP_KMH[1])
    lac_min_speed_mps: float = 50.0 * MPS_PER_KMH
    time_step_s: float = 0.5
    drive_off_distance_m: float = 0.25
    stop_time_step_s: float = 1.0
    braking_safety_margin_m: float = 0.1
    min_coast_speed_mps: float = 5.0 * MPS_PER_KMH
    no_recuperation_below_mps: float = 10.0 * MPS_PER_KMH
    speed_grid_step_mps: float = 0.05
    source: str = ""

    def __post_init__(self):
        v, amax = _pairs(self.acc_speed_mps, self.acc_max_mps2, "acc_max_mps2")
        _, dmin = _pairs(self.acc_speed_mps, self.dec_max_mps2, "dec_max_mps2")
        if v[0] < 0:
            raise ConfigError(f"driver setting 'acc_speed_mps': speeds must be >= 0, got {v[0]:g}")
        if min(amax) <= 0:
            raise ConfigError(f"driver setting 'acc_max_mps2': accelerations must be > 0, got {min(amax):g}")
        if max(dmin) >= 0:
            raise ConfigError(f"driver setting 'dec_max_mps2': decelerations must be < 0, got {max(dmin):g}")
        object.__setattr__(self, "acc_speed_mps", v)
        object.__setattr__(self, "acc_max_mps2", amax)
        object.__setattr__(self, "dec_max_mps2", dmin)
        object.__setattr__(self, "df_target_speed", _pairs(*self.df_target_speed, "df_target_speed"))
        object.__setattr__(self, "df_velocity_drop", _pairs(*self.df_velocity_drop, "df_velocity_drop"))
        checks = (
            ("preview_distance_factor", self.preview_distance_factor, 0.0, True),
            ("df_scaling", self.df_scaling, None, False),
            ("df_offset", self.df_offset, None, False),
            ("lac_min_speed_mps", self.lac_min_speed_mps, 0.0, False),
            ("time_step_s", self.time_step_s, 0.0, True),
            ("drive_off_distance_m", self.drive_off_distance_m, 0.0, True),
            ("stop_time_step_s", self.stop_time_step_s, 0.0, True),
            ("braking_safety_margin_m", self.braking_safety_margin_m, 0.0, False),
            ("min_coast_speed_mps", self.min_coast_speed_mps, 0.0, False),
            ("no_recuperation_below_mps", self.no_recuperation_below_mps, 0.0, False),
            ("speed_grid_step_mps", self.speed_grid_step_mps, 0.0, True),
        )
        for name, val, lo, lo_open in checks:
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val):
                raise ConfigError(f"driver setting '{name}': expected a finite number, got {val!r}")
            if lo is not None and (val < lo or (lo_open and val <= lo)):
                raise ConfigError(f"driver setting '{name}': {val:g} must be {'>' if lo_open else '>='} {lo:g}")
        df_min = self.df_offset - abs(self.df_scaling)
        if self.look_ahead and df_min <= 0:
            raise ConfigError(f"driver settings 'df_offset' - |'df_scaling'| = {df_min:g}: the decision factor "
                              "must stay > 0")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_vacc(cls, limits: VectoAccelerationLimits, lac: VectoLookAhead | None = None,
                  **overrides) -> "VectoDriver":
        """Settings from a read ``.vacc`` file and a job's ``LAC`` block ``lac`` (None = VECTO's defaults);
        ``overrides`` replace fields (e.g. ``look_ahead=False``).

        Rows below 5 km/h other than the first are dropped, as VECTO's
        ``AccelerationCurveData`` does.
        """
        v = np.asarray(limits.speed_mps, dtype=float)
        keep = np.ones(v.size, dtype=bool)
        low = np.flatnonzero(v < 5.0 * MPS_PER_KMH)
        keep[low[1:]] = False
        kw = dict(acc_speed_mps=v[keep], acc_max_mps2=np.asarray(limits.max_acceleration_mps2)[keep],
                  dec_max_mps2=np.asarray(limits.max_deceleration_mps2)[keep], source=limits.source)
        if lac is not None:
            kw.update(look_ahead=bool(lac.enabled), preview_distance_factor=float(lac.preview_distance_factor),
                      df_offset=float(lac.df_offset), df_scaling=float(lac.df_scaling),
                      df_target_speed=(lac.df_target_speed.speed_mps, lac.df_target_speed.factor),
                      df_velocity_drop=(lac.df_velocity_drop.speed_mps, lac.df_velocity_drop.factor),
                      lac_min_speed_mps=float(lac.min_speed_mps))
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def from_job(cls, job: VectoJob, **overrides) -> "VectoDriver":
        """The driver of a VECTO job: its ``.vacc`` (VECTO's generic ``Truck.vacc`` when it names none) and LAC."""
        limits = job.acceleration_limits if job.acceleration_limits is not None else read_vacc(TRUCK_VACC_FILE)
        return cls.from_vacc(limits, job.look_ahead, **overrides)

    @classmethod
    def default(cls, **overrides) -> "VectoDriver":
        """VECTO's generic truck driver: ``Truck.vacc`` and the default look-ahead coasting (on)."""
        return cls.from_vacc(_truck_vacc(), None, **overrides)

    def as_dict(self) -> dict:
        """The settings as plain numbers (for ``Cycle.meta`` and reports)."""
        return asdict(self)


_TRUCK_VACC: list = []


def _truck_vacc() -> VectoAccelerationLimits:
    if not _TRUCK_VACC:
        _TRUCK_VACC.append(read_vacc(TRUCK_VACC_FILE))
    return _TRUCK_VACC[0]


# ---------------------------------------------------------------------------- small pure functions

def _find_index(xs, v: float) -> int:
    """VECTO's ``AccelerationCurveData.FindIndex``: right end of the segment used at ``v``."""
    if v < xs[0]:
        return 1
    for i, x in enumerate(xs):
        if x > v:
            return i if i > 0 else 1
    return len(xs) - 1


def acceleration_limits_mps2(settings: VectoDriver, speed_mps: float) -> tuple[float, float]:
    """``(a_max, a_min)`` of the ``.vacc`` table at a speed: linear, extrapolated. [m/s²]"""
    xs, amax, dmin = settings.acc_speed_mps, settings.acc_max_mps2, settings.dec_max_mps2
    i = _find_index(xs, speed_mps)
    w = (speed_mps - xs[i - 1]) / (xs[i] - xs[i - 1])
    return amax[i - 1] + w * (amax[i] - amax[i - 1]), dmin[i - 1] + w * (dmin[i] - dmin[i - 1])


def deceleration_distance_m(settings: VectoDriver, v1_mps: float, v2_mps: float) -> float:
    """Distance to slow from ``v1`` to ``v2`` at the ``.vacc`` deceleration curve (0 if ``v1 <= v2``). [m]

    Segment by segment as VECTO's ``ComputeDecelerationDistance``: constant
    deceleration ``(v2² − v1²)/(2a)``; linear ``a(v) = k v + d``: the exact
    solution of ``dv/dt = a(v)``, ``s = m/k (e^{kt} − 1) + b t`` with
    ``t = ln((k v2 + d)/(k v1 + d))/k``, ``m = v1 + d/k``, ``b = −d/k``.
    """
    if v1_mps <= v2_mps:
        return 0.0
    xs, dmin = settings.acc_speed_mps, settings.dec_max_mps2
    i1, i2 = _find_index(xs, v1_mps), _find_index(xs, v2_mps)
    dist = 0.0
    for i in range(i2, i1 + 1):
        lo = max(v2_mps, xs[i - 1])
        hi = min(v1_mps, xs[i])
        if i == 1 and v2_mps < xs[0]:
            lo = v2_mps  # below the table: the first segment extrapolated
        if i == len(xs) - 1 and v1_mps > xs[-1]:
            hi = v1_mps
        if hi <= lo:
            continue
        dl, dr = dmin[i - 1], dmin[i]
        if dl == dr:
            dist += (lo * lo - hi * hi) / (2.0 * dl)
            continue
        k = (dl - dr) / (xs[i - 1] - xs[i])
        d = dl - k * xs[i - 1]
        t = math.log((lo * k + d) / (hi * k + d)) / k
        m = hi + d / k
        dist += m / k * (math.exp(k * t) - 1.0) + (-d / k) * t
    return dist


def _lookup_held(curve, x: float) -> float:
    xs, ys = curve
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = _find_index(xs, x)
    return ys[i - 1] + (x - xs[i - 1]) / (xs[i] - xs[i - 1]) * (ys[i] - ys[i - 1])


def decision_factor(settings: VectoDriver, v_mps: float, v_target_mps: float) -> float:
    """LAC decision factor ``DF_offset − DF_scaling · DF_vel(v_t) · DF_vdrop(v − v_t)``. [-]"""
    return settings.df_offset - settings.df_scaling * _lookup_held(settings.df_target_speed, v_target_mps) * \
        _lookup_held(settings.df_velocity_drop, v_mps - v_target_mps)


def coasting_distance_m(settings: VectoDriver, v_mps: float, v_target_mps: float, height_drop_m: float,
                        resisting_force_n: float, lac_mass_kg: float) -> float:
    """Look-ahead coasting distance ``ΔE / (DF · F_c)`` (Driver_LAC.md). [m]

    ``ΔE = m g Δh_drop + m (v² − v_t²)/2`` with ``height_drop_m`` the current
    altitude minus the trigger's; ``resisting_force_n`` is ``F_c``.
    """
    de = lac_mass_kg * GRAVITY_MPS2 * height_drop_m + 0.5 * lac_mass_kg * (v_mps ** 2 - v_target_mps ** 2)
    return de / (decision_factor(settings, v_mps, v_target_mps) * resisting_force_n)


# ---------------------------------------------------------------------------- the profile, prepared once

@dataclass(frozen=True, eq=False)
class _Prepared:
    """A profile in the form the loop reads (all float64 / int32, contiguous)."""

    row_s: np.ndarray        # row distances [m]
    row_vt: np.ndarray       # effective target of the stretch from each row [m/s]
    row_h: np.ndarray        # altitude at each row (Δh = Δs · grade) [m]
    row_g: np.ndarray        # grade of each stretch [-]
    chg_s: np.ndarray        # rows where the target changes or the truck stops [m]
    chg_v: np.ndarray        # target there (0 at a stop) [m/s]
    chg_h: np.ndarray        # altitude there [m]
    chg_stop: np.ndarray     # 1 at a stop [-]
    chg_stand: np.ndarray    # standing time there [s]
    stand0_s: float          # standing time at the start [s]
    fingerprint: str


_PREPARED: "weakref.WeakKeyDictionary[VectoProfile, _Prepared]" = weakref.WeakKeyDictionary()


def _prepare(profile: VectoProfile) -> _Prepared:
    got = _PREPARED.get(profile)
    if got is not None:
        return got
    s = np.ascontiguousarray(profile.distance_m, dtype=float)
    n = s.size
    eff = profile.effective_target_mps()  # raises when every target is 0
    stop_row = np.asarray(profile.is_stop, dtype=bool).copy()
    stand = np.where(stop_row, profile.stop_s, 0.0).astype(float)
    vt = np.where(stop_row, 0.0, eff)  # the target a stop row announces
    vt[-1] = 0.0
    stop_row[-1] = True  # the truck ends at rest
    g = np.ascontiguousarray(profile.grade, dtype=float)
    h = profile_altitude_m(s, g)
    stand0 = float(stand[0]) if stop_row[0] and stand[0] > 0 else (1.0 if profile.target_speed_mps[0] == 0 else 0.0)
    # change points: every stop after the first row, and every row whose effective target differs from the row before
    idx = np.arange(1, n)
    chg = stop_row[1:] | (eff[1:] != eff[:-1])
    rows = idx[chg]
    fp = hashlib.sha1(b"".join(np.ascontiguousarray(a, dtype=float).tobytes()
                               for a in (s, profile.target_speed_mps, g, profile.stop_s))).hexdigest()
    prep = _Prepared(
        row_s=s, row_vt=np.ascontiguousarray(eff, dtype=float), row_h=np.ascontiguousarray(h), row_g=g,
        chg_s=np.ascontiguousarray(s[rows]), chg_v=np.ascontiguousarray(vt[rows]),
        chg_h=np.ascontiguousarray(h[rows]), chg_stop=np.ascontiguousarray(stop_row[rows], dtype=np.int32),
        chg_stand=np.ascontiguousarray(stand[rows]), stand0_s=stand0, fingerprint=fp)
    _PREPARED[profile] = prep
    return prep


# ---------------------------------------------------------------------------- the powertrain, tabulated

@dataclass(frozen=True, eq=False)
class ForceTables:
    """The powertrain callbacks tabulated for one profile (what the loop reads).

    Attributes
    ----------
    dv_mps
        Step of the speed grid (from 0). [m/s]
    max_traction_n, road_load_flat_n, drag_n, lac_loss_n
        On the speed grid: full-load force, road load at grade 0, coasting drag
        (coast force − road load) and the LAC driveline loss force. [N]
    g0, dg
        First grade and step of the grade grid. [-]
    grade_force_n
        ``road_load(0, g) − road_load(0, 0)`` on the grade grid. [N]
    mass_kg, lac_mass_kg
        Newton's-law mass and the LAC energy mass. [kg]
    max_speed_mps
        The truck's top speed (VECTO's ``MaxVehicleSpeed``): targets above it are
        driven at it; ``inf`` when the forces object gives none. [m/s]
    upshift_speeds_mps, downshift_speeds_mps, interruption_s
        The gearbox as the driver sees it (empty: no interruptions): accelerating
        through ``upshift_speeds_mps[i]`` in gear ``i`` shifts up and interrupts
        the traction for ``interruption_s``; below ``downshift_speeds_mps[i]`` the
        gear is ``i`` again. [m/s], [s]
    digest
        SHA-1 of everything above: equal digests drive identically.
    """

    dv_mps: float
    max_traction_n: np.ndarray
    road_load_flat_n: np.ndarray
    drag_n: np.ndarray
    lac_loss_n: np.ndarray
    g0: float
    dg: float
    grade_force_n: np.ndarray
    mass_kg: float
    lac_mass_kg: float
    max_speed_mps: float
    upshift_speeds_mps: tuple
    downshift_speeds_mps: tuple
    interruption_s: float
    digest: str


def _arr(f, what: str, v, g, label: str) -> np.ndarray:
    out = np.asarray(f(v, g), dtype=float)
    out = np.broadcast_to(out, np.broadcast(np.asarray(v), np.asarray(g)).shape).astype(float)
    bad = np.flatnonzero(~np.isfinite(out))
    if bad.size:
        vv = np.broadcast_to(v, out.shape).ravel()[bad[0]]
        gg = np.broadcast_to(g, out.shape).ravel()[bad[0]]
        raise CycleError(f"powertrain_forces.{what} returned {out.ravel()[bad[0]]} at {vv:g} m/s, grade {gg:g}; it "
                         "must be a finite force", label)
    return out


def force_tables(profile: VectoProfile, powertrain_forces: PowertrainForces,
                 settings: VectoDriver | None = None) -> ForceTables:
    """Tabulate the powertrain callbacks for a profile (vectorised, one call per callback and grid).

    Speed grid: 0 to 1.25 × the highest target + 2 m/s in steps of
    ``settings.speed_grid_step_mps``; grade grid: 129 points over the
    profile's grade range.  Checks that the road load splits into a speed and
    a grade part and that the full load and the coasting drag do not depend on
    the grade (the loop's assumptions).

    Raises
    ------
    CycleError
        A callback returns a non-finite value, a mass is not > 0, or an
        assumption above does not hold (naming the callback and the point).
    """
    settings = settings or VectoDriver.default()
    label = profile.source or profile.name
    pf = powertrain_forces
    for attr in ("max_traction_n", "coast_force_n", "road_load_n"):
        if not callable(getattr(pf, attr, None)):
            raise CycleError(f"powertrain_forces has no callable '{attr}(speed_mps, grade)'", label)
    mass = float(getattr(pf, "mass_kg", float("nan")))
    lac_mass = float(getattr(pf, "lac_mass_kg", mass))
    for name, m in (("mass_kg", mass), ("lac_mass_kg", lac_mass)):
        if not (math.isfinite(m) and m > 0):
            raise CycleError(f"powertrain_forces.{name} = {m!r}; it must be a mass > 0 kg", label)
    v_cap = float(getattr(pf, "max_speed_mps", math.inf))
    if not v_cap > 0:
        raise CycleError(f"powertrain_forces.max_speed_mps = {v_cap!r}; it must be a speed > 0 m/s", label)
    up, dn, t_int = _shift_hook(pf, label)
    v_top = 1.25 * float(np.max(profile.target_speed_mps)) + 2.0
    dv = float(settings.speed_grid_step_mps)
    nv = int(math.ceil(v_top / dv)) + 1
    v = np.arange(nv) * dv
    g_lo, g_hi = float(np.min(profile.grade)), float(np.max(profile.grade))
    if g_hi - g_lo < 1e-6:
        g_lo, g_hi = g_lo - 1e-3, g_hi + 1e-3
    ng = 129
    gg = np.linspace(g_lo, g_hi, ng)
    # one call per callback: the speed grid at grade 0, the grade grid at rest, probes of the loop's
    # assumptions (three speeds at grade 0 and on the steepest grades), the top speed
    probe_v = np.array([0.3, 0.7, 1.0]) * (v_top - 2.0) / 1.25
    npb = probe_v.size
    finite_cap = math.isfinite(v_cap) and v_cap < v[-1]
    vv = np.concatenate((v, np.zeros(ng), np.tile(probe_v, 3), [v_cap if finite_cap else 0.0]))
    gv = np.concatenate((np.zeros(nv), gg, np.zeros(npb), np.full(npb, g_lo), np.full(npb, g_hi), [0.0]))
    road_all = _arr(pf.road_load_n, "road_load_n", vv, gv, label)
    fmax_all = _arr(pf.max_traction_n, "max_traction_n", vv, gv, label)
    coast_all = _arr(pf.coast_force_n, "coast_force_n", vv, gv, label)
    i_g, i_p = nv, nv + ng
    road0, f_max = road_all[:nv], fmax_all[:nv].copy()
    base = float(road0[0])
    f_grade = road_all[i_g:i_p] - base
    drag = coast_all[:nv] - road0
    if finite_cap:  # targets are capped there: hold the top speed's full load above it
        f_max = np.where(v > v_cap, float(fmax_all[-1]), f_max)
    lac_fn = getattr(pf, "lac_loss_force_n", None)
    lac = _arr(lambda x, _g: lac_fn(x), "lac_loss_force_n", v, np.zeros(nv), label) if callable(lac_fn) else drag
    # the loop's assumptions, checked on exact callback values
    r0, fm0 = road_all[i_p:i_p + npb], fmax_all[i_p:i_p + npb]
    cd0 = coast_all[i_p:i_p + npb] - r0
    for j, gx in enumerate((g_lo, g_hi)):
        sl = slice(i_p + (j + 1) * npb, i_p + (j + 2) * npb)
        r = road_all[sl]
        rg = float(np.interp(gx, gg, road_all[i_g:i_p]))  # exact: gx is the first or last grid grade
        sep = r0 + (rg - base)
        worst = int(np.argmax(np.abs(r - sep)))
        if abs(r[worst] - sep[worst]) > 1e-6 * (1.0 + abs(r[worst])) + 1e-6:
            raise CycleError(f"powertrain_forces.road_load_n({probe_v[worst]:g}, {gx:g}) = {r[worst]:g} N is not "
                             f"road_load(v, 0) + road_load(0, g) - road_load(0, 0) = {sep[worst]:g} N; the VECTO "
                             "driver needs a road load that splits into a speed and a grade part", label)
        fm = fmax_all[sl]
        if np.max(np.abs(fm - fm0) - 1e-6 * (1.0 + np.abs(fm0))) > 0:
            raise CycleError(f"powertrain_forces.max_traction_n depends on the grade ({fm[0]:g} N at grade {gx:g} "
                             f"vs {fm0[0]:g} N at 0); the VECTO driver needs the full load of the best gear", label)
        cd = coast_all[sl] - r
        if np.max(np.abs(cd - cd0) - 1e-6 * (1.0 + np.abs(r))) > 1e-6:
            raise CycleError("powertrain_forces.coast_force_n - road_load_n depends on the grade; the VECTO driver "
                             "needs the driveline drag as a function of speed only", label)
    arrays = [np.ascontiguousarray(a, dtype=float) for a in (f_max, road0, drag, lac, f_grade)]
    h = hashlib.sha1()
    for a in arrays:
        h.update(a.tobytes())
    h.update(np.array([dv, gg[0], gg[1] - gg[0], mass, lac_mass, v_cap, t_int, *up, *dn]).tobytes())
    return ForceTables(dv_mps=dv, max_traction_n=arrays[0], road_load_flat_n=arrays[1], drag_n=arrays[2],
                       lac_loss_n=arrays[3], g0=float(gg[0]), dg=float(gg[1] - gg[0]), grade_force_n=arrays[4],
                       mass_kg=mass, lac_mass_kg=lac_mass, max_speed_mps=v_cap, upshift_speeds_mps=up,
                       downshift_speeds_mps=dn, interruption_s=t_int, digest=h.hexdigest())


def _shift_hook(pf, label: str) -> tuple[tuple, tuple, float]:
    """The optional gearbox hook of a forces object: (upshift speeds, downshift speeds, interruption time)."""
    up = getattr(pf, "upshift_speeds_mps", None)
    t_int = float(getattr(pf, "traction_interruption_s", 0.0) or 0.0)
    if up is None or len(up) == 0 or t_int == 0.0:
        return (), (), 0.0
    up = tuple(float(x) for x in up)
    dn = getattr(pf, "downshift_speeds_mps", None)
    dn = up if dn is None else tuple(float(x) for x in dn)
    if not (math.isfinite(t_int) and 0.0 < t_int <= 10.0):
        raise CycleError(f"powertrain_forces.traction_interruption_s = {t_int!r}; allowed (0, 10] s", label)
    if len(dn) != len(up) or not all(math.isfinite(x) and x > 0 for x in up + dn) or \
            any(b <= a for a, b in zip(up, up[1:])) or any(d > u for d, u in zip(dn, up)):
        raise CycleError(f"powertrain_forces.upshift_speeds_mps {up} / downshift_speeds_mps {dn}: need increasing "
                         "speeds > 0, one downshift speed <= its upshift speed per shift", label)
    return up, dn, t_int


# ---------------------------------------------------------------------------- the loop (Python form)

_DRIVE, _BRAKEMODE = 0, 1
_PH_COAST, _PH_BRAKE = 0, 1
_ACT_BRAKE, _ACT_COAST = 0, 1
_EPS = 1e-9
_MAX_RETRY = 40
# VECTO constants (Constants.SimulationSettings)
_LOWER_BOUND_DT_S = 0.25          # LowerBoundTimeInterval
_ACTION_TOL_M = 0.25              # DriverActionDistanceTolerance
_NEXT_TARGET_DISTANCE_M = 2.5     # BrakeNextTargetDistance
_STALL_SPEED_MPS = 1.0 / KMH_PER_MPS      # below this a truck at full load with a < 0 counts as stalled (optikit)

#: Error codes of the loop (C and Python).
_OK, _ERR_START, _ERR_STALL, _ERR_FULL, _ERR_STUCK = 0, 1, 2, 3, 4


class _Entry:
    __slots__ = ("j", "trig", "v", "action", "coast_start", "brake_start")

    def __init__(self, j, trig, v, action, coast_start, brake_start):
        self.j, self.trig, self.v, self.action = j, trig, v, action
        self.coast_start, self.brake_start = coast_start, brake_start

    @property
    def action_dist(self) -> float:
        return min(self.coast_start, self.brake_start)

    def copy(self) -> "_Entry":
        return _Entry(self.j, self.trig, self.v, self.action, self.coast_start, self.brake_start)

    def same(self, other) -> bool:
        return abs(self.trig - other.trig) < 1e-9 and abs(self.v - other.v) < 1e-9


def _lerp(tab, dx: float, x0: float, x: float) -> float:
    u = (x - x0) / dx
    n = len(tab)
    i = int(u) if u > 0 else 0
    if i > n - 2:
        i = n - 2
    w = u - i
    return tab[i] + w * (tab[i + 1] - tab[i])


class _PyLoop:
    """The driver loop in Python: the same algorithm as ``_driver_c.C_SOURCE``, statement for statement."""

    def __init__(self, prep: _Prepared, tab: ForceTables, st: VectoDriver, n_max: int):
        self.p, self.T, self.st = prep, tab, st
        self.row_s, self.row_vt, self.row_h, self.row_g = (a.tolist() for a in
                                                           (prep.row_s, prep.row_vt, prep.row_h, prep.row_g))
        self.chg_s, self.chg_v, self.chg_h = prep.chg_s.tolist(), prep.chg_v.tolist(), prep.chg_h.tolist()
        self.chg_stop, self.chg_stand = prep.chg_stop.tolist(), prep.chg_stand.tolist()
        self.fmax, self.road0, self.drag, self.lac = (a.tolist() for a in (
            tab.max_traction_n, tab.road_load_flat_n, tab.drag_n, tab.lac_loss_n))
        self.fgrade = tab.grade_force_n.tolist()
        self.up, self.dn = list(tab.upshift_speeds_mps), list(tab.downshift_speeds_mps)
        self.n_max = n_max
        self.t, self.s, self.v, self.act, self.grd = [], [], [], [], []
        self.err = (_OK, 0.0, 0.0)

    # --- lookups ---------------------------------------------------------
    def acc(self, v):
        return acceleration_limits_mps2(self.st, v)

    def decel(self, v1, v2):
        return deceleration_distance_m(self.st, v1, v2)

    def road(self, v1, v2, g):
        vr = math.sqrt(0.5 * (v1 * v1 + v2 * v2))
        return _lerp(self.road0, self.T.dv_mps, 0.0, vr) + _lerp(self.fgrade, self.T.dg, self.T.g0, g)

    def fmax_at(self, v1, v2):
        return _lerp(self.fmax, self.T.dv_mps, 0.0, 0.5 * (v1 + v2))

    def drag_at(self, v1, v2):
        return _lerp(self.drag, self.T.dv_mps, 0.0, 0.5 * (v1 + v2))

    def alt(self, s):
        k = self.k
        rs = self.row_s
        while k < len(rs) - 2 and rs[k + 1] <= s:
            k += 1
        return self.row_h[k] + (s - rs[k]) * self.row_g[k]

    def row_grade_at(self, s):
        k, rs = self.k, self.row_s
        while k < len(rs) - 1 and rs[k + 1] <= s:
            k += 1
        return self.row_g[k]

    def check_grade(self, ds, g):
        """The larger of the step gradient and the mean row grade of the step's ends (see the C form)."""
        return max(g, 0.5 * (self.row_grade_at(self.s_now) + self.row_grade_at(self.s_now + ds)))

    def step_grade(self, ds):
        return (self.alt(self.s_now + ds) - self.alt(self.s_now)) / ds if ds > 0 else self.row_g[self.k]

    @staticmethod
    def v_end(v, a, ds):
        d = v * v + 2.0 * a * ds
        return math.sqrt(d) if d > 0 else 0.0

    def compute_acc(self, ds, vt):
        v = self.v_now
        a = (vt * vt - v * v) / (2.0 * ds)
        amax, amin = self.acc(v)
        return min(max(a, amin), amax)

    def fl_margin(self, x, ds, g):
        v = self.v_now
        v2 = self.v_end(v, x, ds)
        return self.fmax_at(v, v2) - self.road(v, v2, g) - self.T.mass_kg * x

    def full_load(self, a, ds, g):
        """(a, limited): ``a``, or the acceleration at full load when ``a`` needs more (see the C form)."""
        if self.fl_margin(a, ds, g) >= 0.0:
            return a, False
        x = a
        for _ in range(4):
            x += self.fl_margin(x, ds, g) / self.T.mass_kg
        x = min(x, a)
        if self.fl_margin(x, ds, g) >= 0.0:
            return x, True
        lo = hi = x
        step = 0.5
        for _ in range(60):
            if self.fl_margin(lo, ds, g) >= 0.0:
                break
            lo = hi - step
            step *= 2.0
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            if self.fl_margin(mid, ds, g) >= 0.0:
                lo = mid
            else:
                hi = mid
        return lo, True

    def coast_acc(self, ds, g):
        v, m = self.v_now, self.T.mass_kg
        x = -(self.road(v, v, g) + self.drag_at(v, v)) / m
        for _ in range(3):
            v2 = self.v_end(v, x, ds)
            x = -(self.road(v, v2, g) + self.drag_at(v, v2)) / m
        return x

    def coast_dist(self, v, j):
        vt = self.chg_v[j]
        vr = math.sqrt(0.5 * (v * v + vt * vt))
        fc = _lerp(self.road0, self.T.dv_mps, 0.0, vr) + _lerp(self.lac, self.T.dv_mps, 0.0, v)
        return coasting_distance_m(self.st, v, vt, self.alt(self.s_now) - self.chg_h[j], fc, self.T.lac_mass_kg)

    # --- the strategy ------------------------------------------------------
    def entry(self, j, v):
        st = self.st
        trig, vt = self.chg_s[j], self.chg_v[j]
        d_b = self.decel(v, vt) + st.braking_safety_margin_m
        action = _ACT_BRAKE
        d_c = self.coast_dist(v, j) if st.look_ahead else -1.0
        if not st.look_ahead or d_c < 0:
            d_c = d_b
        elif v > st.lac_min_speed_mps:
            action = _ACT_COAST
        else:
            d_c = -1.0
        return _Entry(j, trig, vt, action, trig - d_c, trig - d_b)

    def lookahead(self, ds):
        st, v, s = self.st, self.v_now, self.s_now
        big = max(2.0 * ds, v * KMH_PER_MPS * st.preview_distance_factor, 1.2 * self.decel(v, 0.0) + ds)
        best_b = best_c = None
        j = self.ic
        while j < len(self.chg_s) and self.chg_s[j] <= s + big:
            if self.chg_v[j] < v:
                e = self.entry(j, v)
                if best_b is None or e.brake_start < best_b.brake_start:
                    best_b = e
                if best_c is None or e.coast_start < best_c.coast_start:
                    best_c = e
            if self.chg_stop[j]:
                break
            j += 1
        if best_b is None:
            return None
        return best_c if abs(best_b.trig - best_c.trig) < 1e-9 else best_b

    def update_next(self, ds):
        st, v = self.st, self.v_now
        e = self.lookahead(ds)
        n = self.nxt
        if n is None:
            self.nxt = e
            return
        if v > n.v:
            d_b = self.decel(v, n.v) + st.braking_safety_margin_m
            if n.action == _ACT_COAST:
                n.coast_start = n.trig - self.coast_dist(v, n.j)
                n.brake_start = n.trig - d_b
            else:
                n.brake_start = n.trig - d_b
                n.coast_start = math.inf
        if e is None:
            self.nxt = None
        elif e.same(n):
            if e.action != n.action and e.action_dist > self.s_now:
                self.nxt = e
        elif e.action_dist < n.action_dist:
            self.nxt = e

    def drive_step(self, ds, vt, check_next):
        """(kind, ...) of an accelerate/cruise request towards ``vt``."""
        st = self.st
        v, s = self.v_now, self.s_now
        g = self.step_grade(ds)
        gc = self.check_grade(ds, g)
        a = self.compute_acc(ds, vt)
        a, fl = self.full_load(a, ds, gc)
        if fl and v * v + 2.0 * a * ds <= 0.0:
            return ("error", _ERR_STALL if v > 0 else _ERR_START, g)
        n = self.nxt
        if check_next and n is not None and a > 0:
            v2 = self.v_end(v, a, ds)
            if v2 > n.v:
                nb = self.decel(v2, n.v) + st.braking_safety_margin_m
                if n.action == _ACT_COAST:
                    nc = self.coast_dist(v2, n.j)
                    nad, sf = (nb, 0.5) if nb > nc else (nc, 4.0)
                    ok = s + ds <= n.trig - nad + _ACTION_TOL_M * sf and s + ds <= n.trig - nb
                    newds = 0.5 * ds
                else:
                    ok = s + ds < n.trig - nb
                    newds = n.trig - nb - s - 0.5 * _ACTION_TOL_M
                if not ok and abs(newds - ds) > 1e-3:
                    if newds <= 1e-3:
                        newds = 0.5 * ds
                    v2n = self.v_end(v, a, newds)
                    dtn = 2.0 * newds / (v + v2n) if v + v2n > 0 else math.inf
                    if dtn < _LOWER_BOUND_DT_S:
                        a = self.compute_acc(ds, v)
                        a, fl = self.full_load(a, ds, gc)
                        if fl and v * v + 2.0 * a * ds <= 0.0:
                            return ("error", _ERR_STALL, g)
                    else:
                        return ("retry", newds)
        act = ACCELERATE if (a > 1e-9 or fl) else CRUISE
        up = self.up
        if up and self.gear < len(up) and a > 0:  # accelerating through an upshift: end there
            u = up[self.gear]
            if v < u <= self.v_end(v, a, ds):
                dsu = min((u * u - v * v) / (2.0 * a), ds)
                return ("step", a, act, dsu, self.step_grade(dsu), True)
        return ("step", a, act, ds, g)

    def roll_step(self, d_chg):
        """One step of a traction interruption (VECTO's Roll); see the C form.  Returns (a, ds, g, dt)."""
        v, m, dt = self.v_now, self.T.mass_kg, self.roll_left
        est = v * dt
        g = self.step_grade((est if est < d_chg else d_chg) if est > 1e-6 else 1e-6)
        a = -self.road(v, v, g) / m
        for _ in range(3):
            v2 = v + a * dt
            if v2 < 0:
                v2 = 0.0
            a = -self.road(v, v2, g) / m
        amax, amin = self.acc(v)
        if a < amin:
            a = amin
        vmax = max(self.row_vt[self.k], v)
        if a > 0 and v + a * dt > vmax:
            a = (vmax - v) / dt
        v2 = v + a * dt
        if v2 < 0:
            dt = -v / a
            v2 = 0.0
        ds = 0.5 * (v + v2) * dt
        if ds > d_chg:
            ds = d_chg
            v2 = self.v_end(v, a, ds)
            dt = 2.0 * ds / (v + v2)
        return a, ds, g, dt

    def brake_acc(self, ds, vt, td):
        """DrivingActionBrake: the deceleration towards ``vt`` (``td``: the distance to reach it, or None)."""
        v, s = self.v_now, self.s_now
        a = self.compute_acc(ds, vt)
        amax, amin = self.acc(v)
        if a == amin:
            v2 = self.v_end(v, a, ds)
            a2 = self.acc(v2)[1]
            an = min(a, a2)
            if v * v + 2.0 * an * ds >= 0.0:
                a = an
        if td is not None and td > s + 1e-12:
            a_req = (vt * vt - v * v) / (2.0 * (td - s))
            if a_req > a:
                a = a_req
        return a

    def brake_mode(self, ds):
        st = self.st
        b = self.brk
        v, s = self.v_now, self.s_now
        if 0.0 < v <= b.v:
            return self.drive_step(ds, b.v, False)
        if v <= 0.0:
            return ("creep",)
        b.brake_start = b.trig - (self.decel(v, b.v) + st.braking_safety_margin_m)
        if b.action == _ACT_BRAKE:
            self.phase = _PH_BRAKE
        if self.phase == _PH_COAST:
            e = self.lookahead(ds)
            if e is not None and abs(e.trig - b.trig) > 1e-9 and e.brake_start < b.brake_start:
                self.brk = b = e
            rem = b.brake_start - s
            if rem / v < _LOWER_BOUND_DT_S or s + _ACTION_TOL_M > b.brake_start:
                self.phase = _PH_BRAKE
            elif s + ds > b.brake_start:
                return ("retry", rem)
            if v < st.min_coast_speed_mps:
                self.phase = _PH_BRAKE
        g = self.step_grade(ds)
        if self.phase == _PH_COAST:
            a = self.coast_acc(ds, g)
            amax, amin = self.acc(v)
            if a > amax:
                a = amax
            if a < amin or v * v + 2.0 * a * ds < 0.0:
                a = self.brake_acc(ds, b.v, None)
                if b.brake_start - s <= _ACTION_TOL_M:
                    self.phase = _PH_BRAKE
                return ("step", a, BRAKE, ds, g)
            vmax = max(self.row_vt[self.k], v)
            if a >= 0.0 and self.v_end(v, a, ds) > vmax:
                return ("step", self.brake_acc(ds, v, None), BRAKE, ds, g)
            return ("step", a, COAST, ds, g)
        td = None
        if v < st.min_coast_speed_mps:
            td = b.trig
        elif b.v == 0.0:
            td = b.trig - st.braking_safety_margin_m
        return ("step", self.brake_acc(ds, b.v, td), BRAKE, ds, g)

    def strategy(self, ds):
        if self.mode == _BRAKEMODE:
            e = self.lookahead(ds)
            b = self.brk
            if e is not None and not e.same(b) and (e.action_dist <= b.action_dist or
                                                    self.s_now <= e.brake_start <= self.s_now + ds):
                self.brk = e
            if self.s_now >= self.brk.trig - 1e-3:
                self.mode = _DRIVE
                self.nxt = None
        if self.mode == _DRIVE:
            self.update_next(ds)
            n = self.nxt
            if n is not None:
                rem = n.action_dist - self.s_now
                est = rem / self.v_now if self.v_now > 0 else (math.inf if rem > 0 else -math.inf)
                if abs(rem) <= _ACTION_TOL_M or est < _LOWER_BOUND_DT_S:
                    self.mode = _BRAKEMODE
                    self.brk = n.copy()
                    self.phase = _PH_COAST
                elif self.s_now + ds > n.action_dist:
                    return ("retry", rem)
        if self.mode == _BRAKEMODE:
            return self.brake_mode(ds)
        return self.drive_step(ds, self.row_vt[self.k], True)

    # --- output ------------------------------------------------------------
    def emit(self, t, s, v, act, g):
        if len(self.t) >= self.n_max:
            raise OverflowError
        self.t.append(t)
        self.s.append(s)
        self.v.append(v)
        self.act.append(act)
        self.grd.append(g)

    def stand(self, dur):
        st = self.st
        left = dur
        while left > 1e-12:
            dt = st.stop_time_step_s if left > st.stop_time_step_s * 1.05 else left
            self.t_now += dt
            left -= dt
            self.emit(self.t_now, self.s_now, 0.0, HALT, self.row_g[self.k])

    def run(self):
        st = self.st
        rs, cs = self.row_s, self.chg_s
        n_rows, n_chg = len(rs), len(cs)
        self.k, self.ic = 0, 0
        self.s_now, self.v_now, self.t_now = rs[0], 0.0, 0.0
        self.mode, self.nxt, self.brk, self.phase = _DRIVE, None, None, _PH_COAST
        self.gear, self.roll_left = 0, 0.0
        up, dn = self.up, self.dn
        self.t.append(0.0)
        self.s.append(self.s_now)
        self.v.append(0.0)
        self.stand(self.p.stand0_s)
        s_end = rs[-1]
        while self.s_now < s_end - 1e-7:
            while self.k < n_rows - 2 and rs[self.k + 1] <= self.s_now + _EPS:
                self.k += 1
            while self.ic < n_chg - 1 and cs[self.ic] <= self.s_now + _EPS:
                self.ic += 1
            v = self.v_now
            ds = v * st.time_step_s if v > 0 else st.drive_off_distance_m
            d_chg = cs[self.ic] - self.s_now
            while self.gear > 0 and v < dn[self.gear - 1]:
                self.gear -= 1
            while self.gear < len(up) and v > up[self.gear] + 1e-9:
                self.gear += 1
            if self.roll_left > 1e-9 and v > 0.0:
                a, ds, g, dt_roll = self.roll_step(d_chg)
                d = v * v + 2.0 * a * ds
                v2 = math.sqrt(d) if d > 0 else 0.0
                self.roll_left -= dt_roll
                self.t_now += dt_roll
                s_new = self.s_now + ds
                if abs(s_new - cs[self.ic]) < 1e-7:
                    s_new = cs[self.ic]
                self.s_now, self.v_now = s_new, (v2 if v2 > 1e-9 else 0.0)
                self.emit(self.t_now, self.s_now, self.v_now, ROLL, g)
                if self.s_now >= cs[self.ic] - 1e-7 and self.chg_stop[self.ic]:
                    if self.v_now > 0.0:
                        self.v_now = 0.0
                        self.v[-1] = 0.0
                    while self.k < n_rows - 2 and rs[self.k + 1] <= self.s_now + _EPS:
                        self.k += 1
                    self.stand(self.chg_stand[self.ic])
                    self.mode, self.nxt, self.roll_left = _DRIVE, None, 0.0
                continue
            self.roll_left = 0.0
            if ds >= d_chg - _EPS or d_chg <= _NEXT_TARGET_DISTANCE_M or (
                    v > 0 and (d_chg - ds) / v < _LOWER_BOUND_DT_S):
                ds = d_chg
            res = None
            for _ in range(_MAX_RETRY):
                res = self.strategy(ds)
                if res[0] != "retry":
                    break
                nd = res[1]
                if not (1e-6 < nd < ds - 1e-9):
                    nd = 0.5 * ds if nd <= 1e-6 else ds
                    if nd == ds:
                        break
                ds = nd
            if res[0] == "retry":
                res = self.drive_step(ds, self.row_vt[self.k], False) if self.mode == _DRIVE else \
                    ("step", self.brake_acc(ds, self.brk.v, None), BRAKE, ds, self.step_grade(ds))
            if res[0] == "error":
                self.err = (res[1], self.s_now, res[2])
                return
            if res[0] == "creep":  # halted before the trigger: creep to the next row in two steps
                d = cs[self.ic] - self.s_now
                vp = min(1.0 / KMH_PER_MPS, math.sqrt(self.acc(0.0)[0] * d))
                g = self.step_grade(d)
                self.t_now += d / vp
                self.s_now += 0.5 * d
                self.emit(self.t_now, self.s_now, vp, ACCELERATE, g)
                self.t_now += d / vp
                self.s_now = cs[self.ic]
                self.v_now = 0.0
                self.emit(self.t_now, self.s_now, 0.0, BRAKE, g)
            else:
                _, a, act, ds, g = res[:5]
                shift = len(res) > 5 and res[5]
                d = v * v + 2.0 * a * ds
                if d < 0.0:  # the truck halts within ds
                    ds = -v * v / (2.0 * a)
                    v2 = 0.0
                else:
                    v2 = math.sqrt(d)
                if v + v2 <= 0.0:
                    self.err = (_ERR_STUCK, self.s_now, g)
                    return
                self.t_now += 2.0 * ds / (v + v2)
                s_new = self.s_now + ds
                if abs(s_new - cs[self.ic]) < 1e-7:
                    s_new = cs[self.ic]
                self.s_now, self.v_now = s_new, (v2 if v2 > 1e-9 else 0.0)
                self.emit(self.t_now, self.s_now, self.v_now, act, g)
                if shift:
                    self.gear += 1
                    self.roll_left = self.T.interruption_s
            if self.s_now >= cs[self.ic] - 1e-7 and self.chg_stop[self.ic]:
                if self.v_now > 0.0:  # pragma: no cover - the braking logic arrives at rest
                    self.v_now = 0.0
                    self.v[-1] = 0.0
                while self.k < n_rows - 2 and rs[self.k + 1] <= self.s_now + _EPS:
                    self.k += 1
                self.stand(self.chg_stand[self.ic])
                self.mode, self.nxt = _DRIVE, None


def _run_python(prep: _Prepared, tab: ForceTables, st: VectoDriver, n_max: int):
    loop = _PyLoop(prep, tab, st, n_max)
    try:
        loop.run()
    except OverflowError:
        return None
    return (np.array(loop.t), np.array(loop.s), np.array(loop.v), np.array(loop.act, dtype=np.int8),
            np.array(loop.grd), loop.err)


# ---------------------------------------------------------------------------- the loop (compiled)

class _CInput(ctypes.Structure):
    _fields_ = [(n, ctypes.c_void_p) for n in (
        "row_s", "row_vt", "row_h", "row_g", "chg_s", "chg_v", "chg_h", "chg_stop", "chg_stand",
        "acc_v", "acc_a", "acc_d", "dft_v", "dft_f", "dfd_v", "dfd_f",
        "fmax", "road0", "drag", "lac", "fgrade")] + [(n, ctypes.c_int) for n in (
            "n_rows", "n_chg", "n_acc", "n_dft", "n_dfd", "nv", "ng", "lac_on")] + [(n, ctypes.c_double) for n in (
                "dv", "g0", "dg", "mass", "mass_lac", "gravity", "stand0", "pdf", "df_off", "df_scale",
                "lac_vmin", "dt_target", "ds_driveoff", "stop_step", "margin", "v_min_coast")] + [
                    ("up_v", ctypes.c_void_p), ("dn_v", ctypes.c_void_p), ("n_up", ctypes.c_int),
                    ("t_int", ctypes.c_double)]


_LIB: list = []


def _library():
    if not _LIB:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            lib = _codegen.load_library(C_SOURCE, "vecto_driver")
        if lib is None:
            reasons = "; ".join(str(w.message) for w in caught) or "no library"
            warnings.warn(f"optikit: the VECTO driver runs its Python loop (same numbers, slower): {reasons}",
                          RuntimeWarning, stacklevel=3)
        else:
            fn = lib.vecto_drive
            fn.restype = ctypes.c_int
            fn.argtypes = [ctypes.POINTER(_CInput), ctypes.c_int] + [ctypes.c_void_p] * 5 + \
                [ctypes.POINTER(ctypes.c_double)]
        _LIB.append(lib)
    return _LIB[0]


def _run_c(lib, prep: _Prepared, tab: ForceTables, st: VectoDriver, n_max: int):
    keep = []

    def ptr(a, dtype=np.float64):
        a = np.ascontiguousarray(a, dtype=dtype)
        keep.append(a)
        return a.ctypes.data

    inp = _CInput(
        row_s=ptr(prep.row_s), row_vt=ptr(prep.row_vt), row_h=ptr(prep.row_h), row_g=ptr(prep.row_g),
        chg_s=ptr(prep.chg_s), chg_v=ptr(prep.chg_v), chg_h=ptr(prep.chg_h), chg_stop=ptr(prep.chg_stop, np.int32),
        chg_stand=ptr(prep.chg_stand), acc_v=ptr(st.acc_speed_mps), acc_a=ptr(st.acc_max_mps2),
        acc_d=ptr(st.dec_max_mps2), dft_v=ptr(st.df_target_speed[0]), dft_f=ptr(st.df_target_speed[1]),
        dfd_v=ptr(st.df_velocity_drop[0]), dfd_f=ptr(st.df_velocity_drop[1]), fmax=ptr(tab.max_traction_n),
        road0=ptr(tab.road_load_flat_n), drag=ptr(tab.drag_n), lac=ptr(tab.lac_loss_n),
        fgrade=ptr(tab.grade_force_n),
        n_rows=prep.row_s.size, n_chg=prep.chg_s.size, n_acc=len(st.acc_speed_mps),
        n_dft=len(st.df_target_speed[0]), n_dfd=len(st.df_velocity_drop[0]), nv=tab.max_traction_n.size,
        ng=tab.grade_force_n.size, lac_on=int(bool(st.look_ahead)),
        dv=tab.dv_mps, g0=tab.g0, dg=tab.dg, mass=tab.mass_kg, mass_lac=tab.lac_mass_kg, gravity=GRAVITY_MPS2,
        stand0=prep.stand0_s, pdf=st.preview_distance_factor, df_off=st.df_offset, df_scale=st.df_scaling,
        lac_vmin=st.lac_min_speed_mps, dt_target=st.time_step_s, ds_driveoff=st.drive_off_distance_m,
        stop_step=st.stop_time_step_s, margin=st.braking_safety_margin_m, v_min_coast=st.min_coast_speed_mps,
        up_v=ptr(tab.upshift_speeds_mps or (0.0,)), dn_v=ptr(tab.downshift_speeds_mps or (0.0,)),
        n_up=len(tab.upshift_speeds_mps), t_int=tab.interruption_s)
    t = np.empty(n_max)
    s = np.empty(n_max)
    v = np.empty(n_max)
    act = np.empty(n_max, dtype=np.int8)
    g = np.empty(n_max)
    err = (ctypes.c_double * 3)()
    n = lib.vecto_drive(ctypes.byref(inp), n_max, t.ctypes.data, s.ctypes.data, v.ctypes.data, act.ctypes.data,
                        g.ctypes.data, err)
    if n < 0:
        return None
    code = int(err[0])
    return t[:n].copy(), s[:n].copy(), v[:n].copy(), act[1:n].copy(), g[1:n].copy(), (code, err[1], err[2])


# ---------------------------------------------------------------------------- the public entry points

def _run(prep, tab, st, force_python=False):
    n_max = int(4.0 * (float(np.sum(np.diff(prep.row_s) / np.maximum(prep.row_vt[:-1], 0.5))) / st.time_step_s)
                + 2.0 * float(np.sum(prep.chg_stand) + prep.stand0_s) / st.stop_time_step_s + 40 * prep.chg_s.size
                + 1000)
    lib = None if force_python else _library()
    for _ in range(6):
        out = _run_c(lib, prep, tab, st, n_max) if lib is not None else _run_python(prep, tab, st, n_max)
        if out is not None:
            return out
        n_max *= 4
    raise CycleError("the VECTO driver did not reach the end of the profile (too many steps)")  # pragma: no cover


_RESULTS: "collections.OrderedDict[tuple, tuple]" = collections.OrderedDict()
_RESULTS_MAX = 32


def drive_tables(profile: VectoProfile, tables: ForceTables, settings: VectoDriver | None = None, *,
                 name: str | None = None, use_python: bool = False) -> Cycle:
    """:func:`drive` with the powertrain already tabulated by :func:`force_tables`.

    The trace of a (profile, tables digest, settings) triple is computed once
    per process and reused (a sweep whose points share a traction envelope
    converts the profile once).

    Parameters
    ----------
    use_python
        Run the Python form of the loop even when the compiled one is available
        (for tests).
    """
    settings = settings or VectoDriver.default()
    label = profile.source or profile.name
    prep = _prepare(profile)
    key = (prep.fingerprint, tables.digest, settings, bool(use_python))
    raw = _RESULTS.get(key)
    if raw is None:
        run_prep = prep
        if math.isfinite(tables.max_speed_mps):  # VECTO: min(MaxVehicleSpeed, target)
            run_prep = dataclasses.replace(prep, row_vt=np.minimum(prep.row_vt, tables.max_speed_mps),
                                           chg_v=np.minimum(prep.chg_v, tables.max_speed_mps))
        raw = _run(run_prep, tables, settings, force_python=use_python)
        _RESULTS[key] = raw
        while len(_RESULTS) > _RESULTS_MAX:
            _RESULTS.popitem(last=False)
    else:
        _RESULTS.move_to_end(key)
    t, s, v, act, g_step, (code, at_m, grade) = raw
    if code == _ERR_START:
        raise CycleError(f"the truck cannot start at {at_m:g} m on grade {grade * 100:.3g} %: its full load does not "
                         "exceed the road load at standstill", label)
    if code in (_ERR_STALL, _ERR_STUCK):
        raise CycleError(f"the truck stalls at {at_m:.0f} m on grade {grade * 100:.3g} %: its full load cannot hold "
                         "any speed there", label)
    row = np.clip(np.searchsorted(prep.row_s, s, side="right") - 1, 0, prep.row_s.size - 1)
    g_sample = profile.grade[row]
    motor_off = (act == COAST) | (act == ROLL) | ((act == BRAKE) & (v[:-1] < settings.no_recuperation_below_mps))
    meta = {
        "kind": "distance",
        "driver": "vecto",
        "profile_distance_m": profile.distance_m,
        "profile_target_speed_mps": profile.target_speed_mps,
        "profile_grade": profile.grade,
        "profile_stop_s": profile.stop_s,
        "profile_pto_cycle_flag": profile.pto_cycle_flag,
        "effective_target_speed_mps": prep.row_vt,
        "distance_at_sample_m": s,
        "driver_action": act,
        "driver_action_names": DRIVER_ACTIONS,
        "motor_off": motor_off,
        "motor_disengaged": act == ROLL,
        "step_grade": g_step,
        "driver_settings": settings.as_dict(),
        "force_tables_digest": tables.digest,
        "max_speed_mps": tables.max_speed_mps,
        "duration_exact_s": float(t[-1]),
        "time_at_target_s": profile.time_at_target_s(),
        "length_m": profile.length_m,
    }
    return Cycle(name=name or profile.name, time_s=t, speed_mps=v, grade=g_sample, source=profile.source, meta=meta)


def drive(profile: VectoProfile, powertrain_forces: PowertrainForces, settings: VectoDriver | None = None, *,
          name: str | None = None) -> Cycle:
    """Drive a distance-based profile as VECTO's driver does; return the time trace at VECTO's sampling.

    See the module docstring for the rules.

    Parameters
    ----------
    profile
        The checked profile (:func:`optikit.data.vecto.read_vecto_profile`).
    powertrain_forces
        The truck (:class:`PowertrainForces`).
    settings
        Driver settings; None = :meth:`VectoDriver.default` (VECTO's generic
        truck ``.vacc``, look-ahead coasting on).
    name
        Name of the trace; defaults to the profile's.

    Returns
    -------
    Cycle
        One sample per VECTO step.  ``meta`` holds the profile's arrays (as
        :func:`~optikit.data.vecto.profile_to_cycle` does), ``driver_action``
        (int8 per step, names in ``driver_action_names``), ``motor_off`` (bool
        per step), ``step_grade`` (per step), ``distance_at_sample_m``,
        ``duration_exact_s``, ``time_at_target_s``, ``driver_settings`` and the
        digest of the tabulated powertrain.

    Raises
    ------
    CycleError
        Bad callbacks (see :func:`force_tables`), or a truck that cannot start
        or stalls on a climb (naming the distance and the grade).
    """
    settings = settings or VectoDriver.default()
    return drive_tables(profile, force_tables(profile, powertrain_forces, settings), settings, name=name)


def driver_actions(cycle: Cycle) -> tuple[np.ndarray, np.ndarray] | None:
    """``(driver_action, motor_off)`` per step of a VECTO-driver cycle, aligned with ``cycle`` (None otherwise).

    A cycle shortened with :meth:`Cycle.head` keeps its first steps; the
    arrays are cut to its ``n_steps``.
    """
    act = cycle.meta.get("driver_action")
    if act is None or cycle.meta.get("driver") != "vecto":
        return None
    n = cycle.n_steps
    return np.asarray(act[:n]), np.asarray(cycle.meta["motor_off"][:n])
