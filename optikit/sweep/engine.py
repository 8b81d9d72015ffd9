"""The sweep engine: points, batches, execution (serial or Dask) and the Parquet store.

Flow of :func:`run_sweep`
-------------------------
1. **Check everything first.**  The sweep file, the base problem, every
   parameter name (an unknown one gets the nearest name as a suggestion), the
   problem of *every* point (each value range-checked by
   :func:`optikit.config.from_mapping`, the same checks and messages as a
   problem file), the cycles, the results folder (``--resume`` or not) and
   the Dask scheduler (reachable within a timeout, with workers that import
   this optikit).  Nothing is written before all of this passed, so bad input
   leaves no partial dataset behind.
2. **Points.**  Each combination of parameter values × cycle is a point (for
   ``optimise`` all cycles go into one point) with a stable id, a hash of
   everything that defines it (action and options, base problem, cycle data,
   parameter values).  Points are batched, cycle by cycle, so that a worker
   reuses its cached model across a batch and the scheduling overhead is small
   next to the model's cost.
3. **Execution.**  In-process (``serial``), on a local Dask cluster of worker
   processes (the default), or on an existing cluster (``scheduler=``).  A
   failing point becomes a row with ``status = 'error'`` and the error text;
   it never stops the sweep.  A batch whose worker died is rescheduled by
   Dask; a batch that keeps killing workers is split and, for a single point,
   recorded as an error.
4. **Store.**  The client (never a worker: a remote cluster need not share a
   file system) writes each completed batch as one Parquet file under
   ``results/<sweep>/points/``: to a hidden temporary name, then
   ``os.replace`` into place, so a crash never leaves a half-written file.
   ``--resume`` reads the ids already stored and skips them, except points
   stored with ``status = 'error'``, which run again; reading de-duplicates
   on the id (a success wins over an error), so a batch written twice is
   harmless.

Worker-side cache
-----------------
For ``simulate`` a worker keeps an LRU of :class:`~optikit.backward.model.BackwardModel`
objects keyed by the *structure* of the problem: every value that is not in
the model's parameter vector (:data:`optikit.backward.PARAMETERS`).  Points that
differ only in parameter-vector values (mass, gear ratio, torque scale, ...)
reuse one model and its compiled cycle function, evaluated with the point's own
parameter vector; the result is that of ``simulate(point_problem, cycle)``
(checked by the tests).  If the model's parameter list ever changes from the
one this module knows, the cache falls back to one model per problem.
"""

# Size: about 1550 lines, over the 600 of the style guide: the sweep engine in one module: point building and
# checks, cycle sources, the actions, the Parquet store and the serial and Dask executors share the task format and
# the worker-side caches; a worker imports this one module.

from __future__ import annotations

# Imports inside functions: Dask, pyarrow, the studies and the forward simulator load on demand, so that a simulate sweep or a worker imports only what its action needs, and a sweep file is checked before any of them loads.

import collections
import copy
import dataclasses
import datetime as _dt
import hashlib
import importlib
import inspect
import json
import logging
import math
import os
import socket
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pandas as pd

from optikit.backward import schema
from optikit.config import (SECTION_CLASSES, Inverter, Motor, Problem, field_info, from_mapping, load_problem,
                            problem_from_dict)
from optikit.io import jsonable
from optikit.errors import ConfigError, InputError, SimulationError, did_you_mean
from optikit.sweep.progress import Progress
from optikit.sweep.spec import CycleSpec, SweepSpec, canonical_value, design_points, load_sweep

__all__ = [
    "Point",
    "SweepPlan",
    "SweepResult",
    "plan_sweep",
    "run_sweep",
    "sweep",
    "read_results",
    "build_problem",
    "simulate_cached",
    "META_COLUMNS",
]

#: Columns every row has, besides the inputs (named after the parameters) and the outputs.
META_COLUMNS = ("point_id", "point", "cycle", "action", "status", "error", "model_s", "model_cpu_s", "point_s",
                "worker", "host", "pid", "finished_at")

#: Largest batch per action when the sweep does not set ``batch_size``.
MAX_BATCH = {"simulate": 32, "validate": 8, "optimise": 2}
#: Batches per worker aimed at, for load balance and fine-grained resume.
BATCHES_PER_WORKER = 4

#: Fields whose change makes :func:`build_problem` reload parameter sets.
_RELOAD_FIELDS = {("truck", "base"), ("battery", "base"), ("powertrain", "motor"), ("powertrain", "inverter"),
                  ("powertrain", "front_motor"), ("powertrain", "front_inverter")}

_SET_CLASSES = {"motors": Motor, "inverters": Inverter}


# --------------------------------------------------------------------------
# Parameters and per-point problems
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class _Param:
    """A sweep parameter resolved against the base problem."""

    name: str
    section: str
    set_name: str | None
    field: str
    type: str  # 'float', 'int', 'str', 'bool'
    meta: dict
    index: int | None = None  # element of a list field (the gear ratios)


#: Sweep names of the rear gear ratios, elements of ``powertrain.gear_ratios`` (first gear first).
_GEAR_NAMES = ("gear_ratio", "gear_ratio_2", "gear_ratio_3", "gear_ratio_4")


def _field_type(cls, name: str) -> str:
    from typing import get_type_hints

    t = get_type_hints(cls)[name]
    return {float: "float", int: "int", str: "str", bool: "bool"}.get(t, str(t))


def parameter_names(problem: Problem) -> list[str]:
    """Every name a sweep parameter may take for this base problem."""
    names = []
    for sec, cls in SECTION_CLASSES.items():
        if sec in ("truck", "battery"):
            names.append(f"{sec}.base")
        names += [f"{sec}.{f}" for f in field_info(cls) if f not in ("name", "gear_ratios")]
    names += [f"powertrain.{g}" for g in _GEAR_NAMES]
    for kind, store in (("motors", problem.motors), ("inverters", problem.inverters)):
        for set_name in sorted(store):
            names += [f"{kind}.{set_name}.{f}" for f in field_info(_SET_CLASSES[kind]) if f != "name"]
    if "kind" in problem.study:
        try:
            names += [f"study.{k}" for k in study_keys(problem) if k != "kind"]
        except ConfigError:  # an unknown kind: reported by the action check
            pass
    return names


def study_keys(problem: Problem) -> tuple[str, ...]:
    """The ``[study]`` keys the base problem's study kind reads (the common ones first).

    Raises
    ------
    ConfigError
        ``[study] kind`` missing or unknown, naming the base problem.
    """
    # The study layer loads on demand, like the action functions below: a simulate sweep never imports it.
    from optikit.studies import study_keys as keys

    return keys(problem)


def _check_study(problem: Problem, source: str | None) -> None:
    """The point's ``[study]``: known keys, the requirements in range (the study's own checks, run up front)."""
    # On demand, as in study_keys.
    from optikit.studies import study_module
    from optikit.studies.base import CommonSettings, read_settings
    from optikit.studies.requirements import Requirements

    Requirements.from_study(problem.study, source)
    try:
        own = study_module(problem.study.get("kind")).Settings
        read_settings(CommonSettings, problem, extra_keys=tuple(f.name for f in dataclasses.fields(own)))
        read_settings(own, problem)
    except ConfigError as exc:
        raise ConfigError(exc.bare_message, source) from None


