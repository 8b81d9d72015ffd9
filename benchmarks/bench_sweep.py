"""Sweep engine throughput: points per second on 1 and 2 local Dask workers, scaling, engine overhead.

The sweep: the baseline truck on the whole urban-delivery cycle (3412 steps),
reduction ratio x test mass, action ``simulate``.  Measured:

* **model time**: the time spent inside the point's model call (``model_s`` of
  each row: the backward evaluation with the worker's cached model), and, for
  reference, a plain loop of :func:`optikit.backward.api.simulate` calls (no
  engine, no cache: it rebuilds the CasADi function for every point);
* **points/s** on 1 and 2 worker processes of a local cluster, from the first
  batch submitted to the last one stored (cluster start-up reported apart);
* **scaling efficiency** = rate(2 workers) / (2 x rate(1 worker));
* **engine overhead per point** = (workers x run time - sum of model times) /
  points: everything that is not the model (building the point's problem,
  shipping batches, Dask scheduling, collecting rows, writing Parquet, the
  progress display), in worker-seconds per point.

The last line is ``ratio: N.Nx``, the model time per point divided by the
engine overhead per point on one worker.  The machine may be shared with
other work: its load average is printed first.

Each configuration runs ``--repeat`` times (default 2) and the fastest run
is shown, the least disturbed by other work on the machine.

Run: ``python benchmarks/bench_sweep.py [--points N] [--repeat K]``.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CYCLE = "carculator_truck40t_urban_delivery"


def _write_sweep(folder: Path, n_gear: int, n_mass: int) -> Path:
    (folder / "base.toml").write_text((ROOT / "problems" / "baseline.toml").read_text())
    p = folder / "bench.toml"
    p.write_text(f"""
[sweep]
name = "bench"
base = "base.toml"
cycles = ["{CYCLE}"]

[parameters."powertrain.gear_ratio"]
grid = {{ lo = 5.0, hi = 12.0, n = {n_gear} }}

[parameters."truck.mass_kg"]
grid = {{ lo = 16000, hi = 40000, n = {n_mass} }}
""")
    return p


def _plain_simulate_s(spec_path: Path, n: int) -> float:
    """Mean time of ``simulate(problem, cycle)`` per point, no engine, no cache. [s]"""
    from optikit.backward.api import load_problem_cycle, simulate
    from optikit.sweep import build_problem, plan_sweep

    plan = plan_sweep(spec_path)
    cycle = load_problem_cycle(plan.base, CYCLE)
    probs = [build_problem(plan.base, plan.params, p.values) for p in plan.points[:n]]
    simulate(probs[0], cycle)
    t0 = time.perf_counter()
    for prob in probs:
        simulate(prob, cycle)
    return (time.perf_counter() - t0) / len(probs)


def _run(spec_path: Path, root: Path, **kw):
    from optikit.sweep import run_sweep

    res = run_sweep(spec_path, results_dir=root, progress=False, **kw)
    assert res.status == "complete" and len(res.table) == res.n_points, res.to_dict()
    assert (res.table["status"] != "error").all(), res.table["error"].dropna().tolist()[:3]
    model = float(res.table["model_s"].sum())
    model_cpu = float(res.table["model_cpu_s"].sum())
    n = res.n_new
    n_w = max(1, res.workers)
    return {
        "label": kw.get("serial") and "in-process (serial)" or f"{res.workers} worker(s)",
        "workers": res.workers,
        "points": n,
        "batch": res.batch_size,
        "startup_s": res.startup_s,
        "run_s": res.run_s,
        "rate": n / res.run_s,
        "model_ms": 1e3 * model / n,
        "model_cpu_ms": 1e3 * model_cpu / n,
        "overhead_ms": 1e3 * (n_w * res.run_s - model) / n,
        "in_point_ms": 1e3 * float((res.table["point_s"] - res.table["model_s"]).mean()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=240, help="points of the sweep (rounded to a 12-wide grid)")
    ap.add_argument("--repeat", type=int, default=2, help="runs of each configuration; the fastest is shown")
    args = ap.parse_args()
    n_gear = 12
    n_mass = max(1, round(args.points / n_gear))
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"bench_sweep: {n_gear * n_mass} points (ratio x mass), action simulate on {CYCLE}; "
          f"{os.cpu_count()} CPU(s), load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; "
          f"best of {args.repeat} runs each")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        spec = _write_sweep(tmp, n_gear, n_mass)
        plain = _plain_simulate_s(spec, 20)
        rows = []
        for label, kw in (("serial", {"serial": True}), ("w1", {"workers": 1}), ("w2", {"workers": 2})):
            runs = [_run(spec, tmp / f"{label}-{i}", **kw) for i in range(args.repeat)]
            rows.append(max(runs, key=lambda r: r["rate"]))  # best of the repeats: least disturbed
    print(f"plain simulate() loop, no engine and no cache: {1e3 * plain:.1f} ms/point "
          f"({1 / plain:.1f} points/s)")
    print()
    head = f"{'run':<22}{'points':>7}{'batch':>7}{'start s':>9}{'run s':>8}{'points/s':>10}" \
           f"{'model ms/pt':>13}{'(cpu ms/pt)':>13}{'overhead ms/pt':>16}"
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r['label']:<22}{r['points']:>7}{r['batch']:>7}{r['startup_s']:>9.2f}{r['run_s']:>8.2f}"
              f"{r['rate']:>10.1f}{r['model_ms']:>13.2f}{r['model_cpu_ms']:>13.2f}{r['overhead_ms']:>16.2f}")
    w1, w2 = rows[1], rows[2]
    speedup = w2["rate"] / w1["rate"]
    eff = speedup / 2.0
    print("(model ms/pt is wall time inside the model call, cpu ms/pt its CPU time: wall well above CPU means the")
    print(" workers did not have a CPU each, the machine being shared)")
    print()
    print(f"speed-up 2 workers / 1 worker: {speedup:.2f}x, scaling efficiency {100 * eff:.0f} %")
    print(f"cache gain: plain simulate() {1e3 * plain:.1f} ms/point vs {w1['model_ms']:.1f} ms/point of model "
          f"time with the worker's cached model")
    ratio = w1["model_ms"] / w1["overhead_ms"] if w1["overhead_ms"] > 0 else float("inf")
    print(f"engine overhead on 1 worker: {w1['overhead_ms']:.2f} ms/point against {w1['model_ms']:.2f} ms/point "
          f"of model time ({w1['in_point_ms']:.2f} ms building the point's problem and row on the worker, "
          f"{w1['overhead_ms'] - w1['in_point_ms']:.2f} ms between points: scheduling, transfer, batch start)")
    print("ratio below = model time per point / engine overhead per point, 1 worker")
    print(f"ratio: {ratio:.1f}x")


if __name__ == "__main__":  # the local cluster's worker processes re-import this file
    main()
