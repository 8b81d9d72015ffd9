"""Figures of the optimisation studies (matplotlib, Agg).  Plots never solve.

* :func:`efficiency_map_with_points`: the drive (motor + inverter) efficiency
  map as a contour, with a cycle's operating points scattered on it (thesis
  figs 6.1, 6.4), coloured by gear when the points carry one;
* :func:`objective_scan`: energy per km against one design variable
  (the shift-map figure of the gearbox studies is in
  :mod:`optikit.results.figures_gearbox`).
"""

from __future__ import annotations

# Imports inside functions: matplotlib (and pandas for the operating points) load only when a figure is drawn.

import math
from pathlib import Path

import numpy as np

__all__ = ["efficiency_map_with_points", "operating_points", "objective_scan", "headline_figure"]

#: Contour levels of the efficiency maps. [-]
LEVELS = [0.5, 0.7, 0.8, 0.85, 0.88, 0.9, 0.92, 0.94, 0.95, 0.96, 0.97, 0.98]


def save_figure(fig, path) -> Path:
    """Lay out, write (creating the folder) and close a figure; the path written."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def operating_points(timeseries, axle: str = "rear"):
    """Operating points of one motor from a backward time series: ``speed_rpm``, ``torque_nm`` (and ``gear``).

    Standing steps (no torque and no speed) are left out.
    """
    import pandas as pd

    tq = np.asarray(timeseries[f"{axle}_torque_nm"], dtype=float)
    w = np.asarray(timeseries[f"{axle}_speed_rad_s"], dtype=float)
    keep = (np.abs(tq) > 1e-6) | (np.abs(w) > 1e-6)
    df = pd.DataFrame({"speed_rpm": w[keep] * 60.0 / (2.0 * math.pi), "torque_nm": tq[keep]})
    if "ctrl_gear" in timeseries:
        df["gear"] = np.asarray(timeseries["ctrl_gear"])[keep].astype(int)
    return df


def efficiency_map_with_points(problem, motor, inverter, points_df, path, title: str = ""):
    """Drive efficiency (motor + inverter) over torque and speed with the operating points (PNG).

    Parameters
    ----------
    problem
        The problem (named in the title).
    motor, inverter
        Parameter sets whose losses give the map (:mod:`optikit.components.motor`,
        :mod:`optikit.components.inverter`, via :func:`optikit.results.effmap.efficiency_grid`).
    points_df
        DataFrame with ``speed_rpm`` and ``torque_nm`` (and optionally ``gear``, 0/1).
    path
        Output file.

    Returns
    -------
    Path of the figure.
    """
    from optikit.results.effmap import efficiency_grid

    plt = _plt()
    g = efficiency_grid(motor, inverter)
    fig, ax = plt.subplots(figsize=(7.2, 5.4))
    cs = ax.contourf(g["speed_rpm"], g["torque_nm"], g["drive"], levels=LEVELS, cmap="viridis", extend="min")
    ax.contour(g["speed_rpm"], g["torque_nm"], g["drive"], levels=LEVELS, colors="k", linewidths=0.3)
    ax.plot(g["speed_rpm"], g["envelope_nm"], "k-", lw=1.2)
    ax.plot(g["speed_rpm"], -g["envelope_nm"], "k--", lw=0.8)
    fig.colorbar(cs, ax=ax, label="drive efficiency (motor + inverter) [-]")
    if points_df is not None and len(points_df):
        if "gear" in points_df and points_df["gear"].nunique() > 1:
            for gear, colour in ((0, "tab:red"), (1, "tab:orange")):
                sel = points_df["gear"] == gear
                ax.scatter(points_df["speed_rpm"][sel], points_df["torque_nm"][sel], s=4, c=colour, alpha=0.5, lw=0,
                           label=f"gear {gear + 1} ({int(sel.sum())} steps)")
            ax.legend(loc="upper right", fontsize=8, markerscale=3)
        else:
            ax.scatter(points_df["speed_rpm"], points_df["torque_nm"], s=4, c="tab:red", alpha=0.5, lw=0,
                       label=f"operating points ({len(points_df)} steps)")
            ax.legend(loc="upper right", fontsize=8, markerscale=3)
    ax.set_xlabel("motor speed [rpm]")
    ax.set_ylabel("motor torque [N·m]")
    ax.set_title(title or f"{problem.name}: {motor.name}")
    return save_figure(fig, path)


def objective_scan(x, kwh_per_km, path, optimum=None, baseline=None, xlabel: str = "ratio [-]"):
    """Energy per km against one design variable, with the optimum and the baseline marked (PNG)."""
    plt = _plt()
    x = np.asarray(x, dtype=float)
    j = np.asarray(kwh_per_km, dtype=float)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ok = np.isfinite(j)
    ax.plot(x[ok], j[ok], "o-", ms=3, lw=1, label="scan (exact model)")
    if optimum is not None:
        ax.plot([optimum[0]], [optimum[1]], "r*", ms=12, label=f"optimum {optimum[0]:.3f}: {optimum[1]:.4f} kWh/km")
    if baseline is not None and baseline[1] is not None and math.isfinite(baseline[1]):
        ax.plot([baseline[0]], [baseline[1]], "ks", ms=6, label=f"baseline {baseline[0]:.3f}: {baseline[1]:.4f} kWh/km")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("battery energy [kWh/km]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def headline_figure(rows, path, title: str = ""):
    """Energy per km of each design of the headline study, backward and forward, as grouped bars (PNG)."""
    plt = _plt()
    labels = [r["design"] for r in rows]
    b = [r["backward_kwh_per_km"] if r["backward_kwh_per_km"] is not None else np.nan for r in rows]
    f = [r["forward_kwh_per_km"] if r["forward_kwh_per_km"] is not None else np.nan for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(9.5, 4.8))
    ax.bar(x - 0.2, b, 0.4, label="backward model")
    ax.bar(x + 0.2, f, 0.4, label="forward simulation")
    for xi, (bi, fi) in enumerate(zip(b, f)):
        if np.isfinite(fi):
            ax.annotate(f"{fi:.3f}", (xi + 0.2, fi), ha="center", va="bottom", fontsize=8)
    finite = [v for v in b + f if np.isfinite(v)]
    if finite:
        ax.set_ylim(0.9 * min(finite), 1.04 * max(finite))
    ax.set_xticks(x, labels, rotation=20, ha="right")
    ax.set_ylabel("battery energy per km [kWh/km]")
    ax.set_title(title or "headline study")
    ax.legend()
    return save_figure(fig, path)
