"""The fixed-rate loop: absolute deadlines, read -> update -> write, hand-off to the logger.

The loop thread does the loop and nothing else: the logger (a writer process behind a
bounded queue) and the live status (a size-1 queue read by another thread) never make
it wait, except in --fast where the logger may, so that nothing is dropped.
"""
from __future__ import annotations

import math
import queue
from collections import deque
import threading
import time
from array import array
from dataclasses import dataclass, field

from ewbd.loop.clock import Deadlines
from ewbd.loop.cycle import ControlCycle
from ewbd.safety import LoopState, Safety

NAN = float("nan")
EVENTS_KEPT = 1000
_NO_PLANT = (NAN, NAN, NAN, NAN, NAN, NAN)
_STATS_CAPACITY = 1 << 20  # per-tick timing kept for percentiles (about 17 min at 1 kHz)

# /ewb/events levels (foxglove.Log)
DEBUG, INFO, WARNING, ERROR, FATAL = 1, 2, 3, 4, 5


class NullSink:
    """A logger that logs nothing (no --log)."""

    def log_tick(self, values: tuple) -> None:
        pass

    def log_event(self, log_time_ns: int, level: int, name: str, message: str) -> None:
        pass

    @property
    def writer_error(self):
        return None

    @property
    def dropped_ticks(self) -> int:
        return 0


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
    fault_cause: str | None = None
    stopped_by: str | None = None
    events: deque = field(default_factory=lambda: deque(maxlen=EVENTS_KEPT))
    fault_counts: dict = field(default_factory=dict)
    event_lines_dropped: int = 0


class _Ring:
    """Fixed-capacity float ring (percentiles over the newest samples, no growth)."""

    __slots__ = ("data", "i", "n")

    def __init__(self, capacity: int):
        self.data = array("f", bytes(4 * capacity))
        self.i = 0
        self.n = capacity

    def add(self, v: float) -> None:
        self.data[self.i % self.n] = v
        self.i += 1

    def values(self) -> array:
        return self.data[: min(self.i, self.n)]


