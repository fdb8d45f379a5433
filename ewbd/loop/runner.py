"""The fixed-rate loop: absolute deadlines, read -> update -> write, hand-off to the logger.

The loop thread does the loop and nothing else: the logger (a writer process behind a
bounded queue) and the live status (a size-1 queue read by another thread) never make
it wait, except in --fast where the logger may, so that nothing is dropped. Each phase of
the tick is one method (docs/architecture.md, "The tick"); the tick record is built by name
(``TICK_SOURCES``).

A ``self_locking`` fault (ewbd/safety.py: the active release) latches like any other, but the
controller keeps running on 0 N, the output enabled, until ``Safety.release_over`` says the
release is over; every detection keeps running meanwhile, and any of them, an E-stop, a disarm,
a reset or the run's end cuts it short: the safe state at once. A tick with no release running
pays nothing for it while armed, and one attribute test otherwise.
"""
from __future__ import annotations

import json
import math
import queue
from collections import deque
import threading
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field

from ewbd.drivers.base import BackendFault, DriverHealth, TelemetrySample
from ewbd.events import Level
from ewbd.loop.arm_gate import ArmGate
from ewbd.loop.clock import Clock, Deadlines
from ewbd.loop.cycle import ControlCycle
from ewbd.loop.scheduling import Scheduling
from ewbd.loop.setpoint import Programme, SetpointSource
from ewbd.loop.sink import LogSink, NullSink
from ewbd.mcaplog.records import LOOP_STATE_CODES, tick_builder
from ewbd.profiles import Profile
from ewbd.safety import LoopState, Safety
from sim_backend.plant import PlantState

NAN = float("nan")
EVENTS_KEPT = 1000
#: the plant fields without a model backend, in PlantState's order: NaN (the screw's mode, a bool: False)
_NO_PLANT = tuple(False if name == "screw_back_driven" else NAN for name in PlantState._fields)
_STATE_CODE = {st: LOOP_STATE_CODES[st.value] for st in LoopState}
_ARMED, _DISARMED = LoopState.ARMED, LoopState.DISARMED  # read every tick: an enum member's lookup costs ~0.1 us
_STATS_CAPACITY = 1 << 20  # per-tick timing kept for percentiles (about 17 min at 1 kHz)

# /ewb/events levels (foxglove.Log), under the names the loop's callers import
DEBUG, INFO, WARNING, ERROR, FATAL = Level

#: The tick record by name: what fills each field of ``TICK_FIELDS`` (ewbd/mcaplog/records.py), an
#: expression over ``LoopRunner._log_tick``'s arguments (``runner`` is the runner) and the names of
#: ``_TICK_PRELUDE``. ``tick_builder`` refuses a field without a source, at import.
TICK_SOURCES: dict[str, str] = {
    "tick": "k",
    "log_time_ns": "t_ns",
    "sample_time_ns": "runner.epoch_offset_ns + round(s.time_s * 1e9)",
    "current_a": "s.current_a",
    "encoder_counts": "s.encoder_counts",
    "encoder_angle_rad": "s.encoder_angle_rad",
    "force_n": "s.force_n",
    "setpoint_n": "r",
    "error_n": "r - s.force_n",
    "voltage_cmd_v": "u",
    "p_term_v": "pid.p_term_v if armed else 0.0",
    "i_term_v": "pid.i_term_v if armed else 0.0",
    "d_term_v": "pid.d_term_v if armed else 0.0",
    "saturated": "pid.saturated and armed",
    "lateness_us": "late_us",
    "compute_us": "compute_us",
    "overruns": "overruns",
    "telemetry_alive_counter": "alive[0]",
    "command_alive_counter": "alive[1]",
    "driver_state": "int(s.driver_state)",
    "fault_bits": "s.fault_bits",
    "motor_speed_radps": "runner._encoder_speed(s)",
    "loop_state": "_STATE_CODE[runner.safety.state]",
    "output_enabled": "armed",
    "mu_estimate": "NAN if runner.scheduling is None else runner.scheduling.mu_estimate",
    # the true plant state (the model backend), by PlantState's names; NaN without one
    **{name: f"x[{i}]" for i, name in enumerate(PlantState._fields)},
}
_TICK_PRELUDE = {  # computed once per record, before the fields
    "pid": "runner.pid",
    "r": "runner.cycle.setpoint_n",
    "alive": "runner.driver.alive_counters()",  # (telemetry, command)
    "x": "(runner.driver.plant_state() if runner.with_plant else None) or _NO_PLANT",
}
_tick_record = tick_builder(TICK_SOURCES, args=("runner", "k", "t_ns", "s", "u", "armed", "late_us", "compute_us",
                                                "overruns"), prelude=_TICK_PRELUDE,
                            namespace={"NAN": NAN, "_NO_PLANT": _NO_PLANT, "_STATE_CODE": _STATE_CODE})


