"""FASTSim 3 reference timings for the optikit backward/forward benchmarks.

What is measured
----------------
One bundled FASTSim 3 battery-electric vehicle (BEV) is driven over a
caller-supplied speed/grade trace with ``fastsim.SimDrive.run()``. That call
is the whole time-stepping simulation, done in FASTSim's Rust core.
``SimDrive.walk()`` is a deprecated alias of ``run()`` in FASTSim 3.1.
The timer covers ``run()`` only. Building the ``Cycle``, ``Vehicle`` and
``SimDrive`` objects is left out. A ``SimDrive`` cannot be run twice: a
second ``run()`` raises "time step 3413", and ``reset()`` raises
"pwr_prop_fwd_max has not been updated". So every repeat builds a new
``SimDrive`` from the same vehicle and cycle. Building one takes about
0.05 ms, and it is reported on its own as ``construct_seconds``. The result
is the best of ``repeats`` runs, timed with ``time.perf_counter``.

The headline numbers use ``save_interval=None``, so no per-step history is
recorded and we time the simulation, not the logging. The same run is then
repeated with ``save_interval=1`` (full history, FASTSim's default) and
reported as ``seconds_with_history``. On the test cycle, history adds about
10 % (8-18 % across runs).

Two normalisations come from the same run. ``us_per_step`` (µs per cycle
sample, i.e. ``seconds / len(time_s)``) is used for the backward
benchmark. ``us_per_sim_second`` (µs per simulated second of cycle time) is
used for the forward benchmark.

Vehicle choice
--------------
FASTSim 3.1 ships no truck or other heavy vehicle among its
``Vehicle.list_resources()``. The default is therefore the heaviest and most
powerful bundled BEV, "2022 Tesla Model 3 RWD thrml" (1752 kg, 239 kW). It
includes cabin, HVAC and battery thermal submodels. The thermal-free
"2022_Renault_Zoe_ZE50_R135.yaml" runs at the same speed, about 16 µs per
step, so those submodels are not what costs time. The bundled conventional
cars run at about 5 µs per step.

Trace following
---------------
``SimParams.trace_miss_opts`` defaults here to ``"Allow"``, so a trace miss
(e.g. a car on a truck cycle) does not abort the run. Whether the trace was
met is reported instead (``trace_met``, ``distance_km`` against
``cycle_distance_km``). On carculator_truck40t_urban_delivery (3413 s,
27.815 km) the Tesla meets the trace under FASTSim's strict ``"Error"``
setting as well, and the run time does not depend on this option.
"""

from __future__ import annotations

import time

import numpy as np

DEFAULT_VEHICLE = "2022 Tesla Model 3 RWD thrml.yaml"


def fastsim_available() -> bool:
    """Return whether FASTSim 3 (``fastsim`` >= 3, Rust core) can be imported.

    Returns
    -------
    bool
        True if ``import fastsim`` succeeds and its major version is 3 or more.
    """
    try:
        import fastsim
    except Exception:
        return False
    try:
        return int(str(fastsim.__version__).split(".")[0]) >= 3
    except (AttributeError, ValueError):
        return False


def _time_runs(fsim, veh, cyc, sim_params, repeats):
    """Return the best construction time, best run time and last run SimDrive."""
    best_cons, best_run, sd = np.inf, np.inf, None
    for _ in range(max(1, int(repeats))):
        t0 = time.perf_counter()
        sd = fsim.SimDrive(veh, cyc, sim_params)
        t1 = time.perf_counter()
        sd.run()
        t2 = time.perf_counter()
        best_cons, best_run = min(best_cons, t1 - t0), min(best_run, t2 - t1)
    return best_cons, best_run, sd