class LoopRunner:
    def __init__(self, *, cycle: ControlCycle, safety: Safety, clock, rate_hz: float, n_ticks: int | None,
                 sink, epoch_offset_ns: int, auto_arm: bool, with_plant: bool, stop: threading.Event,
                 status: "queue.Queue | None" = None, status_interval_s: float = 0.25,
                 requests: "queue.Queue | None" = None, stats_capacity: int = _STATS_CAPACITY):
        self.cycle = cycle
        self.driver = cycle.driver
        self.pid = cycle.controller
        self.safety = safety
        self.clock = clock
        self.period_s = 1.0 / rate_hz
        self.rate_hz = rate_hz
        self.n_ticks = n_ticks
        self.sink = sink
        self.epoch_offset_ns = epoch_offset_ns
        self.auto_arm = auto_arm
        self.with_plant = with_plant
        self.stop = stop
        self.status = status
        self.requests = requests  # (fn(runner, now_s) -> dict, reply(dict)) pairs, bounded, from other threads
        self.event_lines: queue.Queue = queue.Queue(maxsize=256)  # read by a printer thread
        self.status_every = max(1, int(round(status_interval_s * rate_hz)))
        self._lat = _Ring(stats_capacity)
        self._comp = _Ring(stats_capacity)
        self._read = _Ring(stats_capacity)   # per phase: read (driver), update (safety + PID), write
        self._upd = _Ring(stats_capacity)
        self._wr = _Ring(stats_capacity)
        self.report = LoopReport()
        self.tick_count = 0  # read by watchdog monitors: progress of the loop
        self.overruns = 0    # read by status reporters
        self.start_s = 0.0
        self.test_stall_s = 0.0  # test hook: a tick that stalls this long once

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
        """0 V first, then the output off. Never raises: a dead backend is already safe."""
        try:
            self.driver.command_voltage(0.0)
            self.driver.disable()
        except Exception as exc:  # noqa: BLE001
            self.report.events.append((self.clock.now(), ERROR, "safe-state", f"could not command it: {exc}"))

    def arm(self, t_s: float) -> str | None:
        """Arm if the driver is healthy; returns why not otherwise."""
        why = self.safety.healthy_for_arming(self.cycle.sample, self.driver.health(t_s))
        if why is not None:
            return why
        self.pid.reset()  # from rest: the previous error is zero
        self.driver.enable()
        self.safety.arm()
        self.event(t_s, INFO, "state", "armed")
        return None

    def disarm(self, t_s: float, why: str) -> None:
        if self.safety.state is LoopState.ARMED:
            self._safe_state()
            self.safety.disarm()
            self.event(t_s, INFO, "state", f"disarmed: {why}")

    def reset_fault(self, t_s: float) -> bool:
        if self.safety.reset():
            self.event(t_s, INFO, "state", "disarmed: fault reset")
            return True
        return False

    def _fault(self, t_s: float, kind: str, cause: str) -> None:
        self._safe_state()
        self.safety.latch(kind, cause)
        self.event(t_s, ERROR, "fault", f"{kind}: {cause}")

    def run(self) -> LoopReport:
        clock, cycle, driver, pid, safety, sink = self.clock, self.cycle, self.driver, self.pid, self.safety, self.sink
        period, offset, with_plant = self.period_s, self.epoch_offset_ns, self.with_plant
        perf = time.perf_counter
        lat_add, comp_add, read_add = self._lat.add, self._comp.add, self._read.add
        upd_add, wr_add = self._upd.add, self._wr.add
        ARMED = LoopState.ARMED
        start = clock.now()
        self.start_s = start
        wall0 = self.wall0_s = time.perf_counter()
        dl = Deadlines(start, period)
        rep = self.report
        n_ticks = self.n_ticks
        requests = self.requests
        max_late = 0.0
        executed = 0
        self.event(start, INFO, "state", "disarmed: loop started")
        while not self.stop.is_set():
            k = dl.k
            if n_ticks is not None and k >= n_ticks:
                break
            deadline = dl.deadline_s
            clock.sleep_until(deadline)
            wake = clock.now()
            late_us = (wake - deadline) * 1e6
            if requests is not None and not requests.empty():
                self._serve_requests(wake)
            t0 = perf()
            try:
                s = cycle.read(wake)
                health = driver.health(wake)
            except Exception as exc:  # noqa: BLE001  the backend is gone: safe state, end of run
                self._fault(wake, "backend", f"driver read failed: {exc}")
                break
            t1 = perf()
            if safety.state is ARMED:
                fault = safety.check(s, health, wake)
                if fault is not None:
                    self._fault(wake, *fault)
            elif self.auto_arm and safety.state is LoopState.DISARMED:
                self.arm(wake)
            armed = safety.state is ARMED
            try:
                if armed:
                    u = cycle.update(deadline - start)
                    fault = safety.check_command(u)
                    if fault is not None:
                        self._fault(wake, *fault)
                        armed, u = False, 0.0
                        tw = perf()
                    else:
                        tw = perf()
                        cycle.write(u)
                else:
                    cycle.setpoint_n = cycle.setpoint_at(deadline - start)
                    pid.reset()
                    u = 0.0
                    tw = perf()
                    driver.command_voltage(0.0)
            except Exception as exc:  # noqa: BLE001
                self._fault(wake, "backend", f"driver write failed: {exc}")
                break
            t2 = perf()
            if self.test_stall_s:
                time.sleep(self.test_stall_s)
                self.test_stall_s = 0.0
            compute_us = (t2 - t0) * 1e6
            x = driver.plant_state() if with_plant else None
            if s is not None:
                r = cycle.setpoint_n
                sink.log_tick((k, offset + round(deadline * 1e9), offset + round(s.time_s * 1e9), s.current_a,
                               s.encoder_counts, s.encoder_angle_rad, s.force_n, r, r - s.force_n, u,
                               pid.p_term_v if armed else 0.0, pid.i_term_v if armed else 0.0,
                               pid.d_term_v if armed else 0.0, pid.saturated and armed, late_us, compute_us,
                               dl.overruns) + driver.alive_counters() + (tuple(x) if x is not None else _NO_PLANT))
            lat_add(late_us)
            comp_add(compute_us)
            read_add((t1 - t0) * 1e6)
            upd_add((tw - t1) * 1e6)
            wr_add((t2 - tw) * 1e6)
            if late_us > max_late:
                max_late = late_us
            self.tick_count = k + 1
            if self.status is not None and k % self.status_every == 0:
                self._post_status(k, late_us, dl.overruns, cycle.setpoint_n, s)
            missed = dl.advance(clock.now())
            if missed:
                self.overruns = dl.overruns
                self.event(clock.now(), WARNING, "overrun", f"tick {k} overran: skipped {missed} period(s)")
            if armed:
                fault = safety.overrun(missed)
                if fault is not None:
                    self._fault(clock.now(), *fault)
            executed += 1
            if sink.writer_error is not None:
                if safety.state is not LoopState.FAULT:
                    self._fault(clock.now(), "log_writer", f"log writer failed: {sink.writer_error}")
                break
        self._safe_state()
        if sink.writer_error is not None and safety.state is not LoopState.FAULT:
            self._fault(clock.now(), "log_writer", f"log writer failed: {sink.writer_error}")
        rep.wall_s = time.perf_counter() - wall0
        rep.ticks = self.tick_count
        rep.ticks_executed = executed
        rep.overruns = dl.overruns
        rep.skipped_periods = dl.skipped
        rep.lateness_us = self._lat.values()
        rep.compute_us = self._comp.values()
        rep.read_us = self._read.values()
        rep.update_us = self._upd.values()
        rep.write_us = self._wr.values()
        rep.max_lateness_us = max_late
        rep.final_state = safety.state.value
        rep.fault_cause = safety.fault_cause
        rep.fault_counts = dict(safety.counts)
        return rep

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
            reply(result)

    def _post_status(self, k, late_us, overruns, setpoint, s) -> None:
        snap = {"tick": k, "t_s": k * self.period_s, "lateness_us": late_us, "overruns": overruns,
                "state": self.safety.state.value, "setpoint_n": setpoint,
                "force_n": s.force_n if s is not None else math.nan}
        try:
            self.status.put_nowait(snap)
        except queue.Full:
            pass  # the viewer is behind: it gets the next one