def _resolve(name: str, problem: Problem, source: str | None) -> _Param:
    parts = name.split(".")
    allowed = parameter_names(problem)
    unknown = ConfigError(f"parameter '{name}': the problem has no such field{did_you_mean(name, allowed)}", source)
    if len(parts) == 2 and parts[0] in SECTION_CLASSES:
        sec, fld = parts
        if fld == "base" and sec in ("truck", "battery"):
            return _Param(name, sec, None, fld, "str", {})
        cls = SECTION_CLASSES[sec]
        if sec == "powertrain" and fld in _GEAR_NAMES:  # gear g's ratio; one gear beyond the base's adds it
            return _Param(name, sec, None, "gear_ratios", "float", field_info(cls)["gear_ratios"],
                          index=_GEAR_NAMES.index(fld))
        if fld not in field_info(cls) or fld in ("name", "gear_ratios"):
            raise unknown
        return _Param(name, sec, None, fld, _field_type(cls, fld), field_info(cls)[fld])
    if len(parts) == 2 and parts[0] == "study":
        if "kind" not in problem.study:
            raise ConfigError(f"parameter '{name}': the base problem has no [study] kind; [study] keys are swept "
                              f"with action = 'optimise'", source)
        keys = [k for k in study_keys(problem) if k != "kind"]
        if parts[1] not in keys:
            raise ConfigError(f"parameter '{name}': [study] kind '{problem.study['kind']}' has no key "
                              f"'{parts[1]}'{did_you_mean(parts[1], keys)}; allowed: {', '.join(keys)}", source)
        return _Param(name, "study", None, parts[1], "study", {})
    if len(parts) == 3 and parts[0] in _SET_CLASSES:
        kind, set_name, fld = parts
        store = problem.motors if kind == "motors" else problem.inverters
        cls = _SET_CLASSES[kind]
        if set_name not in store:
            raise ConfigError(f"parameter '{name}': the base problem has no {kind[:-1]} set '{set_name}'"
                              f"{did_you_mean(set_name, store)}; it uses {', '.join(sorted(store))}", source)
        if fld not in field_info(cls) or fld == "name":
            raise unknown
        return _Param(name, kind, set_name, fld, _field_type(cls, fld), field_info(cls)[fld])
    raise unknown


def _coerce(p: _Param, value: Any, kind: str, source: str | None) -> Any:
    """A sweep value in the type of its field (ints become floats for float fields)."""
    where = f"parameter '{p.name}'"
    if p.type == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected numbers, got {value!r}", source)
        return canonical_value(float(value))
    if p.type == "study" and kind != "values":
        return canonical_value(float(value))
    if kind != "values":
        raise ConfigError(f"{where} is not a real number ({p.type}); give it as values = [...]", source)
    if p.type == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected integers, got {value!r}", source)
        return int(value)
    if p.type == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}", source)
        return value
    if p.type == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected strings, got {value!r}", source)
        return value
    if p.type == "study":  # numbers, strings or booleans: the study checks its own types and ranges
        return canonical_value(value)
    raise ConfigError(f"{where}: a {p.type} field cannot be swept; sweep a scalar field", source)


def _with_ratio(ratios, p: _Param, value) -> list:
    """The ratio list with gear ``p.index`` set (a gear right after the last one is added)."""
    r = [float(x) for x in ratios]
    if p.index > len(r):
        raise ConfigError(f"parameter '{p.name}': the gearbox has {len(r)} gear(s); sweep "
                          f"'powertrain.{_GEAR_NAMES[len(r)]}' first")
    r[p.index:p.index + 1] = [value]
    return r


def _raw_with(raw: dict, params: list[_Param], values: dict, base: Problem) -> dict:
    out = copy.deepcopy(raw)
    for p in params:
        if p.index is not None:  # one gear ratio: the list, the old keys gone
            pt = out.setdefault("powertrain", {})
            ratios = pt.get("gear_ratios", base.powertrain.gear_ratios)
            pt.pop("gear_ratio", None)
            pt.pop("gear_ratio_2", None)
            pt["gear_ratios"] = _with_ratio(ratios, p, values[p.name])
        elif p.set_name is None:
            out.setdefault(p.section, {})[p.field] = values[p.name]
        else:
            out.setdefault(p.section, {}).setdefault(p.set_name, {})[p.field] = values[p.name]
    return out


def _section_with(cls, kv: dict, source, base_obj, label: str):
    """``from_mapping(cls, kv, base=base_obj)``, memoised: a sweep checks the same section values many times."""
    key = (cls.__name__, label, repr(base_obj), repr(sorted(kv.items())), source)
    obj = _SECTION_CACHE.get(key)
    if obj is None:
        obj = from_mapping(cls, kv, source, base=base_obj, section=label)
        _SECTION_CACHE.put(key, obj)
    return obj


def build_problem(base: Problem, params: list[_Param], values: dict, source: str | None = None) -> Problem:
    """The base problem with the point's parameter values, every value range-checked.

    Equivalent to overriding ``base.raw`` and re-running
    :func:`optikit.config.problem_from_dict` (which is what happens when a
    value swaps a parameter set: ``truck.base``, ``powertrain.motor``, ...);
    for plain field overrides the checked section is rebuilt with
    :func:`optikit.config.from_mapping` on the base's section, which is the same
    check, message and result without re-reading the parameter-set files.

    Raises
    ------
    ConfigError
        A value outside its field's allowed range (or failing a section's
        consistency check), naming ``source``, the field and the value.
    """
    raw = _raw_with(base.raw, params, values, base)
    if any((p.section, p.field) in _RELOAD_FIELDS for p in params):
        problem = problem_from_dict(raw, source, base_dir=base.base_dir)
        if any(p.section == "study" for p in params):
            _check_study(problem, source)
        return problem
    changes: dict[str, Any] = {}
    grouped: dict[tuple, dict] = collections.defaultdict(dict)
    for p in params:
        if p.index is not None:
            kv = grouped[(p.section, p.set_name)]
            kv["gear_ratios"] = tuple(_with_ratio(kv.get("gear_ratios", base.powertrain.gear_ratios), p,
                                                  values[p.name]))
        else:
            grouped[(p.section, p.set_name)][p.field] = values[p.name]
    motors, inverters = dict(base.motors), dict(base.inverters)
    for (sec, set_name), kv in grouped.items():
        if sec == "study":
            changes["study"] = {**base.study, **kv}
        elif set_name is None:
            changes[sec] = _section_with(SECTION_CLASSES[sec], kv, source, getattr(base, sec), sec)
        else:
            store = motors if sec == "motors" else inverters
            store[set_name] = _section_with(_SET_CLASSES[sec], kv, source, store[set_name], f"{sec}.{set_name}")
    # each section's own consistency check (e.g. soc_min < soc_max) ran in from_mapping
    problem = dataclasses.replace(base, motors=motors, inverters=inverters, raw=raw, **changes)
    if "study" in changes:
        _check_study(problem, source)
    return problem


