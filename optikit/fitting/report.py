"""Judging a set of loss constants against a map: figures, result object, error map, parameter file.

The figures are those of the thesis (section 3.2) and a few more:

* **match share**: the share of points whose model efficiency is within
  0.5 percentage points of the map's, ``|Δη| <= 0.5 pt`` (the thesis's "71.5 %
  perfect match", section 3.2.1);
* RMS and largest ``|Δη|``, in percentage points;
* R² of the motor losses (measured ``L`` against ``regressors @ k``,
  unweighted), the fit's own quantity.

``Δη = η_model - η_map``, so a positive error means the model is too
efficient (it under-estimates the losses).
"""

from __future__ import annotations

# Imports inside functions: matplotlib loads only when a figure is drawn.

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from optikit.components import motor as motor_c
from optikit.config import Motor, from_mapping
from optikit.errors import ConfigError, MapError
from optikit.fitting.maps import CONSTANT_NAMES, LossData

__all__ = [
    "MATCH_TOLERANCE_PTS",
    "THESIS_PSO_CONSTANTS",
    "FitResult",
    "error_pts",
    "evaluate",
    "make_result",
    "match_bands_w",
    "plot_error_map",
    "motor_toml",
    "write_motor_toml",
]

#: Tolerance of the match share, thesis section 3.2.1 ("difference in efficiency below 0.5 %"). [percentage points]
MATCH_TOLERANCE_PTS = 0.5
#: Guard so that a point exactly on the tolerance counts as a match despite rounding. [percentage points]
_MATCH_EPS_PTS = 1e-9
#: Largest default colour limit of the error map. [percentage points]
_PLOT_LIMIT_MAX_PTS = 10.0
#: The thesis's PSO result for the ELFA 200 kW motor on the DAF drive map (section 3.2.2).
THESIS_PSO_CONSTANTS = {"k_c": 0.001882, "k_h": 14.7255, "k_ed": 0.003641, "k_w": 1.7761e-5}


@dataclass(frozen=True)
class FitResult:
    """A fit of the loss constants of eq 3.9 to an efficiency map.

    Attributes
    ----------
    method
        ``"lsq"``, ``"pso"`` or ``"bnb"`` (:func:`optikit.fitting.pso.max_match_share`).
    status
        What the solver reports: ``"optimal"`` (a certified global optimum of
        the stated objective), ``"local"`` (a local one, after a polish),
        ``"max_iterations"`` (PSO: the iteration budget ran out; no
        certificate), ``"time_limit"`` (branch and bound stopped with a gap),
        ``"failed"``.
    success
        The solver returned constants that are usable.
    constants
        ``k_c`` [W/(N·m)²], ``k_h`` [W·s/rad], ``k_ed`` [W·s²/rad²], ``k_w`` [W·s³/rad³].
    match_share
        Share of points with ``|Δη| <= 0.5`` percentage points. [-]
    rms_error_pts, max_error_pts
        RMS and largest ``|Δη|``. [percentage points]
    r2_losses
        Coefficient of determination of the motor losses. [-]
    runtime_s
        Wall time of the solve (the map and its regressors were prepared before). [s]
    n_points, n_excluded
        Points fitted and rows left out. [-]
    excluded
        Rows left out, by reason. [-]
    kind
        ``"motor"`` or ``"drive"``.
    objective
        What was optimised, in words.
    objective_value
        Its value at the result (units as ``objective`` states).
    settings
        The method's settings (weights, polish, swarm, coefficients, seed, box).
    standard_errors
        Standard errors of the constants from the linearised least-squares
        covariance (``None`` for PSO); units as ``constants``.
    stats
        Solver statistics (iterations, evaluations, condition number, the
        PSO's best-cost history).
    notes
        Remarks, one line each.
    source
        The map file.
    efficiency_unit
        How the file gave efficiency.
    """

    method: str
    status: str
    success: bool
    constants: dict
    match_share: float
    rms_error_pts: float
    max_error_pts: float
    r2_losses: float
    runtime_s: float
    n_points: int
    n_excluded: int
    excluded: dict
    kind: str
    objective: str
    objective_value: float
    settings: dict = field(default_factory=dict)
    standard_errors: dict | None = None
    stats: dict = field(default_factory=dict)
    notes: tuple = ()
    source: str = ""
    efficiency_unit: str = ""

    @property
    def constants_array(self) -> np.ndarray:
        """``(k_c, k_h, k_ed, k_w)`` as an array. [SI]"""
        return np.array([self.constants[n] for n in CONSTANT_NAMES])

    def to_dict(self) -> dict:
        """Plain mapping (JSON-ready but for NaN) of every field."""
        d = dataclasses.asdict(self)
        d["notes"] = list(self.notes)
        return d

    def motor(self, base):
        """``base`` (a :class:`optikit.config.Motor`) with the fitted constants."""
        return dataclasses.replace(base, **{n: float(v) for n, v in self.constants.items()})


