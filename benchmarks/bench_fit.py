"""Loss-constant identification: lsq (convex NNLS) vs the thesis's particle swarm, on the same maps, in one run.

Maps
----
1. **VECTO** (the headline): the VECTO generic PMSM drive map
   (``optikit/data/maps/vecto_generic_psm_normalized_effmap.csv``) scaled so
   its rated point is the elfa-200 corner (3 800 N·m at 240 kW), inverter
   skim600gd126dlm taken out (``--kind drive``); 509 points inside the
   envelope.
2. **synthetic**: a drive map computed from the elfa-200's own constants on
   its envelope (40 speeds × 25 log-spaced torque fractions, motoring and
   generating) with 0.2-point Gaussian noise on efficiency (seed 1): a map
   the model can represent, as the thesis's DAF map nearly was.

What is timed
-------------
Each method's ``runtime_s``: for lsq the weighting, column scaling, NNLS
solve and standard errors; for pso its 50 × 101 cost evaluations and
updates.  Reading the map and building the regressors (shared by both) is
timed separately.  Times are the best of several repeats (``time.perf_counter``)
because the machine is shared; both methods are deterministic (pso with seed 0),
so repeats give the same constants.

Printed: per map, lsq and pso times and their match shares (plus RMS error),
lsq with the ``match`` polish, and pso's match share over seeds 0-4 (the
thesis's five sample runs).  The last line is ``ratio: <pso_time / lsq_time>x``
on the VECTO map.

Run: ``.venv/bin/python benchmarks/bench_fit.py`` (a few seconds).  With
``--certify`` it also runs :func:`optikit.fitting.pso.max_match_share`, the
branch and bound that certifies the largest match share any constants in the
swarm's box reach on the VECTO map (minutes), before the ratio line.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from optikit.config import load_param_set  # noqa: E402
from optikit.fitting import fit_lsq, fit_pso, loss_data, read_efficiency_map  # noqa: E402
from optikit.fitting.maps import synthetic_map  # noqa: E402

VECTO = ROOT / "optikit" / "data" / "maps" / "vecto_generic_psm_normalized_effmap.csv"
LSQ_REPEATS = 200
PSO_REPEATS = 5


def best_of(fn, repeats):
    """(result of the fastest run, its runtime_s) over ``repeats`` calls."""
    best = None
    for _ in range(repeats):
        res = fn()
        if best is None or res.runtime_s < best.runtime_s:
            best = res
    return best, best.runtime_s


def bench(name, data, prep_s):
    lsq, t_lsq = best_of(lambda: fit_lsq(data), LSQ_REPEATS)
    pso, t_pso = best_of(lambda: fit_pso(data, seed=0), PSO_REPEATS)
    pol, t_pol = best_of(lambda: fit_lsq(data, polish="match"), 20)
    seeds = [fit_pso(data, seed=s).match_share for s in range(5)]
    print(f"== {name}: {data.n_points} points ({data.emap.n_excluded} excluded), "
          f"map + regressors {1e3 * prep_s:.2f} ms")
    print(f"lsq time: {1e3 * t_lsq:.3f} ms   match share {100 * lsq.match_share:.2f} %   "
          f"RMS {lsq.rms_error_pts:.3f} pt   max {lsq.max_error_pts:.2f} pt   (status {lsq.status})")
    print(f"pso time: {1e3 * t_pso:.3f} ms   match share {100 * pso.match_share:.2f} %   "
          f"RMS {pso.rms_error_pts:.3f} pt   max {pso.max_error_pts:.2f} pt   (seed 0, 50 x 100)")
    print(f"lsq+match polish: {1e3 * t_pol:.3f} ms   match share {100 * pol.match_share:.2f} %   "
          f"RMS {pol.rms_error_pts:.3f} pt")
    print("pso match share, seeds 0-4: " + ", ".join(f"{100 * s:.2f} %" for s in seeds))
    for res, label in ((lsq, "lsq"), (pso, "pso")):
        print(f"  {label} constants: " + ", ".join(f"{k} {v:.5g}" for k, v in res.constants.items()))
    verdict_share = "yes" if lsq.match_share >= pso.match_share else "no"
    print(f"lsq {t_pso / t_lsq:.1f}x faster; lsq match share >= pso's: {verdict_share} "
          f"(with match polish: {'yes' if pol.match_share >= pso.match_share else 'no'}, "
          f"{t_pso / t_pol:.1f}x faster)")
    return t_pso / t_lsq


def main(argv=None):
    parser = argparse.ArgumentParser(description="lsq vs pso on the same maps")
    parser.add_argument("--certify", action="store_true",
                        help="also certify the largest match share on the VECTO map (branch and bound, minutes)")
    parser.add_argument("--time-limit-s", type=float, default=900.0, help="time limit of --certify [s]")
    args = parser.parse_args(argv)
    motor = load_param_set("motor", "elfa-200")
    inverter = load_param_set("inverter", "skim600gd126dlm")
    fit_lsq(loss_data(synthetic_map(motor), motor))  # warm-up (imports, first calls)

    t0 = time.perf_counter()
    n_rated = motor.peak_power_w / motor.max_torque_nm * 30.0 / math.pi
    emap = read_efficiency_map(VECTO, rated_speed_rpm=n_rated, rated_torque_nm=motor.max_torque_nm)
    vecto = loss_data(emap, motor, inverter, "drive")
    prep_vecto = time.perf_counter() - t0

    t0 = time.perf_counter()
    syn = loss_data(synthetic_map(motor, inverter, noise_pts=0.2, seed=1), motor, inverter, "drive")
    prep_syn = time.perf_counter() - t0

    bench("synthetic elfa-200 drive map, 0.2-pt noise", syn, prep_syn)
    print()
    ratio = bench("VECTO generic PMSM drive map at the elfa-200 corner", vecto, prep_vecto)
    if args.certify:
        from optikit.fitting.pso import max_match_share

        cert = max_match_share(vecto, incumbent=fit_pso(vecto, seed=0).constants_array,
                               time_limit_s=args.time_limit_s)
        print(f"certified maximum match share over the pso box: {100 * cert.match_share:.2f} % "
              f"(upper bound {100 * cert.stats['upper_bound_share']:.2f} %, status {cert.status}, "
              f"{cert.stats['nodes']} nodes, {cert.runtime_s:.1f} s)")
        print("  at " + ", ".join(f"{k} {v:.5g}" for k, v in cert.constants.items())
              + f"; RMS {cert.rms_error_pts:.2f} pt")
    print(f"ratio: {ratio:.1f}x")


if __name__ == "__main__":
    main()
