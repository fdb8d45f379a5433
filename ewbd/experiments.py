"""Identification experiments: open-loop voltage programmes run by the daemon's own loop.

``ident-steps``, ``ident-prbs`` and ``ident-ramp`` are profiles (``--profile ident-prbs``,
``--profile ident-steps:amplitude_v=2,step_s=0.05``) that drive the motor on voltage with
the force controller bypassed, while everything else of the loop stays as it is: arming,
the safety layer (force, current, speed and travel limits, plausibility, bus checks: an
experiment that would drive the wedge past ``safety.min/max_travel_rad`` ends in the safe
state like any run), the exit's safe-state record and the MCAP log.

The seam (why it is built this way). The loop's control cycle calls, every armed tick,
``setpoint_at(run_time)`` and then ``controller.update(r, y)`` (``ControlCycle.update``);
the runner starts the programme (a ``Profile``) when it arms and resets the controller at
the same tick. A profile makes the controller that runs it (``Profile.make_controller``:
the PID for every force profile). An experiment is a force profile of 0 N for its length
(so ``setpoint_n`` logs 0 and the service's force bounds hold trivially) whose ``value(t)``
notes the programme time ``t`` (time since arming, skipped periods included, so the
programme keeps to the clock even across overruns), and its controller, a
``VoltageProgramme``, returns the voltage of the programme at that noted time. It has the
PID's interface (``update``, ``reset``, ``p_term_v``/``i_term_v``/``d_term_v``,
``saturated``, ``voltage_cmd_v``, ``coefficients``), so neither the cycle nor the runner
knows the difference, and no branch in them was needed. The P/I/D terms are logged as 0:
``ewbd identify`` uses that (and the profile name in the metadata) to tell an open-loop
experiment from a closed-loop run.

Keeping the rig safe. All three are zero-mean (each level is a +,-,-,+ doublet pair, the
PRBS is Manchester-coded, the ramp is a symmetric triangle) and end on 0 V for
``tail_s``, so the motor returns near its start instead of running off. The motor
experiments keep the wedge off the disc (motor and screw only: the gap is about 61 rad of
motor angle, crossed in about 83 ms at no-load speed); before the loop starts the
programme is simulated on the configured model (the plant of ``sim_backend``, in free
motion) and refused (``ConfigError``, exit 2) when the predicted motor angle would come
within ``CONTACT_MARGIN_RAD`` of pad contact, or when the configured model has no gap
(``plant.air_gap_enabled: false``: the pad rests on the disc, there is no free travel to
identify the motor in). The configured travel (``safety.min/max_travel_rad``) is the
safety layer's at run time, as for every run: past it the loop faults into the safe state.

Held to its plan at run time. The model's prediction is only as good as the model and the
rig's timing: a driver board that takes its steps late holds one level for longer than
planned (a stalled firmware-sim catches up with the command it has at that moment), and an
open-loop programme then drifts, in the guest of issue 19 onto the disc (5,223 N). So an
experiment declares what it planned (``PlannedEnvelope``: the force, 0 N off the disc, and the
motor angle it moves through, from its start, as predicted on the model), and the safety
layer's ``experiment`` detection stops the run (the safe state, a latched fault naming the
experiment and the value) as soon as the measured force exceeds the plan by
``safety.experiment_force_margin_n`` or the angle leaves the predicted range widened by
``CONTACT_MARGIN_RAD``, which by the check above ends at or short of pad contact.

Documented limits: |amplitude| <= the controller's output limits and <= ``MAX_AMPLITUDE_V``;
duration <= ``MAX_DURATION_S``; clock and step periods >= 2 loop periods (checked when the
controller is made, against ``loop.rate_hz``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

from ewbd.errors import ConfigError, ProfileError
from ewbd.profiles import Profile
from sim_backend.table import piecewise_linear

EXPERIMENTS = ("ident-steps", "ident-prbs", "ident-ramp")
MAX_AMPLITUDE_V = 12.0
MAX_DURATION_S = 60.0
#: the predicted motor angle must stay this far short of pad contact (and inside the min travel);
#: also the default of every experiment's ``angle_margin_rad`` (the guard's, module doc)
CONTACT_MARGIN_RAD = 10.0

# (key, default) per experiment; every value a float (seed an integer); each also takes
# angle_margin_rad (``_GUARD``): how far the angle may leave the predicted range before the guard stops the run
_DEFAULTS: dict[str, dict[str, float]] = {
    # levels amplitude_v * (1/3, 2/3, 1), each as +L, -L, -L, +L for step_s, then step_s at 0 V
    # on_disc=1: the pad on the disc (for `ewbd identify --model full`): unipolar steps 0 -> L -> 0
    # (a clamping force, never a pull), L = amplitude_v * (1/3, 2/3, 1), each step_s
    "ident-steps": {"amplitude_v": 6.0, "step_s": 0.08, "duration_s": 6.0, "tail_s": 0.5, "on_disc": 0.0},
    # Manchester-coded maximum-length sequence: bit 1 -> (+a, -a), bit 0 -> (-a, +a), each clock_s
    "ident-prbs": {"amplitude_v": 6.0, "clock_s": 0.04, "duration_s": 6.0, "tail_s": 0.5, "seed": 1.0},
    # triangle 0 -> +a -> 0 -> -a -> 0, each leg ramp_s: quasi-static speed, for the friction
    "ident-ramp": {"amplitude_v": 1.0, "ramp_s": 0.5, "duration_s": 4.5, "tail_s": 0.5},
}
_GUARD = {"angle_margin_rad": CONTACT_MARGIN_RAD}


@dataclass(frozen=True)
class PlannedEnvelope:
    """What an open-loop experiment planned, that the safety layer holds it to (module doc).

    ``planned_max_force_n``: the largest |force| the programme plans (0: the pad off the disc);
    ``planned_angle_rad``: the motor angle it moves through, relative to where the run started
    (the configured model's prediction), or None where it plans no angle (the pad on the disc:
    the angle follows the force); ``angle_margin_rad``: how far beyond that range the angle may go.
    """

    experiment: str
    planned_max_force_n: float
    planned_angle_rad: tuple[float, float] | None
    angle_margin_rad: float


class _Noted:
    """The programme time noted by the profile side, read by the controller side."""

    __slots__ = ("t_s",)

    def __init__(self) -> None:
        self.t_s = 0.0


@dataclass(frozen=True)
class Experiment(Profile):
    """An open-loop voltage programme as a profile: force setpoint 0 N, voltage over time."""

    kind: str = ""
    settings: tuple[tuple[str, float], ...] = ()
    voltage_times_s: tuple[float, ...] = ()
    voltage_values_v: tuple[float, ...] = ()
    off_disc: bool = True  # the motor experiments: the wedge must stay off the disc
    noted: _Noted = field(default_factory=_Noted, compare=False, repr=False)

    def value(self, t_s: float) -> float:
        self.noted.t_s = t_s  # the cycle asks for the setpoint first, then runs the controller
        return 0.0

    def voltage_at(self, t_s: float) -> float:
        return piecewise_linear(self.voltage_times_s, self.voltage_values_v, t_s)

    @property
    def amplitude_v(self) -> float:
        return max(abs(v) for v in self.voltage_values_v)

    @property
    def angle_margin_rad(self) -> float:
        return dict(self.settings)["angle_margin_rad"]

    def make_controller(self, config) -> "VoltageProgramme":
        check_experiment(self, config)
        return VoltageProgramme(self, config.controller.output_min_v, config.controller.output_max_v)

    def planned_envelope(self, config) -> PlannedEnvelope:
        """What this experiment plans on the configured rig (checked first: ``check_experiment``)."""
        check_experiment(self, config)
        if not self.off_disc:  # the pad on the disc: the static force of the largest level, no angle
            return PlannedEnvelope(self.name, _static_force_n(self, config), None, self.angle_margin_rad)
        return PlannedEnvelope(self.name, 0.0, predicted_angle_range_rad(self, config), self.angle_margin_rad)


class VoltageProgramme:
    """The controller of an experiment: the programme's voltage at the noted time, limited.

    Same interface as ``ewbd.controller.PID`` (what ControlCycle and the runner use)."""

    def __init__(self, experiment: Experiment, output_min_v: float, output_max_v: float):
        self.experiment = experiment
        self.output_min_v, self.output_max_v = output_min_v, output_max_v
        self.reset()

    def reset(self) -> None:
        self.p_term_v = self.i_term_v = self.d_term_v = 0.0  # no feedback: logged as 0 (open loop)
        self.voltage_cmd_v = 0.0
        self.saturated = False

    def update(self, setpoint_n: float, measurement_n: float) -> float:
        u = self.experiment.voltage_at(self.experiment.noted.t_s)
        lim = min(max(u, self.output_min_v), self.output_max_v)
        self.saturated = lim != u
        self.voltage_cmd_v = lim
        return lim

    def coefficients(self) -> dict[str, float | str]:
        """What the log's ``controller`` metadata records: the programme, not gains."""
        return {"open_loop": "voltage programme", "experiment": self.experiment.kind,
                **{k: v for k, v in self.experiment.settings}}


