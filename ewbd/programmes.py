"""A run's programme: a force profile or an identification experiment, named by one spec,
run for a bounded number of ticks.

The rule: this is the one module that knows both kinds of programme. ``ewbd/profiles.py``
and ``ewbd/experiments.py`` know nothing of each other's specs; whatever takes a
``--profile`` spec (`ewbd run`, `ewbd simulate`) parses it with ``parse_programme``. (The
control protocol admits force specs only, ``step:`` and ``programme``: it parses them with
``parse_profile``, so that no client can start an open-loop experiment.) It is also where a
run asks what its programme planned beyond its setpoints (``planned_envelope``: an experiment's
envelope, which the safety layer holds it to; nothing for a force profile).
"""
from __future__ import annotations

import math

from ewbd.errors import ConfigError
from ewbd.experiments import Experiment, PlannedEnvelope, parse_experiment
from ewbd.profiles import Profile, parse_profile

__all__ = ["MAX_RUN_S", "MAX_SIMULATE_TICKS", "checked_ticks", "n_ticks", "parse_programme", "planned_envelope"]

#: The longest run: a day (227 kB of MCAP per second at 1 kHz); longer belongs to `ewbd serve`,
#: which rotates its log files.
MAX_RUN_S = 86_400.0
#: simulate() keeps every sample in memory (~0.6 kB each): 500 s at 1 kHz is ~300 MB.
MAX_SIMULATE_TICKS = 500_000


def parse_programme(spec: str) -> Profile:
    """``ident-*`` (an experiment, ewbd/experiments.py), else a force profile: ``step:FORCE_N[@T_S]``,
    ``programme``, or the path of a YAML table (ewbd/profiles.py)."""
    if spec.startswith("ident-"):
        return parse_experiment(spec)
    return parse_profile(spec)


def planned_envelope(programme: Profile | None, config) -> PlannedEnvelope | None:
    """What an open-loop experiment plans on the configured rig (``Experiment.planned_envelope``),
    None for a force profile or none: closed loop, the controller holds the setpoint, the safety
    layer's limits bound the rest."""
    return programme.planned_envelope(config) if isinstance(programme, Experiment) else None


def n_ticks(duration_s: float, rate_hz: float) -> int:
    """Samples from t = 0 to t = duration inclusive."""
    return int(duration_s * rate_hz + 1e-9) + 1


def checked_ticks(duration_s: float, rate_hz: float, source: str, *, in_memory: bool = False) -> int:
    """n_ticks of a run, or ConfigError naming ``source`` (e.g. "--duration 1e+12") and the bound.

    ``in_memory``: the samples are kept (simulate), so the tighter MAX_SIMULATE_TICKS applies."""
    if not (duration_s >= 0 and math.isfinite(duration_s)):
        raise ConfigError(f"{source}: the run length must be a finite number of seconds >= 0 (got {duration_s!r})")
    if duration_s > MAX_RUN_S:
        raise ConfigError(f"{source}: {duration_s:g} s is longer than the maximum run of {MAX_RUN_S:g} s "
                          "(use `ewbd serve` for longer)")
    n = n_ticks(duration_s, rate_hz)
    if in_memory and n > MAX_SIMULATE_TICKS:
        raise ConfigError(f"{source}: {duration_s:g} s at {rate_hz:g} Hz is {n} samples; simulate keeps each in "
                          f"memory, at most {MAX_SIMULATE_TICKS} ({MAX_SIMULATE_TICKS / rate_hz:g} s at this rate)")
    return n
