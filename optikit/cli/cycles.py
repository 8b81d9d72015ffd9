"""``optikit cycles [--json]``: list the built-in drive cycles with their figures.

Distance-based VECTO profiles are converted to time traces with the default
driver rule of :mod:`optikit.data.vecto` and no traction limit; their time
figures (duration, mean speed, idle share) depend on that rule, which the
output states.  All 26 built-in files convert and summarise in well under a
second each, so nothing is cached.
"""

from __future__ import annotations

import argparse

from optikit.cli._common import print_json, print_table
from optikit.data.catalog import cycle_path, cycle_kind, cycle_stats, list_cycles, load_cycle
from optikit.data.vecto import A_BRAKE_DEFAULT_MPS2

COLUMNS = [
    "name",
    "kind",
    "duration_s",
    "distance_km",
    "mean_speed_kmh",
    "max_speed_kmh",
    "idle_share_pct",
    "ascent_m",
]

#: How distance-based profiles were turned into time traces for the listing.
CONVERSION = {
    "rule": "optikit.data.vecto default driver rule",
    "a_max": "1.0 m/s² up to 20 km/h, linear to 0.3 m/s² at 85 km/h, 0.3 m/s² beyond",
    "a_brake_mps2": A_BRAKE_DEFAULT_MPS2,
    "dt_s": 1.0,
    "traction_limit": None,
}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "cycles",
        help="list the built-in drive cycles",
        description=(
            "List every built-in drive cycle with duration, distance, mean/max speed, idle share and ascent. "
            "Distance-based VECTO profiles are converted with the default driver rule, no traction limit."
        ),
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=run)


def rows() -> list[dict]:
    """One dict per built-in cycle with the :data:`COLUMNS` figures."""
    out = []
    for name in list_cycles():
        kind = cycle_kind(cycle_path(name))
        stats = cycle_stats(load_cycle(name))
        out.append({"name": name, "kind": kind, **{c: stats[c] for c in COLUMNS[2:]}})
    return out


#: Decimals shown in the table (the JSON keeps full precision).
_DECIMALS = {"duration_s": 1, "distance_km": 3, "mean_speed_kmh": 2, "max_speed_kmh": 2, "idle_share_pct": 1, "ascent_m": 1}


def _round(key: str, value):
    return round(float(value), _DECIMALS[key]) if key in _DECIMALS else value


def run(args: argparse.Namespace) -> int:
    table = rows()
    if args.json:
        print_json({"conversion_of_distance_based": CONVERSION, "cycles": table})
        return 0
    print(
        "Built-in cycles. kind=distance: VECTO profile converted with the default driver rule "
        f"(a_max {CONVERSION['a_max']}; braking {A_BRAKE_DEFAULT_MPS2} m/s²; 1 Hz; no traction limit)."
    )
    print_table([{k: _round(k, v) for k, v in r.items()} for r in table], COLUMNS)
    return 0
