"""Auxiliary consumers: a constant electrical load (thesis section 2.4.3, table 5.6)."""

from __future__ import annotations


def power_w(truck):
    """Auxiliary power drawn from the battery at all times. [W]"""
    return truck.aux_power_w