# --------------------------------------------------------------------------
# Cycles
# --------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class _CycleSource:
    """A sweep cycle as shipped to the workers.

    Time-based cycles travel as the loaded :class:`~optikit.data.cycle.Cycle`;
    distance-based VECTO profiles as the read profile, converted on the worker
    with each point's own traction envelope (as :func:`optikit.backward.api.load_problem_cycle`
    does).
    """

    label: str
    kind: str  # 'time' or 'distance'
    cycle: Any = None
    profile: Any = None
    head_s: float | None = None
    fingerprint: str = ""

    def for_problem(self, problem: Problem):
        """The point's time trace: the stored cycle, or the profile driven with this problem's truck.

        A distance-based profile is converted once per distinct truck as the
        driver sees it and reused by every point that shares it (the worker's
        cache): for VECTO's driver (``[problem] driver = "vecto"``) the key is
        the digest of the tabulated forces (:func:`optikit.data.vecto.driver.force_tables`,
        a few ms), so a point that changes the battery, the auxiliaries or a
        loss model reuses the trace; for the simple rule, the digest of its
        traction limit on a probe grid (:meth:`_probe_digest`).
        """
        if self.kind == "time":
            return self.cycle
        if problem.driver == "vecto":
            # imported here: the sweep package is imported by the CLI before the model is needed
            from optikit.backward.api import problem_driver_settings, vecto_driver_forces
            from optikit.backward.model import BackwardModel
            from optikit.data.vecto.driver import drive_tables, force_tables

            model = BackwardModel(problem)
            settings = problem_driver_settings(problem)
            tables = force_tables(self.profile, vecto_driver_forces(model, model.parameter_vector()), settings)
            key = (self.fingerprint, "vecto", tables.digest, settings)
            cyc = _CYCLE_CACHE.get(key)
            if cyc is None:
                cyc = drive_tables(self.profile, tables, settings)
                if self.head_s is not None:
                    cyc = cyc.head(self.head_s)
                _CYCLE_CACHE.put(key, cyc)
            return cyc
        from optikit.backward.api import traction_accel_limit_fn
        from optikit.data.vecto import profile_to_cycle

        limit = traction_accel_limit_fn(problem)
        key = (self.fingerprint, "simple", self._probe_digest(limit))
        cyc = _CYCLE_CACHE.get(key)
        if cyc is None:
            cyc = profile_to_cycle(self.profile, dt_s=1.0, traction_accel_mps2=limit)
            if self.head_s is not None:
                cyc = cyc.head(self.head_s)
            _CYCLE_CACHE.put(key, cyc)
        return cyc

    def _probe_digest(self, limit) -> str:
        """Digest of the simple rule's traction limit ``f(v, grade)`` on 64 speeds x 65 of the profile's grades.

        The rule reads the limit only at the profile's row grades; the limit is
        the envelope less the road load over the mass (a handful of constants),
        so two trucks equal on this grid drive the profile identically (about
        1 ms, against a conversion of 0.2 s to several seconds).
        """
        probe = getattr(self, "_probe", None)
        if probe is None:
            g = np.unique(np.concatenate((np.quantile(self.profile.grade, np.linspace(0, 1, 64)), [0.0])))
            v = np.linspace(0.0, 1.25 * float(np.max(self.profile.target_speed_mps)) + 2.0, 64)
            probe = (v[:, None], g[None, :])
            object.__setattr__(self, "_probe", probe)
        vals = np.ascontiguousarray(np.asarray(limit(*probe), dtype=float))
        return _sha(vals.tobytes())


def _resolve_cycle_path(spec: CycleSpec, base_dir: Path):
    from optikit.data.catalog import CYCLES_DIR, list_cycles

    if spec.name in list_cycles():
        return CYCLES_DIR / f"{spec.name}.csv"
    p = Path(spec.name)
    if not p.is_absolute() and (base_dir / p).exists():
        return base_dir / p
    return p


def _load_cycles(spec: SweepSpec, base: Problem) -> list[_CycleSource]:
    from optikit.data.catalog import cycle_kind, load_cycle
    from optikit.data.vecto import read_vecto_profile

    specs = spec.cycles or tuple(CycleSpec(name=c) for c in base.cycles)
    out = []
    for cs in specs:
        path = _resolve_cycle_path(cs, spec.base_dir if spec.cycles else Path(base.base_dir))
        if not path.exists():
            load_cycle(cs.name)  # raises CycleError, with the nearest built-in name
        if cycle_kind(path) == "distance":
            profile = read_vecto_profile(path)
            fp = _sha(_sha(path.read_bytes()) + f"|{cs.head_s}")
            src = _CycleSource(label=cs.label, kind="distance", profile=profile, head_s=cs.head_s, fingerprint=fp)
            # the base truck must be able to drive it (a CycleError names the distance and the grade)
            src.for_problem(base)
            out.append(src)
        else:
            cyc = load_cycle(path)
            if cs.head_s is not None:
                cyc = cyc.head(cs.head_s)
            fp = _sha(np.ascontiguousarray(np.vstack([cyc.time_s, cyc.speed_mps, cyc.grade])).tobytes())
            out.append(_CycleSource(label=cs.label, kind="time", cycle=cyc, head_s=cs.head_s, fingerprint=fp))
    return out


# --------------------------------------------------------------------------
# Worker-side caches and the actions
# --------------------------------------------------------------------------

class _LRU:
    def __init__(self, maxsize: int):
        self.maxsize = maxsize
        self.data: collections.OrderedDict = collections.OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, key):
        if key in self.data:
            self.data.move_to_end(key)
            self.hits += 1
            return self.data[key]
        self.misses += 1
        return None

    def put(self, key, value) -> None:
        self.data[key] = value
        self.data.move_to_end(key)
        while len(self.data) > self.maxsize:
            self.data.popitem(last=False)


#: Per-process caches (each Dask worker process has its own).
_SECTION_CACHE = _LRU(4096)
_CYCLE_CACHE = _LRU(16)

def _sha(data) -> str:
    if isinstance(data, str):
        data = data.encode()
    return hashlib.sha1(data).hexdigest()


def structure_key(problem: Problem) -> str:
    """Hash of everything of a problem that the backward model does not read through its parameter vector
    (:func:`optikit.backward.schema.structure_key`)."""
    return schema.structure_key(problem)


def simulate_cached(problem: Problem, cycle, timeseries: bool = False):
    """``simulate(problem, cycle)``, the summary only by default.

    The backward model shares its compiled step and kernel by structure, and a
    cycle's data are converted once per cycle object, so a point costs the
    kernel run and the problem build.
    """
    from optikit.backward.api import simulate

    return simulate(problem, cycle, timeseries=timeseries)


def _action_simulate(problem: Problem, cycle):
    return simulate_cached(problem, cycle)


def _validate_fn():
    import importlib

    mod = importlib.import_module("optikit.forward")
    fn = getattr(mod, "validate", None)
    if fn is None or inspect.ismodule(fn):
        fn = getattr(importlib.import_module("optikit.forward.validate"), "validate")
    return fn


def _optimise_fn():
    import importlib

    return getattr(importlib.import_module("optikit.study"), "optimise")


def _action_validate(problem: Problem, cycle, **options):
    return _validate_fn()(problem, cycle, **options)


def _action_optimise(problem: Problem, cycles, **options):
    return _optimise_fn()(problem, cycles, write=False, **options)


_ACTIONS = {"simulate": _action_simulate, "validate": _action_validate, "optimise": _action_optimise}


