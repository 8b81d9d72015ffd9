"""What every optimisation problem shares: the result object, the design
requirements and the objective over a weighted set of cycles.

Requirements (``[study]`` keys, defaults from thesis table 2.1 / issue 5):

==========================  =========  ==========================================
key                         default    meaning
==========================  =========  ==========================================
``top_speed_kmh``           85         reachable on the flat ...
``top_speed_mass_kg``       25 000     ... at this mass
``gradeability_pct``        12         start-up gradeability ...
``gradeability_mass_kg``    37 000     ... at this mass (GCM)
``ratio_min``/``ratio_max`` 2.0/15.0   bounds of every ratio
==========================  =========  ==========================================

Both requirements are closed-form in the ratio: the top speed needs
``ω(v_top) <= ω_max`` and ``F_env(v_top) >= F_road(v_top, 0)``; start-up
gradeability needs ``T_max GR η / r_w >= F_road(0, grade)`` (the envelope at
standstill is ``T_max``).  :func:`requirement_margins` evaluates them (on floats
or CasADi symbols) so problems can impose them as constraints and name the
binding one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from optikit.components import motor as motor_c, transmission, vehicle
from optikit.config import Problem
from optikit.errors import ConfigError, did_you_mean

__all__ = ["Requirements", "OptimisationResult", "requirement_margins", "STATUSES"]

STATUSES = ("optimal", "infeasible", "iteration-limit", "failed", "nan")


@dataclass(frozen=True)
class Requirements:
    """Design requirements every optimum must meet."""

    top_speed_kmh: float = 85.0
    top_speed_mass_kg: float = 25000.0
    gradeability_pct: float = 12.0
    gradeability_mass_kg: float = 37000.0
    ratio_min: float = 2.0
    ratio_max: float = 15.0

    KEYS = ("top_speed_kmh", "top_speed_mass_kg", "gradeability_pct", "gradeability_mass_kg", "ratio_min",
            "ratio_max")

    @classmethod
    def from_study(cls, study: dict, source: str | None = None) -> "Requirements":
        """Read the requirement keys of a ``[study]`` table (other keys are left to the study)."""
        kw = {}
        limits = {"top_speed_kmh": (0.0, 300.0), "top_speed_mass_kg": (1.0, 100000.0),
                  "gradeability_pct": (0.0, 60.0), "gradeability_mass_kg": (1.0, 100000.0),
                  "ratio_min": (0.1, 100.0), "ratio_max": (0.1, 100.0)}
        for k in cls.KEYS:
            if k in study:
                v = study[k]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ConfigError(f"field 'study.{k}': expected a number, got {v!r}", source)
                lo, hi = limits[k]
                if not (lo <= v <= hi):
                    raise ConfigError(f"field 'study.{k}': {v:g} is outside the allowed [{lo:g}, {hi:g}]", source)
                kw[k] = float(v)
        req = cls(**kw)
        if req.ratio_min > req.ratio_max:
            raise ConfigError(f"study bounds: ratio_min {req.ratio_min:g} > ratio_max {req.ratio_max:g}", source)
        return req

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.KEYS}


def requirement_margins(problem: Problem, req: Requirements, axles) -> dict[str, Any]:
    """Margins of the requirements for a set of driven axles (>= 0 means met).

    Parameters
    ----------
    problem
        Truck and powertrain efficiency.
    req
        The requirements.
    axles
        For the top speed: ``[(motor, ratio), ...]`` of the axles that drive at
        top speed (e.g. the second gear of a two-speed box); for gradeability
        the same list is used unless given as ``{"top": [...], "grade": [...]}``.
        Ratios and motors' fields may be CasADi symbols.

    Returns
    -------
    dict with ``top_speed_overspeed_rad_s`` (ω_max − ω at v_top, the worst axle),
    ``top_speed_force_n`` (envelope force − road load at v_top),
    ``gradeability_force_n`` (start-up envelope force − road load on the grade).
    """
    if isinstance(axles, dict):
        top, grade = axles["top"], axles["grade"]
    else:
        top = grade = axles
    t = problem.truck
    eta = problem.powertrain.gearbox_efficiency
    v_top = req.top_speed_kmh / 3.6
    f_road_top = vehicle.road_load_force_n(t, v_top, 0.0, req.top_speed_mass_kg)
    over = None
    f_top = 0.0
    for m, gr in top:
        w = transmission.motor_speed_rad_s(v_top, gr, t.wheel_radius_m)
        margin = m.max_speed_rad_s - w
        over = margin if over is None else _min(over, margin)
        f_top = f_top + motor_c.max_torque_nm(m, w) * gr * eta / t.wheel_radius_m
    g = req.gradeability_pct / 100.0
    f_road_grade = vehicle.road_load_force_n(t, 0.0, g, req.gradeability_mass_kg)
    f_start = 0.0
    for m, gr in grade:
        f_start = f_start + m.max_torque_nm * gr * eta / t.wheel_radius_m
    return {
        "top_speed_overspeed_rad_s": over,
        "top_speed_force_n": f_top - f_road_top,
        "gradeability_force_n": f_start - f_road_grade,
    }


def _min(a, b):
    from optikit.nonsmooth import fmin

    return fmin(a, b)


def binding_requirement(margins: dict[str, float], tol: float = 1e-6) -> str | None:
    """Name of the first violated (or, if none, None) requirement margin."""
    worst = None
    for k, v in margins.items():
        v = float(v)
        if v < -tol and (worst is None or v < margins[worst]):
            worst = k
    return worst


@dataclass
class OptimisationResult:
    """Outcome of an optimisation study.

    Attributes
    ----------
    study
        The study kind ('gear-ratio', 'two-speed', 'torque-split', 'sizing').
    status
        One of :data:`STATUSES`; only 'optimal' carries an optimum.
    design
        The design variables at the optimum (or the last iterate, see ``last_iterate``).
    objective_kwh_per_km
        Battery energy per km at the optimum (weighted over the cycles); ``None`` unless optimal.
    baseline
        The problem's own design and its energy per km, for comparison.
    binding
        The binding (or violated) requirement or constraint, by name.
    solver_stats, timings_s
        What the solvers reported; wall-clock times by phase.
    """

    study: str
    status: str
    design: dict = field(default_factory=dict)
    objective_kwh_per_km: float | None = None
    baseline: dict = field(default_factory=dict)
    binding: str | None = None
    message: str = ""
    constraint_activity: dict = field(default_factory=dict)
    solver_stats: dict = field(default_factory=dict)
    timings_s: dict = field(default_factory=dict)
    last_iterate: dict | None = None
    extra: dict = field(default_factory=dict)
    validation: dict | None = None
    run_dir: str | None = None

    def __post_init__(self):
        if self.status not in STATUSES:
            raise ValueError(f"unknown status {self.status!r}")
        if self.status != "optimal":
            self.objective_kwh_per_km = None

    @property
    def success(self) -> bool:
        return self.status == "optimal"

    def to_dict(self) -> dict:
        return {
            "study": self.study,
            "status": self.status,
            "success": self.success,
            "design": self.design,
            "objective_kwh_per_km": self.objective_kwh_per_km,
            "baseline": self.baseline,
            "binding": self.binding,
            "message": self.message,
            "constraint_activity": self.constraint_activity,
            "solver_stats": self.solver_stats,
            "timings_s": self.timings_s,
            "last_iterate": self.last_iterate,
            "validation": self.validation,
            "run_dir": self.run_dir,
            **{k: v for k, v in self.extra.items() if not isinstance(v, np.ndarray)},
        }


STUDY_KINDS = ("gear-ratio", "two-speed", "torque-split", "sizing")


def study_kind(problem: Problem) -> str:
    """The ``[study] kind`` of a problem, checked."""
    kind = problem.study.get("kind")
    if kind is None:
        raise ConfigError(f"missing field 'study.kind'; allowed: {', '.join(STUDY_KINDS)}", problem.source or None)
    if kind not in STUDY_KINDS:
        raise ConfigError(f"field 'study.kind': unknown kind '{kind}'{did_you_mean(str(kind), STUDY_KINDS)}; "
                          f"allowed: {', '.join(STUDY_KINDS)}", problem.source or None)
    return kind
