"""Forward-facing simulation: the PI driver drives the truck in time (thesis sections 2.3.1, 2.4).

One step of ``Δt`` (default 0.1 s) from ``t_k`` to ``t_{k+1}``:

1. **Reference.** The cycle's speed and grade are interpolated linearly
   between its samples at ``t_k`` and ``t_{k+1}``; the reference acceleration
   of the step is ``a_ref = (v_ref(t_{k+1}) - v_ref(t_k)) / Δt``.
2. **Gear** (several gears): the shift map decides from the speed ``v_k``, the
   demanded acceleration ``a_ref``, the grade and, with a preview, the times
   until the reference begins the braking that takes it down to the preview's
   speed levels, with the braking hold whether the reference's demand brakes
   (:func:`optikit.controllers.shift_decision`,
   the backward model's rule), or VECTO's rule from each gear's operating
   point at the reference demand (:func:`optikit.controllers.vecto_amt.vecto_step`,
   the default of a VECTO truck); a shift interrupts traction and regeneration
   for ``shift_time_s`` (rounded up to whole steps): no traction force, the
   friction brakes take any braking (the powertrain's ``regen_enable`` control
   is 0 for those steps, so the backward model's own blending gives everything
   to friction).
3. **Driver** (:mod:`optikit.forward.driver`): pedal from the speed error
   ``v_ref(t_k) - v_k``.  A positive pedal demands motor torque
   ``pedal × T_max(ω)`` on each motor, i.e. a wheel force
   ``pedal × Σ T_max(ω_i) GR_i η / r_w`` (eqs 2.4, 2.5); a negative pedal
   demands the brake force ``|pedal| × F_b,max`` (eq 3.15).  For two motors
   the split map then shares the demanded force between the axles (a share
   that asks one motor for more than its envelope is clipped there, as in
   the backward model, and the step counts as at the limit).
4. **Powertrain**: :meth:`optikit.backward.model.BackwardModel.powertrain_response`,
   the backward model's own physics (traction clipping, brake blending,
   regeneration limits, all losses, battery power and SoC).  There is no
   second copy of the physics here.
5. **Truck**: Newton's law (:func:`optikit.components.vehicle.acceleration_mps2`).

Integration scheme
------------------
Semi-implicit midpoint Euler with a one-step predictor: the powertrain and
the road load are evaluated at the predicted mid-step speed
``v_m = max(v_k + a_{k-1} Δt / 2, 0)`` (``a_{k-1}`` the previous step's
acceleration), giving the acceleration ``a_k``; then
``v_{k+1} = max(v_k + a_k Δt, 0)`` (a braking truck stops, it never reverses;
an overloaded truck on a climb stalls rather than rolls back) and the position
advances by the trapezoid ``(v_k + v_{k+1}) Δt / 2``.  Powers are constant
over the step.  Evaluating at the mid-step speed makes the mechanical energy
balance close as the backward model's (which uses the step-mean speed)
except for ``k_rot M a_k (a_k - a_{k-1}) Δt² / 2`` per step, a few joules
where the reference acceleration changes.  While the reference stands still
(zero at both ends of the step) and the truck is slower than
``hold_speed_kmh``, the brakes hold it: speed 0, no traction, no losses but the
auxiliaries (as the backward model's standing steps).

How it runs
-----------
The step is one CasADi SX ``Function`` of (state, reference, parameters,
driver settings, controller tables); the cycle's energy, loss and tracking
totals are accumulated in the carried state, so the summary needs no per-step
output.  There is no Python work per step:

* with a C compiler (the default when ``gcc``/``cc`` is on the PATH), CasADi's
  code generator writes the step (and a summary-only variant) as C, and a
  ten-line C loop runs it over the whole cycle.  The library is compiled once
  per step structure (problem constants, layout, controller-map shapes),
  cached on disk (``$OPTIKIT_CACHE_DIR`` or the temp folder) and in the
  process; parameters, driver gains and map values are inputs, so every new
  design reuses it.  (A ``mapaccum`` over the step was measured first: with a
  40-row carried state CasADi builds a tower of unrolled loops that takes
  0.6-1.5 s to construct per cycle length and writes the state history, about
  1 µs per step; the C loop takes about 0.2 µs.)
* without a compiler, or with ``jit=False``, the same step runs in CasADi's
  virtual machine under ``mapaccum`` (same numbers, slower).

Limits, trace misses, divergence
--------------------------------
* A step is **at the limit** when the pedal command is beyond +1 (the motors at
  their envelope), beyond -1 (braking at the tyre-road limit), or the
  powertrain reports a step beyond an envelope (motor over-speed, a split share
  beyond one motor's torque).  ``infeasible_steps`` counts these steps (of
  ``Δt``, not of the cycle); ``unmet_wheel_kwh`` is the wheel energy the
  reference needed there but the truck could not deliver.
* A **limit stretch** is a run of at-limit steps together with the steps right
  after it in which the speed error still exceeds the trace tolerance (the
  truck catching up); ``limit_stretches`` lists them as ``[t_start, t_end]``,
  merging stretches less than ``STRETCH_MERGE_GAP_S`` (1 s) apart.
* A step **misses the trace** when ``|v_ref - v| > 2 km/h``
  (``TRACE_TOLERANCE_KMH``); status ``'trace-miss'`` when any step does.  A trace miss is
  reported, not raised.
* The run **diverges** on non-finite states, a sustained pedal oscillation or
  a runaway speed error (:mod:`optikit.forward.driver`): the state freezes at
  that step, the status is ``'diverged'``, ``diverged_at_s`` tells when, and
  the summary and time series cover the run up to then.
"""

# Size: about 850 lines, over the 600 of the style guide: the forward step (driver, gearbox and its controllers,
# powertrain, Newton, limits, divergence) must be one CasADi expression for the compiled loop, with the loop,
# inputs and result beside it.

from __future__ import annotations

import ctypes
import dataclasses
import functools
import hashlib
import json
import math
import time as _time
import weakref
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import pandas as pd

