"""Result of a backward evaluation: summary figures and the time series."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from optikit.units import J_PER_KWH



@dataclass(frozen=True, eq=False)
class BackwardResult:
    """What the backward model computed over one cycle.

    Attributes
    ----------
    summary
        Headline figures (see :meth:`to_dict`), energies in kWh, distances in km.
    timeseries
        One row per step: every output of :data:`optikit.backward.OUTPUTS` plus
        time, speed and grade.
    """

    cycle_name: str
    summary: dict
    timeseries: pd.DataFrame = field(repr=False)
    params: dict = field(default_factory=dict, repr=False)

    @property
    def status(self) -> str:
        """'ok', or 'infeasible' when some steps are beyond the envelope."""
        return "ok" if self.summary["infeasible_steps"] == 0 else "infeasible"

    @property
    def kwh_per_km(self) -> float:
        return self.summary["kwh_per_km"]

    def to_dict(self) -> dict:
        return {"cycle": self.cycle_name, "status": self.status, **self.summary}

    def to_pandas(self) -> pd.DataFrame:
        return self.timeseries

    @staticmethod
    def _summary(model, cycle, totals, soc_end, n_infeasible) -> dict:
        from optikit.backward.model import LOSS_PARTS, OUTPUTS

        tot = {n: float(totals[i]) for i, n in enumerate(OUTPUTS)}
        st = cycle.steps()
        distance_m = float(np.sum(st["speed_mps"] * st["dt_s"]))
        e_batt = tot["battery_power_w"] / J_PER_KWH
        losses = {k: tot[f"loss_{k}_w"] / J_PER_KWH for k in LOSS_PARTS}
        dist_km = distance_m / 1000.0
        kwh_km = e_batt / dist_km if dist_km > 0 else float("nan")
        usable = model.problem.battery.usable_energy_kwh
        summary = {
            "energy_kwh": e_batt,
            "distance_km": dist_km,
            "duration_s": float(np.sum(st["dt_s"])),
            "kwh_per_km": kwh_km,
            "range_km": usable / kwh_km if kwh_km > 0 else float("inf"),
            "regen_kwh": tot["regen_battery_power_w"] / J_PER_KWH,
            "regen_wheel_kwh": tot["regen_wheel_power_w"] / J_PER_KWH,
            "traction_wheel_kwh": tot["traction_wheel_power_w"] / J_PER_KWH,
            "infeasible_steps": int(n_infeasible),
            "unmet_wheel_kwh": tot["unmet_wheel_power_w"] / J_PER_KWH,
            "soc_end": soc_end,
            "losses_kwh": losses,
        }
        return summary

    @classmethod
    def from_totals(cls, model, cycle, totals, soc_end, n_infeasible, p):
        """A result with the summary only (empty time series)."""
        summary = cls._summary(model, cycle, totals, soc_end, n_infeasible)
        params = dict(zip(model.param_names, map(float, p)))
        return cls(cycle_name=cycle.name, summary=summary, timeseries=pd.DataFrame(), params=params)

    @classmethod
    def from_arrays(cls, model, cycle, Y, totals, soc_end, p, ctrl):
        from optikit.backward.model import OUTPUTS, output_index

        infeasible = Y[output_index("infeasible")] > 0.5
        summary = cls._summary(model, cycle, totals, soc_end, np.count_nonzero(infeasible))
        st = cycle.steps()
        t_end = cycle.time_s[1:]
        df = pd.DataFrame(Y.T, columns=list(OUTPUTS))
        df.insert(0, "time_s", t_end)
        df.insert(1, "dt_s", st["dt_s"])
        df.insert(2, "speed_mps", st["speed_mps"])
        df.insert(3, "accel_mps2", st["accel_mps2"])
        df.insert(4, "grade", st["grade"])
        for i, n in enumerate(("gear", "front_share", "front_regen_share", "front_on", "rear_on")):
            df[f"ctrl_{n}"] = ctrl[i]
        df["infeasible"] = infeasible
        params = dict(zip(model.param_names, map(float, p)))
        return cls(cycle_name=cycle.name, summary=summary, timeseries=df, params=params)
