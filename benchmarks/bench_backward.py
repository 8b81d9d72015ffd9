"""µs per cycle step of one numeric backward evaluation: optikit vs FASTSim 3.

Work compared: the baseline truck (problems/baseline.toml) on the 3 412-step
40 t urban-delivery cycle (carculator_truck40t_urban_delivery), against FASTSim
3's bundled BEV on the same cycle, both measured in this run.

optikit's figure is one call of the compiled cycle Function (CasADi JIT, C
compiled with gcc -O3) returning the summary (all energy integrals and losses
by part) with the cycle data already converted to CasADi matrices — the work
an optimiser or a sweep repeats per design.  The CasADi virtual-machine
figure (no compiler) and the call returning the full time series are printed
too.  Each figure is the best of several repeats.
"""

from __future__ import annotations

import os
import sys
import time


sys.path.insert(0, os.path.dirname(__file__))

from optikit.backward import BackwardModel  # noqa: E402
from optikit.backward.model import jit_available  # noqa: E402
from optikit.config import load_problem  # noqa: E402
from optikit.data.catalog import load_cycle  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def best_of(fn, repeats=30):
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    problem = load_problem(os.path.join(HERE, "..", "problems", "baseline.toml"))
    cycle = load_cycle("carculator_truck40t_urban_delivery")
    model = BackwardModel(problem)
    pc = model.prepare(cycle)
    p = model.parameter_vector()
    soc0 = problem.battery.soc_initial
    n = pc.n_steps
    vm = model.totals_function(n, False)
    vm_full = model.cycle_function(n, False)
    t_vm = best_of(lambda: vm(soc0, pc.data_dm, pc.ctrl_dm, p))
    t_full = best_of(lambda: vm_full(soc0, pc.data_dm, pc.ctrl_dm, p), 10)
    print(f"cycle: {cycle.name}, {n} steps")
    print(f"optikit (CasADi VM, summary):        {t_vm / n * 1e6:8.3f} us/step")
    print(f"optikit (CasADi VM, full timeseries): {t_full / n * 1e6:8.3f} us/step")
    ours = t_vm
    if jit_available():
        jit = model.totals_function(n, True)
        jit(soc0, pc.data_dm, pc.ctrl_dm, p)
        t_jit = best_of(lambda: jit(soc0, pc.data_dm, pc.ctrl_dm, p))
        print(f"optikit (CasADi JIT, summary):       {t_jit / n * 1e6:8.3f} us/step")
        ours = t_jit
    e = float(vm(soc0, pc.data_dm, pc.ctrl_dm, p)[0][0]) / 3.6e6
    print(f"optikit energy: {e:.3f} kWh ({e / (cycle.distance_m / 1000):.4f} kWh/km)")
    import _fastsim_ref

    if not _fastsim_ref.fastsim_available():
        print("FASTSim 3 not installed (pip install fastsim): no reference measured")
        print("ratio: n/a")
        return
    ref = _fastsim_ref.fastsim_backward_us_per_step(cycle.time_s, cycle.speed_mps, cycle.grade, repeats=10)
    print(f"FASTSim {ref['fastsim_version']} ({ref['vehicle']}): {ref['us_per_step']:8.3f} us/step, "
          f"{ref.get('energy_kwh', float('nan')):.3f} kWh")
    print(f"ratio: {ref['us_per_step'] / (ours / n * 1e6):.1f}x")


if __name__ == "__main__":
    main()
