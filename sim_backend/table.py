"""Piecewise-linear tables over time: the one interpolation behind setpoint profiles and mu_table.

Breakpoints ``times`` never decrease; a repeated time is a jump (at that instant the later
value holds). Before the first point the first value holds, after the last the last.
"""
from __future__ import annotations

import bisect
from collections.abc import Sequence


def piecewise_linear(times: Sequence[float], values: Sequence[float], t: float) -> float:
    j = bisect.bisect_right(times, t)  # first point strictly after t: a jump at t is taken
    if j == 0:
        return values[0]
    if j == len(times):
        return values[-1]
    t0, t1 = times[j - 1], times[j]
    v0, v1 = values[j - 1], values[j]
    return v0 + (v1 - v0) * (t - t0) / (t1 - t0)
