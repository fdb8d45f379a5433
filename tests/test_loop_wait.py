"""The hybrid wait of the real-time clock (sleep to a margin before the deadline, then spin) keeps
the loop's semantics: it never returns before the deadline, sleeps most of the way, and the loop
over it keeps absolute deadlines and skips (and counts) the periods an overrun missed.

Functional, not timed: the clock runs on a scripted time source (the ``time`` module the clock
module sees is replaced here), so each assertion is exact."""
from __future__ import annotations

import threading

import numpy as np
import pytest

import ewbd.loop.clock as clock_mod
from ewbd.config import load_config
from ewbd.controller import PID
from ewbd.drivers.model import ModelDriver
from ewbd.loop.clock import MonotonicClock
from ewbd.loop.cycle import ControlCycle
from ewbd.loop.runner import LoopRunner, NullSink
from ewbd.profiles import step
from ewbd.safety import Safety


class ScriptedTime:
    """monotonic() moves by ``tick_s`` per call; sleep(d) by d plus the next scripted wake-up latency."""

    def __init__(self, t0: float = 100.0, tick_s: float = 1e-7, latencies=()):
        self.t, self.tick_s = t0, tick_s
        self.latencies = list(latencies)
        self.sleeps: list[tuple[float, float]] = []  # (asked at, duration)
        self.calls = 0

    def monotonic(self) -> float:
        self.t += self.tick_s
        self.calls += 1
        return self.t

    def sleep(self, d: float) -> None:
        assert d > 0
        self.sleeps.append((self.t, d))
        self.t += d + (self.latencies.pop(0) if self.latencies else 0.0)

    def perf_counter(self) -> float:
        return self.t

    def time_ns(self) -> int:
        return int(self.t * 1e9)


@pytest.fixture
def scripted(monkeypatch):
    def make(**kw) -> ScriptedTime:
        st = ScriptedTime(**kw)
        monkeypatch.setattr(clock_mod, "time", st)
        return st
    return make


def test_sleeps_to_the_margin_then_spins_to_the_deadline(scripted):
    st = scripted(latencies=[30e-6])
    clock = MonotonicClock(spin_margin_s=100e-6, spin_at_sched_other=True)
    t = st.t + 1e-3
    clock.sleep_until(t)
    [(asked, d)] = st.sleeps
    assert asked + d == pytest.approx(t - 100e-6, abs=1e-12)  # slept until the margin before the deadline
    assert t <= st.t < t + 2e-7  # woke 30 us late, 70 us before the deadline, and spun to it (one read past)
    assert clock.spin_s == pytest.approx(70e-6, abs=1e-6)


def test_a_late_wake_up_or_a_past_deadline_does_not_spin(scripted):
    st = scripted(latencies=[250e-6])  # woken later than the margin: already past the deadline
    clock = MonotonicClock(spin_margin_s=100e-6, spin_at_sched_other=True)
    t = st.t + 1e-3
    clock.sleep_until(t)
    assert st.t >= t and clock.spin_s == 0.0
    calls = st.calls
    clock.sleep_until(st.t - 1.0)  # in the past: no sleep, no spin, one clock read
    assert len(st.sleeps) == 1 and st.calls == calls + 1


def test_inside_the_margin_it_only_spins(scripted):
    st = scripted()
    clock = MonotonicClock(spin_margin_s=100e-6, spin_at_sched_other=True)
    t = st.t + 40e-6
    clock.sleep_until(t)
    assert st.sleeps == [] and st.t >= t and clock.spin_s == pytest.approx(40e-6, abs=1e-6)


def test_margin_zero_is_a_plain_sleep(scripted):
    st = scripted(latencies=[55e-6])
    clock = MonotonicClock(spin_margin_s=0.0, spin_at_sched_other=True)
    t = st.t + 1e-3
    clock.sleep_until(t)
    assert len(st.sleeps) == 1 and st.t >= t + 55e-6 - 1e-9 and clock.spin_s == 0.0
    with pytest.raises(ValueError):
        MonotonicClock(spin_margin_s=-1e-6)


