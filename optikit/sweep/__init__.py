"""Design-space sweeps: many designs × cycles, in-process or on a Dask cluster.

A sweep file (:mod:`optikit.sweep.spec`) names a base problem, the parameters
to vary (a list of values, a grid or a Latin hypercube), the cycles and the
action run at each point (``simulate``, ``validate`` or ``optimise``).
:func:`run_sweep` checks everything, runs the points in batches on a local
cluster of worker processes (default), an existing Dask cluster
(``scheduler=``) or in-process (``serial=True``), and stores one row per point
in a Parquet dataset under ``results/<sweep>/points/`` that ``resume=True``
completes after an interruption (:mod:`optikit.sweep.engine`).

Examples
--------
>>> from optikit.sweep import sweep  # doctest: +SKIP
>>> df = sweep("problems/sweep_gear_mass.toml", workers=2)  # doctest: +SKIP
>>> df[["powertrain.gear_ratio", "truck.mass_kg", "kwh_per_km", "status"]]  # doctest: +SKIP
"""

from optikit.sweep.engine import (
    META_COLUMNS,
    Point,
    SweepPlan,
    SweepResult,
    build_problem,
    plan_sweep,
    read_results,
    run_sweep,
    simulate_cached,
    sweep,
)
from optikit.sweep.progress import Progress
from optikit.sweep.spec import ACTIONS, CycleSpec, ParameterSpec, SweepSpec, design_points, load_sweep, sweep_from_dict

__all__ = [
    "ACTIONS",
    "CycleSpec",
    "META_COLUMNS",
    "ParameterSpec",
    "Point",
    "Progress",
    "SweepPlan",
    "SweepResult",
    "SweepSpec",
    "build_problem",
    "design_points",
    "load_sweep",
    "plan_sweep",
    "read_results",
    "run_sweep",
    "simulate_cached",
    "sweep",
    "sweep_from_dict",
]