from optikit._codegen import load_library
from optikit.backward.result import energy_summary, thermal_summary
from optikit._codegen import jit_available
from optikit.backward.model import LOSS_PARTS, OUTPUTS, BackwardModel
from optikit.backward.schema import CTRL_ROWS, D as DATA_ROW
from optikit.components import brakes, vehicle
from optikit.config import Problem
from optikit.controllers import (PREVIEW_LEVELS_MPS, ShiftMap, SplitMap, VectoAMTShift, default_shift_map,
                                 default_split_map, demand_brakes, shift_decision, time_to_slowdown_s, vecto_amt)
from optikit.errors import ConfigError
from optikit.forward.driver import DriverSettings, check_loop_stability
from optikit.nonsmooth import clip, current_eps, fabs, fmax, where_positive
from optikit.units import KMH_PER_MPS
from optikit.data.cycle import Cycle
from optikit.backward.api import load_problem_cycle

__all__ = ["ForwardModel", "ForwardResult", "simulate", "default_shift_map", "STATE_ROWS", "REF_ROWS", "DRIVER_ROWS",
           "SERIES"]


#: Reference inputs per step: the reference speed at the step's ends, the grade, and the preview of the route (the
#: times from the step's start to the reference's braking phases down to each of the shift maps' preview levels,
#: :func:`optikit.controllers.time_to_slowdown_s`).
REF_ROWS = ("speed_ref_start_mps", "speed_ref_end_mps", "grade",
            *(f"time_to_slowdown_{j}_s" for j in range(len(PREVIEW_LEVELS_MPS))))
#: Driver settings input (see :meth:`DriverSettings.vector`).
DRIVER_ROWS = ("kp_per_mps", "ki_per_m", "feedforward", "anti_windup", "dt_s", "trace_tolerance_mps",
               "divergence_error_mps", "chatter_steps", "hold_speed_mps")

#: The state of VECTO's shift rule (:data:`optikit.controllers.vecto_amt.STATE` but the gear): time since the last
#: upshift and downshift [s], 1 in the drive-off phase, 1 when the previous step moved.
_GEAR_RULE = ("gear_t_up_s", "gear_t_down_s", "gear_drive_off", "gear_was_moving")
#: Dynamic part of the carried state.
_DYN = ("speed_mps", "soc", "integral_m", "gear", "time_in_gear_s", "shift_remaining_s", "accel_prev_mps2",
        "distance_m", "pedal_prev", "dpedal_prev", "chatter", "time_s", "diverged", "diverged_at_s", "in_stretch",
        *_GEAR_RULE)
#: Integrated powers (J at the end) in the carried state.
_ENERGY = ("battery_power_w", *(f"loss_{p}_w" for p in LOSS_PARTS), "traction_wheel_power_w",
           "regen_wheel_power_w", "regen_battery_power_w", "unmet_wheel_power_w", "derated",
           "derate_unmet_wheel_power_w", "thermal_heat_in_w", "thermal_heat_rejected_w")
#: Other totals in the carried state.
_TRACK = ("limit_steps", "error_max_mps", "error_sq_int_m2_s", "time_outside_s", "error_max_free_mps")
STATE_ROWS = _DYN + tuple(f"int_{n}" for n in _ENERGY) + _TRACK
_SIDX = {n: i for i, n in enumerate(STATE_ROWS)}

#: Per-step time-series columns besides the powertrain outputs.
_EXTRA = ("speed_ref_mps", "speed_mps", "speed_eval_mps", "accel_mps2", "accel_ref_mps2", "distance_m",
          "pedal", "pedal_command", "pedal_feedforward", "gear", "shifting", "hold", "speed_error_mps",
          "at_limit", "trace_miss", "in_limit_stretch", "road_load_force_n", "integral_m")
#: Time-series columns of the full output, in order.
SERIES = _EXTRA + tuple(o for o in OUTPUTS if o not in ("soc",)) + ("soc",)
#: Columns of the summary-only output (what the limit stretches need).
_LEAN = ("in_limit_stretch",)

_BIG = 1e9


def _vec(expr_dict, names):
    return ca.vertcat(*[expr_dict[n] for n in names])


