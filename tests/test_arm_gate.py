"""The arming gate (issue 19): the loop arms when, over its last window (loop.arm_gate.window_s, 1 s),
at most 1 % of its ticks overran and no gap between two ticks exceeded 5 periods.

On a scripted clock (a simulated clock that claims to be a real one, waking late where the test
says), in process and deterministic: the gate's bookkeeping against a plain reading of the rule;
auto-arm (`ewbd run`) with 1 % of the ticks overrunning at random, 10 %, and a stall of 6 periods;
an arm request that waits for the gate (`ewbctl arm`: ``LoopRunner.arm_waiting``) and arms when it
opens within the bound, or is refused with the figures and the remedies; the refusal of a driver
fault bit, named from the DBC.
"""
from __future__ import annotations

import queue
import random
import threading

import pytest

from ewbd.config import load_config
from ewbd.controller import PID
from ewbd.drivers.base import DriverHealth, DriverState, TelemetrySample
from ewbd.drivers.model import ModelDriver
from ewbd.loop.arm_gate import ArmGate
from ewbd.loop.clock import SimulatedClock
from ewbd.loop.cycle import ControlCycle
from ewbd.loop.runner import LoopRunner, NullSink
from ewbd.profiles import step
from ewbd.safety import LoopState, Safety

RATE_HZ = 1000.0
PERIOD_S = 1.0 / RATE_HZ


class ScriptedClock(SimulatedClock):
    """Simulated time that claims to be real (so the gate applies): the ``n``-th wake-up is late by
    ``late(n)`` seconds, and ``at[n](runner)`` runs just before the ``n``-th tick (a request arriving)."""

    simulated = False

    def __init__(self, late=lambda n: 0.0, at=None):
        super().__init__()
        self.late, self.at, self.calls, self.runner = late, at or {}, 0, None

    def sleep_until(self, t_s):
        super().sleep_until(t_s)
        self.t += self.late(self.calls)
        hook = self.at.get(self.calls)
        if hook is not None:
            hook(self.runner)
        self.calls += 1


def late_at_random(share: float, seed: int):
    """Each wake-up late by 1.5 periods with probability ``share``: the tick overruns, one period skipped."""
    rng = random.Random(seed)
    return lambda n: 1.5 * PERIOD_S if rng.random() < share else 0.0


def make_runner(clock: ScriptedClock, n_ticks: int | None, auto_arm: bool = True, overrides=()):
    config, _ = load_config(overrides=[f"loop.rate_hz={RATE_HZ!r}", *overrides])
    driver = ModelDriver(config)
    driver.open()
    prof = step(1000.0, 0.0)
    runner = LoopRunner(cycle=ControlCycle(driver, PID(config.controller, config.dt_s), prof.value),
                        safety=Safety(config, on_bus=False), clock=clock, rate_hz=RATE_HZ, n_ticks=n_ticks,
                        sink=NullSink(), epoch_offset_ns=0, auto_arm=auto_arm, with_plant=True,
                        stop=threading.Event(), requests=queue.Queue(), programme=prof,
                        arm_gate=ArmGate(config.loop.arm_gate, RATE_HZ, config.loop.realtime))
    clock.runner = runner
    return runner


def armed_at_s(runner) -> float | None:
    return next((t - runner.start_s for t, _, name, msg in runner.report.events if name == "state" and msg == "armed"),
                None)


# ------------------------------------------------------------------ the rule, tick by tick
def reference_open(history: list[tuple[int, int]], k: int, window: int, share: float, max_gap: int) -> bool:
    """The rule as README states it, read plainly: over the last ``window`` ticks before tick ``k``
    (at least min(window, 1/share) of them), overrun ticks <= share of those ticks, and no gap
    between two executed ticks (1 + the periods an overrun skipped) beyond ``max_gap``."""
    if k < min(window, round(1 / share)):
        return False
    inside = [(kk, m) for kk, m in history if kk >= k - window]
    return len(inside) <= share * min(k, window) and all(1 + m <= max_gap for _, m in inside)


@pytest.mark.parametrize("p_overrun, p_stall, seed", [(0.01, 0.0, 1), (0.012, 0.001, 2), (0.1, 0.0, 3),
                                                       (0.005, 0.002, 4), (0.3, 0.01, 5)])
