"""Forward-facing validation simulator: a PI driver drives the truck in time (thesis sections 2.3-2.4).

* :func:`simulate` runs the forward simulation of a problem over a cycle and
  returns a :class:`ForwardResult` (status, summary, time series);
* :func:`validate` runs the backward model and the forward simulator on the same
  design and controllers and returns a :class:`ValidationResult` (energy gap,
  gap by loss part, tracking);
* :class:`DriverSettings` holds the PI driver's gains and options.

The physics is the backward model's
(:meth:`optikit.backward.model.BackwardModel.powertrain_response`); see
:mod:`optikit.forward.simulator` for the step, the integration scheme and how
the cycle runs without Python work per step, :mod:`optikit.forward.driver` for
the driver and how its gains were tuned.
"""

from optikit.forward.driver import TRACE_TOLERANCE_KMH, DriverSettings, check_loop_stability
from optikit.forward.simulator import ForwardModel, ForwardResult, default_shift_map, simulate
from optikit.forward.validate import DEFAULT_TOLERANCE_PCT, ValidationResult, validate

__all__ = ["simulate", "validate", "ForwardResult", "ValidationResult", "DriverSettings", "ForwardModel",
           "default_shift_map", "check_loop_stability", "TRACE_TOLERANCE_KMH", "DEFAULT_TOLERANCE_PCT"]