class ForwardModel:
    """The forward simulator of one problem's truck, with its controllers.

    Parameters
    ----------
    problem
        Truck, powertrain and battery.
    shift_map
        Two-speed gear shift map; default :func:`default_shift_map` (the rule at
        the problem's ``powertrain.shift_speed_kmh``, with the minimum time in gear
        of :meth:`ShiftMap.at_speed_kmh`).
    split_map
        Two-motor torque-split map; default the problem's fixed ``front_share``
        with both motors on (as the backward model's default controls).
    """

    def __init__(self, problem: Problem, shift_map: ShiftMap | None = None, split_map: SplitMap | None = None):
        self.problem = problem
        self.backward = BackwardModel(problem)
        if shift_map is None:
            shift_map = default_shift_map(problem)
        if split_map is None:
            split_map = default_split_map(problem)
        if not isinstance(shift_map, (ShiftMap, VectoAMTShift)):
            raise ConfigError("shift_map must be an optikit.controllers.ShiftMap or VectoAMTShift, got "
                              f"{type(shift_map).__name__}")
        if split_map is not None and not isinstance(split_map, SplitMap):
            raise ConfigError(f"split_map must be an optikit.controllers.SplitMap, got {type(split_map).__name__}")
        self.shift_map = shift_map
        self.split_map = split_map
        #: Carried state: the simulator's rows, then the backward model's thermal rows (``model_<row>``).
        self.state_rows = STATE_ROWS + tuple(f"model_{n}" for n in self.backward.state_rows[1:])
        self.state_index = {n: i for i, n in enumerate(self.state_rows)}
        #: Per row of the backward model's state, its row in the carried state (``soc``, then ``model_<row>``).
        self.model_rows = tuple(n if n == "soc" else f"model_{n}" for n in self.backward.state_rows)

    # ------------------------------------------------------------------
    @property
    def layout(self) -> str:
        return self.backward.layout

    def plant_gains_mps2(self, p) -> dict[str, float]:
        """Acceleration per unit pedal when braking and in traction (largest: the larger ratio). [m/s²]"""
        bm = self.backward
        P, truck, rear, front, mass = bm.parameter_sets(p)
        k_m = min(float(bm.equivalent_mass_kg(p, g)) for g in range(bm.n_gears))
        # the gear with the most traction (at standstill: the envelope is T_max) sets the loop gain
        f_env = max(float(bm.envelope_force_n(0.0, g, p)) for g in range(bm.n_gears))
        return {"braking": float(vehicle.max_brake_force_n(truck, mass) / k_m), "traction": f_env / k_m}

    # ------------------------------------------------------------------
    # One step
    # ------------------------------------------------------------------
    def step_expressions(self, x, ref, p, drv, shv, spv):
        """State update and per-step outputs of one forward step (symbolic).

        Parameters
        ----------
        x
            Carried state, rows :data:`STATE_ROWS`.
        ref
            Reference of the step, rows :data:`REF_ROWS`.
        p
            Model parameters, :data:`optikit.backward.PARAMETERS`.
        drv
            Driver settings, :data:`DRIVER_ROWS`.
        shv, spv
            Shift- and split-map tables (:meth:`ShiftMap.parameter_vector`, :meth:`SplitMap.parameter_vector`).

        Returns
        -------
        (x_next, outputs) with outputs a dict of the :data:`SERIES` columns.
        """
        bm = self.backward
        sidx = self.state_index
        S = {n: x[i] for n, i in sidx.items()}
        D = {n: drv[i] for i, n in enumerate(DRIVER_ROWS)}
        P, truck, rear, front, mass = bm.parameter_sets(p)
        dt = D["dt_s"]
        vr0, vr1, grade = ref[0], ref[1], ref[2]
        v = S["speed_mps"]

        # --- reference
        a_ref = (vr1 - vr0) / dt
        vr_mid = 0.5 * (vr0 + vr1)
        ref_moving = where_positive(vr0 + vr1 - 1e-6, 1.0, 0.0)
        hold = (1.0 - ref_moving) * (1.0 - where_positive(v - D["hold_speed_mps"], 1.0, 0.0))
        v_m = (1.0 - hold) * fmax(v + 0.5 * dt * S["accel_prev_mps2"], 0.0)

        x_model = ca.vertcat(*[S[n] for n in self.model_rows])

        # --- gear (several gears): the shift controller, traction interrupted during a shift
        gear_state = {}
        if bm.multi_speed:
            sm = self.shift_map
            busy = where_positive(S["shift_remaining_s"] - 1e-9, 1.0, 0.0)
            if isinstance(sm, VectoAMTShift):
                gear, shifted, t_in_next, rem, gear_state = self._vecto_rule_gear(S, x_model, sm, busy, v, vr_mid,
                                                                                  a_ref, grade, ref_moving, dt, p)
            else:
                f = sm.unpack(shv, sm.n_breakpoints, sm.n_boundaries)
                t_lev = [ref[3 + j] for j in range(len(PREVIEW_LEVELS_MPS))] if sm.has_preview else None
                # the braking hold reads whether the reference's demand brakes, as the backward model's step does
                brk = demand_brakes(bm, vr_mid, a_ref, grade, ref_moving, p) if sm.has_braking_hold else None
                up, dn = sm.thresholds_expr(a_ref, shv, grade, t_lev, brk)
                gear, shifted = shift_decision(S["gear"], S["time_in_gear_s"], v, up, dn, f["min_time_in_gear_s"],
                                               busy)
                rem = shifted * f["shift_time_s"] + (1.0 - shifted) * S["shift_remaining_s"]
                t_in_next = (1.0 - shifted) * S["time_in_gear_s"] + dt
            shifting = where_positive(rem - 1e-9, 1.0, 0.0)
            rem_next = fmax(rem - dt, 0.0)
        else:
            gear = 0.0 * v
            shifting = 0.0 * v
            t_in_next = S["time_in_gear_s"] + dt
            rem_next = 0.0 * v

        # --- what the pedal commands at ±1
        f_env = bm.envelope_force_n(v_m, gear, p, x=x_model)
        f_bmax = vehicle.max_brake_force_n(truck, mass)

        # --- driver
        f_ff = ref_moving * bm.wheel_force_demand_n(vr_mid, a_ref, grade, p, gear)
        u_ff = D["feedforward"] * where_positive(f_ff, f_ff / f_env, f_ff / f_bmax, 1000.0)
        e = vr0 - v
        cmd = u_ff + D["kp_per_mps"] * e + D["ki_per_m"] * S["integral_m"]
        pedal = clip(cmd, -1.0, 1.0)
        f_req = where_positive(pedal, pedal * f_env, pedal * f_bmax, 1e-3)
        f_req = (1.0 - hold) * (f_req - shifting * fmax(f_req, 0.0, 1000.0))
        sat_hi = where_positive(cmd - 1.0, 1.0, 0.0)
        sat_lo = where_positive(-1.0 - cmd, 1.0, 0.0)
        windup = fmax(fmax(sat_hi * where_positive(e, 1.0, 0.0), sat_lo * where_positive(-e, 1.0, 0.0)), shifting)
        integrate = 1.0 - D["anti_windup"] * windup
        integral_next = (1.0 - hold) * (S["integral_m"] + integrate * e * dt)

        # --- controls of the powertrain: the backward model's defaults, the gear, the split map, and no
        # regeneration while the gearbox shifts (the friction brakes take it all)
        c = self._default_controls(v)
        c["gear"] = gear
        c["regen_enable"] = 1.0 - shifting
        if bm.dual and self.split_map is not None:
            share, on_f, on_r = self.split_map.lookup_expr(f_req, v_m, spv)
            c.update(front_share=share, front_regen_share=brakes.front_regen_share(on_f, on_r), front_on=on_f,
                     rear_on=on_r)
        ctrl = ca.vertcat(*[c[n] for n in CTRL_ROWS])

        # --- powertrain (the backward model's physics) and Newton's law
        x_model_next, out = bm.powertrain_response(x_model, v_m, f_req, dt, 1.0 - hold, ctrl, p)
        soc_next = x_model_next[0]
        f_del = out["wheel_force_delivered_n"]
        f_road = bm.road_load_force_n(v_m, grade, p)
        a = bm.acceleration_mps2(f_del, v_m, grade, p, gear)
        v_next = (1.0 - hold) * fmax(v + a * dt, 0.0)
        a_eff = (v_next - v) / dt

        # --- limits, unmet energy, tracking
        pt_limit = out["infeasible"]
        trac_sat = sat_hi * (1.0 - shifting)
        at_limit = fmax(fmax(trac_sat, sat_lo), pt_limit)
        f_need = ref_moving * bm.wheel_force_demand_n(v_m, a_ref, grade, p, gear)
        unmet = out["unmet_wheel_power_w"] + (trac_sat * fmax(f_need - f_del, 0.0) +
                                              sat_lo * fmax(f_del - f_need, 0.0)) * v_m
        e_end = vr1 - v_next
        ae = fabs(e_end)
        miss = where_positive(ae - D["trace_tolerance_mps"], 1.0, 0.0)
        in_stretch = fmax(at_limit, S["in_stretch"] * miss)

        # --- divergence: non-finite, sustained oscillation, runaway error with an unsaturated pedal
        dp = pedal - S["pedal_prev"]
        reversal = where_positive(-dp * S["dpedal_prev"], 1.0, 0.0) * where_positive(fabs(dp) - 0.5, 1.0, 0.0)
        chatter = reversal * (S["chatter"] + 1.0)
        finite = 1.0
        for q in (v_next, soc_next, integral_next, cmd, out["battery_power_w"]):
            finite = finite * (fabs(q) < 1e300)
        runaway = where_positive(ae - D["divergence_error_mps"], 1.0, 0.0) * (1.0 - at_limit)
        bad = fmax(fmax(1.0 - finite, where_positive(chatter - D["chatter_steps"] + 0.5, 1.0, 0.0)), runaway)
        t_next = S["time_s"] + dt

        new = {
            "speed_mps": v_next, "soc": soc_next, "integral_m": integral_next, "gear": gear,
            "time_in_gear_s": t_in_next, "shift_remaining_s": rem_next, "accel_prev_mps2": a_eff,
            "distance_m": S["distance_m"] + 0.5 * (v + v_next) * dt, "pedal_prev": pedal, "dpedal_prev": dp,
            "chatter": chatter, "time_s": t_next, "diverged": S["diverged"], "diverged_at_s": S["diverged_at_s"],
            "in_stretch": in_stretch,
            **{n: gear_state.get(n, S[n]) for n in _GEAR_RULE},
            "limit_steps": S["limit_steps"] + at_limit,
            "error_max_mps": fmax(S["error_max_mps"], ae),
            "error_sq_int_m2_s": S["error_sq_int_m2_s"] + e_end * e_end * dt,
            "time_outside_s": S["time_outside_s"] + miss * dt,
            "error_max_free_mps": fmax(S["error_max_free_mps"], (1.0 - in_stretch) * ae),
        }
        powers = dict(out)
        powers["unmet_wheel_power_w"] = unmet
        for n in _ENERGY:
            new[f"int_{n}"] = S[f"int_{n}"] + powers[n] * dt
        for j, n in enumerate(bm.state_rows[1:], start=1):  # the motors' thermal state
            new[f"model_{n}"] = x_model_next[j]
        x_new = _vec(new, self.state_rows)
        # freeze the state at the first divergent step and record when it happened
        i = sidx["diverged"]
        x_frozen = ca.vertcat(x[:i], 1.0, t_next, x[i + 2:])
        x_next = ca.if_else(S["diverged"] > 0.5, x, ca.if_else(bad, x_frozen, x_new))

        y = dict(out)
        y.update(bm.road_power_outputs(v_m, a_eff, grade, 1.0 - hold, p, gear))
        y.update({
            "speed_ref_mps": vr1, "speed_mps": v_next, "speed_eval_mps": v_m, "accel_mps2": a_eff,
            "accel_ref_mps2": a_ref, "distance_m": new["distance_m"], "pedal": pedal, "pedal_command": cmd,
            "pedal_feedforward": u_ff, "gear": gear, "shifting": shifting, "hold": hold, "speed_error_mps": e_end,
            "at_limit": at_limit, "trace_miss": miss, "in_limit_stretch": in_stretch, "road_load_force_n": f_road,
            "integral_m": integral_next, "unmet_wheel_power_w": unmet, "infeasible": at_limit,
        })
        return x_next, y

    def _default_controls(self, v) -> dict:
        """The backward model's default controls by :data:`CTRL_ROWS` name, as expressions of the step (``v``). [-]"""
        return {n: float(x) + 0.0 * v for n, x in zip(CTRL_ROWS, self.backward.default_controls(1)[:, 0])}

    def _vecto_rule_gear(self, S, x_model, sm, busy, v, vr_mid, a_ref, grade, ref_moving, dt, p):
        """VECTO's shift rule (:func:`optikit.controllers.vecto_amt.vecto_step`, the step the backward model
        runs over a cycle) on the truck's present speed: each gear's operating point from the powertrain's own
        physics at the reference demand (the dry runs), the start gear engaged at standstill without an
        interruption, no decision while a shift is in progress.

        Returns
        -------
        (gear, shifted, time_in_gear_next, shift_remaining, rule state rows of the next step)
        """
        bm = self.backward
        G = bm.n_gears
        P, truck, rear, front, mass = bm.parameter_sets(p)
        moving = fmax(ref_moving, where_positive(v - 1e-3, 1.0, 0.0))
        outs = []
        for g in range(G):
            cg = self._default_controls(v)
            cg["gear"] = 0.0 * v + g
            f_dem = ref_moving * bm.wheel_force_demand_n(vr_mid, a_ref, grade, p, float(g))
            _, og = bm.powertrain_response(x_model, v, f_dem, dt, ref_moving, ca.vertcat(*[cg[n] for n in CTRL_ROWS]),
                                           p)
            outs.append(og)
        poly = vecto_amt.polygon(sm, rear.motor)
        inp = vecto_amt.gear_inputs(rear.motor, outs, vecto_amt.rotor_masses_kg(bm, p, G), a_ref, v, moving)
        x = {"moving": moving, "braking": where_positive(-outs[0]["wheel_force_demand_n"], 1.0, 0.0),
             "coasting": 0.0 * v, "accelerating": where_positive(a_ref - 1e-6, 1.0, 0.0),
             "v_post_mps": vecto_amt.post_shift_speed_mps(sm, bm, v, grade, p, G),
             "gear_start": vecto_amt.start_gear(sm, bm, poly, grade, p), "dt_s": dt}
        st = {"gear": S["gear"], "t_up_s": S["gear_t_up_s"], "t_down_s": S["gear_t_down_s"],
              "drive_off": S["gear_drive_off"], "was_moving": S["gear_was_moving"]}
        new, changed = vecto_amt.vecto_step(sm, poly, st, x, inp, G)
        keep = 1.0 - busy  # a shift in progress: the gear and the phase held, the timers run
        gear = keep * new["gear"] + busy * S["gear"]
        changed = keep * changed
        shifted = changed * S["gear_was_moving"]  # the start gear engages at standstill: no interruption
        rem = shifted * sm.shift_time_s + (1.0 - shifted) * S["shift_remaining_s"]
        t_in_next = (1.0 - changed) * S["time_in_gear_s"] + dt
        state = {"gear_t_up_s": keep * new["t_up_s"] + busy * (S["gear_t_up_s"] + dt),
                 "gear_t_down_s": keep * new["t_down_s"] + busy * (S["gear_t_down_s"] + dt),
                 "gear_drive_off": keep * new["drive_off"] + busy * S["gear_drive_off"],
                 "gear_was_moving": keep * new["was_moving"] + busy * S["gear_was_moving"]}
        return gear, shifted, t_in_next, rem, state

    @functools.cached_property
    def step_function(self) -> ca.Function:
        """``step(x, ref, p, drv, shift, split) -> (x_next, y)`` with ``y`` the :data:`SERIES` columns."""
        x = ca.SX.sym("x", len(self.state_rows))
        ref = ca.SX.sym("ref", len(REF_ROWS))
        p = ca.SX.sym("p", len(self.backward.param_names))
        drv = ca.SX.sym("drv", len(DRIVER_ROWS))
        shv = ca.SX.sym("shift", self.shift_map.parameter_vector().size)
        spv = ca.SX.sym("split", self.split_map.parameter_vector().size if self.split_map is not None else 1)
        x_next, y = self.step_expressions(x, ref, p, drv, shv, spv)
        return ca.Function("forward_step", [x, ref, p, drv, shv, spv],
                           [ca.densify(x_next), ca.densify(_vec(y, SERIES))],
                           ["x", "ref", "p", "drv", "shift", "split"], ["x_next", "y"])

    @functools.cached_property
    def lean_step_function(self) -> ca.Function:
        """The step with only the limit-stretch flag as per-step output (for summary-only runs)."""
        step = self.step_function
        x, ref, p, drv, shv, spv = step.sx_in()
        x_next, y = step(x, ref, p, drv, shv, spv)
        rows = [SERIES.index(c) for c in _LEAN]
        return ca.Function("forward_step_lean", [x, ref, p, drv, shv, spv], [x_next, y[rows]],
                           ["x", "ref", "p", "drv", "shift", "split"], ["x_next", "y"])

    @functools.cached_property
    def _key(self) -> str:
        return hashlib.sha1(self.step_function.serialize().encode()).hexdigest()

    def cycle_function(self, n_steps: int, full: bool = True) -> ca.Function:
        """``cycle(x0, ref[3×N], p, drv, shift, split) -> (x_end, Y)`` in CasADi's VM (``mapaccum``).

        ``Y`` holds every :data:`SERIES` column when ``full``, else only the
        limit-stretch flag (the summary comes from ``x_end``).
        """
        return _cycle_function(self, int(n_steps), bool(full))

    # ------------------------------------------------------------------
    # Numeric use
    # ------------------------------------------------------------------
    def prepare(self, cycle, dt_s: float = 0.1, params: dict | None = None) -> "ForwardInputs":
        """The reference on the simulation grid, kept per cycle object and step for every later run.

        The route-preview rows (time to the next slow-down) are computed only for a gearbox that shifts:
        no other controller reads them.  A shift map's preview counts the braking phase before each fall: whether
        each interval of the cycle's reference brakes is the backward model's
        (:func:`optikit.controllers.demand_brakes` of its step data with ``params``).
        """
        preview = self.backward.multi_speed
        braking = None
        if preview and isinstance(self.shift_map, ShiftMap) and self.shift_map.has_preview:
            bm = self.backward
            data = bm.cycle_data(cycle)
            braking = np.asarray(demand_brakes(bm, data[DATA_ROW.speed_mps], data[DATA_ROW.accel_mps2],
                                               data[DATA_ROW.grade], data[DATA_ROW.moving],
                                               bm.parameter_vector(params or {})), dtype=bool)
        key = (float(dt_s), preview, None if braking is None else hashlib.sha1(np.packbits(braking)).hexdigest())
        per_cycle = _INPUTS.setdefault(cycle, {})
        if key not in per_cycle:
            per_cycle[key] = ForwardInputs.from_cycle(cycle, dt_s, preview=preview, braking=braking)
        return per_cycle[key]

    def initial_state(self, inputs: "ForwardInputs", params: dict | None = None) -> np.ndarray:
        """The carried state at the start (rows :attr:`state_rows`; the model's thermal rows start as the
        backward model's :meth:`~optikit.backward.model.BackwardModel.initial_state`)."""
        sidx = self.state_index
        x0 = np.zeros(len(self.state_rows))
        x0[sidx["speed_mps"]] = inputs.speed_ref_mps[0]
        x0[sidx["time_in_gear_s"]] = _BIG
        x0[sidx["gear_t_up_s"]] = _BIG
        x0[sidx["gear_t_down_s"]] = _BIG
        if isinstance(self.shift_map, VectoAMTShift):  # as the backward model: the top gear until the start gear
            x0[sidx["gear"]] = self.backward.n_gears - 1
        x0[sidx["time_s"]] = inputs.time_s[0]
        xm = self.backward.initial_state(params)
        for n, value in zip(self.model_rows, xm):
            x0[sidx[n]] = value
        return x0

    def run(self, cycle, *, params: dict | None = None, driver: DriverSettings | None = None, dt_s: float = 0.1,
            jit: bool | None = None, timeseries: bool = True, inputs: "ForwardInputs | None" = None) -> "ForwardResult":
        """Simulate ``cycle``; see :func:`simulate`."""
        driver = DriverSettings() if driver is None else driver
        if not isinstance(driver, DriverSettings):
            raise ConfigError(f"driver must be an optikit.forward.DriverSettings, got {type(driver).__name__}")
        p = self.backward.parameter_vector(params or {})
        inputs = inputs if inputs is not None else self.prepare(cycle, dt_s, params)
        check_loop_stability(driver, self.plant_gains_mps2(p), inputs.dt_s)
        jit = jit_available() if jit is None else bool(jit)
        spv = self.split_map.parameter_vector() if self.split_map is not None else np.zeros(1)
        x0 = self.initial_state(inputs, params)
        drv = driver.vector(inputs.dt_s)
        shv = self.shift_map.parameter_vector()
        t0 = _time.perf_counter()
        loop = _c_loop(self) if jit else None
        t_build = _time.perf_counter() - t0
        if loop is not None:
            t0 = _time.perf_counter()
            x_end, Y = loop.run(x0, inputs.ref_rows, p, drv, shv, spv, timeseries)
            t_run = _time.perf_counter() - t0
            backend = "c-loop"
        else:
            t0 = _time.perf_counter()
            f = self.cycle_function(inputs.n_steps, full=timeseries)
            t_build += _time.perf_counter() - t0
            t0 = _time.perf_counter()
            x_end, Y = f(ca.DM(x0), inputs.ref_dm, ca.DM(p), ca.DM(drv), ca.DM(shv), ca.DM(spv))
            x_end, Y = np.asarray(x_end).ravel(), np.asarray(Y).T
            t_run = _time.perf_counter() - t0
            backend = "casadi-vm"
        timings = {"build_s": t_build, "run_s": t_run, "backend": backend}
        return ForwardResult.from_run(self, cycle, inputs, x_end, Y, timeseries, p, driver, timings)