def _check_action(action: str, options: dict, source: str | None, base: Problem | None = None) -> None:
    """The action's function exists here, takes these options, and the base problem has what it needs."""
    if action == "simulate":
        if options:
            raise ConfigError(f"section '[options]': action 'simulate' takes no options, got "
                              f"{', '.join(options)}", source)
        return
    try:
        fn = _validate_fn() if action == "validate" else _optimise_fn()
    except (ImportError, AttributeError) as exc:
        where = "optikit.forward.validate" if action == "validate" else "optikit.study.optimise"
        raise ConfigError(f"field 'sweep.action': '{action}' needs {where}, which this installation lacks ({exc})",
                          source) from None
    if "write" in options:
        raise ConfigError("field 'options.write': a sweep stores its own results; write is always false", source)
    keys = ()
    if action == "optimise" and base is not None:
        keys = study_keys(base)  # ConfigError naming the base problem when [study] kind is missing or unknown
    sig = inspect.signature(fn)
    names = [n for n, p in sig.parameters.items() if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)][2:]
    if any(p.kind == p.VAR_KEYWORD for p in sig.parameters.values()):
        # what the ``**`` takes: optimise passes it to the study (its [study] keys), validate to the forward
        # simulator (its keyword arguments); a sweep stores its own results, so no results_root
        names = [n for n in names if n != "results_root"]
        if action == "optimise":
            names += [k for k in keys if k != "kind" and k not in names]
        else:
            fwd = inspect.signature(getattr(importlib.import_module("optikit.forward"), "simulate"))
            names += [n for n, p in fwd.parameters.items() if p.kind == p.KEYWORD_ONLY and n not in names]
    for k in options:
        if k not in names:
            raise ConfigError(f"unknown key 'options.{k}' for action '{action}'{did_you_mean(k, names)}; "
                              f"allowed: {', '.join(n for n in names if n != 'write') or 'none'}", source)


# --------------------------------------------------------------------------
# Rows
# --------------------------------------------------------------------------

def _scalar(v: Any) -> Any:
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, np.bool_):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    if isinstance(v, (list, tuple, np.ndarray)):
        try:
            return json.dumps(np.asarray(v).tolist())
        except (TypeError, ValueError):
            return str(v)
    return str(v)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        k = str(k)
        if isinstance(v, dict):
            if k == "losses_kwh" and not prefix:
                out.update({f"loss_{kk}_kwh": _scalar(vv) for kk, vv in v.items()})
            else:
                out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = _scalar(v)
    return out


def outputs_of(result: Any) -> tuple[str, dict]:
    """The status and the flat scalar outputs of an action's result.

    Uses ``result.to_dict()`` (or ``.summary``, or the dict itself); nested
    dicts are flattened as ``key.sub`` (the backward losses as
    ``loss_<part>_kwh``); lists become JSON text.  The status is
    ``result.status``, else ``'passed'``/``'failed'`` from ``result.passed``,
    else ``'ok'``.
    """
    if isinstance(result, dict):
        d = dict(result)
    elif hasattr(result, "to_dict"):
        d = dict(result.to_dict())
    elif hasattr(result, "summary"):
        d = dict(result.summary)
    else:
        d = {"value": result}
    status = getattr(result, "status", None) if not isinstance(result, dict) else None
    if status is None:
        status = d.get("status")
    if status is None and hasattr(result, "passed"):
        status = "passed" if result.passed else "failed"
    d.pop("status", None)
    d.pop("cycle", None)
    flat = _flatten(d)
    for k in list(flat):
        if k in META_COLUMNS:
            flat[f"out.{k}"] = flat.pop(k)
    return str(status or "ok"), flat


def _error_text(exc: BaseException) -> str:
    text = f"{type(exc).__name__}: {exc}".replace("\n", " ")
    return text if len(text) <= 1000 else text[:997] + "..."


# --------------------------------------------------------------------------
# Points and batches
# --------------------------------------------------------------------------

@dataclass(frozen=True)
class Point:
    """One point of a sweep: parameter values and a cycle (or all cycles, for ``optimise``).

    Attributes
    ----------
    index
        Position in the sweep's order.
    point_id
        Stable id: a hash of the action and its options, the base problem, the
        cycle data and the parameter values.
    cycle
        Cycle label (``'a+b'`` for an ``optimise`` point over cycles a and b).
    values
        ``{parameter name: value}``.
    """

    index: int
    point_id: str
    cycle: str
    values: dict


def _run_point(task: dict, point: tuple) -> dict:
    """Run one point; never raises (an error becomes the row's status and text)."""
    point_id, index, cycle_key, values = point
    t0 = time.perf_counter()
    row = {"point_id": point_id, "point": index, "cycle": cycle_key, **values, "action": task["action_name"]}
    model_s = model_cpu_s = float("nan")
    try:
        problem = build_problem(task["base"], task["params"], values, task["source"])
        sources = task["cycles"]
        action = task["action"]
        if task["multi_cycle"]:
            cycles = [sources[c].for_problem(problem) for c in task["cycle_keys"]]
            problem = dataclasses.replace(problem, cycles=tuple(task["cycle_keys"]),
                                          cycle_weights=task["cycle_weights"])
            arg = cycles
        else:
            arg = sources[cycle_key].for_problem(problem)
        t1, c1 = time.perf_counter(), time.process_time()
        res = action(problem, arg, **task["options"]) if task["options"] else action(problem, arg)
        model_s, model_cpu_s = time.perf_counter() - t1, time.process_time() - c1
        status, outs = outputs_of(res)
        row.update(status=status, error=None, **outs)
    except Exception as exc:  # noqa: BLE001 - a failing point is a row, never the end of the sweep
        row.update(status="error", error=_error_text(exc))
    row["model_s"] = model_s
    row["model_cpu_s"] = model_cpu_s
    row["point_s"] = time.perf_counter() - t0
    return row


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return "serial"


def _simulate_rows(task: dict, points: list) -> list[dict]:
    """Rows of ``simulate`` points, the designs of one truck structure on one cycle run as one batch.

    The points' problems are built (and checked) one by one; those that share
    the compiled step (:func:`optikit.backward.schema.structure_key`), the
    cycle and the controls go through :meth:`BackwardModel.evaluate_batch`
    together (one C call for the group).  Dual layouts with a split map take
    their controls from each point's demand, so they run one by one.
    """
    from optikit.backward.api import controls_for
    from optikit.backward.model import BackwardModel

    rows, groups = {}, collections.defaultdict(list)
    for pt in points:
        point_id, index, cycle_key, values = pt
        t0 = time.perf_counter()
        row = {"point_id": point_id, "point": index, "cycle": cycle_key, **values, "action": task["action_name"]}
        rows[point_id] = row
        try:
            problem = build_problem(task["base"], task["params"], values, task["source"])
            cycle = task["cycles"][cycle_key].for_problem(problem)
        except Exception as exc:  # noqa: BLE001 - a failing point is a row, never the end of the sweep
            row.update(status="error", error=_error_text(exc), model_s=float("nan"), model_cpu_s=float("nan"),
                       point_s=time.perf_counter() - t0)
            continue
        own_split = problem.powertrain.layout == "dual" and problem.controllers.get("split_map")
        key = (structure_key(problem), id(cycle)) if not own_split else (point_id,)
        groups[key].append((point_id, problem, cycle, time.perf_counter() - t0))
    for members in groups.values():
        t1, c1 = time.perf_counter(), time.process_time()
        try:
            first = members[0][1]
            model = BackwardModel(first)
            ctrl = controls_for(model, members[0][2])
            P = np.array([model.parameter_vector(schema.parameter_values(m[1])) for m in members])
            results = model.evaluate_batch(members[0][2], P, ctrl)
            outs = [outputs_of(r) for r in results]
            err = None
        except Exception as exc:  # noqa: BLE001
            outs, err = None, _error_text(exc)
        dt, dc = (time.perf_counter() - t1) / len(members), (time.process_time() - c1) / len(members)
        for j, (point_id, _, _, t_build) in enumerate(members):
            row = rows[point_id]
            if err is None:
                status, o = outs[j]
                row.update(status=status, error=None, **o)
            else:
                row.update(status="error", error=err)
            row.update(model_s=dt, model_cpu_s=dc, point_s=t_build + dt)
    return [rows[pt[0]] for pt in points]


