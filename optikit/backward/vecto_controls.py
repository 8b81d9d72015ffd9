"""The controls a VECTO truck runs with in the backward model, and the backward model's part of VECTO's shift rule.

:func:`vecto_controls` builds the per-step controls (:data:`~optikit.backward.schema.CTRL_ROWS`)
of a problem that carries a VECTO truck (``Problem.vecto``):

* ``motor_off`` from the VECTO driver's modes when the cycle was driven by it
  (:func:`optikit.data.vecto.driver.driver_actions`: coasting, braking below the
  recuperation speed); 0 otherwise (the model still switches the motors off
  when they may not recuperate);
* for a gearbox of several gears, ``gear`` and ``regen_enable`` from VECTO's
  "AMT - EffShift (BEV)" strategy with the timers of the truck's gearbox file
  (:class:`optikit.controllers.VectoAMTShift`, :meth:`~optikit.controllers.VectoAMTShift.for_vecto_truck`).

The rule itself is one controller, :mod:`optikit.controllers.vecto_amt` (the
forward simulator compiles the same step).  What the backward model adds here
(:func:`rule_controls`, registered as the rule's backward runner): the *dry
runs* — the model evaluated once per gear over the whole cycle, every step at
the same wheel demand in each gear, as VECTO's test powertrain — from which
the per-gear operating points are read by name, the step data (speed,
demanded acceleration, VECTO's step grade, the moving flag, coasting from
``motor_off``), then the rule's compiled pass over the steps.  After a shift
the driveline is disengaged for ``TracInt``: the steps within it get
``regen_enable`` < 1 (the friction brakes take any braking).  Traction is not
interrupted: the cycle imposes the speed (the backward model's premise), so a
shift costs no time and no rolling-out here; the shift count and the time
share of each gear are comparable with VECTO's ``.vsum``.
"""

from __future__ import annotations

import numpy as np

from optikit.backward.schema import C, D, Y
from optikit.controllers import vecto_amt
from optikit.controllers.vecto_amt import VectoAMTShift
from optikit.data.vecto.driver import driver_actions

__all__ = ["vecto_controls", "rule_controls", "vecto_rule"]


def vecto_rule(vecto) -> VectoAMTShift:
    """VECTO's rule with the timers and start settings of a VECTO truck's gearbox file."""
    return VectoAMTShift.for_vecto_truck(vecto)


def vecto_controls(model, cycle, params: dict | None = None) -> np.ndarray:
    """Per-step controls of a VECTO truck's backward model over ``cycle`` (see the module docstring)."""
    data = model.cycle_data(cycle)
    ctrl = model.default_controls(data.shape[1])
    acts = driver_actions(cycle)
    if acts is not None:
        ctrl[C.motor_off] = np.asarray(acts[1], dtype=float)
    if model.multi_speed:
        gear, regen = rule_controls(model, cycle, vecto_rule(model.vecto), params, ctrl)
        ctrl[C.gear] = gear
        ctrl[C.regen_enable] = regen
    return ctrl


def rule_controls(model, cycle, rule: VectoAMTShift, params: dict | None = None, ctrl: np.ndarray | None = None):
    """(gear, regen_enable) per step of ``cycle`` when ``rule`` drives the gearbox of ``model``'s truck.

    Parameters
    ----------
    model
        A :class:`~optikit.backward.model.BackwardModel` (analytic motor or motor map).
    cycle
        The cycle.
    rule
        The strategy.
    params
        Model parameters.
    ctrl
        The other controls (``motor_off`` marks coasting; ``gear`` and ``regen_enable`` are ignored);
        default the model's.
    """
    data = model.cycle_data(cycle)
    if ctrl is None:
        ctrl = model.default_controls(data.shape[1])
    ng = model.n_gears
    p = model.parameter_vector(params or {})
    x0 = model.initial_state(params)
    outs = []
    for g in range(ng):  # the dry runs: the whole cycle in each gear
        c = np.array(ctrl, dtype=float)
        c[C.gear] = g
        c[C.regen_enable] = 1.0
        Yg = model.kernel.run(x0, data, c, p, timeseries=True).Y
        outs.append({n: Yg[:, Y[n]] for n in vecto_amt.OUTPUT_NAMES})
    P, truck, rear, front, mass = model.parameter_sets(p)
    poly = vecto_amt.polygon(rule, rear.motor)
    v, a, grade, dt, moving = (data[D[n]] for n in ("speed_mps", "accel_mps2", "grade", "dt_s", "moving"))
    m_rot = [float(m) for m in vecto_amt.rotor_masses_kg(model, p, ng)]
    inp = vecto_amt.gear_inputs(rear.motor, outs, m_rot, a, v, moving)
    inp = {k: [np.asarray(x, dtype=float) for x in vals] for k, vals in inp.items()}
    # the start gear of each step's grade (a few distinct grades: evaluated once each)
    grades, inv = np.unique(np.round(grade, 5), return_inverse=True)
    g_start = np.asarray(vecto_amt.start_gear(rule, model, poly, grades, p), dtype=float)[inv]
    x = {"moving": moving > 0.5, "braking": outs[0]["wheel_force_demand_n"] < 0.0,
         "coasting": ctrl[C.motor_off] > 0.5, "accelerating": a > 1e-6,
         "v_post_mps": np.asarray(vecto_amt.post_shift_speed_mps(rule, model, v, grade, p, ng), dtype=float),
         "gear_start": g_start, "dt_s": dt}
    gear = vecto_amt.run_rule(rule, poly, inp, x, ng)
    return gear, rule.regen_enable(gear, dt)


vecto_amt.set_backward_runner(rule_controls)
