"""The daemon's driver state machine and the detections that lead to the safe state.

States: ``disarmed`` (at start-up and after any restart), ``armed``, ``fault`` (latched;
leaving it needs an explicit reset, which returns to ``disarmed``). Safe state: command
0 V, then disable the driver output.

The assumption behind the safe state: with tan(alpha) > mu (either geometry) the wedge
is not self-locking, so with the motor unpowered the calliper pushes it back and the
brake releases by itself. Configurations where tan(alpha) <= mu are refused when the
config is loaded (``SelfLockingError``), so the daemon never arms one.

Every threshold is in seconds or counts (never in periods), from the ``safety`` and
``can`` sections of the config.

One fault releases actively before the safe state: ``self_locking``, the gain scheduler's
estimate of mu within its margin of tan(alpha) (ewbd/loop/scheduling.py). The sensors are
healthy then, but near self-locking the wedge backs out at 0 V at a speed proportional to
tan(alpha) - mu (seconds from full force) while a turning disc heats the pad on; the controller
takes the force down in about 0.2 s. So the loop latches the fault and keeps the controller
running on 0 N (``releases_actively``) until the measured force is below
``safety.self_lock_release_force_n`` or ``safety.self_lock_release_s`` has passed, whichever
first (``release_over``); then the safe state. Every detection keeps running meanwhile, and any
of them, an E-stop, a disarm or a reset cuts the release short into the safe state at once.
``self_lock_release_s: 0`` is the safe state at once.

An open-loop experiment (ewbd/experiments.py) is also held to its plan (``experiment``): given
its ``PlannedEnvelope``, the run faults as soon as the force exceeds the planned force by
``safety.experiment_force_margin_n`` or the motor angle, from where the armed run started,
leaves the planned range widened by the envelope's margin. A run without an experiment pays
one ``is None`` per tick for it.
"""
from __future__ import annotations

import math
from collections import deque
from enum import Enum

from ewbd.errors import ConfigError
from ewbd.drivers.base import DriverHealth, DriverState, TelemetrySample
from ewbd.experiments import PlannedEnvelope
from sim_backend.model import contact_motor_angle_rad, static_force_per_motor_rad


class LoopState(str, Enum):
    DISARMED = "disarmed"
    ARMED = "armed"
    FAULT = "fault"


#: detection names: the summary counts faults by these, the README's table lists them
DETECTIONS = ("telemetry_stale", "heartbeat_stale", "e2e_errors", "driver_fault", "bus", "limit", "non_finite",
              "plausibility", "overruns", "log_writer", "backend", "estop", "self_locking", "experiment",
              "plant_self_locked")

#: a timeout must span at least this many loop periods (one late frame must not fault)
MIN_TIMEOUT_PERIODS = 3

# ``check`` runs every tick: names read once (an enum member's lookup costs ~0.1 us in 3.11)
_BUS_FAULT_STATES = frozenset(("bus-off", "error-passive", "down"))
_DRIVER_FAULT = DriverState.FAULT
_isfinite = math.isfinite


def check_timeouts_fit_rate(config) -> None:
    """Refuse a bus configuration whose timeouts cannot hold at its loop rate (``ConfigError``
    naming the keys and the rate). Frames are sent once per period (telemetry, commands) or
    per DRV_Status cycle, so a timeout shorter than a few of them faults on the first late
    frame. (The firmware's command watchdog bounds the rate in the config schema itself.)"""
    from firmware_protocol.codec import get_protocol
    rate = config.loop.rate_hz
    proto = get_protocol()
    bad = []
    for key, frame in (("telemetry_timeout_s", "DRV_Telemetry"), ("heartbeat_timeout_s", "DRV_Status")):
        cycle_s = proto.cycle_time_s(frame, rate)
        value = getattr(config.can, key)
        if cycle_s and value < MIN_TIMEOUT_PERIODS * cycle_s - 1e-12:
            bad.append(f"can.{key} {value:g} s is shorter than {MIN_TIMEOUT_PERIODS} {frame} cycles "
                       f"({MIN_TIMEOUT_PERIODS * cycle_s * 1e3:g} ms)")
    if bad:
        raise ConfigError(f"{'; '.join(bad)} at loop.rate_hz {rate:g}: raise the timeout or the rate")