def test_the_gate_follows_the_rule_at_every_tick(p_overrun, p_stall, seed):
    config, _ = load_config()
    g = config.loop.arm_gate
    gate = ArmGate(g, RATE_HZ)
    window = round(g.window_s * RATE_HZ)
    rng = random.Random(seed)
    history: list[tuple[int, int]] = []
    k, opened = 0, 0
    while k < 20_000:
        want = reference_open(history, k, window, g.max_overrun_share, g.max_gap_periods)
        assert gate.is_open(k) is want, (k, history[-5:])
        opened += want
        r = rng.random()
        missed = rng.randint(5, 9) if r < p_stall else 1 if r < p_stall + p_overrun else 0
        if missed:
            gate.overrun(k, missed)
            history.append((k, missed))
        k += 1 + missed
    if p_overrun >= 0.1:
        assert opened == 0
    else:
        assert opened > 0


def test_the_gate_forgets_beyond_its_window():
    """What it holds stays within one window, however long the loop runs overrunning."""
    config, _ = load_config()
    gate = ArmGate(config.loop.arm_gate, RATE_HZ)
    for k in range(0, 200_000, 2):
        gate.overrun(k, 1)
    assert len(gate._overruns) <= 501  # noqa: SLF001  (a window of 1000 deadlines, one overrun per two)


# ------------------------------------------------------------------ auto-arm (`ewbd run`)
@pytest.mark.parametrize("seed", range(5))
def test_auto_arm_with_one_percent_of_the_ticks_overrunning_at_random(seed):
    clock = ScriptedClock(late_at_random(0.01, seed))
    runner = make_runner(clock, 500)
    rep = runner.run()
    t_arm = armed_at_s(runner)
    assert t_arm is not None and t_arm < 1.5, (t_arm, rep.never_armed)
    assert rep.never_armed is None and rep.final_state == "armed"
    assert rep.overruns > 0


def test_auto_arm_with_ten_percent_of_the_ticks_overrunning_never_arms_and_says_why():
    clock = ScriptedClock(late_at_random(0.10, 7))
    runner = make_runner(clock, 5000)
    rep = runner.run()
    assert armed_at_s(runner) is None and rep.final_state == "disarmed"
    why = rep.never_armed
    share = float(why.split(" % of its ticks overran")[0].rsplit(" ", 1)[1])
    assert 8.0 < share < 12.0, why
    for text in ("the loop is not on time", "over its last 1 s", "at most 1 %: loop.arm_gate.max_overrun_share",
                 "longest gap between two ticks was 2 periods", "(at most 5: loop.arm_gate.max_gap_periods)",
                 "SCHED_FIFO for the loop thread (loop.realtime.sched_fifo_priority: now null, e.g. 80)",
                 "a CPU of its own (loop.realtime.cpu_affinity: now null",
                 "a lower loop.rate_hz (now 1000 Hz)"):
        assert text in why, (text, why)


def test_a_stall_of_six_periods_keeps_the_gate_closed_for_a_window():
    # wake-up 50 (tick 50) is 6 periods late: the next tick runs 7 periods after it
    clock = ScriptedClock(lambda n: 6 * PERIOD_S if n == 50 else 0.0)
    runner = make_runner(clock, 1200, overrides=["loop.arm_gate.window_s=1.0"])  # 1.2 s from the start, unarmed
    rep = runner.run()
    t_arm = armed_at_s(runner)
    # the stall at tick 50 leaves the 1000-tick window at tick 1051: armed then, not before
    assert t_arm == pytest.approx(1.051, abs=1.5e-3), t_arm
    assert rep.final_state == "armed"


def test_a_stall_of_four_periods_is_within_the_gap_limit():
    clock = ScriptedClock(lambda n: 4 * PERIOD_S if n == 50 else 0.0)  # a gap of 5 periods
    runner = make_runner(clock, 200)
    runner.run()
    # one overrun in 100 ticks is 1 %: armed at the gate's first judgement
    assert armed_at_s(runner) == pytest.approx(0.1, abs=1e-6)


def test_refused_after_a_stall_of_six_periods_names_the_gap():
    clock = ScriptedClock(lambda n: 6 * PERIOD_S if n == 300 else 0.0)
    runner = make_runner(clock, 600, auto_arm=False)
    runner.run()
    why = runner.arm(clock.now())
    assert runner.safety.state is LoopState.DISARMED
    assert "the longest gap between two ticks was 7 periods (at most 5: loop.arm_gate.max_gap_periods)" in why, why
    assert "0.2 % of its ticks overran (1 of 600;" in why, why


def test_a_simulated_clock_is_always_on_time():
    config, _ = load_config()
    driver = ModelDriver(config)
    driver.open()
    clock = SimulatedClock()
    runner = LoopRunner(cycle=ControlCycle(driver, PID(config.controller, config.dt_s), step(1000.0).value),
                        safety=Safety(config, on_bus=False), clock=clock, rate_hz=config.loop.rate_hz, n_ticks=10,
                        sink=NullSink(), epoch_offset_ns=0, auto_arm=True, with_plant=True, stop=threading.Event(),
                        arm_gate=ArmGate(config.loop.arm_gate, config.loop.rate_hz))
    runner.run()
    assert [t for t, _, name, msg in runner.report.events if name == "state" and msg == "armed"] == [0.0]