#: VM cycle functions by (step hash, steps, full), shared by every model whose step is identical.
_VM_FUNCTIONS: dict = {}


def _cycle_function(model: ForwardModel, n: int, full: bool) -> ca.Function:
    """The VM cycle function of ``model``'s step over ``n`` steps (built once per process)."""
    k = (model._key, n, full)
    if k not in _VM_FUNCTIONS:
        step = model.step_function if full else model.lean_step_function
        acc = step.mapaccum("forward_steps", n)
        x0 = ca.MX.sym("x0", step.size1_in(0))
        ref = ca.MX.sym("ref", len(REF_ROWS), n)
        ins = [ca.MX.sym(nm, step.size1_in(i)) for i, nm in ((2, "p"), (3, "drv"), (4, "shift"), (5, "split"))]
        xs, Y = acc(x0, ref, *ins)
        if len(_VM_FUNCTIONS) >= 16:
            _VM_FUNCTIONS.pop(next(iter(_VM_FUNCTIONS)))
        _VM_FUNCTIONS[k] = ca.Function("forward_cycle", [x0, ref, *ins], [xs[:, -1], Y],
                                       ["x0", "ref", "p", "drv", "shift", "split"], ["x_end", "Y"])
    return _VM_FUNCTIONS[k]


# ----------------------------------------------------------------------
# The compiled C loop
# ----------------------------------------------------------------------
_C_LOOP_TEMPLATE = """
/* optikit forward simulator: run the generated step over the cycle. */
/* the full step, in the other translation unit */
int {full_name}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
#define FWD_NX {nx}
#define FWD_NREF {nref}
#define FWD_NY {ny}
#define FWD_NYL {nyl}
#define FWD_SZ_ARG {sz_arg}
#define FWD_SZ_RES {sz_res}
#define FWD_SZ_IW {sz_iw}
#define FWD_SZ_W {sz_w}

CASADI_SYMBOL_EXPORT int forward_run(const casadi_real* x0, const casadi_real* ref, long long n,
                                     const casadi_real* p, const casadi_real* drv, const casadi_real* shv,
                                     const casadi_real* spv, casadi_real* x_end, casadi_real* y, int full) {{
  casadi_real xa[FWD_NX], xb[FWD_NX];
  casadi_real *x = xa, *xn = xb, *tmp;
  const casadi_real* arg[FWD_SZ_ARG];
  casadi_real* res[FWD_SZ_RES];
  casadi_int iw[FWD_SZ_IW + 1];
  casadi_real w[FWD_SZ_W + 1];
  long long k;
  int i;
  for (i = 0; i < FWD_NX; ++i) x[i] = x0[i];
  arg[2] = p; arg[3] = drv; arg[4] = shv; arg[5] = spv;
  for (k = 0; k < n; ++k) {{
    arg[0] = x;
    arg[1] = ref + FWD_NREF * k;
    res[0] = xn;
    if (full) {{
      res[1] = y + FWD_NY * k;
      forward_step(arg, res, iw, w, 0);
    }} else {{
      res[1] = y + FWD_NYL * k;
      forward_step_lean(arg, res, iw, w, 0);
    }}
    tmp = x; x = xn; xn = tmp;
  }}
  for (i = 0; i < FWD_NX; ++i) x_end[i] = x[i];
  return 0;
}}
"""

