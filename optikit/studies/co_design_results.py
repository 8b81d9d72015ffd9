"""Result types of the convex co-design (issue 16): one optimum, the Pareto front, the forward replay plan."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from optikit.config import Problem
from optikit.io import jsonable
from optikit.studies import co_design_exact as exact
from optikit.studies.co_design_exact import Design
from optikit.studies.convex_model import ConvexSolution
import pandas as pd

__all__ = ["CoDesignResult", "ParetoPoint", "ParetoResult"]


@dataclass
class CoDesignResult:
    """Outcome of :func:`solve_co_design`.

    Attributes
    ----------
    status
        'optimal', 'optimal-inaccurate', 'infeasible', 'unbounded' or 'failed'.
    solver, solver_status
        The conic solver and its own status (cvxpy's name).
    duality_gap
        Primal − dual objective the solver reported at the optimum (objective units).
    design
        The convex optimum (None unless solved); ``convex_kwh_per_km`` its energy in the convex model.
    exact
        The exact backward model at ``design`` (:class:`~optikit.studies.co_design_exact.ExactEvaluation`).
    sized, exact_sized
        The design with its battery raised until the exact model meets the range and discharge limits
        (``design`` when they hold), and its exact evaluation.
    polished, exact_polished
        The exact compass search's design from ``sized`` (``exact_polish``) and its exact evaluation;
        ``polish_evaluations`` exact runs (of every cycle) it took.
    model_gap_pct
        ``100 (exact − convex) / exact`` energy per km at ``design``.
    gear_sequence_history
        Where the shift rule reads the design (``gear_sequence = "design"``): per round of the fixed point the
        convex optimum and its sequence's gear changes (round 0: the problem's own design's sequence).
    binding, slacks
        When infeasible: the constraint family that cannot be met within the bounds and every family's
        phase-one slack (normalised).
    """

    status: str
    solver: str
    solver_status: str
    objective_kind: str
    duality_gap: float | None = None
    objective: float | None = None
    solve_time_s: float = 0.0
    solves: int = 0
    wall_time_s: float = 0.0
    design: Design | None = None
    convex_kwh_per_km: float | None = None
    convex_per_cycle_kwh_per_km: list = field(default_factory=list)
    exact: object = None
    sized: Design | None = None
    exact_sized: object = None
    polished: Design | None = None
    exact_polished: object = None
    polish_evaluations: int = 0
    exact_time_s: float = 0.0
    model_gap_pct: float | None = None
    binding: str | None = None
    slacks: dict = field(default_factory=dict)
    message: str = ""
    ratio_history: list = field(default_factory=list)
    gear_sequence_history: list = field(default_factory=list)
    switching_fit: object = None
    solution: ConvexSolution | None = field(default=None, repr=False)

    @property
    def success(self) -> bool:
        return self.status in ("optimal", "optimal-inaccurate")

    @property
    def final(self) -> Design | None:
        """The design the study proposes: polished, else sized, else the convex optimum."""
        return self.polished or self.sized or self.design

    @property
    def exact_final(self):
        """The exact evaluation of :attr:`final`."""
        return self.exact_polished or self.exact_sized or self.exact

    @property
    def kwh_per_km(self) -> float | None:
        """Exact energy per km of :attr:`final`. [kWh/km]"""
        ev = self.exact_final
        return None if ev is None else ev.kwh_per_km

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("status", "solver", "solver_status", "objective_kind", "duality_gap",
                                          "objective", "solve_time_s", "solves", "wall_time_s",
                                          "convex_kwh_per_km", "convex_per_cycle_kwh_per_km", "model_gap_pct",
                                          "binding", "slacks", "message", "ratio_history", "gear_sequence_history",
                                          "polish_evaluations",
                                          "exact_time_s")}
        for k in ("design", "exact", "sized", "exact_sized", "polished", "exact_polished", "switching_fit"):
            v = getattr(self, k)
            d[k] = None if v is None else (v.to_dict() if hasattr(v, "to_dict") else dataclasses.asdict(v))
        return jsonable(d)


@dataclass
class ParetoPoint:
    """One design of the front: the weight λ on cost (0 = energy only) and its optimum."""

    weight: float
    result: CoDesignResult


@dataclass
class ParetoResult:
    """The energy-per-km / component-cost front of :func:`pareto_front`."""

    points: list
    wall_time_s: float
    energy_ref_kwh_per_km: float
    cost_ref_eur: float
    settings: object = None  # the CoDesignSettings of the sweep

    def rows(self) -> list[dict]:
        """One row per design: weight, the convex optimum (design, cost, convex energy) and the final design
        (polished or sized: design, cost, exact energy)."""
        out = []
        for p in self.points:
            r = p.result
            d, f, ev = r.design, r.final, r.exact_final
            out.append({"weight": p.weight, "status": r.status,
                        "convex_scale": d.scale if d else None, "convex_battery_kwh": d.battery_kwh if d else None,
                        "convex_cost_eur": d.component_cost_eur if d else None,
                        "convex_kwh_per_km": r.convex_kwh_per_km,
                        "scale": f.scale if f else None, "battery_kwh": f.battery_kwh if f else None,
                        **(f.ratios if f else {}), "component_cost_eur": f.component_cost_eur if f else None,
                        "exact_kwh_per_km": ev.kwh_per_km if ev else None,
                        "convex_design_exact_kwh_per_km": r.exact.kwh_per_km if r.exact else None,
                        "model_gap_pct": r.model_gap_pct, "duality_gap": r.duality_gap})
        return out

    def to_pandas(self):

        return pd.DataFrame(self.rows())

    def replay_designs(self, problem: Problem) -> list[tuple[str, dict]]:
        """``(label, params)`` of each solved design for the forward replay (exact-model parameters)."""
        out = []
        for p in self.points:
            r = p.result
            d = r.final
            if d is not None:
                law = exact.mass_law(problem, self.settings)
                out.append((f"λ={p.weight:.3f} s={d.scale:.3f} E={d.battery_kwh:.0f}kWh",
                            exact.design_params(exact.design_problem(problem, d.battery_kwh, law), d.scale,
                                                d.battery_kwh, d.ratios, law)))
        return out
