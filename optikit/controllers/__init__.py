"""Controllers that execute what the optimisers produce, in the backward model and the forward simulator.

* :mod:`~optikit.controllers.shift` — gear shift maps for 2 to 4 gears
  (:class:`ShiftMap`), the one shift rule (:func:`shift_decision`), the gears of
  a cycle (:func:`gear_sequences`) and the regeneration a shift interrupts
  (:func:`regen_enable_from_gears`);
* :mod:`~optikit.controllers.vecto_amt` — VECTO's AMT shift strategy for
  battery-electric trucks (:class:`VectoAMTShift`), the regulator's rule, as a
  selectable controller for analytic motors and the motor maps of VECTO trucks
  (the default of a VECTO truck; the backward model's dry runs in
  :mod:`optikit.backward.vecto_controls`);
* :mod:`~optikit.controllers.split` — the torque-split map of two motors (:class:`SplitMap`);
* :mod:`~optikit.controllers.synthesis` — maps from optimal decisions: initial
  thresholds that split the DP's gears, and the compiled evaluation of many
  candidate maps' energy (:class:`MapCosts`) for the map optimiser.

Each map is evaluated in two ways that share one set of formulas: numerically
for the backward model (which takes its controls from the cycle) and as
expressions that accept floats, numpy arrays and CasADi symbols for the forward
simulator's compiled step (the table values may themselves be symbols, so one
compiled step serves every map of the same shape).

Maps are read from TOML (:func:`load_controllers`, :func:`problem_controllers`):
a ``[shift_map]`` table (its ``kind`` 'map', the default, or 'vecto-amt') and a
``[split_map]`` table with the keys of their ``to_dict``.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from optikit.controllers.common import pwl_interp, pwl_weights
from optikit.controllers.shift import (MIN_TIME_IN_GEAR_S, PREVIEW_LEVELS_MPS, ShiftMap, demand_brakes, gear_indicator,
                                       gear_sequences, regen_enable_from_gears, shift_decision, step_time_to_slowdown_s,
                                       time_to_slowdown_s)
from optikit.controllers.split import MODE_BOTH, MODE_FRONT, MODE_REAR, SplitMap
from optikit.controllers.vecto_amt import VectoAMTShift
from optikit.errors import ConfigError, did_you_mean

__all__ = ["ShiftMap", "VectoAMTShift", "SplitMap", "MODE_BOTH", "MODE_FRONT", "MODE_REAR", "MIN_TIME_IN_GEAR_S",
           "pwl_weights", "pwl_interp", "shift_decision", "gear_sequences", "gear_indicator",
           "regen_enable_from_gears", "load_controllers", "problem_controllers", "default_shift_map",
           "default_split_map", "shift_controller_from_dict", "time_to_slowdown_s",
           "step_time_to_slowdown_s", "PREVIEW_LEVELS_MPS", "demand_brakes"]

#: ``[shift_map] kind`` → controller class.
SHIFT_KINDS = {"map": ShiftMap, "vecto-amt": VectoAMTShift}


def shift_controller_from_dict(data: dict, source: str | None = None):
    """A shift controller from a ``[shift_map]`` table: a :class:`ShiftMap` (``kind = 'map'``, the default)
    or VECTO's rule (``kind = 'vecto-amt'``)."""
    kind = data.get("kind", "map") if isinstance(data, dict) else "map"
    if kind not in SHIFT_KINDS:
        raise ConfigError(f"field 'shift_map.kind': unknown kind {kind!r}{did_you_mean(str(kind), SHIFT_KINDS)}; "
                          f"allowed: {', '.join(SHIFT_KINDS)}", source)
    return SHIFT_KINDS[kind].from_dict(data, source)


def load_controllers(path) -> dict:
    """Read a controllers TOML file: optional ``[shift_map]`` and ``[split_map]`` tables.

    Returns
    -------
    dict with ``shift_map`` (:class:`ShiftMap`, :class:`VectoAMTShift` or None) and
    ``split_map`` (:class:`SplitMap` or None).

    Raises
    ------
    ConfigError
        Missing or malformed file, unknown table or key (with a suggestion),
        overlapping shift thresholds, a split share outside [0, 1].
    """
    p = Path(path)
    label = str(path)
    if not p.is_file():
        raise ConfigError("controllers file does not exist or is not a file", label)
    try:
        data = tomllib.loads(p.read_bytes().decode("utf-8-sig"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"not a valid UTF-8 TOML file: {exc}".replace("\n", " "), label) from None
    allowed = ("shift_map", "split_map")
    for key in data:
        if key not in allowed:
            raise ConfigError(f"unknown table '{key}'{did_you_mean(key, allowed)}; allowed: {', '.join(allowed)}",
                              label)
    return {"shift_map": shift_controller_from_dict(data["shift_map"], label) if "shift_map" in data else None,
            "split_map": SplitMap.from_dict(data["split_map"], label) if "split_map" in data else None}


def problem_controllers(problem) -> dict:
    """The problem's own controllers: its ``[shift_map]`` and ``[split_map]`` tables, checked.

    Returns
    -------
    dict with ``shift_map`` and ``split_map`` (each None when the problem has none).

    Raises
    ------
    ConfigError
        A malformed table, naming the problem file and the key.
    """
    src = problem.source or None
    c = getattr(problem, "controllers", {}) or {}
    return {"shift_map": shift_controller_from_dict(c["shift_map"], src) if "shift_map" in c else None,
            "split_map": SplitMap.from_dict(c["split_map"], src) if "split_map" in c else None}


def default_shift_map(problem):
    """The shift controller a multi-speed problem runs without one given: its own ``[shift_map]``; else for
    a VECTO truck VECTO's rule with its gearbox file's timers (:meth:`VectoAMTShift.for_vecto_truck`, what
    the backward model runs for it by default), else :meth:`ShiftMap.for_gears` for its number of gears from
    ``powertrain.shift_speed_kmh`` (two gears: :meth:`ShiftMap.at_speed_kmh`, with :data:`MIN_TIME_IN_GEAR_S`)
    — the one constructor every study, the backward model and the forward simulator use."""
    own = problem_controllers(problem)["shift_map"]
    if own is not None:
        return own
    if getattr(problem, "vecto", None) is not None and problem.powertrain.n_gears > 1:
        return VectoAMTShift.for_vecto_truck(problem.vecto)
    n = max(2, problem.powertrain.n_gears)
    return ShiftMap.for_gears(n, problem.powertrain.shift_speed_kmh, name="problem-shift-speed")


def default_split_map(problem) -> "SplitMap | None":
    """The split map a dual-motor problem runs without one given: its own ``[split_map]``, else None
    (the fixed ``powertrain.front_share`` with both motors on)."""
    return problem_controllers(problem)["split_map"]
