"""The figures of each study kind, drawn from its result (plots never solve).

:data:`FIGURES` maps a study kind to the figure functions of its run folder;
each takes ``(result, folder)`` and returns the paths it wrote.  Every
optimum gets its operating points on the drive efficiency map (as thesis
figs 6.1/6.4); the gear-ratio study adds its objective scan, the gearbox
studies the shift map over the optimal gear decisions.
"""

from __future__ import annotations

from pathlib import Path

from optikit.results import figures_co_design, figures_gearbox, figures_sizing, figures_torque_split, plots

__all__ = ["FIGURES", "study_figures", "operating_points_figure"]


def operating_points_figure(result, folder: Path) -> list[Path]:
    ex = result.extra
    ts, pr = ex.get("timeseries"), ex.get("problem")
    if ts is None or pr is None:
        return []
    m = pr.rear_motor.scaled((ex.get("params") or {}).get("torque_scale", pr.powertrain.torque_scale))
    design = ", ".join(f"{k} {v:.4g}" for k, v in result.design.items() if isinstance(v, (int, float)))
    return [plots.efficiency_map_with_points(pr, m, pr.rear_inverter, plots.operating_points(ts),
                                             folder / "operating_points.png",
                                             title=f"{result.study} optimum: {design}")]


def scan_figure(result, folder: Path) -> list[Path]:
    scan = result.extra.get("scan")
    if not scan:
        return []
    return [plots.objective_scan(scan["ratio"], scan["kwh_per_km"], folder / "scan.png",
                                 optimum=(result.design["gear_ratio"], result.objective_kwh_per_km),
                                 baseline=(result.baseline["design"]["gear_ratio"], result.baseline.get("kwh_per_km")),
                                 xlabel="gear ratio [-]")]


#: Study kind → figure functions (a kind not listed gets the operating points).
FIGURES = {
    "gear-ratio": (operating_points_figure, scan_figure),
    "two-speed": (operating_points_figure, *figures_gearbox.FIGURES),
    "gearbox": (operating_points_figure, *figures_gearbox.FIGURES),
    "torque-split": figures_torque_split.FIGURES,
    "sizing": figures_sizing.FIGURES,
    "co-design": (operating_points_figure, *figures_co_design.FIGURES),
}


def study_figures(result, folder) -> list[Path]:
    """Every figure of the result's study kind, written into ``folder``."""
    folder = Path(folder)
    out = []
    for fn in FIGURES.get(result.study, (operating_points_figure,)):
        out += fn(result, folder)
    return out