def _lfsr_bits(n: int, seed: int) -> list[int]:
    """A maximum-length sequence (Fibonacci LFSR, taps of x^9 + x^5 + 1, period 511), rotated by seed."""
    state = 0x1FF
    bits = []
    for _ in range(511):
        bits.append(state & 1)
        fb = ((state >> 0) ^ (state >> 4)) & 1
        state = (state >> 1) | (fb << 8)
    r = seed % 511
    seq = bits[r:] + bits[:r]
    return [seq[i % 511] for i in range(n)]


def _pieces(levels: list[float], period_s: float) -> tuple[list[float], list[float]]:
    """Piecewise-constant levels, each for ``period_s``, as a table with jumps."""
    times, values = [], []
    for i, v in enumerate(levels):
        times += [i * period_s, (i + 1) * period_s]
        values += [v, v]
    return times, values


def _steps(s: dict[str, float], a: float, T: float, active_s: float) -> tuple[list[float], list[float]]:
    """ident-steps: levels a * (1/3, 2/3, 1) as doublet pairs (or, on the disc, unipolar steps)."""
    levels: list[float] = []
    fracs = (1 / 3, 2 / 3, 1.0)
    pattern = (lambda L: [L, 0.0]) if s["on_disc"] else (lambda L: [L, -L, -L, L, 0.0])
    i = 0
    while (len(levels) + len(pattern(1.0))) * T <= active_s + 1e-9:
        levels += pattern(a * fracs[i % 3])
        i += 1
    if not levels:
        raise ProfileError("profile ident-steps: duration_s - tail_s must hold at least one doublet pair (5 step_s)")
    return _pieces(levels, T)