def error_pts(data: LossData, constants) -> np.ndarray:
    """``Δη = η_model - η_map`` at every point. [percentage points]"""
    return 100.0 * (data.model_efficiency(constants) - data.efficiency)


def evaluate(data: LossData, constants, tolerance_pts: float = MATCH_TOLERANCE_PTS) -> dict:
    """Match share, RMS and largest efficiency error, R² of the losses for ``constants``.

    Parameters
    ----------
    data
        The map's regression.
    constants
        ``(k_c, k_h, k_ed, k_w)``. [SI]
    tolerance_pts
        Match tolerance. [percentage points]

    Returns
    -------
    dict with ``match_share`` [-], ``rms_error_pts``, ``max_error_pts``
    [percentage points], ``r2_losses`` [-].
    """
    e = error_pts(data, constants)
    y = data.motor_loss_w
    res = y - data.model_motor_loss_w(constants)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    return {
        "match_share": float(np.mean(np.abs(e) <= tolerance_pts + _MATCH_EPS_PTS)),
        "rms_error_pts": float(np.sqrt(np.mean(e**2))),
        "max_error_pts": float(np.max(np.abs(e))),
        "r2_losses": float(1.0 - np.sum(res**2) / ss_tot) if ss_tot > 0 else math.nan,
    }


def match_bands_w(data: LossData, tolerance_pts: float = MATCH_TOLERANCE_PTS) -> tuple[np.ndarray, np.ndarray]:
    """Interval ``[lo, hi]`` of *motor* loss within which each point matches (``|Δη| <= tolerance``). [W]

    Motoring ``P/(η+δ) - P <= L_tot <= P/(η-δ) - P`` (no upper end when
    ``η <= δ``), generating ``P (1-η-δ) <= L_tot <= P (1-η+δ)``, with
    ``δ = tolerance_pts / 100`` (plus the same rounding guard as
    :func:`evaluate`) and ``L_tot = L_motor + L_inv``.  The equivalence is
    exact, so a match count needs one matrix product and two comparisons.
    """
    d = (tolerance_pts + _MATCH_EPS_PTS) / 100.0
    p, eta, l_inv = data.power_w, data.efficiency, data.inverter_loss_w
    with np.errstate(divide="ignore", invalid="ignore"):
        lo = np.where(data.motoring, p / (eta + d) - p, p * (1.0 - eta - d)) - l_inv
        hi_m = np.where(eta - d > 0, p / (eta - d) - p, np.inf)
        hi = np.where(data.motoring, hi_m, p * (1.0 - eta + d)) - l_inv
    return lo, hi


def make_result(data: LossData, constants, *, method: str, status: str, success: bool, runtime_s: float,
                objective: str, objective_value: float, settings: dict | None = None,
                standard_errors=None, stats: dict | None = None, notes: tuple = ()) -> FitResult:
    """Assemble a :class:`FitResult`, computing its figures with :func:`evaluate`."""
    k = np.asarray(constants, dtype=float)
    figures = evaluate(data, k)
    emap = data.emap
    se = None if standard_errors is None else {n: float(v) for n, v in zip(CONSTANT_NAMES, standard_errors)}
    return FitResult(
        method=method, status=status, success=success,
        constants={n: float(v) for n, v in zip(CONSTANT_NAMES, k)},
        runtime_s=float(runtime_s), n_points=data.n_points, n_excluded=emap.n_excluded,
        excluded=dict(emap.excluded), kind=data.kind, objective=objective, objective_value=float(objective_value),
        settings=dict(settings or {}), standard_errors=se, stats=dict(stats or {}),
        notes=tuple(emap.notes) + tuple(notes), source=emap.source, efficiency_unit=emap.efficiency_unit,
        **figures,
    )


# --------------------------------------------------------------------------
# Error map (thesis fig 3.4)
# --------------------------------------------------------------------------

