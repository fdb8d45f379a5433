"""The fixed-rate loop: absolute deadlines, read -> update -> write, hand-off to the logger.

The loop thread does the loop and nothing else: the logger (a writer process behind a
bounded queue) and the live status (a size-1 queue read by another thread) never make
it wait, except in --fast where the logger may, so that nothing is dropped.
"""
from __future__ import annotations

import math
import queue
import threading
import time
from array import array
from dataclasses import dataclass, field

from ewbd.loop.clock import Deadlines
from ewbd.loop.cycle import ControlCycle
from ewbd.safety import LoopState, Safety

NAN = float("nan")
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
    ticks: int = 0
    overruns: int = 0
    skipped_periods: int = 0
    lateness_us: array = field(default_factory=lambda: array("f"))
    compute_us: array = field(default_factory=lambda: array("f"))
    read_us: array = field(default_factory=lambda: array("f"))
    max_lateness_us: float = 0.0
    final_state: str = "disarmed"
    fault_cause: str | None = None
    stopped_by: str | None = None
    events: list = field(default_factory=list)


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
                 stats_capacity: int = _STATS_CAPACITY):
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
        self.status_every = max(1, int(round(status_interval_s * rate_hz)))
        self._lat = _Ring(stats_capacity)
        self._comp = _Ring(stats_capacity)
        self._read = _Ring(stats_capacity)
        self.report = LoopReport()
        self.tick_count = 0  # read by watchdog monitors: progress of the loop
        self.test_stall_s = 0.0  # test hook: a tick that stalls this long once

    # --- events (cheap: the sink queues them to the writer process) ---
    def event(self, t_s: float, level: int, name: str, message: str) -> None:
        self.report.events.append((t_s, level, name, message))
        self.sink.log_event(self.epoch_offset_ns + round(t_s * 1e9), level, name, message)

    def _safe_state(self) -> None:
        self.driver.command_voltage(0.0)
        self.driver.disable()

    def _arm(self, t_s: float) -> None:
        self.pid.reset()  # from rest: the previous error is zero
        self.driver.enable()
        self.safety.state = LoopState.ARMED
        self.event(t_s, INFO, "state", "armed")

    def _fault(self, t_s: float, cause: str) -> None:
        self._safe_state()
        self.safety.latch(cause)
        self.event(t_s, ERROR, "fault", cause)

    def run(self) -> LoopReport:
        clock, cycle, driver, pid, safety, sink = self.clock, self.cycle, self.driver, self.pid, self.safety, self.sink
        period, offset, with_plant = self.period_s, self.epoch_offset_ns, self.with_plant
        perf = time.perf_counter
        lat_add, comp_add, read_add = self._lat.add, self._comp.add, self._read.add
        start = clock.now()
        dl = Deadlines(start, period)
        rep = self.report
        n_ticks = self.n_ticks
        max_late = 0.0
        self.event(start, INFO, "state", "disarmed: loop started")
        while not self.stop.is_set():
            k = dl.k
            if n_ticks is not None and k >= n_ticks:
                break
            deadline = dl.deadline_s
            clock.sleep_until(deadline)
            wake = clock.now()
            late_us = (wake - deadline) * 1e6
            t0 = perf()
            s = cycle.read(wake)
            t1 = perf()
            state = safety.state
            age = driver.sample_age_s(wake)
            if state is LoopState.ARMED:
                cause = safety.check(s, age, True)
                if cause is not None:
                    self._fault(wake, cause)
                    state = safety.state
            elif state is LoopState.DISARMED and self.auto_arm and safety.healthy_for_arming(s, age) is None:
                self._arm(wake)
                state = safety.state
            if state is LoopState.ARMED:
                u = cycle.update(deadline - start)
                cycle.write(u)
            else:
                cycle.setpoint_n = cycle.setpoint_at(deadline - start)
                pid.reset()
                u = 0.0
                driver.command_voltage(0.0)
            t2 = perf()
            if self.test_stall_s:
                time.sleep(self.test_stall_s)
                self.test_stall_s = 0.0
            compute_us = (t2 - t0) * 1e6
            log_ns = offset + round(deadline * 1e9)
            x = driver.plant_state() if with_plant else None
            if s is not None:
                r = cycle.setpoint_n
                sink.log_tick((k, log_ns, offset + round(s.time_s * 1e9), s.current_a, s.encoder_counts,
                               s.encoder_angle_rad, s.force_n, r, r - s.force_n, u,
                               pid.p_term_v if state is LoopState.ARMED else 0.0,
                               pid.i_term_v if state is LoopState.ARMED else 0.0,
                               pid.d_term_v if state is LoopState.ARMED else 0.0,
                               pid.saturated and state is LoopState.ARMED, late_us, compute_us, dl.overruns)
                              + (tuple(x) if x is not None else (NAN, NAN, NAN, NAN, NAN, NAN)))
            lat_add(late_us)
            comp_add(compute_us)
            read_add((t1 - t0) * 1e6)
            if late_us > max_late:
                max_late = late_us
            self.tick_count = k + 1
            if self.status is not None and k % self.status_every == 0:
                self._post_status(k, late_us, dl.overruns, r if s is not None else cycle.setpoint_n, s)
            missed = dl.advance(clock.now())
            if missed:
                self.event(clock.now(), WARNING, "overrun", f"tick {k} overran: skipped {missed} period(s)")
            if sink.writer_error is not None and safety.state is not LoopState.FAULT:
                self._fault(clock.now(), f"log writer failed: {sink.writer_error}")
                break
        self._safe_state()
        rep.ticks = self.tick_count
        rep.overruns = dl.overruns
        rep.skipped_periods = dl.skipped
        rep.lateness_us = self._lat.values()
        rep.compute_us = self._comp.values()
        rep.read_us = self._read.values()
        rep.max_lateness_us = max_late
        rep.final_state = safety.state.value
        rep.fault_cause = safety.fault_cause
        return rep

    def _post_status(self, k, late_us, overruns, setpoint, s) -> None:
        snap = {"tick": k, "t_s": k * self.period_s, "lateness_us": late_us, "overruns": overruns,
                "state": self.safety.state.value, "setpoint_n": setpoint,
                "force_n": s.force_n if s is not None else math.nan}
        try:
            self.status.put_nowait(snap)
        except queue.Full:
            pass  # the viewer is behind: it gets the next one