def _prbs(s: dict[str, float], a: float, T: float, active_s: float) -> tuple[list[float], list[float]]:
    """ident-prbs: the Manchester-coded sequence, one bit per 2 clock_s."""
    n_bits = _whole(active_s, 2 * T)
    if n_bits < 8:
        raise ProfileError(f"profile ident-prbs: duration_s - tail_s holds only {n_bits} bits of 2 clock_s (need 8)")
    levels: list[float] = []
    for b in _lfsr_bits(n_bits, int(s["seed"])):
        levels += [a, -a] if b else [-a, a]
    return _pieces(levels, T)


def _ramp(_s: dict[str, float], a: float, T: float, active_s: float) -> tuple[list[float], list[float]]:
    """ident-ramp: whole triangles 0 -> +a -> 0 -> -a -> 0, each leg ramp_s."""
    n = _whole(active_s, 4 * T)
    if n < 1:
        raise ProfileError("profile ident-ramp: duration_s - tail_s must hold one triangle (4 ramp_s)")
    times: list[float] = []
    values: list[float] = []
    for j in range(n):
        t0 = 4 * T * j
        times += [t0, t0 + T, t0 + 2 * T, t0 + 3 * T]
        values += [0.0, a, 0.0, -a]
    times.append(4 * T * n)
    values.append(0.0)
    return times, values


