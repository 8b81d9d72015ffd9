"""Efficiency maps of a motor or a motor drive, and what they say about the losses.

Two file formats are read (one header line, comma separated, UTF-8 with or
without BOM, ``#`` comment lines ignored):

* **long form**: columns ``speed_rpm, torque_nm, efficiency``, one operating
  point per row, motoring (torque > 0) and generating (torque < 0) points
  alike.  Efficiency is a fraction in (0, 1] or a percentage in (0, 100]; the
  unit is detected from the median (> 1 means percent) and reported.
* **VECTO normalised map**: columns ``speed_norm, torque_norm, pel_norm`` (and
  the informational ``efficiency_derived``, which may be blank), with
  ``speed_norm = n / n_rated``, ``torque_norm = T / T_rated`` and
  ``pel_norm = P_el / (T_rated ω_rated)`` (see ``optikit/data/PROVENANCE.md``
  §5a).  It is scaled with a rated speed and torque; ``P_el`` includes the
  inverter, so such a map is a *drive* map.

Bad input raises :class:`optikit.errors.MapError` with one line naming the file,
the row or column, the value and what is allowed: an unknown or missing
column, a value that is not a finite number, a negative speed, an efficiency
outside its range, a duplicated operating point, too few usable points.  Rows
are numbered as lines of a file without comment lines (header = row 1).

Points that carry no information are *excluded and counted*, not errors:
zero speed or zero torque (efficiency undefined; such rows are not checked
for duplicates: the VECTO file repeats a ``0, 0`` row), generating points of a
VECTO map with no net electrical output (efficiency <= 0), and, once a motor is
known (:func:`restrict_to_envelope`), points beyond its speed and torque
envelope.

:func:`loss_data` turns a map into the linear regression of section 3.2:
the measured motor loss at each point and the four regressors of eq 3.9 (with
the current-based copper term of section 4.4), built by calling
:func:`optikit.components.motor.losses_w` itself with unit constants, so the
physics is written once.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from optikit.io import read_numeric_csv

from optikit.errors import MapError, did_you_mean
from optikit.components import inverter as inverter_c, motor as motor_c
from optikit.components.efficiency import conversion_efficiency

__all__ = [
    "EfficiencyMap",
    "LossData",
    "LONG_COLUMNS",
    "VECTO_COLUMNS",
    "CONSTANT_NAMES",
    "read_efficiency_map",
    "read_long_map",
    "read_vecto_map",
    "restrict_to_envelope",
    "loss_data",
    "efficiency_from_losses",
    "synthetic_map",
]

#: Columns of the long-form map.
LONG_COLUMNS = ("speed_rpm", "torque_nm", "efficiency")
#: Columns of the VECTO normalised map (``efficiency_derived`` is informational and may be blank).
VECTO_COLUMNS = ("speed_norm", "torque_norm", "pel_norm", "efficiency_derived")
#: The loss constants of eq 3.9, in the order of the regressor columns.
CONSTANT_NAMES = ("k_c", "k_h", "k_ed", "k_w")

_RPM_TO_RAD_S = 2.0 * math.pi / 60.0
#: Relative tolerance on the envelope: a point on its boundary, rounded as a file writes it, is inside. [-]
ENVELOPE_RTOL = 1e-3


@dataclass(frozen=True, eq=False)
class EfficiencyMap:
    """Operating points of an efficiency map, SI inside but for the speed.

    Attributes
    ----------
    speed_rpm
        Speed of each point, > 0. [rpm]
    torque_nm
        Torque of each point, > 0 motoring, < 0 generating, never 0. [N·m]
    efficiency
        Efficiency as a fraction in (0, 1]. [-]
    row
        Row of each point in the file (header = row 1), for messages. [-]
    source
        The file it came from.
    file_format
        ``"long"``, ``"vecto"`` or ``"synthetic"`` (:func:`synthetic_map`).
    efficiency_unit
        How the file gave efficiency: ``"fraction"``, ``"percent"`` or
        ``"pel_norm"`` (derived from the normalised electrical power). [-]
    excluded
        Number of rows left out, by reason. [-]
    notes
        What was assumed or detected while reading, one line each.
    rated_speed_rpm, rated_torque_nm
        Scaling of a VECTO map (``None`` for a long-form map). [rpm], [N·m]
    """

    speed_rpm: np.ndarray
    torque_nm: np.ndarray
    efficiency: np.ndarray
    row: np.ndarray
    source: str = ""
    file_format: str = "long"
    efficiency_unit: str = "fraction"
    excluded: dict = field(default_factory=dict)
    notes: tuple = ()
    rated_speed_rpm: float | None = None
    rated_torque_nm: float | None = None

    def __post_init__(self):
        for attr in ("speed_rpm", "torque_nm", "efficiency", "row"):
            arr = np.ascontiguousarray(np.asarray(getattr(self, attr), dtype=float if attr != "row" else int))
            arr.setflags(write=False)
            object.__setattr__(self, attr, arr)

    @property
    def n_points(self) -> int:
        """Number of usable points. [-]"""
        return int(self.speed_rpm.size)

    @property
    def n_excluded(self) -> int:
        """Number of rows left out, all reasons together. [-]"""
        return int(sum(self.excluded.values()))

    @property
    def omega_rad_s(self) -> np.ndarray:
        """Speed of each point. [rad/s]"""
        return self.speed_rpm * _RPM_TO_RAD_S

    def subset(self, keep: np.ndarray, reason: str | None = None, note: str | None = None) -> "EfficiencyMap":
        """The map with only the points where ``keep`` is true; the others are counted under ``reason``."""
        keep = np.asarray(keep, dtype=bool)
        excluded = dict(self.excluded)
        n_out = int((~keep).sum())
        if reason is not None and n_out:
            excluded[reason] = excluded.get(reason, 0) + n_out
        notes = self.notes + ((note,) if note and n_out else ())
        return dataclasses.replace(
            self,
            speed_rpm=self.speed_rpm[keep],
            torque_nm=self.torque_nm[keep],
            efficiency=self.efficiency[keep],
            row=self.row[keep],
            excluded=excluded,
            notes=notes,
        )


# --------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------

def _read_table(path, allowed: tuple[str, ...], required: tuple[str, ...], blank_ok: tuple[str, ...] = ()):
    """Read a numeric CSV: (columns dict, row numbers, label).

    :func:`optikit.io.read_numeric_csv` raising :class:`MapError`; the columns in
    ``blank_ok`` may hold blank cells (read as NaN; informational, never used).
    """
    header, out, label = read_numeric_csv(path, allowed, MapError, required=required, blank_ok=blank_ok)
    cols = {h: out[:, j] for j, h in enumerate(header)}
    return cols, np.arange(2, out.shape[0] + 2), label


def _header(path) -> list[str]:
    """The column names of a CSV file, or [] when unreadable (the reader then says why)."""
    try:
        text = Path(path).read_bytes().decode("utf-8-sig")
    except (OSError, UnicodeDecodeError):
        return []
    for ln in text.splitlines():
        if ln.strip() and not ln.lstrip().startswith("#"):
            return [h.strip() for h in next(csv.reader([ln]))]
    return []


def _check_duplicates(speed: np.ndarray, torque: np.ndarray, rows: np.ndarray, names: tuple[str, str], label: str):
    """Raise on the first repeated (speed, torque) pair, naming both rows."""
    first: dict[tuple[float, float], int] = {}
    for s, t, r in zip(speed.tolist(), torque.tolist(), rows.tolist()):
        key = (s, t)
        if key in first:
            raise MapError(
                f"row {r}: duplicate point ({names[0]} {s:g}, {names[1]} {t:g}), first given in row {first[key]}",
                label,
            )
        first[key] = r


def _check_speed(speed: np.ndarray, rows: np.ndarray, name: str, label: str):
    neg = np.flatnonzero(speed < 0)
    if neg.size:
        i = int(neg[0])
        raise MapError(f"row {rows[i]}, column '{name}': {speed[i]:g} is negative; allowed >= 0", label)


def read_long_map(path: str | Path) -> EfficiencyMap:
    """Read a long-form map ``speed_rpm, torque_nm, efficiency``.

    Parameters
    ----------
    path
        CSV file.

    Returns
    -------
    EfficiencyMap
        Efficiency as a fraction; ``efficiency_unit`` says what the file held.

    Raises
    ------
    MapError
        For an unknown or missing column, a value that is not a finite number,
        a negative speed, an efficiency outside (0, 1] (fraction) or (0, 100]
        (percent), a duplicated (speed, torque) point; each naming the row or
        column.
    """
    cols, rows, label = _read_table(path, LONG_COLUMNS, LONG_COLUMNS)
    speed, torque, eff = cols["speed_rpm"], cols["torque_nm"], cols["efficiency"]
    _check_speed(speed, rows, "speed_rpm", label)
    # Zero speed or torque: no power, efficiency undefined whatever the file says (excluded, counted).
    defined = (speed > 0) & (torque != 0)
    _check_duplicates(speed[defined], torque[defined], rows[defined], ("speed_rpm", "torque_nm"), label)
    percent = bool(np.median(eff[defined]) > 1.0) if defined.any() else False
    hi = 100.0 if percent else 1.0
    unit = "percent" if percent else "fraction"
    bad = np.flatnonzero(defined & ~((eff > 0) & (eff <= hi)))
    if bad.size:
        i = int(bad[0])
        allowed = "(0, 100] %" if percent else "(0, 1] (fraction; the file was read as fractions)"
        raise MapError(f"row {rows[i]}, column 'efficiency': {eff[i]:g} is outside the allowed {allowed}", label)
    m = EfficiencyMap(
        speed_rpm=speed, torque_nm=torque, efficiency=eff / hi, row=rows, source=label, file_format="long",
        efficiency_unit=unit,
        notes=(f"efficiency read as {'percent (median > 1)' if percent else 'fraction (median <= 1)'}",),
    )
    return m.subset(defined, "zero speed or torque (efficiency undefined)")


def read_vecto_map(path: str | Path, rated_speed_rpm: float, rated_torque_nm: float) -> EfficiencyMap:
    """Read a VECTO normalised map and scale it to a rated point.

    ``n = speed_norm n_rated``, ``T = torque_norm T_rated`` and
    ``P_el = pel_norm T_rated ω_rated``; the efficiency is ``T ω / P_el``
    motoring and ``P_el / (T ω)`` generating, computed from ``pel_norm`` at
    full precision (``efficiency_derived`` is ignored).

    Parameters
    ----------
    path
        CSV file with ``speed_norm, torque_norm, pel_norm`` (and optionally
        ``efficiency_derived``).
    rated_speed_rpm
        Rated speed n_rated. [rpm]
    rated_torque_nm
        Rated torque T_rated. [N·m]

    Raises
    ------
    MapError
        As :func:`read_long_map`, and for an efficiency above 1 (electrical
        power below the mechanical power when motoring, above it when
        generating) or a non-positive rating.
    """
    label = str(path)
    for name, val in (("rated speed", rated_speed_rpm), ("rated torque", rated_torque_nm)):
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise MapError(f"{name} {val!r} for scaling the VECTO map must be a number > 0", label)
    cols, rows, label = _read_table(path, VECTO_COLUMNS, VECTO_COLUMNS[:3], blank_ok=("efficiency_derived",))
    sn, tn, pn = cols["speed_norm"], cols["torque_norm"], cols["pel_norm"]
    _check_speed(sn, rows, "speed_norm", label)
    defined = (sn > 0) & (tn != 0)
    _check_duplicates(sn[defined], tn[defined], rows[defined], ("speed_norm", "torque_norm"), label)
    omega_rated = rated_speed_rpm * _RPM_TO_RAD_S
    speed = sn * rated_speed_rpm
    torque = tn * rated_torque_nm
    p_mech = tn * sn  # normalised T ω
    with np.errstate(divide="ignore", invalid="ignore"):
        eff = np.where(tn > 0, p_mech / pn, pn / p_mech)
    # Motoring needs 0 < η <= 1; generating η <= 1 (η <= 0 is excluded below, not an error).
    valid = (eff <= 1.0) & ((tn < 0) | (eff > 0))
    over = np.flatnonzero(defined & ~valid)
    if over.size:
        i = int(over[0])
        what = "motoring" if tn[i] > 0 else "generating"
        raise MapError(
            f"row {rows[i]}, column 'pel_norm': {pn[i]:g} gives {what} efficiency {eff[i]:g} outside the "
            f"allowed (0, 1] at speed_norm {sn[i]:g}, torque_norm {tn[i]:g}", label)
    eff = np.where(defined, eff, 1.0)  # placeholders for rows excluded below
    m = EfficiencyMap(
        speed_rpm=speed, torque_nm=torque, efficiency=np.where(eff > 0, eff, 1.0), row=rows, source=label,
        file_format="vecto", efficiency_unit="pel_norm",
        notes=(f"VECTO normalised map scaled with n_rated {rated_speed_rpm:.6g} rpm, T_rated "
               f"{rated_torque_nm:.6g} N·m (P_rated {rated_torque_nm * omega_rated / 1e3:.6g} kW)",),
        rated_speed_rpm=float(rated_speed_rpm), rated_torque_nm=float(rated_torque_nm),
    )
    m = m.subset(defined, "zero speed or torque (efficiency undefined)")
    return m.subset(
        (m.torque_nm > 0) | (eff[defined] > 0),
        "generating with no net electrical output (efficiency <= 0)",
    )


def read_efficiency_map(path: str | Path, rated_speed_rpm: float | None = None,
                        rated_torque_nm: float | None = None) -> EfficiencyMap:
    """Read a long-form or VECTO normalised map, telling them apart by the header.

    Parameters
    ----------
    path
        CSV file.
    rated_speed_rpm, rated_torque_nm
        Scaling of a VECTO map (required for one, ignored otherwise). [rpm], [N·m]
    """
    header = _header(path)
    if any(h in ("speed_norm", "torque_norm", "pel_norm") for h in header):
        if rated_speed_rpm is None or rated_torque_nm is None:
            raise MapError("a VECTO normalised map needs a rated speed and torque to scale it", str(path))
        return read_vecto_map(path, rated_speed_rpm, rated_torque_nm)
    return read_long_map(path)


def restrict_to_envelope(emap: EfficiencyMap, motor) -> EfficiencyMap:
    """Exclude (and count) the points beyond the motor's speed and torque envelope.

    Inside means ``n <= n_max`` and ``-T_regen(ω) <= T <= T_max(ω)`` of
    :mod:`optikit.components.motor`, with a relative tolerance of
    :data:`ENVELOPE_RTOL` (0.1 %) so that a point on the boundary, rounded as
    a file writes it, is inside.
    """

    w = emap.omega_rad_s
    t = emap.torque_nm
    tol = 1.0 + ENVELOPE_RTOL
    inside = emap.speed_rpm <= motor.max_speed_rpm * tol
    t_max = np.asarray(motor_c.max_torque_nm(motor, w), dtype=float)
    t_gen = np.asarray(motor_c.regen_torque_limit_nm(motor, w), dtype=float)
    inside &= np.where(t > 0, t <= t_max * tol, -t <= t_gen * tol)
    return emap.subset(inside, f"beyond the envelope of motor '{motor.name}'")


# --------------------------------------------------------------------------
# The regression
# --------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class LossData:
    """An efficiency map as a linear regression for the loss constants (eq 3.9).

    The measured motor loss is ``L = T ω (1/η - 1) - L_inv`` motoring and
    ``L = |T| ω (1 - η) - L_inv`` generating, with ``L_inv`` the inverter
    model's loss for a drive map (zero for a motor map); the model's is
    ``regressors @ k`` with ``k = (k_c, k_h, k_ed, k_w)``.

    Attributes
    ----------
    emap
        The map after every exclusion.
    kind
        ``"motor"`` or ``"drive"``.
    motor, inverter
        The parameter sets used (inverter ``None`` for a motor map).
    omega_rad_s, torque_nm
        Operating points. [rad/s], [N·m]
    power_w
        Mechanical power magnitude ``|T| ω``. [W]
    motoring
        True where T > 0. [-]
    efficiency
        Efficiency from the map (motor or drive, as ``kind``). [-]
    regressors
        ``(n, 4)``: ``(k_T I)²``, ``ω``, ``ω²``, ``ω³``. [N²·m²], [rad/s], [rad²/s²], [rad³/s³]
    inverter_loss_w
        Inverter loss of the inverter model (zeros for a motor map). [W]
    motor_loss_w
        Measured motor loss, the regression target. [W]
    """

    emap: EfficiencyMap
    kind: str
    motor: object
    inverter: object
    omega_rad_s: np.ndarray
    torque_nm: np.ndarray
    power_w: np.ndarray
    motoring: np.ndarray
    efficiency: np.ndarray
    regressors: np.ndarray
    inverter_loss_w: np.ndarray
    motor_loss_w: np.ndarray

    @property
    def n_points(self) -> int:
        """Number of points in the regression. [-]"""
        return int(self.power_w.size)

    @property
    def total_loss_w(self) -> np.ndarray:
        """Measured total loss (motor + inverter for a drive map). [W]"""
        return self.motor_loss_w + self.inverter_loss_w

    def model_motor_loss_w(self, constants) -> np.ndarray:
        """Motor loss of the model, ``regressors @ k``; ``constants`` (4,) or (4, m) for m candidates. [W]"""
        return self.regressors @ np.asarray(constants, dtype=float)

    def model_efficiency(self, constants) -> np.ndarray:
        """Efficiency of the model at every point (eqs 3.10, 3.11, times the inverter's for a drive). [-]

        ``constants`` of shape (4,) gives (n,), of shape (4, m) gives (n, m).
        """
        k = np.asarray(constants, dtype=float)
        loss = self.model_motor_loss_w(k)
        if k.ndim == 2:
            return efficiency_from_losses(self.power_w[:, None], loss + self.inverter_loss_w[:, None],
                                          self.motoring[:, None])
        return efficiency_from_losses(self.power_w, loss + self.inverter_loss_w, self.motoring)


def efficiency_from_losses(power_w, loss_w, motoring):
    """Efficiency from mechanical power magnitude and total loss. [-]

    ``P / (P + L)`` motoring (eq 3.10), ``(P - L) / P`` generating (eq 3.11).
    For a drive map ``L`` holds the inverter loss too, which makes these the
    products ``η_m η_inv`` of section 3.2.1.
    """

    return conversion_efficiency(power_w, loss_w, motoring)


def _regressor_columns(motor, torque_nm, omega_rad_s) -> np.ndarray:
    """Regressors of eq 3.9 from the motor model itself: column j is the loss with constant j = 1, others 0."""

    cols = []
    for name in CONSTANT_NAMES:
        unit = dataclasses.replace(motor, **{n: (1.0 if n == name else 0.0) for n in CONSTANT_NAMES})
        cols.append(np.asarray(motor_c.losses_w(unit, torque_nm, omega_rad_s)["total"], dtype=float))
    return np.column_stack(cols)


def loss_data(emap: EfficiencyMap, motor, inverter=None, kind: str = "motor") -> LossData:
    """Build the regression of a map for a motor (and inverter for a drive map).

    Points beyond the motor's envelope are excluded and counted first.

    Parameters
    ----------
    emap
        The map.
    motor
        :class:`optikit.config.Motor`; its envelope, torque constant and rated
        voltage (flux-weakening copper term) are used, its loss constants not.
    inverter
        :class:`optikit.config.Inverter`, required for ``kind="drive"``.
    kind
        ``"motor"`` (the map is the motor's) or ``"drive"`` (motor + inverter:
        the inverter model's losses are taken out, section 3.2.1).

    Raises
    ------
    MapError
        When fewer usable points than loss constants remain.
    """

    if kind not in ("motor", "drive"):
        raise MapError(f"kind '{kind}' is not one of motor, drive{did_you_mean(kind, ('motor', 'drive'))}",
                       emap.source)
    if kind == "drive" and inverter is None:
        raise MapError("a drive map needs an inverter model", emap.source)
    emap = restrict_to_envelope(emap, motor)
    n_min = len(CONSTANT_NAMES)
    if emap.n_points < n_min:
        reasons = "; ".join(f"{k}: {v}" for k, v in emap.excluded.items()) or "none excluded"
        raise MapError(
            f"only {emap.n_points} usable point(s), need at least {n_min} (one per loss constant); "
            f"excluded {emap.n_excluded} ({reasons})", emap.source)
    w = emap.omega_rad_s
    t = emap.torque_nm
    p = np.abs(t) * w
    motoring = t > 0
    eta = emap.efficiency
    with np.errstate(divide="ignore"):
        total = np.where(motoring, p * (1.0 / eta - 1.0), p * (1.0 - eta))
    if kind == "drive":
        i = motor_c.current_a(motor, t, w)
        l_inv = np.asarray(inverter_c.losses_w(inverter, motor, i, w, t)["total"], dtype=float)
    else:
        l_inv = np.zeros_like(p)
    return LossData(
        emap=emap, kind=kind, motor=motor, inverter=inverter if kind == "drive" else None,
        omega_rad_s=w, torque_nm=t, power_w=p, motoring=motoring, efficiency=eta,
        regressors=_regressor_columns(motor, t, w), inverter_loss_w=l_inv, motor_loss_w=total - l_inv,
    )


def synthetic_map(motor, inverter=None, speeds_rpm=None, torque_fractions=None, noise_pts: float = 0.0,
                  seed: int = 0, source: str = "synthetic") -> EfficiencyMap:
    """A map computed from a motor's own loss constants (and an inverter's), for round trips and benchmarks.

    Points: every speed in ``speeds_rpm`` times every fraction of the motoring
    envelope ``T_max(ω)`` and of the generating limit ``T_regen(ω)``.
    Efficiency by :func:`optikit.components.motor.losses_w` (and
    :func:`optikit.components.inverter.losses_w` for a drive map) through
    :func:`efficiency_from_losses`, plus Gaussian noise if asked.  Points whose
    efficiency falls outside (0, 1] are left out and counted.

    Parameters
    ----------
    motor
        :class:`optikit.config.Motor`; its constants are the truth.
    inverter
        :class:`optikit.config.Inverter` for a drive map, ``None`` for a motor map.
    speeds_rpm
        Speeds; default 40 evenly spaced up to the maximum speed, zero left out. [rpm]
    torque_fractions
        Fractions of the envelope torque; default 25 log-spaced from 0.01 to 1. [-]
    noise_pts
        Standard deviation of the noise added to efficiency. [percentage points]
    seed
        Seed of the noise. [-]
    source
        Label of the map.
    """

    n = np.asarray(speeds_rpm if speeds_rpm is not None
                   else np.linspace(motor.max_speed_rpm / 40, motor.max_speed_rpm, 40), dtype=float)
    f = np.asarray(torque_fractions if torque_fractions is not None else np.geomspace(0.01, 1.0, 25), dtype=float)
    nn, ff = np.meshgrid(n, f, indexing="ij")
    w = nn.ravel() * _RPM_TO_RAD_S
    fr = ff.ravel()
    speed = np.concatenate([nn.ravel(), nn.ravel()])
    w2 = np.concatenate([w, w])
    torque = np.concatenate([fr * np.asarray(motor_c.max_torque_nm(motor, w)),
                             -fr * np.asarray(motor_c.regen_torque_limit_nm(motor, w))])
    ml = motor_c.losses_w(motor, torque, w2)
    loss = np.asarray(ml["total"], dtype=float)
    if inverter is not None:
        loss = loss + np.asarray(inverter_c.losses_w(inverter, motor, ml["current_a"], w2, torque)["total"])
    eta = efficiency_from_losses(np.abs(torque) * w2, loss, torque > 0)
    if noise_pts:
        eta = eta + np.random.default_rng(seed).normal(0.0, noise_pts / 100.0, eta.size)
    kind = "drive" if inverter is not None else "motor"
    m = EfficiencyMap(speed_rpm=speed, torque_nm=torque, efficiency=np.where((eta > 0) & (eta <= 1), eta, 1.0),
                      row=np.arange(2, speed.size + 2), source=source, file_format="synthetic",
                      notes=(f"synthetic {kind} map of motor '{motor.name}' with {noise_pts:g}-point noise "
                             f"(seed {seed})",))
    return m.subset((eta > 0) & (eta <= 1), "synthetic efficiency outside (0, 1]")
