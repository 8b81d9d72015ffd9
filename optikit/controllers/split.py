"""Torque-split map for two motors: the front share of the demanded wheel force and the mode
(0 = both motors, 1 = front only, 2 = rear only), tabulated over demanded wheel force and speed.

Evaluated numerically (:meth:`SplitMap.lookup`) for the backward model and as
expressions (:meth:`SplitMap.lookup_expr`: floats, numpy arrays and CasADi
symbols; the table values may be symbols, see :meth:`SplitMap.parameter_vector`)
for the forward simulator's compiled step; the nearest-breakpoint rule of the
mode uses cell indicators with boundaries half-way between breakpoints (ties
go to the lower breakpoint, as ``argmin``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from optikit.controllers.common import as_tuple, nearest_indicators, pwl_weights, read_fields
from optikit.errors import ConfigError
from optikit.nonsmooth import fabs, where_positive
from optikit.units import KMH_PER_MPS, MPS_PER_KMH

__all__ = ["SplitMap", "MODE_BOTH", "MODE_FRONT", "MODE_REAR"]

MODE_BOTH, MODE_FRONT, MODE_REAR = 0, 1, 2


def _is(value, target):
    """1 where ``value`` equals the integer code ``target`` (codes are whole numbers), else 0."""
    return where_positive(0.5 - fabs(value - target), 1.0, 0.0)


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
        object.__setattr__(self, "force_breakpoints_n", as_tuple(self.force_breakpoints_n))
        object.__setattr__(self, "speed_breakpoints_mps", as_tuple(self.speed_breakpoints_mps))
        share = np.atleast_2d(np.asarray(self.front_share, dtype=float))
        object.__setattr__(self, "front_share", tuple(tuple(float(x) for x in r) for r in share))
        m = np.atleast_2d(np.asarray(self.mode, dtype=float))
        if not np.all(np.isfinite(m) & (m == np.round(m))):
            raise ConfigError(f"split map '{self.name}': mode values must be 0 (both), 1 (front), 2 (rear), "
                              f"got {m.tolist()}")
        object.__setattr__(self, "mode", tuple(tuple(int(x) for x in r) for r in m))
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
            i, j = (int(k) for k in np.unravel_index(np.nanargmax(np.abs(np.nan_to_num(s, nan=9) - 0.5)), s.shape))
            raise ConfigError(f"split map '{self.name}': front_share {float(s[i, j]):g} at row {i}, column {j} "
                              f"(force {f[i]:g} N, speed {v[j] * KMH_PER_MPS:g} km/h) is outside [0, 1]", source)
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
        from scipy.interpolate import RegularGridInterpolator  # scipy loads only when a split map is looked up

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

    @property
    def shape(self) -> tuple[int, int]:
        """(number of force breakpoints, number of speed breakpoints)."""
        return len(self.force_breakpoints_n), len(self.speed_breakpoints_mps)

    def parameter_vector(self) -> np.ndarray:
        """The map as one vector: force and speed breakpoints, shares and modes (row-major).

        See :meth:`unpack`; SI units (N, m/s).
        """
        return np.array([*self.force_breakpoints_n, *self.speed_breakpoints_mps,
                         *np.asarray(self.front_share, dtype=float).ravel(),
                         *np.asarray(self.mode, dtype=float).ravel()])

    @staticmethod
    def unpack(vec, shape: tuple[int, int]) -> dict:
        """Split a :meth:`parameter_vector` (numbers or a CasADi vector) into its fields."""
        nf, nv = shape
        o = nf + nv
        return {"force": [vec[i] for i in range(nf)], "speed": [vec[nf + j] for j in range(nv)],
                "share": [[vec[o + i * nv + j] for j in range(nv)] for i in range(nf)],
                "mode": [[vec[o + nf * nv + i * nv + j] for j in range(nv)] for i in range(nf)]}

    def lookup_expr(self, force_n, speed_mps, vec=None):
        """(front_share, front_on, rear_on) as expressions; the same rule as :meth:`lookup`.

        Parameters
        ----------
        force_n
            Demanded wheel force (float, array or CasADi symbol). [N]
        speed_mps
            Vehicle speed. [m/s]
        vec
            The map's :meth:`parameter_vector`, possibly symbolic; default this map's values.
        """
        f = self.unpack(self.parameter_vector() if vec is None else vec, self.shape)
        wf, wv = pwl_weights(force_n, f["force"]), pwl_weights(speed_mps, f["speed"])
        nf_, nv_ = nearest_indicators(force_n, f["force"]), nearest_indicators(speed_mps, f["speed"])
        share = 0.0 * force_n
        is_front = 0.0 * force_n
        is_rear = 0.0 * force_n
        for i in range(len(wf)):
            for j in range(len(wv)):
                share = share + wf[i] * wv[j] * f["share"][i][j]
                cell = nf_[i] * nv_[j]
                is_front = is_front + cell * _is(f["mode"][i][j], MODE_FRONT)
                is_rear = is_rear + cell * _is(f["mode"][i][j], MODE_REAR)
        share = is_front + (1.0 - is_front - is_rear) * share  # front only: 1, rear only: 0
        return share, 1.0 - is_rear, 1.0 - is_front

    @classmethod
    def from_dict(cls, data: dict, source: str | None = None) -> "SplitMap":
        """Build from the keys of :meth:`to_dict` (speeds in km/h), checking every key and value."""
        return cls(**read_fields(data, source, "split_map", {
            "name": ("name", str, None),
            "force_breakpoints_n": ("force_breakpoints_n", list, None),
            "speed_breakpoints_kmh": ("speed_breakpoints_mps", list, MPS_PER_KMH),
            "front_share": ("front_share", "table", None),
            "mode": ("mode", "table", None),
        }))

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "force_breakpoints_n": list(self.force_breakpoints_n),
            "speed_breakpoints_kmh": [v * KMH_PER_MPS for v in self.speed_breakpoints_mps],
            "front_share": [list(r) for r in self.front_share],
            "mode": [list(r) for r in self.mode],
        }
