"""The loop's setpoint: a held force, or a profile started at a run time.

One object for `ewbd run` and `ewbd serve`. The loop thread is its only user: requests
change it between ticks. Arming never moves the brake by itself: every state change away
from armed (disarm, fault, E-stop) cancels it to 0 N, and arming starts from 0 N; only an
operator's setpoint or run (or `ewbd run`'s own programme, started when it arms) raises it.
"""
from __future__ import annotations

import math
from collections.abc import Callable

from ewbd.profiles import Profile


class Programme:
    """What a source can run: a force over time since its start, for a duration, then held.
    A ``Profile`` is one; so is any function of time (``duration_s`` inf: it never ends)."""

    __slots__ = ("name", "value", "duration_s", "end_n")

    def __init__(self, name: str, value: Callable[[float], float], duration_s: float = math.inf,
                 end_n: float | None = None):
        self.name, self.value, self.duration_s = name, value, duration_s
        self.end_n = end_n

    @classmethod
    def of(cls, profile: Profile) -> "Programme":
        return cls(profile.name, profile.value, profile.duration_s, profile.values_n[-1])


class SetpointSource:
    __slots__ = ("constant_n", "profile", "t0_s")

    def __init__(self) -> None:
        self.constant_n = 0.0
        self.profile: Programme | None = None
        self.t0_s = 0.0  # run time at which the profile started

    def value(self, t_run_s: float) -> float:
        p = self.profile
        if p is None:
            return self.constant_n
        t = t_run_s - self.t0_s
        if t > p.duration_s:  # done: hold its last value
            self.constant_n, self.profile = (p.value(p.duration_s) if p.end_n is None else p.end_n), None
            return self.constant_n
        return p.value(t)

    def hold(self, force_n: float) -> None:
        self.profile, self.constant_n = None, float(force_n)

    def start(self, programme: Profile | Programme, t_run_s: float) -> None:
        self.profile = programme if isinstance(programme, Programme) else Programme.of(programme)
        self.t0_s = t_run_s

    def cancel(self) -> None:
        """0 N, no profile: what every disarm, fault and E-stop leaves."""
        self.profile, self.constant_n = None, 0.0

    def describe(self) -> str:
        return f"profile {self.profile.name}" if self.profile else f"setpoint {self.constant_n:g} N"