def _run_batch(task: dict, points: list) -> dict:
    """Run a batch of points (on a worker, or in-process); returns the rows."""
    worker, host, pid = _worker_name(), socket.gethostname(), os.getpid()
    if task["action"] is _action_simulate and not task["multi_cycle"] and not task["options"]:
        batch = _simulate_rows(task, points)
    else:
        batch = [_run_point(task, pt) for pt in points]
    rows = []
    for row in batch:
        row.update(worker=worker, host=host, pid=pid,
                   finished_at=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds"))
        rows.append(row)
    return {"rows": rows, "worker": worker, "pid": pid}


def _worker_check() -> dict:
    """Run on every worker before the sweep: its optikit version, and the imports done (CasADi) up front."""
    import optikit
    import optikit.backward.api  # noqa: F401 - warm-up: CasADi and the model, off the first batch's clock

    return {"optikit": optikit.__version__, "pid": os.getpid()}


# --------------------------------------------------------------------------
# The store
# --------------------------------------------------------------------------

def _arrow_type(values: list):
    import pyarrow as pa

    seen = {type(v) for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))}
    if not seen:
        return None
    if seen <= {bool}:
        return pa.bool_()
    if seen <= {int}:
        return pa.int64()
    if seen <= {int, float}:
        return pa.float64()
    if seen <= {str}:
        return pa.string()
    return pa.string()


def _null(v) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v))