# ------------------------------------------------------------------ an arm that waits (`ewbctl arm`)
class ArmRequest:
    """``runner.arm_waiting`` from the request queue, as ewbd serve's arm does; the answer and its tick."""

    def __init__(self, wait_s: float = 1.5):
        self.wait_s, self.answers, self.sent_tick = wait_s, [], None

    def send(self, runner) -> None:
        self.sent_tick = runner.tick_count  # the tick about to run
        runner.requests.put((lambda r, now_s: r.arm_waiting(now_s, self.wait_s, self._done(r)), lambda _: None))

    def _done(self, runner):
        return lambda why: self.answers.append((runner.tick_count, why))


def test_an_arm_waits_for_the_gate_and_arms_when_it_opens():
    # a stall of 10 periods at tick 100; the arm comes at tick 400: the gate opens at tick 1101
    req = ArmRequest()
    clock = ScriptedClock(lambda n: 10 * PERIOD_S if n == 100 else 0.0, at={390: req.send})
    runner = make_runner(clock, 2000, auto_arm=False)
    runner.run()
    [(tick, why)] = req.answers
    assert why is None and tick == 1101, (tick, why)
    assert armed_at_s(runner) == pytest.approx(1.101, abs=1e-6)


def test_an_arm_waits_at_most_its_bound_then_is_refused_with_the_figures():
    req = ArmRequest(wait_s=1.5)
    clock = ScriptedClock(late_at_random(0.10, 11), at={200: req.send})
    runner = make_runner(clock, 4000, auto_arm=False)
    runner.run()
    [(tick, why)] = req.answers
    assert why is not None and runner.safety.state is not LoopState.ARMED
    assert 1.5 <= (tick - req.sent_tick) / RATE_HZ <= 1.503, (tick, req.sent_tick)
    for text in ("% of its ticks overran", "loop.arm_gate.max_overrun_share", "longest gap between two ticks",
                 "loop.realtime.sched_fifo_priority", "loop.realtime.cpu_affinity", "a lower loop.rate_hz"):
        assert text in why, (text, why)


@pytest.mark.parametrize("seed", range(3))
def test_an_arm_into_a_loop_overrunning_one_percent_arms_within_its_bound(seed):
    req = ArmRequest(wait_s=1.5)
    clock = ScriptedClock(late_at_random(0.01, 100 + seed), at={1990: req.send})
    runner = make_runner(clock, 5000, auto_arm=False)
    runner.run()
    [(tick, why)] = req.answers
    assert why is None, why
    assert runner.report.overruns > 10


@pytest.mark.parametrize("urgent", ["disarm", "estop"])
def test_a_disarm_or_an_estop_refuses_the_waiting_arm(urgent):
    req = ArmRequest()
    hooks = {10: req.send, 40: lambda r: getattr(r, f"request_{urgent}")()}
    clock = ScriptedClock(at=hooks)  # the arm waits for the gate's first 100 ticks
    runner = make_runner(clock, 300, auto_arm=False)
    runner.run()
    [(tick, why)] = req.answers
    name = "a disarm" if urgent == "disarm" else "an E-stop"
    assert tick == 40 and why == f"{name} came while the arm waited for the arming gate", (tick, why)
    assert armed_at_s(runner) is None


def test_a_window_of_zero_arms_at_once():
    clock = ScriptedClock(late_at_random(0.5, 3))
    runner = make_runner(clock, 10, overrides=["loop.arm_gate.window_s=0"])
    runner.run()
    assert armed_at_s(runner) is not None and armed_at_s(runner) < 2 * PERIOD_S  # at the first tick


# ------------------------------------------------------------------ the driver's refusal
def test_a_driver_fault_bit_refusal_names_the_bit_from_the_dbc_and_the_reset():
    config, _ = load_config()
    safety = Safety(config, on_bus=True)
    health = DriverHealth(sample_age_s=0.001, heartbeat_age_s=0.01, e2e_errors=0, bus_state="ok")
    sample = TelemetrySample(0.0, 0.0, 0, 0.0, 0.0, DriverState.FAULT, 0x81, False)
    why = safety.healthy_for_arming(sample, health)
    assert why.startswith("driver reports fault bits 0x81 (bit 0 Sts_Flt_CmdTimeout: no valid PC_DriverCmd within "
                          "the command timeout; bit 7 Sts_Flt_EStop: E-stop (from PC_EStop or the hardware input))"), why
    assert "`ewbctl reset` clears a latched fault" in why
