"""Controllers that execute what the optimisers produce: a gear shift map and a
torque-split map.  Both the forward simulator and the backward model use them.

Shift map (two gears, 0 = first, 1 = second): thresholds on vehicle speed as
functions of the demanded acceleration (the reference acceleration of the
cycle), with hysteresis (downshift speed <= upshift speed), a minimum time in
gear, and a shift time during which traction is interrupted.

Split map (two motors): the front share of the demanded wheel torque and the
mode (0 = both motors, 1 = front only, 2 = rear only) tabulated over demanded
wheel force and vehicle speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from optikit.errors import ConfigError

__all__ = ["ShiftMap", "SplitMap", "MODE_BOTH", "MODE_FRONT", "MODE_REAR"]

MODE_BOTH, MODE_FRONT, MODE_REAR = 0, 1, 2


def _as_tuple(x) -> tuple[float, ...]:
    return tuple(float(v) for v in np.atleast_1d(np.asarray(x, dtype=float)))


@dataclass(frozen=True)
class ShiftMap:
    """Two-gear shift map.

    Attributes
    ----------
    accel_breakpoints_mps2
        Demanded-acceleration breakpoints, increasing (one value = constant map). [m/s²]
    upshift_speed_mps
        Speed above which first gear shifts up, per breakpoint. [m/s]
    downshift_speed_mps
        Speed below which second gear shifts down, per breakpoint, <= upshift. [m/s]
    min_time_in_gear_s
        No shift before this long in the current gear. [s]
    shift_time_s
        Traction is interrupted for this long at each shift. [s]
    """

    accel_breakpoints_mps2: tuple[float, ...] = (0.0,)
    upshift_speed_mps: tuple[float, ...] = (35.0 / 3.6,)
    downshift_speed_mps: tuple[float, ...] = (35.0 / 3.6,)
    min_time_in_gear_s: float = 0.0
    shift_time_s: float = 0.5
    name: str = "shift-map"

    def __post_init__(self):
        for f in ("accel_breakpoints_mps2", "upshift_speed_mps", "downshift_speed_mps"):
            object.__setattr__(self, f, _as_tuple(getattr(self, f)))
        self.validate()

    def validate(self, source: str | None = None) -> None:
        a, up, dn = self.accel_breakpoints_mps2, self.upshift_speed_mps, self.downshift_speed_mps
        if not (len(a) == len(up) == len(dn)) or len(a) == 0:
            raise ConfigError(f"shift map '{self.name}': breakpoints, upshift and downshift speeds need the same "
                              f"non-zero length, got {len(a)}, {len(up)}, {len(dn)}", source)
        if any(b <= c for c, b in zip(a, a[1:])):
            raise ConfigError(f"shift map '{self.name}': accel_breakpoints_mps2 must increase, got {a}", source)
        for i, (u, d) in enumerate(zip(up, dn)):
            if not (math.isfinite(u) and math.isfinite(d) and u >= 0 and d >= 0):
                raise ConfigError(f"shift map '{self.name}': speeds must be finite and >= 0 (breakpoint {i})", source)
            if d > u:
                raise ConfigError(
                    f"shift map '{self.name}': thresholds overlap at breakpoint {i} "
                    f"(a = {a[i]:g} m/s²): downshift {d * 3.6:.2f} km/h > upshift {u * 3.6:.2f} km/h", source)
        for f, lo in (("min_time_in_gear_s", 0.0), ("shift_time_s", 0.0)):
            v = getattr(self, f)
            if not (math.isfinite(v) and v >= lo):
                raise ConfigError(f"shift map '{self.name}': {f} = {v!r} must be >= {lo:g} s", source)

    @classmethod
    def thesis(cls) -> "ShiftMap":
        """The thesis's rule: shift at 35 km/h both ways (table 6.1), 0.5 s shifts."""
        return cls(name="thesis-35kmh")

    def thresholds(self, accel_mps2):
        """(upshift, downshift) speeds at the demanded acceleration (linear, held at the ends). [m/s]"""
        a = np.asarray(accel_mps2, dtype=float)
        up = np.interp(a, self.accel_breakpoints_mps2, self.upshift_speed_mps)
        dn = np.interp(a, self.accel_breakpoints_mps2, self.downshift_speed_mps)
        return up, dn

    def gear_sequence(self, speed_mps, accel_mps2, dt_s, gear0: int = 0) -> np.ndarray:
        """Gear at each step of a backward cycle when the map drives the gearbox.

        The gear of step ``k`` is decided from the speed and demanded
        acceleration of that step, with hysteresis and the minimum time in
        gear.  A sequential rule: written as a loop over steps because each
        decision depends on the previous gear (numpy has no scan).
        """
        v = np.asarray(speed_mps, dtype=float)
        up, dn = self.thresholds(accel_mps2)
        dt = np.broadcast_to(np.asarray(dt_s, dtype=float), v.shape)
        gears = np.empty(v.size, dtype=np.int8)
        g, t_in = int(gear0), math.inf
        for k in range(v.size):
            if t_in >= self.min_time_in_gear_s:
                if g == 0 and v[k] > up[k]:
                    g, t_in = 1, 0.0
                elif g == 1 and v[k] < dn[k]:
                    g, t_in = 0, 0.0
            gears[k] = g
            t_in += dt[k]
        return gears

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "accel_breakpoints_mps2": list(self.accel_breakpoints_mps2),
            "upshift_speed_kmh": [u * 3.6 for u in self.upshift_speed_mps],
            "downshift_speed_kmh": [d * 3.6 for d in self.downshift_speed_mps],
            "min_time_in_gear_s": self.min_time_in_gear_s,
            "shift_time_s": self.shift_time_s,
        }