class SweepStore:
    """The Parquet dataset of one sweep: ``<root>/<name>/points/*.parquet`` and ``sweep.json``.

    Parameters
    ----------
    path
        The sweep's folder, ``results/<name>``.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.points_dir = self.path / "points"
        self.meta_path = self.path / "sweep.json"
        self.types: dict[str, Any] = {}

    def files(self) -> list[Path]:
        """The completed batch files, in write order."""
        if not self.points_dir.is_dir():
            return []
        return sorted(p for p in self.points_dir.glob("*.parquet") if not p.name.startswith("."))

    def read(self) -> pd.DataFrame:
        """All stored rows, de-duplicated on ``point_id`` (see :func:`read_results`)."""
        return read_results(self.path)

    def meta(self) -> dict | None:
        if not self.meta_path.is_file():
            return None
        try:
            return json.loads(self.meta_path.read_text())
        except (OSError, ValueError):
            return None

    def clean_tmp(self) -> int:
        """Remove temporary files of batches that were being written when a run died."""
        n = 0
        if self.points_dir.is_dir():
            for p in self.points_dir.glob(".tmp-*"):
                p.unlink(missing_ok=True)
                n += 1
        return n

    def create(self, meta: dict, copies: dict[str, Path]) -> None:
        """Create the folder with ``sweep.json`` and copies of the input files (atomically each)."""
        self.points_dir.mkdir(parents=True, exist_ok=True)
        for name, src in copies.items():
            if src and Path(src).is_file():
                self._atomic_bytes(self.path / name, Path(src).read_bytes())
        self._atomic_bytes(self.meta_path, json.dumps(jsonable(meta), indent=2).encode())

    def _atomic_bytes(self, dest: Path, data: bytes) -> None:
        tmp = dest.parent / f".tmp-{uuid.uuid4().hex}-{dest.name}"
        tmp.write_bytes(data)
        os.replace(tmp, dest)

    def learn_types(self, rows: list[dict]) -> None:
        cols: dict[str, list] = collections.defaultdict(list)
        for r in rows:
            for k, v in r.items():
                cols[k].append(v)
        for k, vals in cols.items():
            t = _arrow_type(vals)
            if t is None:
                continue
            old = self.types.get(k)
            if old is None or old == t:
                self.types[k] = t
            elif {str(old), str(t)} <= {"int64", "double"}:
                import pyarrow as pa

                self.types[k] = pa.float64()
            else:
                import pyarrow as pa

                self.types[k] = pa.string()

    def write_batch(self, rows: list[dict], columns: list[str]) -> Path:
        """Write one batch's rows as a Parquet file, atomically (temporary name, then ``os.replace``)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        self.learn_types(rows)
        names = list(columns) + [c for c in self._union(rows) if c not in columns]
        for c in self.types:
            if c not in names:
                names.append(c)
        arrays, fields = [], []
        for c in names:
            vals = [r.get(c) for r in rows]
            t = self.types.get(c)
            if t is None:
                t = pa.string()  # all missing so far: a typed null column
            if str(t) == "string":
                vals = [None if _null(v) else str(v) for v in vals]
            elif str(t) == "double":
                vals = [None if v is None else float(v) for v in vals]
            elif str(t) == "int64":
                vals = [None if _null(v) else int(v) for v in vals]
            elif str(t) == "bool":
                vals = [None if _null(v) else bool(v) for v in vals]
            arrays.append(pa.array(vals, type=t))
            fields.append(pa.field(c, t))
        table = pa.Table.from_arrays(arrays, schema=pa.schema(fields))
        self.points_dir.mkdir(parents=True, exist_ok=True)
        name = f"{time.time_ns():020d}-{uuid.uuid4().hex[:8]}.parquet"
        tmp = self.points_dir / f".tmp-{name}"
        pq.write_table(table, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        dest = self.points_dir / name
        os.replace(tmp, dest)
        return dest

    @staticmethod
    def _union(rows: list[dict]) -> list[str]:
        seen: dict[str, None] = {}
        for r in rows:
            for k in r:
                seen.setdefault(k, None)
        return list(seen)


def read_results(path: str | Path) -> pd.DataFrame:
    """Read a sweep's Parquet dataset (``results/<sweep>`` or its ``points/`` folder).

    Each batch file is read on its own and the tables concatenated, so files
    written by different runs (with different output columns) combine; rows
    are de-duplicated on ``point_id``: the first written row that is not an
    error is kept, else (a point that failed every time) the last error row.

    Returns
    -------
    pandas.DataFrame
        One row per stored point; empty (no columns) when nothing is stored.
    """
    p = Path(path)
    pdir = p / "points" if (p / "points").is_dir() else p
    files = sorted(f for f in pdir.glob("*.parquet") if not f.name.startswith(".")) if pdir.is_dir() else []
    frames = []
    for f in files:
        try:
            frames.append(pd.read_parquet(f))
        except Exception as exc:  # noqa: BLE001 - pyarrow's errors for a damaged file
            raise InputError(f"unreadable batch file ({_error_text(exc)[:200]}); remove it and run the sweep "
                             f"again with --resume", str(f)) from None
    frames = [f for f in frames if len(f)]
    if not frames:
        return pd.DataFrame()
    df = pd.concat(frames, ignore_index=True, sort=False)
    order = np.arange(len(df))
    failed = (df["status"] == "error").to_numpy() if "status" in df else np.zeros(len(df), bool)
    # rank: successful rows first in write order, then error rows newest first (a retried point keeps its
    # success, a point that failed again its latest error); the kept rows stay in write order
    rank = np.where(failed, len(df) + (len(df) - order), order)
    keep = df.assign(_rank=rank).sort_values("_rank", kind="stable").drop_duplicates("point_id", keep="first")
    return df.loc[np.sort(keep.index.to_numpy())].reset_index(drop=True)


def _versions() -> dict:
    """Versions of Python and of the libraries a sweep uses (only those already imported: no slow imports)."""
    import platform
    import sys

    out = {"python": platform.python_version()}
    for mod in ("optikit", "casadi", "numpy", "pandas", "pyarrow", "dask", "distributed"):
        m = sys.modules.get(mod)
        if m is not None and hasattr(m, "__version__"):
            out[mod] = m.__version__
    return out


# --------------------------------------------------------------------------
# The plan: everything checked, nothing written
# --------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class SweepPlan:
    """A checked sweep: its points, the base problem, the cycles, the results folder.

    Built by :func:`plan_sweep`, which checks everything and writes nothing.
    """

    spec: SweepSpec
    base: Problem
    params: list
    cycles: dict
    points: list
    context: str
    store: SweepStore
    action: Callable
    action_name: str
    options: dict = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return len(self.points)

    def task(self) -> dict:
        multi = self.action_name == "optimise"
        keys = list(self.cycles)
        weights = tuple(self.base.cycle_weights) if (multi and not self.spec.cycles
                                                     and len(self.base.cycle_weights) == len(keys)) \
            else tuple(1.0 for _ in keys)
        return {"base": self.base, "params": self.params, "source": self.spec.source or None,
                "action": self.action, "action_name": self.action_name, "options": dict(self.options),
                "multi_cycle": multi, "cycle_keys": keys, "cycle_weights": weights, "cycles": self.cycles}


def _as_spec(spec: SweepSpec | str | Path) -> SweepSpec:
    return spec if isinstance(spec, SweepSpec) else load_sweep(spec)


def plan_sweep(spec: SweepSpec | str | Path, *, results_dir: str | Path | None = None,
               action: Callable | None = None, options: dict | None = None) -> SweepPlan:
    """Check a sweep completely and enumerate its points, without writing anything.

    Parameters
    ----------
    spec
        A :class:`SweepSpec` or the path of a sweep TOML file.
    results_dir
        Root of the results; default :func:`optikit.results.store.default_results_dir`.
    action
        A function ``action(problem, cycle, **options)`` run at each point
        instead of the spec's action (extensions, tests); it must be importable
        by the workers.  The spec's action name is still used for the ids.
    options
        Keyword arguments of ``action`` (default: the spec's ``[options]``).

    Raises
    ------
    ConfigError
        Unknown parameter (with the nearest name), an out-of-range value at any
        point, an unknown option, a missing base problem.
    CycleError
        A cycle that does not exist or cannot be read.
    """
    from optikit.results.store import default_results_dir

    spec = _as_spec(spec)
    src = spec.source or None
    base = load_problem(spec.base)
    params = [_resolve(p.name, base, src) for p in spec.parameters]
    opts = dict(spec.options if options is None else options)
    if action is None:
        _check_action(spec.action, opts, src, base)
        fn = _ACTIONS[spec.action]
    else:
        fn = action

    # coerce and check every value, then build every point's problem (range checks)
    by_name = {p.name: p for p in params}
    kind = {p.name: p.kind for p in spec.parameters}
    for ps, rp in zip(spec.parameters, params):
        for v in (ps.lo, ps.hi) if ps.kind == "lhs" else ps.values:
            _coerce(rp, v, ps.kind, src)
    designs = [{k: _coerce(by_name[k], v, kind[k], src) for k, v in d.items()} for d in design_points(spec)]
    for d in designs:
        build_problem(base, params, d, src)

    sources = _load_cycles(spec, base)
    cycles = {c.label: c for c in sources}
    context = _sha(json.dumps(jsonable({"action": spec.action, "options": opts, "base": base.raw,
                                         "custom": getattr(action, "__qualname__", None)}), sort_keys=True))
    points = []
    if spec.action == "optimise":
        label = "+".join(cycles)
        cfp = _sha("|".join(c.fingerprint for c in sources))
        cyc_iter = [(label, cfp)]
    else:
        cyc_iter = [(c.label, c.fingerprint) for c in sources]
    for label, cfp in cyc_iter:
        for d in designs:
            pid = _sha(json.dumps(jsonable({"context": context, "cycle": cfp, "params": d}), sort_keys=True))[:16]
            points.append(Point(index=len(points), point_id=pid, cycle=label, values=d))
    root = Path(results_dir) if results_dir is not None else default_results_dir()
    return SweepPlan(spec=spec, base=base, params=params, cycles=cycles, points=points, context=context,
                     store=SweepStore(root / spec.name), action=fn, action_name=spec.action, options=opts)


# --------------------------------------------------------------------------
# Result
# --------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class SweepResult:
    """What a sweep run did, and the table of all its points.

    Attributes
    ----------
    name
        The sweep's name.
    status
        ``'complete'`` (every point has a row) or ``'partial'`` (stopped by
        ``max_batches``).
    path
        The sweep's results folder.
    table
        One row per point of the sweep stored so far, in the sweep's order.
    n_points
        Points of the sweep.
    n_new
        Points run by this call.
    n_skipped
        Points found already done (``resume``).
    counts
        Rows by status.
    workers
        Number of workers (0 = in-process).
    scheduler
        Scheduler address, ``'local'`` or ``'serial'``.
    batch_size
        Points per batch.
    n_batches
        Batches run by this call.
    check_s
        Time to check the sweep and enumerate its points. [s]
    startup_s
        Time to start or reach the cluster. [s]
    run_s
        Time from the first batch submitted to the last written. [s]
    wall_s
        Total time of the call. [s]
    parameters
        Names of the swept parameters (input columns of the table).
    """

    name: str
    status: str
    path: Path
    table: pd.DataFrame = field(repr=False)
    parameters: tuple = ()
    n_points: int = 0
    n_new: int = 0
    n_skipped: int = 0
    counts: dict = field(default_factory=dict)
    workers: int = 0
    scheduler: str = "serial"
    batch_size: int = 1
    n_batches: int = 0
    check_s: float = 0.0
    startup_s: float = 0.0
    run_s: float = 0.0
    wall_s: float = 0.0

    @property
    def success(self) -> bool:
        """True when every point has a row (some may have failed: see ``counts['error']``)."""
        return self.status == "complete"

    @property
    def n_errors(self) -> int:
        return int(self.counts.get("error", 0))

    @property
    def rate_points_s(self) -> float:
        """Points run per second by this call, cluster start excluded. [1/s]"""
        return self.n_new / self.run_s if self.run_s > 0 else float("nan")

    def to_pandas(self) -> pd.DataFrame:
        return self.table

    def to_dict(self) -> dict:
        """Summary figures (without the table)."""
        return {"name": self.name, "status": self.status, "path": str(self.path),
                "parameters": list(self.parameters), "n_points": self.n_points,
                "n_new": self.n_new, "n_skipped": self.n_skipped, "counts": dict(self.counts),
                "workers": self.workers, "scheduler": self.scheduler, "batch_size": self.batch_size,
                "n_batches": self.n_batches, "check_s": self.check_s, "startup_s": self.startup_s,
                "run_s": self.run_s, "wall_s": self.wall_s, "rate_points_s": self.rate_points_s}


# --------------------------------------------------------------------------
# Execution
# --------------------------------------------------------------------------

def _probe_scheduler(address: str, timeout_s: float) -> None:
    """A plain TCP connection to the scheduler's host and port, so that a wrong address fails fast and cleanly."""
    from distributed.comm import parse_address, parse_host_port

    try:
        proto, loc = parse_address(address)
        if proto not in ("tcp", "tls", "ws", "wss"):
            return  # inproc://, ucx://: left to Dask
        host, port = parse_host_port(loc, 8786)
    except (ValueError, TypeError):
        raise InputError(f"'{address}' is not a scheduler address like tcp://HOST:8786", "--scheduler") from None
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        reason = str(exc) or type(exc).__name__
        raise InputError(f"no Dask scheduler answered at '{address}' within {timeout_s:g} s ({reason}); start one "
                         f"with 'dask scheduler' and workers with 'dask worker {address}'", "--scheduler") from None


def _connect(scheduler: str | None, workers: int | None, timeout_s: float):
    """A Dask client (and the local cluster it owns, if any); raises InputError when unreachable."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError("dask.distributed is not installed: pip install 'optikit[dist]', or run with --serial",
                         "--scheduler" if scheduler else "--workers") from None
    if scheduler:
        _probe_scheduler(scheduler, timeout_s)
        client = Client.__new__(Client)  # keep a handle, to close a half-made client (else __del__ hangs)
        try:
            client.__init__(scheduler, timeout=f"{timeout_s}s", set_as_default=False)
        except Exception as exc:  # noqa: BLE001 - OSError, TimeoutError: something else listens there
            try:
                client.close(timeout=1)
            except Exception:  # noqa: BLE001
                pass
            raise InputError(f"'{scheduler}' accepts connections but no Dask scheduler answered within "
                             f"{timeout_s:g} s ({_error_text(exc)[:80]}); check the address and port of "
                             f"'dask scheduler'", "--scheduler") from None
        try:
            client.wait_for_workers(1, timeout=timeout_s)
        except Exception:  # noqa: BLE001 - TimeoutError
            client.close()
            raise InputError(f"the Dask scheduler at '{scheduler}' has no workers after {timeout_s:g} s; start "
                             f"some with 'dask worker {scheduler}'", "--scheduler") from None
        try:
            info = client.run(_worker_check)
        except Exception as exc:  # noqa: BLE001 - a worker without optikit
            client.close()
            raise InputError(f"the workers of '{scheduler}' cannot run optikit ({_error_text(exc)}); install "
                             f"optikit on every worker", "--scheduler") from None
        import optikit

        bad = sorted(a for a, v in info.items() if v.get("optikit") != optikit.__version__)
        if bad:
            client.close()
            raise InputError(f"worker(s) {', '.join(bad)} of '{scheduler}' run another optikit version than "
                             f"{optikit.__version__}", "--scheduler")
        return client, None, len(info)
    import dask

    n = workers or max(1, os.cpu_count() or 1)
    # Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536, which pins glibc's mmap threshold: every
    # per-step output matrix of the model is then mmap'd and unmapped: 19-22 ms instead of 12 ms per point on
    # the urban-delivery cycle, measured on the development VM.  Our workers live for one sweep: leave malloc
    # at its defaults.
    # The scheduler always runs an HTTP server (health, metrics): on a free port, never a clash on 8787.
    with dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address="127.0.0.1:0",
                               host="127.0.0.1", silence_logs=logging.ERROR)
    client = Client(cluster, set_as_default=False)
    client.run(_worker_check)
    return client, cluster, n


def _batches(points: list[Point], size: int) -> list[list[Point]]:
    out: list[list[Point]] = []
    for p in points:  # points come cycle by cycle: never mix cycles in a batch
        if out and len(out[-1]) < size and out[-1][-1].cycle == p.cycle:
            out[-1].append(p)
        else:
            out.append([p])
    return out


def _auto_batch_size(n_todo: int, n_workers: int, action: str) -> int:
    cap = MAX_BATCH.get(action, 8)
    return int(max(1, min(cap, math.ceil(n_todo / max(1, n_workers * BATCHES_PER_WORKER)))))


def _payload(points: list[Point]) -> list:
    return [(p.point_id, p.index, p.cycle, p.values) for p in points]


def _execute_serial(plan, batches, on_rows, should_stop):
    task = plan.task()
    for b in batches:
        if should_stop():
            return
        on_rows(_run_batch(task, _payload(b))["rows"])


def _killed_row(plan, p: Point) -> dict:
    return {"point_id": p.point_id, "point": p.index, "cycle": p.cycle, **p.values, "action": plan.action_name,
            "status": "error",
            "error": "KilledWorker: the worker process died while running this point alone, on every retry",
            "model_s": float("nan"), "model_cpu_s": float("nan"), "point_s": float("nan"), "worker": None, "host": None, "pid": None,
            "finished_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")}


def _execute_dask(client, plan, batches, on_rows, should_stop):
    """Run the batches on a Dask cluster, storing each as it completes.

    A worker that dies makes Dask reschedule the tasks it held.  A task whose
    workers die ``allowed-failures`` times raises ``KilledWorker``: its points
    are set aside (they may only have shared a worker with the culprit) and,
    once everything else is done, run again one at a time, alone on the
    cluster, so that only a point that kills its worker by itself gets an
    error row.
    """
    from distributed import as_completed

    try:
        from distributed.scheduler import KilledWorker
    except ImportError:  # pragma: no cover - older layout
        from distributed import KilledWorker

    task = plan.task()
    run_id = uuid.uuid4().hex[:8]
    tries: dict[str, int] = {}
    suspects: list[Point] = []
    meta: dict[str, tuple] = {}  # key -> (future, batch) of every batch not yet stored

    def submit(batch: list[Point]):
        key = f"optikit-sweep-{plan.spec.name}-{run_id}-{batch[0].index}-{len(batch)}-{uuid.uuid4().hex[:6]}"
        fut = client.submit(_run_batch, task, _payload(batch), key=key, pure=False)
        meta[fut.key] = (fut, batch)
        return fut

    def outcome(fut, batch: list[Point], alone: bool):
        """The batch's rows, or None when it was set aside or resubmitted."""
        try:
            return fut.result()["rows"]
        except KilledWorker:
            if alone:
                return [_killed_row(plan, batch[0])]
            suspects.extend(batch)
            return None
        except Exception as exc:  # noqa: BLE001 - the batch function itself failed (environment, not a point)
            key = batch[0].point_id
            tries[key] = tries.get(key, 0) + 1
            if tries[key] <= 1:
                return submit(batch)
            raise SimulationError(f"a batch of sweep '{plan.spec.name}' failed twice outside its points: "
                                  f"{_error_text(exc)}; completed batches are saved, rerun with --resume") from exc
        finally:
            fut.release()

    ac = as_completed([submit(b) for b in batches], loop=client.loop)
    try:
        for fut in ac:
            batch = meta.pop(fut.key)[1]
            rows = outcome(fut, batch, alone=False)
            if rows is None:
                continue
            if not isinstance(rows, list):  # resubmitted
                ac.add(rows)
                continue
            on_rows(rows)
            if should_stop():
                return
        while suspects and not should_stop():
            p = suspects.pop(0)
            fut = submit([p])
            rows = outcome(fut, [p], alone=True)  # blocks until the point is done
            meta.pop(fut.key, None)
            while not isinstance(rows, list):  # resubmitted after an environment error
                again = rows
                rows = outcome(again, [p], alone=True)
                meta.pop(again.key, None)
            on_rows(rows)
    finally:
        ac.clear()
        pending = [f for f, _ in meta.values()]
        if pending:
            client.cancel(pending)


def run_sweep(spec: SweepSpec | str | Path, *, scheduler: str | None = None, workers: int | None = None,
              serial: bool = False, resume: bool = False, results_dir: str | Path | None = None,
              batch_size: int | None = None, max_batches: int | None = None, connect_timeout_s: float = 10.0,
              progress: bool | Progress = True, action: Callable | None = None, options: dict | None = None,
              on_batch: Callable[[int, int], None] | None = None) -> SweepResult:
    """Run a design-space sweep and store one row per point under ``results/<sweep>/``.

    Parameters
    ----------
    spec
        A :class:`SweepSpec` or the path of a sweep TOML file.
    scheduler
        Address of an existing Dask scheduler (``tcp://host:8786``); default:
        start a local cluster of ``workers`` processes.
    workers
        Worker processes of the local cluster; default the number of CPUs.
    serial
        Run in this process, without Dask (reference runs, debugging).
    resume
        Complete a sweep whose folder already holds some points; without it, a
        folder holding points is an error.
    results_dir
        Root of the results; default ``$OPTIKIT_RESULTS`` or ``./results``.
    batch_size
        Points per task; default the spec's, else chosen from the number of
        points and workers (at most :data:`MAX_BATCH` for the action).
    max_batches
        Stop after this many batches are written (a trial run; complete it with
        ``resume=True``).
    connect_timeout_s
        How long to wait for the scheduler and its first worker. [s]
    progress
        Show the progress bar on stderr (or a :class:`Progress` to draw into).
    action, options
        A custom point function and its keyword arguments, see :func:`plan_sweep`.
    on_batch
        Called as ``on_batch(batches_written, points_written)`` after each batch
        is stored (tests, monitoring).

    Returns
    -------
    SweepResult
        With ``.table`` (``.to_pandas()``) holding every stored point of the sweep.

    Raises
    ------
    InputError
        Any bad input (see :func:`plan_sweep`), a folder already holding points
        without ``resume``, a folder of another sweep definition, an unreachable
        scheduler.  Nothing is written in these cases.
    """
    t_start = time.perf_counter()
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise InputError(f"--workers {workers!r}: expected an integer >= 1", "--workers")
    if batch_size is not None and (isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1):
        raise InputError(f"--batch-size {batch_size!r}: expected an integer >= 1", "--batch-size")
    if max_batches is not None and (isinstance(max_batches, bool) or not isinstance(max_batches, int)
                                    or max_batches < 1):
        raise InputError(f"--max-batches {max_batches!r}: expected an integer >= 1", "--max-batches")
    if not (connect_timeout_s > 0 and math.isfinite(connect_timeout_s)):
        raise InputError(f"--connect-timeout {connect_timeout_s!r}: expected a number of seconds > 0",
                         "--connect-timeout")
    if serial and scheduler:
        raise InputError("give either serial or a scheduler, not both", "--serial")

    plan = plan_sweep(spec, results_dir=results_dir, action=action, options=options)
    store = plan.store
    ids = {p.point_id for p in plan.points}
    meta = store.meta()
    existing = store.read() if store.points_dir.is_dir() else pd.DataFrame()
    n_stored = len(existing)
    if n_stored and not resume:
        raise InputError(f"{store.path} already holds {n_stored} stored point(s); pass --resume to complete "
                         f"the sweep, or remove the folder or rename the sweep", plan.spec.source or None)
    if meta is not None and meta.get("context") not in (None, plan.context) and n_stored:
        raise ConfigError(f"{store.path} holds a sweep with another base problem, action or options than "
                          f"this one; rename the sweep ([sweep] name) or remove the folder",
                          plan.spec.source or None)
    # a point stored with status 'error' is not done: --resume runs it again
    done_ids = set(existing.loc[existing["status"] != "error", "point_id"]) & ids if n_stored else set()
    todo = [p for p in plan.points if p.point_id not in done_ids]
    check_s = time.perf_counter() - t_start

    # --- reach the cluster before anything is written
    t0 = time.perf_counter()
    client = cluster = None
    n_workers = 0
    if not serial and todo:
        client, cluster, n_workers = _connect(scheduler, workers, connect_timeout_s)
    startup_s = time.perf_counter() - t0
    size = batch_size or plan.spec.batch_size or _auto_batch_size(len(todo), max(1, n_workers), plan.action_name)
    batches = _batches(todo, size)

    try:
        store.create({"name": plan.spec.name, "context": plan.context, "spec": plan.spec.to_dict(),
                      "parameters": list(plan.spec.parameter_names), "cycles": list(plan.cycles),
                      "n_points": plan.n_points, "created": (meta or {}).get("created") or
                      _dt.datetime.now().isoformat(timespec="seconds"),
                      "updated": _dt.datetime.now().isoformat(timespec="seconds"), "versions": _versions()},
                     {"sweep.toml": Path(plan.spec.source) if plan.spec.source else None,
                      "problem.toml": Path(plan.spec.base)})
        store.clean_tmp()
        if n_stored:
            store.learn_types(existing.to_dict("records"))

        if isinstance(progress, Progress):
            bar = progress
        else:
            bar = Progress(plan.n_points, done=len(done_ids), label=plan.spec.name, enabled=bool(progress))
        bar.start()
        columns = list(META_COLUMNS[:3]) + list(plan.spec.parameter_names) + list(META_COLUMNS[3:6])
        state = {"batches": 0, "points": 0}

        def on_rows(rows: list[dict]) -> None:
            store.write_batch(rows, columns)
            state["batches"] += 1
            state["points"] += len(rows)
            bar.update(len(rows), errors=sum(r.get("status") == "error" for r in rows))
            if on_batch is not None:
                on_batch(state["batches"], state["points"])

        def should_stop() -> bool:
            return max_batches is not None and state["batches"] >= max_batches

        t_run = time.perf_counter()
        try:
            if client is None:
                _execute_serial(plan, batches, on_rows, should_stop)
            else:
                _execute_dask(client, plan, batches, on_rows, should_stop)
        except BaseException as exc:  # Ctrl-C, or a failure outside the points: say what is kept
            how = "interrupted" if isinstance(exc, KeyboardInterrupt) else "stopped"
            bar.close(f"{how}: {len(done_ids) + state['points']}/{plan.n_points} points saved in "
                      f"{store.path}; complete the sweep with --resume")
            raise
        run_s = time.perf_counter() - t_run
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()

    table = store.read()
    stale = 0
    if len(table):
        stale = int((~table["point_id"].isin(ids)).sum())
        order = {p.point_id: p.index for p in plan.points}
        table = table[table["point_id"].isin(ids)].copy()
        table["point"] = table["point_id"].map(order).astype("int64")
        table = table.sort_values("point").reset_index(drop=True)
    counts = {str(k): int(v) for k, v in table["status"].value_counts().items()} if len(table) else {}
    status = "complete" if len(table) == plan.n_points else "partial"
    bar.close(f"{stale} stored row(s) of points no longer in the sweep were ignored" if stale else None)
    table.attrs.update({"sweep": plan.spec.name, "status": status, "path": str(store.path)})
    return SweepResult(name=plan.spec.name, status=status, path=store.path, table=table,
                       parameters=plan.spec.parameter_names, n_points=plan.n_points,
                       n_new=state["points"], n_skipped=len(done_ids), counts=counts, workers=n_workers,
                       scheduler=scheduler or ("local" if client is not None else "serial"), batch_size=size,
                       n_batches=state["batches"], check_s=check_s, startup_s=startup_s, run_s=run_s,
                       wall_s=time.perf_counter() - t_start)


def sweep(spec: SweepSpec | str | Path, **kwargs) -> pd.DataFrame:
    """Run a sweep (see :func:`run_sweep`, same arguments) and return its table.

    Returns
    -------
    pandas.DataFrame
        One row per point: the point id and index, the cycle, the inputs (one
        column per parameter, named as in the sweep file), ``action``,
        ``status``, ``error``, the outputs, the timings ``model_s`` (the
        action's wall time), ``model_cpu_s`` (its CPU time: far below
        ``model_s`` means the CPUs were shared) and ``point_s`` (the whole
        point), all in [s], and the worker that ran it.  ``df.attrs`` holds the
        sweep's name, status and results folder.
    """
    return run_sweep(spec, **kwargs).to_pandas()