def test_under_the_fair_scheduler_it_sleeps_without_spinning(scripted):
    """At SCHED_OTHER (this test's thread) the default clock sleeps to the deadline itself: a spin
    there is CPU time the fair scheduler holds against the loop at its next wake-up."""
    import os
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    st = scripted(latencies=[30e-6])
    clock = MonotonicClock()
    t = st.t + 1e-3
    clock.sleep_until(t)
    [(asked, d)] = st.sleeps
    assert asked + d == pytest.approx(t, abs=1e-12) and clock.spin_s == 0.0


class _SlowReads(ModelDriver):
    """Reads that take scripted time (a slow computation) on the scripted clock."""

    def __init__(self, config, st: ScriptedTime, slow: dict[int, float]):
        super().__init__(config)
        self.st, self.slow, self.reads = st, slow, 0

    def read(self, now_s):
        s = super().read(now_s)
        self.st.t += self.slow.get(self.reads, 0.0)
        self.reads += 1
        return s


class _Rows(NullSink):
    def __init__(self):
        self.rows = []

    def log_tick(self, values):
        self.rows.append(values)


def test_loop_over_the_hybrid_wait_keeps_absolute_deadlines_and_skips_overruns(scripted):
    # wake-ups 20-90 us late (inside the 100 us margin) and one 400 us late (past it)
    rng = np.random.default_rng(1)
    lat = list(rng.uniform(20e-6, 90e-6, 200))
    lat[40] = 400e-6
    st = scripted(latencies=lat)
    config, _ = load_config()
    driver = _SlowReads(config, st, {10: 3.5e-3})  # read 10 takes 3.5 periods: 3 deadlines missed
    driver.open()
    sink = _Rows()
    clock = MonotonicClock(spin_margin_s=100e-6, spin_at_sched_other=True)
    runner = LoopRunner(cycle=ControlCycle(driver, PID(config.controller, config.dt_s), step(1000.0).value),
                        safety=Safety(config, on_bus=False), clock=clock, rate_hz=1000.0, n_ticks=100, sink=sink,
                        epoch_offset_ns=0, auto_arm=True, with_plant=True, stop=threading.Event())
    rep = runner.run()
    assert rep.overruns == 1 and rep.skipped_periods == 3
    assert rep.ticks == 100 and rep.ticks_executed == 97  # the missed periods are skipped, not caught up
    ticks = np.array([r[0] for r in sink.rows[:-1]])      # the last row is the exit's safe-state record
    log_ns = np.array([r[1] for r in sink.rows[:-1]])
    np.testing.assert_array_equal(ticks, np.r_[0:11, 14:100])
    # every log time is its absolute deadline start + k * period, whatever the wake-up and compute jitter
    start_ns = log_ns[0]
    np.testing.assert_allclose(log_ns - start_ns, ticks * 1_000_000, atol=1)
    late = np.asarray(rep.lateness_us)
    assert np.all(late >= 0)
    # inside the margin the spin ends on the deadline (within a clock read, 0.1 us here); only the
    # 41st sleep (the wake-up of tick 44: ticks 1-10 and 14-43 slept before it) is 400 - 100 us late
    late_at = np.flatnonzero(late > 0.5)
    np.testing.assert_array_equal(ticks[late_at], [44])
    assert late[late_at[0]] == pytest.approx(300.0, abs=1.0)
    assert clock.spin_s > 0


def test_the_loop_thread_gets_a_short_fair_slice_at_sched_other():
    """At SCHED_OTHER the loop thread asks EEVDF for a 100 us slice (it preempts on wake-up)."""
    from types import SimpleNamespace

    from ewbd.loop.realtime import FAIR_SLICE_NS, apply_thread_settings
    out = {}

    def body():
        out["warnings"] = apply_thread_settings(SimpleNamespace(sched_fifo_priority=None, cpu_affinity=None))
        with open("/proc/thread-self/sched") as f:
            out["sched"] = f.read()

    t = threading.Thread(target=body)
    t.start()
    t.join()
    slice_lines = [ln for ln in out["sched"].splitlines() if ln.startswith("se.slice")]
    if not slice_lines:
        pytest.skip("this kernel shows no se.slice (before EEVDF's custom slices, 6.12)")
    if any("slice" in w for w in out["warnings"]):
        pytest.skip(f"not applied here: {out['warnings']}")
    assert int(float(slice_lines[0].split(":")[1])) == FAIR_SLICE_NS