#: Compiled loops by step digest (:attr:`ForwardModel._key`); None where compiling failed.
_C_LOOPS: dict = {}
#: Step digests by structure key (:func:`_structure_key`): a second model of the same truck and maps finds
#: its compiled loop without building (and hashing) its step again.
_STEP_KEYS: dict = {}


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        if getattr(o, "vecto", None) is not None:  # a VECTO truck's problem: its maps by the digest of their data
            o = dataclasses.replace(o, vecto=o.vecto.digest)
        return {"__class__": type(o).__qualname__, **dataclasses.asdict(o)}
    raise TypeError(f"no exact JSON form for {type(o).__name__}")


def _structure_key(model: ForwardModel) -> str | None:
    """SHA-1 of everything the step Function is built from, None when some part has no exact text form.

    The model's class, the whole problem (every field: conservative), the shift
    and split maps and the smoothing width in force.  Floats are written by
    ``repr`` (exact); NaN and inf stay distinct.
    """
    try:
        text = json.dumps([type(model).__module__, type(model).__qualname__, model.problem, model.shift_map,
                           model.split_map, current_eps()], default=_json_default, sort_keys=True)
    except (TypeError, ValueError):
        return None
    return hashlib.sha1(text.encode()).hexdigest()


class _CLoop:
    """The step generated as C, compiled with a loop over the cycle (:mod:`optikit._codegen`), loaded with ctypes.

    ``lib`` is None when no compiler works (a warning was issued).
    """

    def __init__(self, full: ca.Function, lean: ca.Function):
        for f in (full, lean):
            for i in range(f.n_out()):
                if f.nnz_out(i) != f.numel_out(i):  # pragma: no cover - step_function densifies
                    raise RuntimeError(f"{f.name()} output {i} is sparse")
        self.nx, self.ny, self.nyl = full.numel_out(0), full.numel_out(1), lean.numel_out(1)
        # two translation units (the step, and its lean twin with the loop), compiled side by side
        units = []
        for f, unit in ((full, "optikit_forward_full.c"), (lean, "optikit_forward_lean.c")):
            cg = ca.CodeGenerator(unit, {"with_header": False})
            cg.add(f)
            units.append(cg.dump())
        sizes = {k: max(getattr(full, k)(), getattr(lean, k)()) for k in ("sz_arg", "sz_res", "sz_iw", "sz_w")}
        units[1] += _C_LOOP_TEMPLATE.format(nx=self.nx, nref=len(REF_ROWS), ny=self.ny, nyl=self.nyl,
                                            full_name=full.name(), **sizes)
        self.lib = load_library(units, "fwd")
        if self.lib is None:
            return
        self._fn = self.lib.forward_run
        dp = ctypes.POINTER(ctypes.c_double)
        self._fn.argtypes = [dp, dp, ctypes.c_longlong, dp, dp, dp, dp, dp, dp, ctypes.c_int]
        self._fn.restype = ctypes.c_int

    def run(self, x0, ref_rows, p, drv, shv, spv, full: bool):
        """Run over ``ref_rows`` (N×3, C order); returns (x_end, Y) with Y of shape (N, ny or nyl)."""
        n = ref_rows.shape[0]
        dp = ctypes.POINTER(ctypes.c_double)

        def ptr(a):
            return a.ctypes.data_as(dp)

        arrs = [np.ascontiguousarray(a, dtype=float) for a in (x0, p, drv, shv, spv)]
        x_end = np.empty(self.nx)
        y = np.empty((n, self.ny if full else self.nyl))
        rc = self._fn(ptr(arrs[0]), ptr(ref_rows), n, ptr(arrs[1]), ptr(arrs[2]), ptr(arrs[3]), ptr(arrs[4]),
                      ptr(x_end), ptr(y), int(bool(full)))
        if rc != 0:  # pragma: no cover
            raise RuntimeError(f"forward_run returned {rc}")
        return x_end, y


