"""The orchestrator of the optimisation studies: solve, replay forward, write the run.

:func:`optimise` is what ``optikit optimise PROBLEM.toml`` runs:

1. **solve**: :func:`optikit.studies.base.run_study` runs the study of
   ``[study] kind`` (:data:`optikit.studies.KINDS`) and returns the result
   with its forward replay plan;
2. **forward replay** of an optimum (``validate=True``): the design with the
   controllers derived from it (the shift map of a two-speed optimum, the
   split map of a torque-split optimum) runs in the forward simulator
   (:func:`optikit.forward.validate`) on every optimisation cycle and, where
   the study lists them (two-speed), on the held-out ``[study]
   validation_cycles`` and against its reference design; each run reports
   the forward energy per km and the gap to the backward model;
3. **run folder** (``write=True``): ``results/<kind>/<timestamp>-<hash>/``
   with a copy of the problem, ``result.json`` (everything), ``design.json``,
   ``constraint_activity.json``, ``solver_stats.json``, ``validation.json``,
   the time series at the optimum (Parquet), ``design.toml`` (the optimum as
   a problem file: ratios and the shift or split map as data, which
   ``simulate``, ``simulate --forward``, ``validate`` and ``sweep`` read on any
   cycle), the derived controllers as a TOML file
   :func:`optikit.controllers.load_controllers` reads, and the
   figures: operating points on the drive efficiency map (as thesis figs 6.1,
   6.4), the objective scan (gear ratio), the shift map over the optimal gear
   decisions (two-speed).

A study module may add designs to the plan with ``extra_replays(problem,
result)`` and summarise the replays with ``summarise_validation(result,
outcomes)``; its figures are :mod:`optikit.results.figures`'s.  A solve that is not optimal is written too
(its status, binding requirement and message), never replayed, and carries
no objective.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from optikit.config import Problem
from optikit.errors import ConfigError
from optikit.studies import study_kind, study_module
from optikit.studies.base import CommonSettings, ReplayRun, StudyResult, read_settings, run_study
from optikit.studies.cycles import resolve_cycles
from optikit.forward.validate import validate as forward_validate
from optikit.results.design_file import design_toml, toml_value
from optikit.results.figures import study_figures
from optikit.results.store import RunWriter

__all__ = ["optimise", "replay_forward", "write_run"]


def optimise(problem: Problem, cycles=None, *, validate: bool = True, write: bool = True,
             results_root=None, **opts):
    """Solve the problem's study, replay its optimum forward and write the run folder.

    Parameters
    ----------
    problem
        A problem with a ``[study]`` table (``kind`` and the study's keys).
    cycles
        Cycle names or objects to optimise over (default the problem's, with its weights).
    validate
        Replay the optimum in the forward simulator.
    write
        Write ``results/<kind>/<run>/`` (with ``design.toml``, the optimum as a problem file).
    results_root
        Root of the results (default ``$OPTIKIT_RESULTS`` or ``./results``).
    **opts
        Overrides of the study's keys.

    Returns
    -------
    StudyResult
        With ``validation`` (forward replays), ``run_dir`` and ``design_file`` filled in.

    Raises
    ------
    ConfigError
        Unknown kind or key, bad bounds, an empty cycle set (exit code 2 in the CLI).
    """
    kind = study_kind(problem)
    if cycles is not None and not isinstance(cycles, (str,)) and len(list(cycles)) == 0:
        raise ConfigError("empty cycle set: give at least one cycle", problem.source or None)
    mod = study_module(kind)
    t0 = time.perf_counter()
    if hasattr(mod, "Settings"):
        result = run_study(problem, cycles, **opts)
    else:
        result = mod.solve(problem, cycles, **opts)
    result.timings_s.setdefault("solve_total", time.perf_counter() - t0)
    if validate and result.success:
        t1 = time.perf_counter()
        result.validation = replay_forward(problem, result, mod, cycles)
        result.timings_s["forward_validation"] = time.perf_counter() - t1
    elif result.success:
        result.validation = {"status": "not run (validate=False)"}
    if write:
        write_run(problem, result, mod, results_root)
    return result


def _plan(problem: Problem, result, mod, cycles) -> list[dict]:
    """The replay plan as dicts: the result's own (studies on :mod:`optikit.studies.base`) or the module's."""
    if isinstance(result, StudyResult):
        runs = list(result.replay)
        extra = getattr(mod, "extra_replays", None)
        if extra is not None:
            runs += list(extra(problem, result))
        return [r.__dict__.copy() if isinstance(r, ReplayRun) else dict(r) for r in runs]
    if hasattr(mod, "validation_runs"):
        return mod.validation_runs(result)

    ex = result.extra
    wcs = ex.get("_cycles") or resolve_cycles(problem, cycles)
    pr = ex.get("problem", problem)
    return [{"label": "optimum", "role": "optimisation", "optimum": True, "problem": pr, "cycle": wc.cycle,
             "params": ex.get("params", {}), "shift_map": ex.get("shift_map"), "split_map": ex.get("split_map")}
            for wc in wcs]


def replay_forward(problem: Problem, result, mod=None, cycles=None) -> dict:
    """Run the optimum (and the study's comparison designs) in the forward simulator.

    Returns
    -------
    dict with ``runs`` (one per design × cycle: forward and backward kWh/km, the
    gap, pass/fail), ``passed`` (every replay of the optimum within
    ``[study] forward_tolerance_pct``), ``max_abs_gap_pct``, and the study's own summary.
    """

    tol = read_settings(CommonSettings, problem, {}, extra_keys=tuple(problem.study)).forward_tolerance_pct
    outcomes = []
    for run in _plan(problem, result, mod, cycles):
        run.setdefault("optimum", True)
        t = time.perf_counter()
        v = forward_validate(run["problem"], run["cycle"], params=run.get("params") or None,
                             shift_map=run.get("shift_map"), split_map=run.get("split_map"), tolerance_pct=tol)
        run["validation"] = v.to_dict()
        run["time_s"] = time.perf_counter() - t
        outcomes.append(run)
    rows = []
    for o in outcomes:
        v = o["validation"]
        rows.append({"label": o["label"], "role": o.get("role", "optimisation"), "cycle": o["cycle"].name,
                     "optimum": bool(o["optimum"]), "params": o.get("params"),
                     "backward_kwh_per_km": v["backward"]["kwh_per_km"],
                     "forward_kwh_per_km": v["forward"]["kwh_per_km"],
                     "energy_gap_pct": v["energy_gap_pct"], "passed": v["passed"], "status": v["status"],
                     "forward_status": v["forward"]["status"], "tracking": v["tracking"], "time_s": o["time_s"]})
    opt_rows = [r for r in rows if r["optimum"] and r["role"] == "optimisation"]
    gaps = [abs(r["energy_gap_pct"]) for r in opt_rows if r["energy_gap_pct"] is not None and
            math.isfinite(r["energy_gap_pct"])]
    summary = {"tolerance_pct": tol, "runs": rows, "passed": bool(opt_rows) and all(r["passed"] for r in opt_rows),
               "max_abs_gap_pct": max(gaps) if gaps else None}
    if mod is not None and hasattr(mod, "summarise_validation"):
        summary.update(mod.summarise_validation(result, outcomes))
    return summary


def _controllers_toml(result) -> str | None:
    """The derived controllers as a TOML file :func:`optikit.controllers.load_controllers` reads."""

    out = []
    for key in ("shift_map", "split_map"):
        m = result.extra.get(key)
        if m is None or not hasattr(m, "to_dict"):
            continue
        out.append(f"[{key}]")
        out += [f"{k} = {toml_value(v)}" for k, v in m.to_dict().items()]
        out.append("")
    return "\n".join(out) if out else None


def write_run(problem: Problem, result, mod=None, results_root=None) -> Path:
    """Write the run folder of a study (see the module docstring); sets ``result.run_dir`` and
    ``result.design_file`` (``design.toml``: the optimum as a problem file)."""

    kind = result.study
    src = problem.source if problem.source and Path(problem.source).is_file() else None
    meta = {"kind": kind, "status": result.status, "solver_stats": result.solver_stats,
            "timings_s": result.timings_s}
    ex = result.extra
    with RunWriter(kind, problem_path=src, root=results_root, meta=meta) as rw:
        result.run_dir = str(rw.final)  # where the folder lands when complete (result.json records it)
        if result.success and ex.get("problem") is not None:
            text = design_toml(ex["problem"], ex.get("params") or {}, ex.get("shift_map"), ex.get("split_map"),
                               cycles=ex.get("_cycles"),
                               title=f"{kind} optimum of '{problem.name}': {result.objective_kwh_per_km:.6f} kWh/km "
                                     f"(exact backward model)\ndesign: {result.design}")
            rw.file("design.toml").write_text(text)
            result.design_file = str(rw.final / "design.toml")
        d = result.to_dict()
        rw.write_json("result.json", d)
        rw.write_json("design.json", {"status": result.status, "design": result.design,
                                      "objective_kwh_per_km": result.objective_kwh_per_km,
                                      "baseline": result.baseline, "binding": result.binding,
                                      "message": result.message, "design_file": result.design_file})
        rw.write_json("constraint_activity.json", result.constraint_activity)
        rw.write_json("solver_stats.json", {"solver_stats": result.solver_stats, "timings_s": result.timings_s})
        if result.validation is not None:
            rw.write_json("validation.json", result.validation)
        ts = ex.get("timeseries")
        if ts is not None:
            rw.write_table("timeseries", ts)
        text = _controllers_toml(result)
        if text:
            rw.file("controllers.toml").write_text(text)
        if result.success:
            if mod is not None and hasattr(mod, "write_plots"):  # a study not yet on optikit.studies.base
                mod.write_plots(result, rw.tmp)
            else:
                study_figures(result, rw.tmp)
    result.run_dir = str(rw.path)
    return rw.path
