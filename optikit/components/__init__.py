"""Component physics as pure functions.

Every function here accepts floats, numpy arrays and CasADi symbols alike (the
non-smooth parts go through :mod:`optikit.nonsmooth`), and reads its
parameters from the dataclasses of :mod:`optikit.config`, whose fields may
themselves be CasADi symbols.  The backward model, the optimisers and the
forward simulator all call these functions; there is no second copy.

Signs: traction force/torque > 0, regeneration < 0; battery power > 0 is
discharge.
"""

from optikit.components import auxiliaries, battery, brakes, efficiency, inverter, motor, transmission, vehicle

__all__ = ["auxiliaries", "battery", "brakes", "efficiency", "inverter", "motor", "transmission", "vehicle"]