def fastsim_backward_us_per_step(
    time_s: np.ndarray,
    speed_mps: np.ndarray,
    grade: np.ndarray | None = None,
    repeats: int = 5,
    vehicle: str = DEFAULT_VEHICLE,
    trace_miss_opts: str = "Allow",
) -> dict:
    """Time one FASTSim 3 simulation of a bundled BEV over a given cycle.

    Parameters
    ----------
    time_s : numpy.ndarray
        Cycle time in s, strictly increasing, shape (N,).
    speed_mps : numpy.ndarray
        Target speed in m/s, shape (N,).
    grade : numpy.ndarray or None, optional
        Road grade as a fraction (rise/run), shape (N,). None means flat.
    repeats : int, optional
        Number of timed runs. The fastest one is reported.
    vehicle : str, optional
        File name from ``fastsim.Vehicle.list_resources()``.
    trace_miss_opts : {"Allow", "AllowChecked", "Error", "Correct"}, optional
        FASTSim's trace-miss handling. The default ``"Allow"`` never aborts.

    Returns
    -------
    dict
        ``vehicle`` (name), ``vehicle_mass_kg``, ``n_steps`` (N cycle
        samples; FASTSim solves N-1 steps), ``seconds`` (best ``run()`` time,
        no history), ``us_per_step`` (``seconds / N * 1e6``),
        ``us_per_sim_second`` (``seconds / (t[-1] - t[0]) * 1e6``),
        ``seconds_with_history`` (best ``run()`` time with
        ``save_interval=1``), ``construct_seconds`` (best ``SimDrive(...)``
        time), ``energy_kwh`` (chemical energy drawn from the battery,
        including battery losses), ``energy_electrical_kwh`` (at the battery
        terminals), ``distance_km`` (reached), ``cycle_distance_km``
        (trapezoidal integral of the trace), ``trace_met`` (FASTSim's
        ``cyc_met_overall``), ``trace_miss_opts`` and ``fastsim_version``.

    Raises
    ------
    ImportError
        If FASTSim is not installed.
    RuntimeError
        If FASTSim stops before the end of the cycle.
    """
    import fastsim as fsim

    t = np.asarray(time_s, dtype=float)
    v = np.asarray(speed_mps, dtype=float)
    cyc_dict = {"time_seconds": t.tolist(), "speed_meters_per_second": v.tolist()}
    if grade is not None:
        cyc_dict["grade"] = np.asarray(grade, dtype=float).tolist()
    cyc = fsim.Cycle.from_dict(cyc_dict)

    sp = fsim.SimParams.default().to_dict()
    sp["trace_miss_opts"] = trace_miss_opts
    sim_params = fsim.SimParams.from_dict(sp)

    out = {}
    for save_interval in (1, None):  # the second pass, no history, is the headline
        veh = fsim.Vehicle.from_resource(vehicle)
        veh.set_save_interval(save_interval)
        cons, run, sd = _time_runs(fsim, veh, cyc, sim_params, repeats)
        out[save_interval] = (cons, run)

    d = sd.to_dict()
    state = d["veh"]["state"]
    if state["i"] != len(t) - 1:
        raise RuntimeError(f"FASTSim stopped at step {state['i']} of {len(t) - 1}")
    pt = d["veh"]["pt_type"]
    res_state = next(iter(pt.values()))["res"]["state"]
    cons, seconds = out[None]
    n = len(t)
    return {
        "vehicle": d["veh"]["name"],
        "vehicle_mass_kg": float(state["mass_kilograms"]),
        "n_steps": n,
        "seconds": seconds,
        "us_per_step": seconds / n * 1e6,
        "us_per_sim_second": seconds / (t[-1] - t[0]) * 1e6,
        "seconds_with_history": out[1][1],
        "construct_seconds": cons,
        "energy_kwh": res_state["energy_out_chemical_joules"] / 3.6e6,
        "energy_electrical_kwh": res_state["energy_out_electrical_joules"] / 3.6e6,
        "distance_km": state["dist_meters"] / 1e3,
        "cycle_distance_km": float(np.trapezoid(v, t)) / 1e3,
        "trace_met": bool(state["cyc_met_overall"]),
        "trace_miss_opts": trace_miss_opts,
        "fastsim_version": fsim.__version__,
    }
