"""The arming gate: the loop arms only while it is on time, judged over a window of its own ticks.

The rule (``loop.arm_gate``): over the last ``window_s`` of the loop's ticks (its deadlines, as
`ewbd check` counts them too: 1000 in a second at 1 kHz), at most ``max_overrun_share`` of them
overran (10 at 1 %), and no gap between two executed ticks was longer than ``max_gap_periods``
periods (1 when on time; a tick that stalls s periods makes a gap of s + 1). Time is the loop's
deadline grid (tick indices), so the judgement is exact arithmetic, the same on any clock.

Early in a run the window is what there is of it, but the gate judges no fewer ticks than the
share can resolve: ``1 / max_overrun_share`` (100 ticks at 1 %: one overrun in fewer would already
be more than the share), never more than the window. So a quiet machine arms `ewbd run` after
100 ticks (0.1 s at 1 kHz), as the loop always has, and a busy one as soon as its last window is
good enough.

The cost: nothing on an on-time tick. Only an overrun (the slow path already) records its tick
and the periods it skipped in a deque that holds one window; the judgement runs only while
something waits to arm.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from ewbd.config import ArmGateParams, RealtimeParams

__all__ = ["ArmGate", "GateFigures"]

_NEVER = -(1 << 62)  # the tick of a gap that never was


@dataclass(frozen=True)
class GateFigures:
    """What the gate measured over its window, in ticks of the loop's deadline grid."""

    history_ticks: int          # ticks (deadlines) judged: the window, or the run so far when shorter
    overrun_ticks: int
    longest_gap_periods: int    # between two executed ticks (1: no period skipped)

    @property
    def overrun_share(self) -> float:
        return self.overrun_ticks / self.history_ticks if self.history_ticks > 0 else 0.0


class ArmGate:
    """The gate of one loop. ``params`` None (or ``window_s`` 0): always open."""

    def __init__(self, params: ArmGateParams | None, rate_hz: float, realtime: RealtimeParams | None = None):
        self.params = params
        self.rate_hz = rate_hz
        self.realtime = realtime  # for the remedies a refusal names
        self.enabled = params is not None and params.window_s > 0
        if self.enabled:
            self.window_ticks = max(1, round(params.window_s * rate_hz))
            share = params.max_overrun_share
            resolves = self.window_ticks if share <= 0 else math.ceil(1.0 / share - 1e-9)
            self.min_history_ticks = min(self.window_ticks, resolves)
        else:
            self.window_ticks = self.min_history_ticks = 0
        self._overruns: deque[tuple[int, int]] = deque()  # (tick, periods it skipped), within one window
        self._big_gap_tick = _NEVER                        # the last overrun whose gap was too long

    def restart(self) -> None:
        """A run's start: its history from tick 0."""
        self._overruns.clear()
        self._big_gap_tick = _NEVER

    def overrun(self, k: int, missed: int) -> None:
        """Tick ``k`` overran and the loop skipped ``missed`` periods after it (the loop's slow path)."""
        self._overruns.append((k, missed))
        if self.enabled and missed + 1 > self.params.max_gap_periods:
            self._big_gap_tick = k
        self._forget_before(k - self.window_ticks)

    def _forget_before(self, k0: int) -> None:
        held = self._overruns
        while held and held[0][0] < k0:
            held.popleft()

    def is_open(self, k: int) -> bool:
        """Whether the loop may arm at tick ``k`` (the ticks before it judged)."""
        if not self.enabled:
            return True
        if k < self.min_history_ticks:
            return False
        start = k - self.window_ticks
        self._forget_before(start)
        if self._big_gap_tick >= start:
            return False
        return len(self._overruns) <= self.params.max_overrun_share * min(k, self.window_ticks)

    def figures(self, k: int) -> GateFigures:
        """The window's figures at tick ``k``."""
        history = min(k, self.window_ticks) if self.enabled else k
        self._forget_before(k - history)
        gap = 1 + max((missed for _, missed in self._overruns), default=0)
        return GateFigures(history, len(self._overruns), gap)

    def refusal(self, k: int) -> str:
        """Why the gate is closed at tick ``k``: the measured share and longest gap against their
        limits, and what makes the loop punctual. (Built on demand: it is not the tick's work.)"""
        p, f = self.params, self.figures(k)
        if k < self.min_history_ticks:
            return (f"the loop is not on time yet: it has run {k} ticks ({k / self.rate_hz:.3g} s); the arming gate "
                    f"judges at least {self.min_history_ticks} ({self.min_history_ticks / self.rate_hz:.3g} s) of "
                    f"its last {p.window_s:g} s (loop.arm_gate.window_s)")
        return (f"the loop is not on time: over its last {f.history_ticks / self.rate_hz:.3g} s, "
                f"{f.overrun_share * 100:.1f} % of its ticks overran ({f.overrun_ticks} of {f.history_ticks}; at most "
                f"{p.max_overrun_share * 100:g} %: loop.arm_gate.max_overrun_share) and the longest gap between two ticks "
                f"was {f.longest_gap_periods} periods (at most {p.max_gap_periods}: loop.arm_gate.max_gap_periods); "
                f"to make it punctual: {'; '.join(self.remedies())}")

    def remedies(self) -> list[str]:
        """SCHED_FIFO, a CPU of its own, a lower rate: each with its key and what the config has now."""
        rt = self.realtime
        fifo = None if rt is None else rt.sched_fifo_priority
        cpus = None if rt is None else rt.cpu_affinity
        return [f"SCHED_FIFO for the loop thread (loop.realtime.sched_fifo_priority: now {_value(fifo)}, e.g. 80)",
                f"a CPU of its own (loop.realtime.cpu_affinity: now {_value(cpus)}, e.g. [1] with isolcpus=1)",
                f"a lower loop.rate_hz (now {self.rate_hz:g} Hz)"]


def _value(v: object) -> str:
    return "null" if v is None else str(v)
