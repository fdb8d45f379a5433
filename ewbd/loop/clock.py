"""Clocks for the fixed-rate loop: the monotonic clock, and a simulated one for --fast and tests.

Both give ``now()`` in seconds and ``sleep_until(t)`` to an absolute time, so the loop
computes absolute deadlines and never sleeps a fixed period.
"""
from __future__ import annotations

import time


class MonotonicClock:
    simulated = False

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t_s: float) -> None:
        delay = t_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)  # clock_nanosleep on CLOCK_MONOTONIC in CPython 3.11+


class SimulatedClock:
    """Time moves only when the loop sleeps: as fast as possible, deterministic."""

    simulated = True

    def __init__(self, start_s: float = 0.0):
        self.t = start_s

    def now(self) -> float:
        return self.t

    def sleep_until(self, t_s: float) -> None:
        if t_s > self.t:
            self.t = t_s

    def advance(self, dt_s: float) -> None:
        """For tests: let time pass inside a tick (e.g. a slow computation)."""
        self.t += dt_s


class Deadlines:
    """Absolute deadlines start + k*period; on overrun the missed periods are skipped, not caught up."""

    __slots__ = ("start_s", "period_s", "k", "overruns", "skipped")

    def __init__(self, start_s: float, period_s: float):
        self.start_s = start_s
        self.period_s = period_s
        self.k = 0
        self.overruns = 0       # ticks that woke after the next deadline had already passed
        self.skipped = 0        # periods skipped in all

    @property
    def deadline_s(self) -> float:
        return self.start_s + self.k * self.period_s

    def advance(self, now_s: float) -> int:
        """After a tick that ended at ``now_s``: move to the next deadline; returns periods skipped."""
        self.k += 1
        nxt = self.start_s + self.k * self.period_s
        if now_s <= nxt:
            return 0
        # late past the next deadline: go to the first deadline still in the future
        k_new = int((now_s - self.start_s) / self.period_s) + 1
        missed = k_new - self.k
        self.k = k_new
        self.overruns += 1
        self.skipped += missed
        return missed