class Safety:
    """Decides, once per tick between read and update, whether the loop may drive the motor."""

    def __init__(self, config, on_bus: bool, experiment: PlannedEnvelope | None = None):
        s = config.safety
        self.params = s
        self.on_bus = on_bus
        self.state = LoopState.DISARMED
        self.fault_cause: str | None = None
        self.fault_kind: str | None = None
        self.counts: dict[str, int] = {}
        self.telemetry_timeout_s = config.can.telemetry_timeout_s if on_bus else None
        self.heartbeat_timeout_s = config.can.heartbeat_timeout_s if on_bus else None
        self._g = static_force_per_motor_rad(config.plant)
        self._theta_contact = contact_motor_angle_rad(config.plant)
        self._gap = config.plant.air_gap_enabled
        self._e2e_times: deque[float] = deque()
        self._e2e_seen = 0
        self._implausible_since: float | None = None
        self._prev_angle: float | None = None
        self._prev_time: float | None = None
        self.consecutive_overruns = 0
        self._umin, self._umax = config.controller.output_min_v, config.controller.output_max_v
        self._u_lo, self._u_hi = self._umin - 1e-9, self._umax + 1e-9  # check_command's bounds, once
        # the thresholds ``check`` compares every tick, as plain floats (the config is frozen)
        self._limits = (s.max_force_n, s.max_current_a, s.min_travel_rad, s.max_travel_rad, s.max_motor_speed_radps)
        self._plausibility = (s.plausibility_band_n, s.plausibility_band_fraction, s.plausibility_time_s)
        self._release_force_n, self._release_s = s.self_lock_release_force_n, s.self_lock_release_s
        # the experiment guard: the run's experiment, if any; while armed, (|force| N, angle lo, hi rad)
        self.experiment = experiment
        self._plan: tuple[float, float, float] | None = None
        self._plan_angle0_rad = 0.0

    # ---------------------------------------------------------------- arming
    def healthy_for_arming(self, sample: TelemetrySample | None, health: DriverHealth) -> str | None:
        """None if the driver may be armed, else why not and what to do about it. A driver fault
        bit is named with its meaning from the DBC (firmware_protocol: the one source)."""
        reset = "`ewbctl reset` clears a latched fault (PC_FaultReset) once its cause is gone"
        if self.state is LoopState.FAULT:
            return f"latched fault ({self.fault_cause}): reset first (`ewbctl reset`)"
        if sample is None:
            return "no telemetry from the driver yet (is the driver board, or ewbd firmware-sim, on the bus?)"
        if sample.fault_bits:
            from firmware_protocol.codec import get_protocol  # only on this refusal: the DBC's bit meanings
            proto = get_protocol()
            status = proto.spec("DRV_Status").message
            names = proto.fault_signals("DRV_Status")  # bit i: the i-th fault signal
            bits = []
            for i in (i for i in range(sample.fault_bits.bit_length()) if sample.fault_bits >> i & 1):
                if i >= len(names):
                    bits.append(f"bit {i}: beyond the DBC's fault bits")
                    continue
                comment = status.get_signal_by_name(names[i]).comment or ""  # "Fault bit 0: no valid ..."
                bits.append(f"bit {i} {names[i]}: {comment.split(': ', 1)[-1].rstrip('.')}")
            return f"driver reports fault bits 0x{sample.fault_bits:x} ({'; '.join(bits)}): {reset}"
        if sample.driver_state == DriverState.FAULT:
            return f"driver is in fault (its DRV_Status names no fault bit): {reset}"
        if self.telemetry_timeout_s is not None and health.sample_age_s > self.telemetry_timeout_s:
            return (f"telemetry is {health.sample_age_s * 1e3:.1f} ms old (at most {self.telemetry_timeout_s * 1e3:g} "
                    "ms: can.telemetry_timeout_s): is the driver board, or ewbd firmware-sim, running?")
        if self.heartbeat_timeout_s is not None and health.heartbeat_age_s > self.heartbeat_timeout_s:
            return (f"no fresh heartbeat ({health.heartbeat_age_s * 1e3:.1f} ms old; at most "
                    f"{self.heartbeat_timeout_s * 1e3:g} ms: can.heartbeat_timeout_s)")
        if health.bus_state not in ("ok", "error-active", "error-warning"):
            return f"bus is {health.bus_state}"
        return None

    # ---------------------------------------------------------------- detections
    def check(self, sample: TelemetrySample | None, health: DriverHealth, now_s: float) -> tuple[str, str] | None:
        """(kind, cause) of a fault detected on this tick, or None. Called every tick while armed."""
        if health.bus_state in _BUS_FAULT_STATES:
            return "bus", f"CAN bus {health.bus_state}"
        if self.telemetry_timeout_s is not None and health.sample_age_s > self.telemetry_timeout_s:
            return "telemetry_stale", (f"telemetry stale: newest valid sample {health.sample_age_s * 1e3:.1f} ms old "
                                       f"(limit {self.telemetry_timeout_s * 1e3:.1f} ms)")
        if self.heartbeat_timeout_s is not None and health.heartbeat_age_s > self.heartbeat_timeout_s:
            return "heartbeat_stale", (f"heartbeat stale: newest status {health.heartbeat_age_s * 1e3:.1f} ms old "
                                       f"(limit {self.heartbeat_timeout_s * 1e3:.1f} ms)")
        if health.e2e_errors != self._e2e_seen or self._e2e_times:  # else no error now nor in the window
            fault = self._e2e_window(health.e2e_errors, now_s)
            if fault is not None:
                return fault
        if sample is None:
            return "telemetry_stale", "no telemetry"
        f, i, th = sample.force_n, sample.current_a, sample.encoder_angle_rad
        if not (_isfinite(f) and _isfinite(i) and _isfinite(th)):
            return "non_finite", f"non-finite sample: force {f} N, current {i} A, encoder angle {th} rad"
        if sample.fault_bits or sample.driver_state == _DRIVER_FAULT:
            return "driver_fault", f"driver fault bits 0x{sample.fault_bits:x} (state {int(sample.driver_state)})"
        max_force_n, max_current_a, min_travel_rad, max_travel_rad, max_speed_radps = self._limits
        if abs(f) > max_force_n:
            return "limit", f"force {f:.0f} N beyond {max_force_n:g} N"
        if abs(i) > max_current_a:
            return "limit", f"current {i:.2f} A beyond {max_current_a:g} A"
        if not min_travel_rad <= th <= max_travel_rad:
            return "limit", f"encoder angle {th:.2f} rad outside the travel [{min_travel_rad:g}, {max_travel_rad:g}] rad"
        plan = self._plan  # an experiment runs: held to its plan
        if plan is not None:
            f_max, lo, hi = plan
            if abs(f) > f_max or not lo <= th <= hi:
                fault = self._off_plan(f, th)
                if fault is not None:
                    return fault
        t, t_prev = sample.time_s, self._prev_time
        if t_prev is not None and t > t_prev:
            w = (th - self._prev_angle) / (t - t_prev)
            if abs(w) > max_speed_radps:
                return "limit", f"motor speed {w:.0f} rad/s beyond {max_speed_radps:g} rad/s"
        self._prev_angle, self._prev_time = th, t
        # plausibility: the force the encoder angle implies through the model's static gain
        expected = self._g * (max(th - self._theta_contact, 0.0) if self._gap else th)
        band_n, band_fraction, band_time_s = self._plausibility
        if abs(f - expected) > band_n + band_fraction * abs(expected):
            if self._implausible_since is None:
                self._implausible_since = now_s
            if now_s - self._implausible_since >= band_time_s:
                return "plausibility", (f"force {f:.0f} N inconsistent with the encoder angle {th:.2f} rad "
                                        f"(model predicts {expected:.0f} N): seized wedge or broken load cell?")
        else:
            self._implausible_since = None
        return None

    def _e2e_window(self, e2e_errors: int, now_s: float) -> tuple[str, str] | None:
        """CRC/counter errors (cumulative ``e2e_errors``) within the window: a fault at the limit."""
        p = self.params
        if self._e2e_seen < 0:  # first check after arming: errors before it do not count
            self._e2e_seen = e2e_errors
        if e2e_errors > self._e2e_seen:
            for _ in range(min(e2e_errors - self._e2e_seen, p.e2e_error_limit)):
                self._e2e_times.append(now_s)
            self._e2e_seen = e2e_errors
        while self._e2e_times and now_s - self._e2e_times[0] > p.e2e_error_window_s:
            self._e2e_times.popleft()
        if len(self._e2e_times) >= p.e2e_error_limit:
            return "e2e_errors", (f"{len(self._e2e_times)} CRC/counter errors within {p.e2e_error_window_s:g} s "
                                  f"(limit {p.e2e_error_limit})")
        return None

    def _off_plan(self, f: float, th: float) -> tuple[str, str] | None:
        """The experiment guard's slow path. ``arm`` leaves the angle range empty, so the first check
        comes here and sets it from that sample (the plan's angles are from the run's start);
        after that, the fault: the experiment, the value, its plan and the margin."""
        env = self.experiment
        f_max, lo, hi = self._plan
        if lo > hi:
            a, b = env.planned_angle_rad
            self._plan_angle0_rad = th
            self._plan = f_max, lo, hi = (f_max, th + a - env.angle_margin_rad, th + b + env.angle_margin_rad)
        if not -f_max <= f <= f_max:
            return "experiment", (f"experiment {env.experiment}: force {f:.0f} N beyond its planned "
                                  f"{env.planned_max_force_n:.0f} N + margin {self.params.experiment_force_margin_n:g} N"
                                  " (safety.experiment_force_margin_n)")
        if not lo <= th <= hi:
            a, b = env.planned_angle_rad
            return "experiment", (f"experiment {env.experiment}: encoder angle {th:.2f} rad, "
                                  f"{th - self._plan_angle0_rad:+.2f} rad from its start, outside its planned "
                                  f"[{a:+.2f}, {b:+.2f}] rad + margin {env.angle_margin_rad:g} rad")
        return None

    def check_command(self, voltage_v: float) -> tuple[str, str] | None:
        if not _isfinite(voltage_v):
            return "non_finite", f"non-finite voltage command {voltage_v}"
        if not self._u_lo <= voltage_v <= self._u_hi:  # the limits hold, whatever computed it
            return "limit", f"voltage command {voltage_v:.3f} V outside [{self._umin:g}, {self._umax:g}] V"
        return None

    def overrun(self, missed: int) -> tuple[str, str] | None:
        if not missed:  # every on-time tick (max_consecutive_overruns >= 1)
            self.consecutive_overruns = 0
            return None
        self.consecutive_overruns += 1
        if self.consecutive_overruns >= self.params.max_consecutive_overruns:
            return "overruns", f"{self.consecutive_overruns} consecutive loop overruns"
        return None

    # ---------------------------------------------------------------- the active release
    def releases_actively(self, kind: str) -> bool:
        """Whether a fault of ``kind`` detected now is released under control before the safe state:
        ``self_locking`` while armed, with a release time above 0 (module docstring)."""
        return kind == "self_locking" and self.state is LoopState.ARMED and self._release_s > 0.0

    def release_over(self, force_n: float, elapsed_s: float) -> str | None:
        """None while the active release goes on; else how it ended (for the event): the measured
        force below its threshold, or the release time over, whichever came first."""
        if force_n < self._release_force_n:
            return f"released: force {force_n:.0f} N after {elapsed_s:.3f} s; safe state"
        if elapsed_s >= self._release_s:
            return (f"release time limit: force {force_n:.0f} N after {elapsed_s:.3f} s (safety.self_lock_release_s "
                    f"{self._release_s:g} s); safe state")
        return None

    # ---------------------------------------------------------------- transitions
    def latch(self, kind: str, cause: str) -> None:
        self.state = LoopState.FAULT
        self.fault_kind = kind
        self.fault_cause = cause
        self.counts[kind] = self.counts.get(kind, 0) + 1

    def arm(self) -> None:
        self.state = LoopState.ARMED
        self._e2e_times.clear()
        self._e2e_seen = -1
        self._implausible_since = None
        self._prev_time = self._prev_angle = None
        self.consecutive_overruns = 0
        env = self.experiment
        if env is not None:  # the angle range empty until the first check (``_off_plan``)
            f_max = env.planned_max_force_n + self.params.experiment_force_margin_n
            self._plan = ((f_max, math.inf, -math.inf) if env.planned_angle_rad is not None
                          else (f_max, -math.inf, math.inf))

    def disarm(self) -> None:
        if self.state is LoopState.ARMED:
            self.state = LoopState.DISARMED

    def reset(self) -> bool:
        """Leave a latched fault (to disarmed). False if there was none."""
        if self.state is LoopState.FAULT:
            self.state = LoopState.DISARMED
            self.fault_cause = self.fault_kind = None
            return True
        return False