def _c_loop(model: ForwardModel) -> "_CLoop | None":
    """The compiled loop of ``model``'s step (None, with a warning, when compiling fails).

    Found by the model's structure key first, so that a new model of a known
    structure (every ``simulate()`` call makes one) does not build its step.
    """
    skey = _structure_key(model)
    key = _STEP_KEYS.get(skey) if skey is not None else None
    if key is None:
        key = model._key
        if skey is not None:
            _STEP_KEYS[skey] = key
    if key not in _C_LOOPS:
        loop = _CLoop(model.step_function, model.lean_step_function)
        _C_LOOPS[key] = loop if loop.lib is not None else None
    return _C_LOOPS[key]


#: Simulation inputs by cycle object (kept while the cycle lives), then by (step, preview).
_INPUTS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


@dataclass(frozen=True, eq=False)
class ForwardInputs:
    """The reference of one cycle on the simulation grid.

    The step is ``duration / round(duration / dt_s)``, so that a whole number of
    steps covers the cycle (0.1 s exactly for cycles of whole tenths of seconds).
    """

    cycle_name: str
    dt_s: float
    time_s: np.ndarray
    speed_ref_mps: np.ndarray
    grade: np.ndarray
    ref_rows: np.ndarray = field(repr=False)

    @property
    def n_steps(self) -> int:
        return self.time_s.size - 1

    @functools.cached_property
    def ref_dm(self) -> ca.DM:
        """The reference as a CasADi matrix (rows :data:`REF_ROWS`), for the virtual-machine path only."""
        return ca.DM(self.ref_rows.T)

    @classmethod
    def from_cycle(cls, cycle, dt_s: float = 0.1, preview: bool = True, braking=None) -> "ForwardInputs":
        """The reference of ``cycle`` on a grid of ``dt_s``; without ``preview`` the route-preview rows say
        "no slow-down ahead" (for controllers that do not read them); ``braking`` (per interval of the cycle,
        :func:`optikit.controllers.time_to_slowdown_s`) extends each fall back over the braking before it."""
        if isinstance(dt_s, bool) or not isinstance(dt_s, (int, float)) or not (0.0 < dt_s <= 1.0):
            raise ConfigError(f"forward step dt_s = {dt_s!r} is outside the allowed (0, 1] s")
        n = max(1, int(round(cycle.duration_s / dt_s)))
        t = cycle.time_s[0] + np.arange(n + 1) * (cycle.duration_s / n)
        t[-1] = cycle.time_s[-1]
        vr = np.interp(t, cycle.time_s, cycle.speed_mps)
        g = np.interp(t, cycle.time_s, cycle.grade)
        t_lev = (time_to_slowdown_s(cycle.time_s, cycle.speed_mps, t[:-1], braking=braking) if preview else
                 np.full((len(PREVIEW_LEVELS_MPS), n), _BIG))
        ref = np.vstack([vr[:-1], vr[1:], 0.5 * (g[:-1] + g[1:]), t_lev])
        return cls(cycle.name, cycle.duration_s / n, t, vr, g, np.ascontiguousarray(ref.T))


