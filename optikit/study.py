"""The orchestrator of the optimisation studies: solve, replay forward, write the run.

:func:`optimise` is what ``optikit optimise PROBLEM.toml`` runs:

1. **dispatch** on ``[study] kind`` to the study's ``solve(problem, cycles,
   **opts)`` (:data:`optikit.problems.SOLVERS`);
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
   the time series at the optimum (Parquet), the derived controllers as a
   TOML file :func:`optikit.controllers.load_controllers` reads, and the
   figures: operating points on the drive efficiency map (as thesis figs 6.1,
   6.4), the objective scan (gear ratio), the shift map over the optimal gear
   decisions (two-speed).

A study module may refine step 2 with ``validation_runs(result)`` (which
designs to replay on which cycles) and ``summarise_validation(result,
outcomes)`` (figures computed from the replays), and add figures with
``write_plots(result, folder)``.  A solve that is not optimal is written too
(its status, binding requirement and message), never replayed, and carries
no objective.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from optikit.config import Problem
from optikit.errors import ConfigError
from optikit.problems import solver_module
from optikit.problems.common import OptimisationResult, resolve_cycles, study_kind, study_option

__all__ = ["optimise", "replay_forward", "write_run"]


def optimise(problem: Problem, cycles=None, *, validate: bool = True, write: bool = True,
             results_root=None, **opts) -> OptimisationResult:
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
        Write ``results/<kind>/<run>/``.
    results_root
        Root of the results (default ``$OPTIKIT_RESULTS`` or ``./results``).
    **opts
        Overrides of the study's keys.

    Returns
    -------
    OptimisationResult
        With ``validation`` (forward replays) and ``run_dir`` filled in.

    Raises
    ------
    ConfigError
        Unknown kind or key, bad bounds, an empty cycle set (exit code 2 in the CLI).
    """
    kind = study_kind(problem)
    if cycles is not None and not isinstance(cycles, (str,)) and len(list(cycles)) == 0:
        raise ConfigError("empty cycle set: give at least one cycle", problem.source or None)
    try:
        mod = solver_module(kind)
    except ModuleNotFoundError as exc:
        raise ConfigError(f"study kind '{kind}' is not available: {exc}", problem.source or None) from None
    t0 = time.perf_counter()
    result = getattr(mod, "solve")(problem, cycles, **opts)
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


def _default_runs(problem: Problem, result: OptimisationResult, cycles) -> list[dict]:
    ex = result.extra
    wcs = ex.get("_cycles") or resolve_cycles(problem, cycles)
    pr = ex.get("problem", problem)
    return [{"label": "optimum", "role": "optimisation", "optimum": True, "problem": pr, "cycle": wc.cycle,
             "params": ex.get("params", {}), "shift_map": ex.get("shift_map"), "split_map": ex.get("split_map")}
            for wc in wcs]


def replay_forward(problem: Problem, result: OptimisationResult, mod=None, cycles=None) -> dict:
    """Run the optimum (and the study's comparison designs) in the forward simulator.

    Returns
    -------
    dict with ``runs`` (one per design × cycle: forward and backward kWh/km, the
    gap, pass/fail), ``passed`` (every replay of the optimum within
    ``[study] forward_tolerance_pct``), ``max_abs_gap_pct``, and the study's own summary.
    """
    try:
        from optikit.forward.validate import validate as forward_validate
    except ImportError as exc:  # the forward simulator is not installed
        return {"status": f"not run: forward simulator unavailable ({exc})"}
    tol = study_option(problem, {}, "forward_tolerance_pct", 1.0, lo=0.0, hi=100.0, lo_open=True)
    runs = mod.validation_runs(result) if mod is not None and hasattr(mod, "validation_runs") else \
        _default_runs(problem, result, cycles)
    outcomes = []
    for run in runs:
        run = dict(run)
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


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v))


def _controllers_toml(result: OptimisationResult) -> str | None:
    """The derived controllers as a TOML file :func:`optikit.controllers.load_controllers` reads."""
    out = []
    for key in ("shift_map", "split_map"):
        m = result.extra.get(key)
        if m is None or not hasattr(m, "to_dict"):
            continue
        out.append(f"[{key}]")
        for k, v in m.to_dict().items():
            out.append(f"{k} = {_toml_value(v)}")
        out.append("")
    return "\n".join(out) if out else None


def write_run(problem: Problem, result: OptimisationResult, mod=None, results_root=None) -> Path:
    """Write the run folder of a study (see the module docstring); sets ``result.run_dir``."""
    from optikit.results.store import RunWriter

    kind = result.study
    src = problem.source if problem.source and Path(problem.source).is_file() else None
    meta = {"kind": kind, "status": result.status, "solver_stats": result.solver_stats,
            "timings_s": result.timings_s}
    with RunWriter(kind, problem_path=src, root=results_root, meta=meta) as rw:
        d = result.to_dict()
        rw.write_json("result.json", d)
        rw.write_json("design.json", {"status": result.status, "design": result.design,
                                      "objective_kwh_per_km": result.objective_kwh_per_km,
                                      "baseline": result.baseline, "binding": result.binding,
                                      "message": result.message})
        rw.write_json("constraint_activity.json", result.constraint_activity)
        rw.write_json("solver_stats.json", {"solver_stats": result.solver_stats, "timings_s": result.timings_s})
        if result.validation is not None:
            rw.write_json("validation.json", result.validation)
        ts = result.extra.get("timeseries")
        if ts is not None:
            rw.write_table("timeseries", ts)
        text = _controllers_toml(result)
        if text:
            rw.file("controllers.toml").write_text(text)
        if result.success:
            _plots(result, rw.tmp, mod)
    result.run_dir = str(rw.path)
    return rw.path


def _plots(result: OptimisationResult, folder: Path, mod=None) -> list[Path]:
    """The study's figures (plots never solve: everything comes from the result)."""
    import numpy as np

    from optikit.results import plots

    out = []
    ex = result.extra
    if mod is not None and hasattr(mod, "write_plots"):
        out += list(mod.write_plots(result, folder) or [])
        return out
    ts = ex.get("timeseries")
    pr = ex.get("problem")
    if ts is not None and pr is not None:
        m = pr.rear_motor.scaled(ex.get("params", {}).get("torque_scale", pr.powertrain.torque_scale))
        design = ", ".join(f"{k} {v:.4g}" for k, v in result.design.items() if isinstance(v, (int, float)))
        out.append(plots.efficiency_map_with_points(pr, m, pr.rear_inverter, plots.operating_points(ts),
                                                    folder / "operating_points.png",
                                                    title=f"{result.study} optimum: {design}"))
    if result.study == "gear-ratio" and ex.get("scan"):
        out.append(plots.objective_scan(ex["scan"]["ratio"], ex["scan"]["kwh_per_km"], folder / "scan.png",
                                        optimum=(result.design["gear_ratio"], result.objective_kwh_per_km),
                                        baseline=(result.baseline["design"]["gear_ratio"],
                                                  result.baseline.get("kwh_per_km")), xlabel="gear ratio [-]"))
    if result.study == "two-speed" and ex.get("shift_map") is not None and ts is not None:
        g = ts["ctrl_gear"].to_numpy()
        r1, r2 = result.design["gear_ratio"], result.design["gear_ratio_2"]
        out.append(plots.shift_map_figure(ex["shift_map"], ts["speed_mps"].to_numpy(), ts["accel_mps2"].to_numpy(),
                                          np.asarray(g, dtype=int), folder / "shift_map.png",
                                          title=f"shift map over the optimal gears ({r1:.3f} / {r2:.3f})"))
    return out