@dataclass(frozen=True)
class SplitMap:
    """Torque-split map for a front and a rear motor.

    Attributes
    ----------
    force_breakpoints_n
        Demanded wheel-force breakpoints, increasing (negative = braking). [N]
    speed_breakpoints_mps
        Vehicle-speed breakpoints, increasing. [m/s]
    front_share
        Front share of the demanded wheel force, shape (n_force, n_speed), in [0, 1]. [-]
    mode
        0 both, 1 front only, 2 rear only; same shape (nearest breakpoint). [-]
    """

    force_breakpoints_n: tuple[float, ...] = (0.0,)
    speed_breakpoints_mps: tuple[float, ...] = (0.0,)
    front_share: tuple = ((0.5,),)
    mode: tuple = ((MODE_BOTH,),)
    name: str = "split-map"

    def __post_init__(self):
        object.__setattr__(self, "force_breakpoints_n", _as_tuple(self.force_breakpoints_n))
        object.__setattr__(self, "speed_breakpoints_mps", _as_tuple(self.speed_breakpoints_mps))
        object.__setattr__(self, "front_share", tuple(map(tuple, np.asarray(self.front_share, dtype=float))))
        object.__setattr__(self, "mode", tuple(map(tuple, np.asarray(self.mode, dtype=int))))
        self.validate()

    def validate(self, source: str | None = None) -> None:
        f, v = self.force_breakpoints_n, self.speed_breakpoints_mps
        s, m = np.asarray(self.front_share), np.asarray(self.mode)
        if s.shape != (len(f), len(v)) or m.shape != s.shape:
            raise ConfigError(f"split map '{self.name}': front_share and mode must have shape "
                              f"({len(f)}, {len(v)}), got {s.shape} and {m.shape}", source)
        for name, bp in (("force_breakpoints_n", f), ("speed_breakpoints_mps", v)):
            if any(b <= a for a, b in zip(bp, bp[1:])):
                raise ConfigError(f"split map '{self.name}': {name} must increase", source)
        if not np.all(np.isfinite(s)) or s.min() < 0.0 or s.max() > 1.0:
            i = np.unravel_index(np.nanargmax(np.abs(np.nan_to_num(s, nan=9) - 0.5)), s.shape)
            raise ConfigError(f"split map '{self.name}': front_share {s[i]!r} at {i} is outside [0, 1]", source)
        if not np.isin(m, (MODE_BOTH, MODE_FRONT, MODE_REAR)).all():
            raise ConfigError(f"split map '{self.name}': mode values must be 0 (both), 1 (front), 2 (rear)", source)

    @classmethod
    def equal(cls) -> "SplitMap":
        """The thesis's equal split: both motors on, 50 % each (section 6.2)."""
        return cls(name="equal-split")

    def lookup(self, force_n, speed_mps):
        """(front_share, front_on, rear_on) for demanded wheel force and speed (numpy).

        The share is interpolated bilinearly (held at the edges); the mode is
        taken at the nearest breakpoint and overrides the share (front only:
        1, rear only: 0).
        """
        from scipy.interpolate import RegularGridInterpolator

        f = np.asarray(force_n, dtype=float)
        v = np.asarray(speed_mps, dtype=float)
        fb, vb = np.asarray(self.force_breakpoints_n), np.asarray(self.speed_breakpoints_mps)
        fc = np.clip(f, fb[0], fb[-1])
        vc = np.clip(v, vb[0], vb[-1])
        s_tab = np.asarray(self.front_share)
        if len(fb) > 1 and len(vb) > 1:
            share = RegularGridInterpolator((fb, vb), s_tab)(np.stack([fc, vc], -1))
        elif len(fb) > 1:
            share = np.interp(fc, fb, s_tab[:, 0])
        elif len(vb) > 1:
            share = np.interp(vc, vb, s_tab[0, :])
        else:
            share = np.full(np.broadcast(fc, vc).shape, s_tab[0, 0])
        i = np.abs(fc[..., None] - fb).argmin(-1) if fb.size > 1 else np.zeros(fc.shape, int)
        j = np.abs(vc[..., None] - vb).argmin(-1) if vb.size > 1 else np.zeros(vc.shape, int)
        mode = np.asarray(self.mode)[i, j]
        share = np.where(mode == MODE_FRONT, 1.0, np.where(mode == MODE_REAR, 0.0, share))
        front_on = (mode != MODE_REAR).astype(float)
        rear_on = (mode != MODE_FRONT).astype(float)
        return share, front_on, rear_on

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "force_breakpoints_n": list(self.force_breakpoints_n),
            "speed_breakpoints_kmh": [v * 3.6 for v in self.speed_breakpoints_mps],
            "front_share": [list(r) for r in self.front_share],
            "mode": [list(r) for r in self.mode],
        }
