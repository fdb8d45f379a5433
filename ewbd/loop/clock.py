"""Clocks for the fixed-rate loop: the monotonic clock, and a simulated one for --fast and tests.

Every clock is a ``Clock``: ``now()`` in seconds and ``sleep_until(t)`` to an absolute time, so
the loop computes absolute deadlines and never sleeps a fixed period.
"""
from __future__ import annotations

import os
import threading
import time
from typing import Protocol


#: how long before a deadline the loop stops sleeping and spins on the clock.  The kernel wakes
#: a sleeping thread tens of us late (timer interrupt, scheduler, the CPU's idle state; ~55 us
#: typical on the CI VMs, cyclictest's own p50), more under load; a spin from a wake-up that
#: early ends within a microsecond of the deadline.  The price is the spin: about
#: (margin - typical wake-up latency) per tick of one core, ~5 % at 1 kHz for 100 us.
SPIN_MARGIN_S = 100e-6
_REALTIME_POLICIES = (os.SCHED_FIFO, os.SCHED_RR)


class Clock(Protocol):
    """What the loop (ewbd/loop/runner.py) and its summary read of a clock."""

    #: time moves only when the loop sleeps (--fast, tests): the loop is on time by construction
    simulated: bool
    #: CPU time the waits spent spinning, in all (0 for a clock that never spins)
    spin_s: float

    def now(self) -> float:
        """The loop's time, in seconds."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Return at ``t_s`` (absolute, on ``now``'s scale) or, if it has passed, at once."""
        ...


class MonotonicClock(Clock):
    """Real time. ``sleep_until`` is a hybrid wait: sleep to ``spin_margin_s`` before the deadline,
    then spin on the clock -- in a real-time thread (SCHED_FIFO/RR) only, unless
    ``spin_at_sched_other``.  Under the fair scheduler a spin is CPU time the scheduler charges
    to the loop: on a busy CPU it then loses its place at wake-up (measured with two CPU hogs:
    p99 lateness 0.45-3 ms spinning, 50-130 us sleeping), so there the loop just sleeps (with
    the short fair slice and 1 ns timer slack of ewbd.loop.realtime)."""

    simulated = False

    def __init__(self, spin_margin_s: float = SPIN_MARGIN_S, spin_at_sched_other: bool = False):
        if not 0.0 <= spin_margin_s < 0.01:
            raise ValueError("spin_margin_s must be in [0, 10 ms)")
        self.spin_margin_s = spin_margin_s
        self.spin_at_sched_other = spin_at_sched_other
        self.spin_s = 0.0  # time spent spinning, in all (the CPU the wait costs)
        self._margin_for: tuple[int, float] | None = None  # (thread, margin): the policy asked once per thread

    def now(self) -> float:
        return time.monotonic()

    def _margin(self) -> float:
        tid = threading.get_ident()
        if self._margin_for is None or self._margin_for[0] != tid:
            realtime = os.sched_getscheduler(0) in _REALTIME_POLICIES
            self._margin_for = (tid, self.spin_margin_s if realtime or self.spin_at_sched_other else 0.0)
        return self._margin_for[1]

    def sleep_until(self, t_s: float) -> None:
        monotonic = time.monotonic
        now = monotonic()
        delay = t_s - self._margin() - now
        if delay > 0:
            time.sleep(delay)  # clock_nanosleep on CLOCK_MONOTONIC in CPython 3.11+
            now = monotonic()
        if now < t_s:
            spin_start = now
            while now < t_s:  # the GIL is released to other threads at the switch interval
                now = monotonic()
            self.spin_s += now - spin_start


class SimulatedClock(Clock):
    """Time moves only when the loop sleeps: as fast as possible, deterministic."""

    simulated = True
    spin_s = 0.0  # a simulated clock never spins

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
