"""Setpoint profiles: ``step:FORCE_N[@T_S]``, ``programme``, or a YAML table.

A profile is a piecewise-linear function of time given by breakpoints; a repeated
time is a jump (a step). Before the first point the first value holds, after the
last the last value holds. ``duration_s`` is the profile's own length.

This module knows force profiles only: a spec that may name an identification experiment
is parsed by ``ewbd.programmes.parse_programme``, which sits above this and ewbd/experiments.py.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from ewbd.errors import ProfileError
from sim_backend.table import piecewise_linear

REFERENCE_FULL_FORCE_N = 10_217.0
PROGRAMME_FRACTIONS = (0.10, 0.20, 0.40, 0.60, 0.80, 1.00)
STEP_DEFAULT_T_S = 0.1
STEP_TAIL_S = 2.0


@dataclass(frozen=True)
class Profile:
    name: str
    times_s: tuple[float, ...]
    values_n: tuple[float, ...]

    def __post_init__(self) -> None:
        if not self.times_s or len(self.times_s) != len(self.values_n):
            raise ProfileError(f"profile {self.name}: needs at least one [time_s, force_n] point")
        if any(not math.isfinite(v) for v in self.times_s + self.values_n):
            raise ProfileError(f"profile {self.name}: times and forces must be finite numbers")
        if self.times_s[0] < 0 or any(b < a for a, b in zip(self.times_s, self.times_s[1:])):
            raise ProfileError(f"profile {self.name}: times must start at >= 0 and never decrease")

    @property
    def duration_s(self) -> float:
        return self.times_s[-1]

    def value(self, t_s: float) -> float:
        return piecewise_linear(self.times_s, self.values_n, t_s)

    @property
    def peak_n(self) -> float:
        return max(abs(v) for v in self.values_n)

    def make_controller(self, config):
        """The controller that runs this profile: the force PID (an identification experiment
        brings its own, ewbd/experiments.py)."""
        from ewbd.controller import PID
        return PID(config.controller, config.dt_s)


def step(force_n: float, at_s: float = STEP_DEFAULT_T_S, tail_s: float = STEP_TAIL_S) -> Profile:
    """A step to ``force_n`` at ``at_s``, held for ``tail_s`` (tuning holds it for ``tuning.hold_s``)."""
    return Profile(f"step:{force_n:g}@{at_s:g}", (0.0, at_s, at_s, at_s + tail_s), (0.0, 0.0, force_n, force_n))


def programme(full_force_n: float = REFERENCE_FULL_FORCE_N) -> Profile:
    """The reference test programme: 0.5 s rest, then each level held 3 s with 2 s at zero after."""
    t, times, values = 0.5, [0.0, 0.5], [0.0, 0.0]
    for frac in PROGRAMME_FRACTIONS:
        f = frac * full_force_n
        times += [t, t + 3.0, t + 3.0, t + 5.0]
        values += [f, f, 0.0, 0.0]
        t += 5.0
    return Profile("programme", tuple(times), tuple(values))


class ForceLimits(Protocol):
    """The force bounds of a programme (the ``service:`` config section has them), read only."""

    @property
    def min_setpoint_n(self) -> float: ...

    @property
    def max_setpoint_n(self) -> float: ...


def force_limit_error(force_n: float, limits: ForceLimits, what: str) -> str | None:
    """The one-line error if ``force_n`` is outside [min_setpoint_n, max_setpoint_n], else None."""
    lo, hi = float(limits.min_setpoint_n), float(limits.max_setpoint_n)
    return None if lo <= force_n <= hi else f"{what} {force_n:g} N: outside [{lo:g}, {hi:g}] N"


def check_profile_forces(prof: Profile, limits: ForceLimits) -> None:
    """Every force of the profile within [min_setpoint_n, max_setpoint_n] (``ProfileError`` otherwise)."""
    for x in (min(prof.values_n), max(prof.values_n)):
        error = force_limit_error(x, limits, f"profile {prof.name}: force")
        if error is not None:
            raise ProfileError(error)


_STEP = re.compile(r"^step:([-+0-9.eE]+)(?:@([-+0-9.eE]+))?$")


def table_from_data(data: object, name: str) -> Profile:
    points = data.get("points") if isinstance(data, dict) else data
    if isinstance(data, dict) and set(data) - {"points", "name"}:
        raise ProfileError(f"profile {name}: unknown keys {sorted(set(data) - {'points', 'name'})} (allowed: points, name)")
    if not isinstance(points, list) or not points:
        raise ProfileError(f"profile {name}: expected 'points: [[time_s, force_n], ...]'")
    times, values = [], []
    for i, p in enumerate(points):
        if (not isinstance(p, (list, tuple)) or len(p) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p)):
            raise ProfileError(f"profile {name}: point {i} must be [time_s, force_n] numbers, got {p!r}")
        times.append(float(p[0]))
        values.append(float(p[1]))
    return Profile(name, tuple(times), tuple(values))


def parse_profile(spec: str) -> Profile:
    """``step:FORCE_N[@T_S]``, ``programme``, or the path of a YAML table (a spec that may also
    name an experiment: ``ewbd.programmes.parse_programme``)."""
    m = _STEP.match(spec.strip())
    if spec.startswith("step:"):
        try:
            if not m:
                raise ValueError
            force, at = float(m.group(1)), float(m.group(2)) if m.group(2) else STEP_DEFAULT_T_S
        except ValueError:
            raise ProfileError(f"profile {spec!r}: expected step:FORCE_N[@T_S], e.g. step:10217@0.1") from None
        if not (math.isfinite(force) and math.isfinite(at)) or at < 0:
            raise ProfileError(f"profile {spec!r}: force must be finite and T_S >= 0")
        return step(force, at)
    if spec == "programme":
        return programme()
    path = Path(spec)
    if not path.suffix.lower() in (".yaml", ".yml") and not path.exists():
        raise ProfileError(f"profile {spec!r}: expected step:FORCE_N[@T_S], programme, or a YAML file")
    from ewbd.config import parse_yaml  # the one YAML loader
    try:
        text = path.read_text()
    except OSError as exc:
        raise ProfileError(f"profile file {spec}: cannot read ({exc.strerror or exc})") from None
    try:
        data = parse_yaml(text, spec)
    except Exception as exc:  # ConfigError from the loader: re-type it as a profile problem
        raise ProfileError(str(exc)) from None
    return table_from_data(data, spec)