def _whole(active_s: float, span_s: float) -> int:
    """How many whole spans fit in the active part (a rounding error short still counts)."""
    return int(active_s / span_s + 1e-9)


#: per experiment: its period setting (> 0, >= 2 loop periods) and the voltage table it builds
_PERIOD_KEY = {"ident-steps": "step_s", "ident-prbs": "clock_s", "ident-ramp": "ramp_s"}
_TABLE = {"ident-steps": _steps, "ident-prbs": _prbs, "ident-ramp": _ramp}


def _settings(kind: str, settings: dict[str, float]) -> dict[str, float]:
    """The defaults of ``kind`` with ``settings`` in, each checked (``ProfileError`` naming the key)."""
    s = {**_DEFAULTS[kind], **_GUARD}
    for k, v in settings.items():
        if k not in s:
            raise ProfileError(f"profile {kind}: unknown setting {k!r} (allowed: {', '.join(s)})")
        s[k] = v
    a, dur, tail = s["amplitude_v"], s["duration_s"], s["tail_s"]
    if not 0 < a <= MAX_AMPLITUDE_V:
        raise ProfileError(f"profile {kind}: amplitude_v {a:g} must be in (0, {MAX_AMPLITUDE_V:g}] V")
    if not 0 < dur <= MAX_DURATION_S:
        raise ProfileError(f"profile {kind}: duration_s {dur:g} must be in (0, {MAX_DURATION_S:g}] s")
    if not 0 <= tail < dur:
        raise ProfileError(f"profile {kind}: tail_s {tail:g} must be in [0, duration_s)")
    key = _PERIOD_KEY[kind]
    if not s[key] > 0:
        raise ProfileError(f"profile {kind}: {key} must be > 0")
    if not s["angle_margin_rad"] > 0:
        raise ProfileError(f"profile {kind}: angle_margin_rad must be > 0")
    return s


def build(kind: str, settings: dict[str, float]) -> Experiment:
    """The experiment ``kind`` with ``settings`` (validated; ``ProfileError`` naming the key)."""
    s = _settings(kind, settings)
    dur = s["duration_s"]
    times, values = _TABLE[kind](s, s["amplitude_v"], s[_PERIOD_KEY[kind]], dur - s["tail_s"])
    # the tail: 0 V until the end
    times += [times[-1], dur]
    values += [0.0, 0.0]
    name = kind + ("" if not settings else ":" + ",".join(f"{k}={v:g}" for k, v in settings.items()))
    return Experiment(name, (0.0, dur), (0.0, 0.0), kind=kind, settings=tuple(s.items()),
                      voltage_times_s=tuple(times), voltage_values_v=tuple(values),
                      off_disc=not s.get("on_disc", 0.0))


def parse_experiment(spec: str) -> Experiment:
    """``ident-steps|ident-prbs|ident-ramp[:KEY=VALUE,...]``."""
    kind, _, rest = spec.strip().partition(":")
    if kind not in EXPERIMENTS:
        raise ProfileError(f"profile {spec!r}: unknown experiment (available: {', '.join(EXPERIMENTS)})")
    settings: dict[str, float] = {}
    for item in filter(None, rest.split(",")):
        k, eq, v = item.partition("=")
        try:
            if not eq:
                raise ValueError
            settings[k.strip()] = float(v)
        except ValueError:
            raise ProfileError(f"profile {spec!r}: expected {kind}[:KEY=VALUE,...], e.g. "
                               f"{kind}:amplitude_v=2 (keys: {', '.join({**_DEFAULTS[kind], **_GUARD})})") from None
        if not math.isfinite(settings[k.strip()]):
            raise ProfileError(f"profile {spec!r}: {k.strip()} must be a finite number")
    return build(kind, settings)