class _EndOfRun(Exception):
    """A phase of the tick ended the run (the backend or the log writer failed); its fault is latched."""


#: why not armed: the arming gate is closed (its message, with the figures, is built only when asked for)
_GATE_CLOSED = "the arming gate is closed"


@dataclass
class LoopReport:
    ticks: int = 0              # deadlines passed (executed + skipped)
    ticks_executed: int = 0
    wall_s: float = 0.0
    overruns: int = 0
    skipped_periods: int = 0
    lateness_us: array = field(default_factory=lambda: array("f"))
    compute_us: array = field(default_factory=lambda: array("f"))
    read_us: array = field(default_factory=lambda: array("f"))
    update_us: array = field(default_factory=lambda: array("f"))
    write_us: array = field(default_factory=lambda: array("f"))
    max_lateness_us: float = 0.0
    final_state: str = "disarmed"
    fault_kind: str | None = None
    fault_cause: str | None = None
    stopped_by: str | None = None
    never_armed: str | None = None  # an auto-arm run that did not arm: why not, as of its end
    events: deque = field(default_factory=lambda: deque(maxlen=EVENTS_KEPT))
    fault_counts: dict = field(default_factory=dict)
    event_lines_dropped: int = 0


class _TickTimes:
    """Each tick's timing in us, kept for percentiles: fixed-capacity float rings over the newest
    ticks (no growth), one per figure, filled by one call per tick; and the run's worst lateness."""

    __slots__ = ("lateness", "compute", "read", "update", "write", "i", "n", "max_lateness_us")

    def __init__(self, capacity: int):
        self.lateness, self.compute, self.read, self.update, self.write = (
            array("f", bytes(4 * capacity)) for _ in range(5))
        self.i = 0
        self.n = capacity
        self.max_lateness_us = 0.0  # of the current run

    def add(self, lateness_us: float, compute_us: float, read_us: float, update_us: float, write_us: float) -> None:
        j = self.i % self.n
        self.lateness[j] = lateness_us
        self.compute[j] = compute_us
        self.read[j] = read_us
        self.update[j] = update_us
        self.write[j] = write_us
        self.i += 1
        if lateness_us > self.max_lateness_us:
            self.max_lateness_us = lateness_us

    def values(self) -> tuple[array, array, array, array, array]:
        """(lateness, compute, read, update, write), the newest ``n`` ticks."""
        m = min(self.i, self.n)
        return self.lateness[:m], self.compute[:m], self.read[:m], self.update[:m], self.write[:m]


def _answer(done: Callable[[str | None], None], why: str | None) -> None:
    """A waiting requester's answer; one that gave up must not end the loop."""
    try:
        done(why)
    except Exception:  # noqa: BLE001
        pass