@dataclass(frozen=True, eq=False)
class ForwardResult:
    """What the forward simulator computed over one cycle.

    Attributes
    ----------
    cycle_name
        The cycle.
    status
        ``'ok'``, ``'trace-miss'`` (some step misses the trace by more than the
        tolerance; see ``limit_stretches``) or ``'diverged'`` (see ``diverged_at_s``).
    summary
        The keys of :class:`optikit.backward.BackwardResult` (energies in kWh,
        distances in km; ``infeasible_steps`` counts forward steps at the limit)
        plus ``speed_error_max_kmh``, ``speed_error_rms_kmh``,
        ``time_outside_2kmh_s``, ``speed_error_max_off_limit_kmh`` (outside the
        limit stretches), ``limit_stretches`` (list of ``[t_start, t_end]`` in s,
        None when the run kept no time series), ``limit_time_s``,
        ``diverged_at_s`` (None unless diverged) and ``dt_s``.
    timeseries
        One row per step (time at the step's end): reference and actual speed,
        pedal, gear, each motor's torque and speed, losses by part, friction
        brake power, battery power and SoC, trace-miss and limit flags, and
        every powertrain output; None when run with ``timeseries=False``.
    """

    cycle_name: str
    status: str
    summary: dict
    timeseries: pd.DataFrame | None = field(repr=False)
    params: dict = field(default_factory=dict, repr=False)
    driver: dict = field(default_factory=dict, repr=False)
    timings: dict = field(default_factory=dict, repr=False)

    @property
    def kwh_per_km(self) -> float:
        return self.summary["kwh_per_km"]

    @property
    def diverged_at_s(self) -> float | None:
        return self.summary["diverged_at_s"]

    def to_dict(self) -> dict:
        return {"cycle": self.cycle_name, "status": self.status, **self.summary}

    def to_pandas(self) -> pd.DataFrame | None:
        return self.timeseries

    @classmethod
    def from_run(cls, model: ForwardModel, cycle, inputs: ForwardInputs, x_end, Y, full: bool, p, driver,
                 timings) -> "ForwardResult":
        S = {n: float(x_end[i]) for n, i in model.state_index.items()}
        t0 = float(inputs.time_s[0])
        div = S["diverged_at_s"]
        diverged = S["diverged"] > 0.5
        t_end = div if diverged else float(inputs.time_s[-1])
        n_done = int(round((t_end - t0) / inputs.dt_s)) if diverged else inputs.n_steps
        duration = t_end - t0
        stretches = None
        ts = None
        if full:
            # one column per array, views of the loop's output where the type is kept (no copy of the table)
            cols = {"time_s": inputs.time_s[1:n_done + 1], "dt_s": np.full(n_done, inputs.dt_s)}
            cols.update({c: Y[:n_done, j] for j, c in enumerate(SERIES)})
            for c in ("at_limit", "trace_miss", "in_limit_stretch", "hold", "shifting", "infeasible"):
                cols[c] = cols[c] > 0.5
            cols["gear"] = np.round(cols["gear"]).astype(int)
            ts = pd.DataFrame(cols, copy=False)
            flags = cols["in_limit_stretch"]
        else:
            flags = Y[:n_done, 0] > 0.5
        stretches = _stretches(flags, inputs.time_s[:n_done + 1])
        integrals = {k[len("int_"):]: v for k, v in S.items() if k.startswith("int_")}
        summary = {
            **energy_summary(integrals, S["distance_m"], duration, model.problem.battery.usable_energy_kwh,
                             int(round(S["limit_steps"])), S["soc"],
                             thermal_summary(model.backward.state_rows, [S[n] for n in model.model_rows])),
            "speed_error_max_kmh": S["error_max_mps"] * KMH_PER_MPS,
            "speed_error_rms_kmh": math.sqrt(max(S["error_sq_int_m2_s"], 0.0) / duration) * KMH_PER_MPS
            if duration > 0 else 0.0,
            "time_outside_2kmh_s": S["time_outside_s"],
            "speed_error_max_off_limit_kmh": S["error_max_free_mps"] * KMH_PER_MPS,
            "limit_stretches": stretches,
            "limit_time_s": S["limit_steps"] * inputs.dt_s,
            "diverged_at_s": div if diverged else None,
            "dt_s": inputs.dt_s,
        }
        status = "diverged" if diverged else ("trace-miss" if S["time_outside_s"] > 0.0 else "ok")
        params = dict(zip(model.backward.param_names, map(float, p)))
        return cls(cycle.name, status, summary, ts, params, driver.to_dict(), timings)


