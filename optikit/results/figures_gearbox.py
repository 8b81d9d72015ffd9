"""Figures of the gearbox studies ('two-speed', 'gearbox'), drawn from the result (plots never solve).

* :func:`shift_map_figure` — every boundary's up- and downshift speed over
  the demanded acceleration, on the gears the map drives on the training
  cycles and, faint, the DP's gears;
* :func:`robustness_figure` — per cycle (training, held-out, robustness
  table), the saving over the single-speed design of the DP bound and of the
  map, backward and forward.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from optikit.results.plots import _plt, save_figure
from optikit.units import KMH_PER_MPS

__all__ = ["shift_map_figure", "robustness_figure", "robustness_table", "GEAR_COLOURS", "TABLE_COLUMNS"]

GEAR_COLOURS = ("tab:red", "tab:orange", "tab:green", "tab:blue")


def shift_map_figure(result, folder: Path) -> list[Path]:
    ts, smap = result.extra.get("timeseries"), result.extra.get("shift_map")
    if smap is None or ts is None or not hasattr(smap, "boundary_thresholds"):
        return []
    plt = _plt()
    v = ts["speed_mps"].to_numpy() * KMH_PER_MPS
    a = ts["accel_mps2"].to_numpy()
    g = np.asarray(ts["ctrl_gear"].to_numpy(), dtype=int)
    mv = v > 0.1
    fig, ax = plt.subplots(figsize=(7.2, 4.8))
    for gear in range(smap.n_gears):
        sel = mv & (g == gear)
        ax.scatter(v[sel], a[sel], s=4, c=GEAR_COLOURS[gear], alpha=0.45, lw=0, label=f"gear {gear + 1} (map)")
    bp = np.asarray(smap.accel_breakpoints_mps2)
    lo = min(a[mv].min() if mv.any() else -1.0, bp.min()) - 0.1
    hi = max(a[mv].max() if mv.any() else 1.0, bp.max()) + 0.1
    aa = np.linspace(lo, hi, 200)
    up, dn = smap.boundary_thresholds(aa)
    for b in range(smap.n_boundaries):
        ax.plot(up[b] * KMH_PER_MPS, aa, "-", c="k", lw=1.5, label="upshift above" if b == 0 else None)
        ax.plot(dn[b] * KMH_PER_MPS, aa, "--", c="k", lw=1.5, label="downshift below" if b == 0 else None)
    ratios = " / ".join(f"{v:.3f}" for k, v in result.design.items() if k.startswith("gear_ratio"))
    ax.set_xlabel("speed [km/h]")
    ax.set_ylabel("demanded acceleration [m/s²]")
    ax.set_title(f"optimised shift map ({ratios}), min {smap.min_time_in_gear_s:.1f} s in gear")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, markerscale=3)
    return [save_figure(fig, Path(folder) / "shift_map.png")]


def robustness_figure(result, folder: Path) -> list[Path]:
    rows = (result.validation or {}).get("robustness_table") or []
    rows = [r for r in rows if r.get("single_speed_kwh_per_km")]
    if not rows:
        return []
    plt = _plt()

    def sav(r, k):
        x = r.get(k)
        ref = r["forward_single_speed_kwh_per_km"] if k.startswith("forward") else r["single_speed_kwh_per_km"]
        return np.nan if x is None or ref is None else 100.0 * (1.0 - x / ref)

    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(7.0, 0.45 * len(rows) + 2), 4.8))
    for i, (k, lab) in enumerate((("dp_kwh_per_km", "DP bound (backward)"), ("map_kwh_per_km", "map (backward)"),
                                  ("forward_map_kwh_per_km", "map (forward)"))):
        ax.bar(x + (i - 1) * 0.27, [sav(r, k) for r in rows], 0.27, label=lab)
    ax.axhline(0.0, c="k", lw=0.8)
    ax.axhline(-0.1, c="tab:red", lw=0.8, ls=":", label="-0.1 % (target floor)")
    ax.set_xticks(x, [f"{r['cycle']} ({r['role'][0]})" for r in rows], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("saving over the single-speed design [%]")
    ax.set_title("robustness: (o)ptimisation, (h)eld-out, (r)obustness cycles")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    return [save_figure(fig, Path(folder) / "robustness.png")]


#: Columns of ``robustness.csv`` / ``robustness.md`` (the per-cycle rows of :func:`summarise_validation
#: <optikit.studies.gearbox_report.summarise_validation>`).
TABLE_COLUMNS = ("cycle", "role", "dp_kwh_per_km", "map_kwh_per_km", "single_speed_kwh_per_km",
                 "forward_map_kwh_per_km", "forward_single_speed_kwh_per_km", "kept_forward_pct",
                 "worse_than_single_pct", "gap_map_pct", "gap_single_speed_pct", "map_shifts")


def robustness_table(result, folder: Path) -> list[Path]:
    """The robustness table as ``robustness.csv`` and a Markdown ``robustness.md`` (the README's form)."""
    rows = (result.validation or {}).get("robustness_table") or []
    if not rows:
        return []
    folder = Path(folder)
    lines = [",".join(TABLE_COLUMNS)]
    md = ["| " + " | ".join(TABLE_COLUMNS) + " |", "|" + "---|" * len(TABLE_COLUMNS)]
    for r in rows:
        vals = [r.get(c) for c in TABLE_COLUMNS]
        lines.append(",".join("" if v is None else (f"{v:.6g}" if isinstance(v, float) else str(v)) for v in vals))
        md.append("| " + " | ".join("" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
                                    for v in vals) + " |")
    (folder / "robustness.csv").write_text("\n".join(lines) + "\n")
    (folder / "robustness.md").write_text("\n".join(md) + "\n")
    return [folder / "robustness.csv", folder / "robustness.md"]


#: The figure functions of the gearbox studies' run folders (after the operating points).
FIGURES = (shift_map_figure, robustness_figure, robustness_table)