def predicted_angle_range_rad(exp: Experiment, config) -> tuple[float, float]:
    """Motor angle range (from rest) of the programme on the configured model, off the disc."""
    c = config.controller
    return _predicted_range(exp, config.plant, config.dt_s, c.output_min_v, c.output_max_v)


@lru_cache(maxsize=8)  # the check and the plan ask for the same prediction (~0.1-0.3 s of Python)
def _predicted_range(exp: Experiment, plant, dt: float, umin: float, umax: float) -> tuple[float, float]:
    from sim_backend.model import continuous_model, zoh
    ad, bd = zoh(continuous_model(plant, in_contact=False), dt)
    x = [0.0] * 5
    lo = hi = 0.0
    n = int(exp.duration_s / dt + 1e-9) + 1
    for k in range(n):
        u = min(max(exp.voltage_at(k * dt), umin), umax)
        x = list(ad @ x + bd[:, 0] * u)
        lo, hi = min(lo, x[2]), max(hi, x[2])
    return float(lo), float(hi)


def _static_force_n(exp: Experiment, config) -> float:
    """The clamping force the largest level of an on-disc experiment holds on the model, at rest."""
    from sim_backend.model import continuous_model
    return continuous_model(config.plant).dc_gain_n_per_v() * exp.amplitude_v


def check_experiment(exp: Experiment, config) -> None:
    """Refuse (ConfigError) an experiment the configured rig cannot run safely; see the module doc."""
    from sim_backend.model import contact_motor_angle_rad
    dt = config.dt_s
    for k, v in exp.settings:
        if k in _PERIOD_KEY.values() and v < 2 * dt - 1e-12:
            raise ConfigError(f"profile {exp.name}: {k} {v:g} s is shorter than 2 loop periods at "
                              f"loop.rate_hz {config.loop.rate_hz:g}")
    c = config.controller
    if exp.amplitude_v > min(c.output_max_v, -c.output_min_v) + 1e-12:
        raise ConfigError(f"profile {exp.name}: amplitude {exp.amplitude_v:g} V beyond the output limits "
                          f"[{c.output_min_v:g}, {c.output_max_v:g}] V (controller.output_min_v/max_v)")
    if not exp.off_disc:
        # the pad on the disc from rest: the static force of the largest level must stay well
        # inside the load cell's and the safety layer's force limit
        if config.plant.air_gap_enabled:
            raise ConfigError(f"profile {exp.name} runs with the pad on the disc from rest, but the configured "
                              "model has the 0.5 mm gap (plant.air_gap_enabled: true)")
        f_max = _static_force_n(exp, config)
        if f_max > 0.8 * config.safety.max_force_n:
            raise ConfigError(f"profile {exp.name}: {exp.amplitude_v:g} V holds {f_max:.0f} N on the model, beyond "
                              f"80 % of safety.max_force_n {config.safety.max_force_n:g} N: lower amplitude_v")
        return
    if not config.plant.air_gap_enabled:
        raise ConfigError(f"profile {exp.name} keeps the wedge off the disc (motor and screw only), but the "
                          "configured model has the pad on the disc at rest: set plant.air_gap_enabled: true")
    lo, hi = predicted_angle_range_rad(exp, config)
    contact = contact_motor_angle_rad(config.plant)
    top = contact - CONTACT_MARGIN_RAD
    if hi > top:
        raise ConfigError(f"profile {exp.name}: the model predicts the motor angle up to {hi:.1f} rad, beyond "
                          f"{top:.1f} rad (pad contact less {CONTACT_MARGIN_RAD:g} rad): the wedge would reach the "
                          "disc; lower amplitude_v or the step/clock/ramp time")
    if hi + exp.angle_margin_rad > contact:  # the guard's bound (from rest) must end short of the disc
        raise ConfigError(f"profile {exp.name}: angle_margin_rad {exp.angle_margin_rad:g} puts the guard's bound at "
                          f"{hi + exp.angle_margin_rad:.1f} rad, past pad contact at {contact:.1f} rad (the model "
                          f"predicts up to {hi:.1f} rad): at most {contact - hi:.1f}")