#: Limit stretches closer than this are reported as one (the sample time of the built-in cycles). [s]
STRETCH_MERGE_GAP_S = 1.0


def _stretches(flags: np.ndarray, t: np.ndarray, merge_gap_s: float = STRETCH_MERGE_GAP_S) -> list[list[float]]:
    """``[t_start, t_end]`` of each run of true flags (flag k covers ``[t[k], t[k+1]]``), rounded to 1 ms.

    Runs separated by less than ``merge_gap_s`` are merged.
    """
    f = np.asarray(flags, dtype=bool)
    if not f.any():
        return []
    d = np.diff(np.r_[0, f.astype(np.int8), 0])
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    out: list[list[float]] = []
    for a, b in zip(starts, ends):
        ta, tb = round(float(t[a]), 3), round(float(t[b]), 3)
        if out and ta - out[-1][1] < merge_gap_s:
            out[-1][1] = tb
        else:
            out.append([ta, tb])
    return out


def simulate(problem: Problem, cycle=None, *, params: dict | None = None, shift_map: ShiftMap | None = None,
             split_map: SplitMap | None = None, driver: DriverSettings | None = None, dt_s: float = 0.1,
             jit: bool | None = None, timeseries: bool = True) -> ForwardResult:
    """Forward simulation of the problem's truck over a cycle, driven by the PI driver.

    Parameters
    ----------
    problem
        The problem.
    cycle
        A :class:`~optikit.data.cycle.Cycle`, a built-in name or a path; default the problem's first cycle.
    params
        Overrides of model parameters (see :data:`optikit.backward.PARAMETERS`).
    shift_map
        Gear shift map (two-speed); default the rule at ``powertrain.shift_speed_kmh``.
    split_map
        Torque-split map (dual); default the fixed ``powertrain.front_share``, both motors on.
    driver
        Driver settings; default :class:`DriverSettings` (PI with feed-forward).
    dt_s
        Fixed step, adjusted so that a whole number of steps covers the cycle. [s]
    jit
        Run the step compiled to C in a C loop (default when a compiler is available); False: CasADi VM.
    timeseries
        Keep the per-step table (False: summary only, faster).

    Returns
    -------
    ForwardResult

    Raises
    ------
    ConfigError
        Bad driver settings or gains that make the loop unstable, bad maps, a bad step.
    """

    if not isinstance(cycle, Cycle):
        cycle = load_problem_cycle(problem, cycle)
    model = ForwardModel(problem, shift_map=shift_map, split_map=split_map)
    return model.run(cycle, params=params, driver=driver, dt_s=dt_s, jit=jit, timeseries=timeseries)