class LoopRunner:
    """The fixed-rate loop. Each tick: urgent flags -> requests -> read -> supervise -> update ->
    write -> record -> the next deadline.

    State changes (arm, disarm, fault, E-stop) happen only in the loop thread: requests
    from other threads go through ``requests`` (bounded, applied between ticks), except
    E-stop and disarm, which are flags checked at the start of every tick so that they
    are never refused or queued behind anything (``request_estop``, ``request_disarm``).
    Arming waits for an on-time loop (``gate``, ewbd/loop/arm_gate.py): auto-arm tries at every
    tick; an arm request may wait for the gate a bounded time (``arm_waiting``), and a disarm or
    an E-stop meanwhile refuses it.
    """

    def __init__(self, *, cycle: ControlCycle, safety: Safety, clock: Clock, rate_hz: float, n_ticks: int | None,
                 sink: LogSink, epoch_offset_ns: int, auto_arm: bool, with_plant: bool, stop: threading.Event,
                 status: "queue.Queue | None" = None, status_interval_s: float = 0.25,
                 requests: "queue.Queue | None" = None, stats_capacity: int = _STATS_CAPACITY,
                 programme: "Profile | Programme | None" = None, arm_gate: ArmGate | None = None,
                 scheduling: "Scheduling | None" = None):
        self.cycle = cycle
        self.driver = cycle.driver
        self.pid = cycle.controller
        self.safety = safety
        self.clock = clock
        self.period_s = 1.0 / rate_hz
        self.rate_hz = rate_hz
        self.n_ticks = n_ticks  # with auto_arm: counted from the tick that armed
        self._end_tick = n_ticks  # the run ends before this tick (None: when stopped); set by the arm
        self.sink = sink
        self.epoch_offset_ns = epoch_offset_ns
        self.auto_arm = auto_arm
        self._auto_arm_pending = auto_arm  # until this run's auto-arm succeeds (``_supervise``)
        self.with_plant = with_plant
        self.stop = stop
        self.stop_reason: str | None = None  # set by whoever sets ``stop`` (e.g. "SIGTERM")
        self.status = status
        self.requests = requests  # (fn(runner, now_s) -> dict, reply(dict)) pairs, bounded, from other threads
        self.event_lines: queue.Queue = queue.Queue(maxsize=256)  # read by a printer thread
        self.status_every = max(1, int(round(status_interval_s * rate_hz)))
        # `ewbd run`'s programme, started when it arms (by default the cycle's own setpoint function)
        if programme is None:
            programme = Programme("programme", cycle.setpoint_at)
        self.programme = programme
        self.source = SetpointSource()
        cycle.setpoint_at = self.source.value
        self.scheduling = scheduling  # gain scheduling over mu (None: off)
        # arming waits for an on-time loop (None: at once); a simulated clock is on time by construction
        self.gate = arm_gate if arm_gate is not None and not clock.simulated else ArmGate(None, rate_hz)
        self._arm_refusal: str | None = None  # why this run's auto-arm has not armed (as of the last tick)
        self._arms_waiting: list = []  # (until_s, done(why)) of arms that wait for the gate (``arm_waiting``)
        self._estop_req, self._disarm_req = threading.Event(), threading.Event()
        self._estop_done: deque = deque()  # callbacks of the requesters (deque: thread-safe appends)
        self._disarm_done: deque = deque()
        self._times = _TickTimes(stats_capacity)  # per phase: read (driver), update (safety + PID), write
        self._deadlines = Deadlines(0.0, self.period_s)  # the run's, from its start
        self.report = LoopReport()
        self.tick_count = 0  # read by watchdog monitors: progress of the loop
        # a bus backend's raw frames, handed to the sink with each tick
        self._take_frames = self.driver.take_frames if self.driver.records_frames else None
        self._enc_t: float | None = None  # the encoder's last distinct sample (time, angle) and speed
        self._enc_a = 0.0
        self._enc_w = NAN
        self.overruns = 0    # read by status reporters
        self._release_t0: float | None = None  # while a self_locking fault releases actively: its start
        self.start_s = 0.0
        self.wall0_s = time.perf_counter()

    # --- events (cheap: the sink queues them to the writer process) ---
    def event(self, t_s: float, level: int, name: str, message: str) -> None:
        """Into the log (/ewb/events), the report (the newest EVENTS_KEPT) and, for the log-line
        printer thread, a bounded queue (never waits: a full queue drops the line, counted)."""
        self.report.events.append((t_s, level, name, message))
        self.sink.log_event(self.epoch_offset_ns + round(t_s * 1e9), level, name, message)
        try:
            self.event_lines.put_nowait((t_s - self.start_s, level, name, message))
        except queue.Full:
            self.report.event_lines_dropped += 1

    def _safe_state(self) -> None:
        """The driver's safe state. Never raises: a dead backend is already safe."""
        try:
            self.driver.safe_state()
        except Exception as exc:  # noqa: BLE001
            self.report.events.append((self.clock.now(), ERROR, "safe-state", f"could not command it: {exc}"))

    # --- state changes (loop thread only) ---
    def arm(self, t_s: float) -> str | None:
        """Arm from rest (setpoint 0 N, controller reset) if the driver is healthy and the loop
        on time (the arming gate); returns why not otherwise. Arming an armed loop changes nothing."""
        if self.safety.state is LoopState.ARMED:
            return None
        why = self._arm_blocker(t_s)
        if why is not None:
            return self._refusal(why)
        self._arm_now(t_s)
        return None

    def _arm_blocker(self, t_s: float) -> str | None:
        """Why the loop may not arm now: the driver's (or a latched fault's) reason, else
        ``_GATE_CLOSED`` while the arming gate is closed, else None."""
        why = self.safety.healthy_for_arming(self.cycle.sample, self.driver.health(t_s))
        if why is None and not self.gate.is_open(self._deadlines.k):
            return _GATE_CLOSED
        return why

    def _refusal(self, why: str) -> str:
        return self.gate.refusal(self._deadlines.k) if why is _GATE_CLOSED else why

    def arm_waiting(self, t_s: float, wait_s: float, done: Callable[[str | None], None]) -> None:
        """Arm as ``arm`` does, then ``done(None)``, or ``done(why)`` if it may not. While the arming
        gate is all that is missing, wait for it, at most ``wait_s``, judged again at every tick (loop
        thread only; a disarm or an E-stop meanwhile answers the arm refused)."""
        why = None if self.safety.state is LoopState.ARMED else self._arm_blocker(t_s)
        if why is _GATE_CLOSED and wait_s > 0:
            self._arms_waiting.append((t_s + wait_s, done))
            return
        if why is None:
            self._arm_now(t_s)
        _answer(done, None if why is None else self._refusal(why))

    def _waiting_arms(self, now_s: float) -> None:
        """2b. The arms that wait for the gate: armed once it opens, refused when the driver's
        health or a fault forbids it, or when their wait is over."""
        armed = self.safety.state is LoopState.ARMED
        why = None if armed else self._arm_blocker(now_s)
        if why is None:
            if not armed:
                self._arm_now(now_s)
            self._answer_waiting(None)
        elif why is not _GATE_CLOSED:
            self._answer_waiting(why)
        elif any(until <= now_s for until, _ in self._arms_waiting):
            message = self._refusal(why)
            due = [done for until, done in self._arms_waiting if until <= now_s]
            self._arms_waiting[:] = [(until, done) for until, done in self._arms_waiting if until > now_s]
            for done in due:
                _answer(done, message)

    def _answer_waiting(self, why: str | None) -> None:
        waiting, self._arms_waiting[:] = list(self._arms_waiting), []
        for _, done in waiting:
            _answer(done, why)

    def _arm_now(self, t_s: float) -> None:
        """The arm itself, from rest (the checks are the caller's)."""
        self.source.cancel()
        if self.scheduling is not None:
            params = self.scheduling.reset()
            if params is not None:
                self.pid.retune(params)  # the gain set to start with
                # exactly (json: repr floats), for `ewbd replay`: the parameters the arm starts from
                self.event(t_s, INFO, "controller", json.dumps(params.model_dump()))
        self.pid.reset()  # from rest: the previous error is zero
        self.driver.enable()
        self.safety.arm()
        self.event(t_s, INFO, "state", "armed")

    @property
    def releasing(self) -> bool:
        """Whether a self_locking fault is releasing actively now (the controller drives, on 0 N)."""
        return self._release_t0 is not None

    def disarm(self, t_s: float, why: str) -> None:
        """Safe state, the profile cancelled, setpoint 0 N (an active release cut short; still latched)."""
        self.source.cancel()
        if self._release_t0 is not None:
            self._end_release(t_s, "cut short by a disarm")
        if self.safety.state is LoopState.ARMED:
            self._safe_state()
            self.safety.disarm()
            self.event(t_s, INFO, "state", f"disarmed: {why}")

    def reset_fault(self, t_s: float) -> bool:
        if self._release_t0 is not None:
            self._end_release(t_s, "cut short by a reset")
        if self.safety.reset():
            self.event(t_s, INFO, "state", "disarmed: fault reset")
            return True
        return False

    def _fault(self, t_s: float, kind: str, cause: str) -> None:
        """Latch the fault: the safe state, or for ``self_locking`` the active release first (module
        docstring); a fault during a release cuts it short."""
        releasing = self._release_t0 is not None
        start = not releasing and self.safety.releases_actively(kind)
        if not start:
            self._safe_state()
        self.source.cancel()
        self.safety.latch(kind, cause)
        self.event(t_s, ERROR, "fault", f"{kind}: {cause}")
        if releasing:
            self._end_release(t_s, f"cut short by {kind}", safe_state=False)  # commanded above
        elif start:
            self._release_t0 = t_s
            p = self.safety.params
            self.event(t_s, WARNING, "release", f"releasing actively: the controller on 0 N until the force is "
                                                f"below {p.self_lock_release_force_n:g} N, at most "
                                                f"{p.self_lock_release_s:g} s; then the safe state")

    def _end_release(self, t_s: float, how: str, safe_state: bool = True) -> None:
        """The active release's end: the safe state (unless the caller commanded it), its event. ``how``
        is ``Safety.release_over``'s text, or "cut short by ..." (the force and time appended)."""
        t0, self._release_t0 = self._release_t0, None
        if safe_state:
            self._safe_state()
        if how.startswith("cut short"):
            s = self.cycle.sample
            force = f"force {s.force_n:.0f} N" if s is not None else "no telemetry"
            how = f"release {how}: {force} after {t_s - t0:.3f} s; safe state"
        self.event(t_s, WARNING, "release", how)  # WARNING: in `ewbd run`'s summary, beside the fault

    def _release_tick(self, s, health, now_s: float) -> bool:
        """4, while a self_locking fault releases actively: every detection (a fault cuts the release
        short), then whether it is over. True while it goes on (the controller drives, on 0 N)."""
        fault = self.safety.check(s, health, now_s)
        if fault is not None:
            self._fault(now_s, *fault)
            return False
        how = self.safety.release_over(s.force_n, now_s - self._release_t0)  # check: s is not None
        if how is not None:
            self._end_release(now_s, how)
            return False
        return True

    def estop(self, t_s: float, why: str = "E-stop requested by an operator") -> None:
        """PC_EStop on the bus, the safe state, latched until a reset."""
        try:
            self.driver.estop()
        except Exception as exc:  # noqa: BLE001  the safe state follows anyway
            why = f"{why}; the E-stop frame could not be sent: {exc}"
        if self.safety.fault_kind != "estop":  # latched already: the frame again, nothing else
            self._fault(t_s, "estop", why)

    # --- urgent requests from other threads: never queued, applied at the next tick ---
    def request_estop(self, done: "Callable[[str], None] | None" = None) -> None:
        """Flag an E-stop (any thread, never blocks); ``done(state)`` is called from the loop
        thread once it is applied."""
        if done is not None:
            self._estop_done.append(done)
        self._estop_req.set()

    def request_disarm(self, done: "Callable[[str], None] | None" = None) -> None:
        if done is not None:
            self._disarm_done.append(done)
        self._disarm_req.set()

    def _urgent(self, now_s: float) -> None:
        for req, apply, waiting, name in (
                (self._estop_req, self.estop, self._estop_done, "an E-stop"),
                (self._disarm_req, lambda t: self.disarm(t, "requested"), self._disarm_done, "a disarm")):
            if req.is_set():
                req.clear()
                apply(now_s)
                while waiting:
                    waiting.popleft()(self.safety.state.value)
                if self._arms_waiting:  # an arm waiting for the gate must not arm after it
                    self._answer_waiting(f"{name} came while the arm waited for the arming gate")

    # --- the run: the tick's phases, in order (docs/architecture.md, "The tick") ---
    def run(self) -> LoopReport:
        """Tick until stopped, the run's end, or a phase that ends it; then the exit tick."""
        dl = self._begin()
        clock, stop, requests, perf = self.clock, self.stop, self.requests, time.perf_counter
        estop_req, disarm_req = self._estop_req, self._disarm_req
        read, supervise, update_and_write = self._read, self._supervise, self._update_and_write
        record, advance = self._record, self._advance
        arms_waiting = self._arms_waiting  # never rebound: emptied and filled in place
        start = self.start_s
        try:
            while not stop.is_set():
                k = dl.k
                if self._end_tick is not None and k >= self._end_tick:
                    break
                deadline = dl.deadline_s
                clock.sleep_until(deadline)
                wake = clock.now()
                if estop_req.is_set() or disarm_req.is_set():
                    self._urgent(wake)                                      # 1. urgent flags
                if requests is not None and not requests.empty():
                    self._serve_requests(wake)                              # 2. requests
                if arms_waiting:
                    self._waiting_arms(wake)                                # 2b. arms waiting for the gate
                t0 = perf()
                s, health = read(wake)                                      # 3. read
                t1 = perf()
                armed = supervise(s, health, wake, k)                       # 4. supervise
                u, tw, armed = update_and_write(armed, deadline - start, wake, perf)  # 5. update + write
                record(k, deadline, wake, s, u, armed, t0, t1, tw, perf())  # 6. record
                advance(k, armed)                                           # 7. the next deadline
        except _EndOfRun:
            pass
        return self._finish()

    def _begin(self) -> Deadlines:
        """The run's start: its time origin, its deadlines, its counts from zero."""
        start = self.clock.now()
        self.start_s = start
        self.wall0_s = time.perf_counter()
        dl = self._deadlines = Deadlines(start, self.period_s)
        self._auto_arm_pending = self.auto_arm
        self._arm_refusal = None
        self._end_tick = self.n_ticks
        self.gate.restart()
        self.report.ticks_executed = 0
        self._times.max_lateness_us = 0.0
        self.event(start, INFO, "state", f"{self.safety.state.value}: loop started")
        return dl

    def _read(self, now_s: float) -> tuple[TelemetrySample | None, DriverHealth]:
        """3. The newest telemetry (None before the first) and the driver's health; a failed read
        ends the run."""
        try:
            return self.cycle.read(now_s), self.driver.health(now_s)
        except BackendFault as exc:  # the backend's own detection (the model plant self-locked)
            self._fault(now_s, exc.kind, exc.cause)
            raise _EndOfRun from exc
        except Exception as exc:  # noqa: BLE001  the backend is gone: safe state, end of run
            self._fault(now_s, "backend", f"driver read failed: {exc}")
            raise _EndOfRun from exc

    def _supervise(self, s, health, now_s: float, k: int) -> bool:
        """4. Safety between read and update; auto-arm (`ewbd run`). True if this tick drives the motor."""
        safety = self.safety
        if safety.state is _ARMED:
            fault = safety.check(s, health, now_s)
            if fault is None and self.scheduling is not None and s is not None:
                fault = self._schedule(s, now_s)
            if fault is None:
                return True
            self._fault(now_s, *fault)
            return self._release_t0 is not None  # self_locking: the controller runs on, on 0 N
        if self._release_t0 is not None:
            return self._release_tick(s, health, now_s)
        if self._auto_arm_pending and safety.state is _DISARMED:
            why = self._arm_blocker(now_s)
            if why is None:
                self._arm_now(now_s)
                self._auto_arm_pending = False
                self._arm_refusal = None
                self.source.start(self.programme, now_s - self.start_s)
                if self.n_ticks is not None:
                    self._end_tick = k + self.n_ticks
            else:
                self._arm_refusal = why  # the run's end says why, if it never arms
        return safety.state is _ARMED

    def _schedule(self, s, now_s: float) -> tuple[str, str] | None:
        """The mu estimate (a fault near self-locking), then the gain set it asks for, bumplessly."""
        sch = self.scheduling
        fault = sch.observe(s, self.cycle.setpoint_n)
        if fault is not None:
            return fault
        switch = sch.switch()
        if switch is not None:
            j, params = switch
            self.retune_bumpless(params)
            # the values exactly (repr), as `ewbctl gains` logs them: `ewbd replay` applies them
            self.event(now_s, INFO, "gains", f"scheduled set {j} (mu {sch.scheduler.mus[j]:g}) at "
                                             f"{sch.estimate_text}: "
                       + ", ".join(f"controller.{k} = {v!r}" for k, v in params.model_dump().items()))
        return None

    def retune_bumpless(self, params) -> None:
        """New controller parameters between two ticks, bumplessly (``PID.retune_bumpless``: a
        new kp with a setpoint weight < 1 would otherwise step the P term, a new kd the D term)."""
        if self.safety.state is LoopState.ARMED or self._release_t0 is not None:
            self.pid.retune_bumpless(params, self.cycle.setpoint_n)
        else:
            self.pid.retune(params)  # at rest: reset every tick anyway

    def _update_and_write(self, armed: bool, run_time_s: float, now_s: float, perf) -> tuple[float, float, bool]:
        """5. The controller's command (armed) or the disarmed hold (0 V); returns (u, t_write, armed).
        A failed update or write ends the run."""
        cycle = self.cycle
        try:
            if armed:
                u = cycle.update(run_time_s)
                fault = self.safety.check_command(u)
                if fault is not None:
                    self._fault(now_s, *fault)  # the safe state is the write
                    return 0.0, perf(), False
                tw = perf()
                cycle.write(u)
                return u, tw, True
            tw = perf()
            cycle.hold(run_time_s)
            return 0.0, tw, False
        except Exception as exc:  # noqa: BLE001  the backend is gone: safe state, end of run
            self._fault(now_s, "backend", f"driver write failed: {exc}")
            raise _EndOfRun from exc

    def _record(self, k: int, deadline_s: float, wake_s: float, s, u: float, armed: bool,
                t0: float, t1: float, tw: float, t2: float) -> None:
        """6. The tick into the log (once there is telemetry), its timing (``t0`` read, ``t1`` update,
        ``tw`` write, ``t2`` done), and the live status."""
        late_us = (wake_s - deadline_s) * 1e6
        compute_us = (t2 - t0) * 1e6
        if s is not None:
            self._log_tick(k, self.epoch_offset_ns + round(deadline_s * 1e9), s, u, armed, late_us, compute_us,
                           self._deadlines.overruns)
        self._times.add(late_us, compute_us, (t1 - t0) * 1e6, (tw - t1) * 1e6, (t2 - tw) * 1e6)
        self.tick_count = k + 1
        if self.status is not None and k % self.status_every == 0:
            self._post_status(k, late_us, self._deadlines.overruns, self.cycle.setpoint_n, s)

    def _log_tick(self, k: int, t_ns: int, s, u: float, armed: bool, late_us: float, compute_us: float,
                  overruns: int) -> None:
        """One tick into the log, its values by name (``TICK_SOURCES``), and the raw bus of this tick with it."""
        self.sink.log_tick(_tick_record(self, k, t_ns, s, u, armed, late_us, compute_us, overruns))
        if self._take_frames is not None:
            frames = self._take_frames()
            if frames:
                self.sink.log_frames(frames)

    def _encoder_speed(self, s) -> float:
        """Motor speed from the encoder, on every backend (the rig has no other): the angle's change
        over the samples' own times; a repeated sample keeps the speed before it, NaN until a second."""
        t = s.time_s
        if self._enc_t is None or t > self._enc_t:
            if self._enc_t is not None:
                self._enc_w = (s.encoder_angle_rad - self._enc_a) / (t - self._enc_t)
            self._enc_t, self._enc_a = t, s.encoder_angle_rad
        return self._enc_w

    def _advance(self, k: int, armed: bool) -> None:
        """7. The next deadline: a late tick skips the periods it missed, counted (armed, too many in a
        row are a fault); a failed log writer ends the run."""
        clock, dl = self.clock, self._deadlines
        missed = dl.advance(clock.now())
        if missed:
            self.overruns = dl.overruns
            self.gate.overrun(k, missed)
            self.event(clock.now(), WARNING, "overrun", f"tick {k} overran: skipped {missed} period(s)")
        if armed:
            fault = self.safety.overrun(missed)
            if fault is not None:
                self._fault(clock.now(), *fault)
        self.report.ticks_executed += 1
        if self.sink.writer_error is not None:
            self._writer_fault()
            raise _EndOfRun

    def _writer_fault(self) -> None:
        """A failed log writer is a fault (latched once; it cuts an active release short)."""
        if self._release_t0 is not None:
            self._end_release(self.clock.now(), "cut short by a failed log writer")
        if self.safety.state is not LoopState.FAULT:
            self._fault(self.clock.now(), "log_writer", f"log writer failed: {self.sink.writer_error}")

    def _finish(self) -> LoopReport:
        """The exit: the safe state, the exit's disarm, its record; the run's report."""
        safety, rep = self.safety, self.report
        if self._release_t0 is not None:  # the run ended during an active release
            self._end_release(self.clock.now(), "cut short by the run's end")
        self._safe_state()
        if self.sink.writer_error is not None:
            self._writer_fault()
        rep.final_state = safety.state.value  # the state the run ended in (before the exit's disarm)
        rep.never_armed = self._never_armed() if self._auto_arm_pending else None
        if self._arms_waiting:
            self._answer_waiting("the loop stopped while the arm waited for the arming gate")
        if safety.state is LoopState.ARMED:
            safety.disarm()
            self.source.cancel()
            why = (f"stopped by {self.stop_reason}" if self.stop_reason
                   else "stopped" if self.stop.is_set() else "end of the run")
            self.event(self.clock.now(), INFO, "state", f"disarmed: {why}; safe state commanded")
        if self.sink.writer_error is None:
            self._record_final(self.tick_count)
        dl, times = self._deadlines, self._times
        rep.wall_s = time.perf_counter() - self.wall0_s
        rep.ticks = self.tick_count
        rep.overruns = dl.overruns
        rep.skipped_periods = dl.skipped
        rep.lateness_us, rep.compute_us, rep.read_us, rep.update_us, rep.write_us = times.values()
        rep.max_lateness_us = times.max_lateness_us
        rep.fault_kind, rep.fault_cause = safety.fault_kind, safety.fault_cause
        rep.fault_counts = dict(safety.counts)
        return rep

    def _never_armed(self) -> str:
        """Why an auto-arm run did not arm: the last tick's reason, the gate's with its figures at the end."""
        why = self._arm_refusal
        if why is None:
            return "the run ended before its first tick"
        return self._refusal(why)

    def _record_final(self, k: int) -> None:
        """The safe-state command as the log's last /ewb/control message: the log shows how it ended."""
        # at the deadline of the tick that would have followed (or now, if that is later)
        now = max(self.clock.now(), self.start_s + k * self.period_s)
        try:
            s = self.cycle.read(now)  # an exit tick: read, the safe state (already commanded), record
        except Exception:  # noqa: BLE001  the backend is gone: its last sample
            s = self.cycle.sample
        if s is None:
            return
        self.cycle.setpoint_n = 0.0
        # this run's overruns, as every tick record has them (the report's are set only after this)
        self._log_tick(k, self.epoch_offset_ns + round(now * 1e9), s, 0.0, False, NAN, NAN, self._deadlines.overruns)

    def _serve_requests(self, now_s: float) -> None:
        """Control requests from other threads, applied between ticks (never blocks)."""
        while True:
            try:
                fn, reply = self.requests.get_nowait()
            except queue.Empty:
                return
            try:
                result = fn(self, now_s)
            except Exception as exc:  # noqa: BLE001  a bad request must not end the loop
                result = {"ok": False, "error": str(exc)}
            try:
                reply(result)
            except Exception:  # noqa: BLE001  a requester that gave up must not end the loop either
                pass

    def _post_status(self, k, late_us, overruns, setpoint, s) -> None:
        snap = {"tick": k, "t_s": k * self.period_s, "lateness_us": late_us, "overruns": overruns,
                "state": self.safety.state.value, "setpoint_n": setpoint,
                "force_n": s.force_n if s is not None else math.nan}
        try:
            self.status.put_nowait(snap)
        except queue.Full:
            pass  # the viewer is behind: it gets the next one