def plot_error_map(data: LossData, constants, path: str | Path | None = None, title: str | None = None,
                   limit_pts: float | None = None):
    """Contour plot of ``Δη`` over speed and torque, with the ±0.5-point match band (thesis fig 3.4).

    Uses :class:`matplotlib.figure.Figure` directly (no pyplot), so it works
    with any backend and in threads.  Triangles whose centroid lies beyond the
    motor's envelope are masked.

    Parameters
    ----------
    data
        The map's regression.
    constants
        ``(k_c, k_h, k_ed, k_w)``. [SI]
    path
        Write a PNG (or any format matplotlib knows by the suffix) here.
    title
        Figure title; by default the match share and RMS error.
    limit_pts
        Colour scale ±limit; by default the 98th percentile of ``|Δη|``, kept
        within 1 to 10 points (larger errors saturate). [percentage points]

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib.tri as mtri
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    k = np.asarray(constants, dtype=float)
    e = error_pts(data, k)
    x = data.emap.speed_rpm
    y = data.torque_nm
    fig = Figure(figsize=(7.5, 5.5), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    lim = float(limit_pts) if limit_pts else float(np.clip(np.percentile(np.abs(e), 98), 2 * MATCH_TOLERANCE_PTS,
                                                             _PLOT_LIMIT_MAX_PTS))
    tri = mtri.Triangulation(x, y)
    xc = x[tri.triangles].mean(axis=1)
    yc = y[tri.triangles].mean(axis=1)
    wc = xc * (2 * math.pi / 60)
    motor = data.motor
    outside = np.where(yc > 0, yc > np.asarray(motor_c.max_torque_nm(motor, wc)) * 1.001,
                       -yc > np.asarray(motor_c.regen_torque_limit_nm(motor, wc)) * 1.001)
    tri.set_mask(outside)
    levels = np.linspace(-lim, lim, 21)
    cs = ax.tricontourf(tri, np.clip(e, -lim, lim), levels=levels, cmap="RdBu_r", extend="both")
    ax.tricontour(tri, e, levels=[-MATCH_TOLERANCE_PTS, MATCH_TOLERANCE_PTS], colors="k", linewidths=0.8,
                  linestyles="solid")
    ax.plot(x, y, ".", ms=1.5, color="0.3")
    cb = fig.colorbar(cs, ax=ax)
    cb.set_label("η_model − η_map [percentage points]")
    ax.set_xlabel("speed [rpm]")
    ax.set_ylabel("torque [N·m]")
    figures = evaluate(data, k)
    ax.set_title(title or (f"{data.kind} map fit: {100 * figures['match_share']:.1f} % within ±0.5 pt (black), "
                           f"RMS {figures['rms_error_pts']:.2f} pt"), fontsize=9)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path)
    return fig


# --------------------------------------------------------------------------
# Motor parameter file
# --------------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v))
    return json.dumps(str(v), ensure_ascii=False)


def motor_toml(base, result: FitResult, name: str | None = None) -> str:
    """Text of a motor parameter file: ``base`` with the fitted constants, and a ``[sources]`` table.

    The result is checked by building a :class:`optikit.config.Motor` from it
    (so the constants are within the fields' allowed ranges); it loads with
    ``load_param_set("motor", path)``.

    Raises
    ------
    MapError
        When a fitted constant lies outside its field's allowed range.
    """

    motor = result.motor(base)
    values = {f.name: getattr(motor, f.name) for f in dataclasses.fields(Motor) if f.init}
    values["name"] = name or f"{base.name}-fit"
    try:
        from_mapping(Motor, values, result.source, section="motor")
    except ConfigError as exc:
        raise MapError(f"fitted constants cannot form a motor parameter set: {exc.bare_message}",
                       result.source) from None
    lines = [
        f"# {values['name']}: envelope of motor '{base.name}', loss constants (eq 3.9) fitted by optikit fit-losses",
        f"# to {result.source} ({result.kind} map, {result.n_points} points, method {result.method}); "
        f"match share {100 * result.match_share:.2f} % within 0.5 pt, RMS {result.rms_error_pts:.3f} pt.",
    ]
    nested = {k: v for k, v in values.items() if dataclasses.is_dataclass(v)}  # the thermal rating
    lines += [f"{k} = {_toml_value(v)}" for k, v in values.items() if k not in nested]
    for k, v in nested.items():
        lines += ["", f"[{k}]"] + [f"{f.name} = {_toml_value(getattr(v, f.name))}" for f in dataclasses.fields(v)]
    lines += [
        "",
        "[sources]",
        f"envelope = {_toml_value(f'as motor parameter set {base.name!r}')}",
        "loss_constants = " + _toml_value(
            f"optikit fit-losses on {result.source}: {result.objective}; status {result.status}"),
    ]
    return "\n".join(lines) + "\n"


def write_motor_toml(path: str | Path, base, result: FitResult, name: str | None = None) -> Path:
    """Write :func:`motor_toml` to ``path`` and return it."""
    p = Path(path)
    p.write_text(motor_toml(base, result, name=name), encoding="utf-8")
    return p
