"""The active release of a ``self_locking`` fault (ewbd/safety.py, README: Safety).

* the hot heating variant (docs/heating/heating-run-hot.yaml): at a guard margin of 0.01 the
  active release protects (the guard trips, the controller takes the force below the threshold
  well inside the release time, the plant's mu stays below tan(alpha) to the profile's end),
  where the 0 V release at once (``self_lock_release_s: 0``) lets the plant self-lock after the
  trip; at the default margin (0.002) the plant self-locks before the guard trips, so no release
  can help (the estimate's lag, README: The heating run);
* in process (the model backend on a simulated clock, a guard margin wide enough to trip at mu
  0.35): the release ends at the force threshold or at the time limit, whichever first, then 0 V
  with the output disabled; the loop is in fault from the trip; an E-stop, a disarm or another
  detection during the release commands the safe state at once, on the bus for the E-stop;
* ``self_lock_release_s: 0`` is the ordinary safe state at once: the same records, bit for bit,
  as a fault that never releases, raised on the same tick.
Simulated clocks throughout: the outcomes are deterministic, no timing a slow machine would miss.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from ewbd.config import load_config
from ewbd.controller import PID
from ewbd.drivers.model import ModelDriver
from ewbd.loop.clock import SimulatedClock
from ewbd.loop.cycle import ControlCycle
from ewbd.loop.runner import LoopRunner, NullSink
from ewbd.loop.scheduling import Scheduling
from ewbd.mcaplog.reader import read_log
from ewbd.mcaplog.records import FIELD_INDEX, LOOP_STATE_CODES
from ewbd.profiles import step
from ewbd.safety import LoopState, Safety
from tests.faultrig import FaultRig

ROOT = Path(__file__).resolve().parents[1]
HEAT = ROOT / "docs" / "heating"
TAN_ALPHA = math.tan(math.radians(24.5))
F = FIELD_INDEX
FAULT_CODE = LOOP_STATE_CODES["fault"]
#: a guard margin that trips at the default plant's mu 0.35 (limit 0.3057), in the first hold
TRIPS = ["scheduling.enabled=true", "scheduling.self_lock_margin_mu=0.15"]


# ------------------------------------------------------------------ the hot heating variant
def _heating(margin: float, release_s: float | None, tmp: Path) -> dict:
    """`ewbd run --fast` of the heating profile on the hot overlay at a guard margin; the summary,
    the fault and release events, and per tick the plant's mu, the force and the output's state."""
    log = tmp / f"hot-{margin}-{release_s}.mcap"
    extra = ["--set", f"scheduling.self_lock_margin_mu={margin}"]
    if release_s is not None:
        extra += ["--set", f"safety.self_lock_release_s={release_s}"]
    p = subprocess.run([sys.executable, "-m", "ewbd", "run", "--fast", "--json", "--overwrite", "--log", str(log),
                        "--config", str(HEAT / "heating-run-hot.yaml"), "--profile",
                        str(HEAT / "heating-profile.yaml")] + extra,
                       capture_output=True, text=True, cwd=ROOT, timeout=1800)
    assert p.returncode in (0, 1), p.stderr[-500:]
    summary = json.loads(p.stdout)
    data = read_log(log)
    ctl, tel, plant = data["/ewb/control"], data["/ewb/telemetry"], data["/ewb/plant"]
    n = len(ctl) - 1  # the exit record ran no tick
    log.unlink()
    return {"summary": summary, "t_s": (ctl.log_time[:n] - ctl.log_time[0]) / 1e9,
            "events": [(e["t_s"], e["name"], e["message"]) for e in summary["events"]
                       if e["name"] in ("fault", "release")],
            "plant_mu": plant["plant_mu"][:n], "force_n": tel["force_n"][:n],
            "enabled": ctl["output_enabled"][:n].astype(bool), "voltage_v": ctl["voltage_cmd_v"][:n]}


@pytest.fixture(scope="module")
def hot(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hot")
    cases = {"0.01": (0.01, None), "0.01, at once": (0.01, 0.0), "0.002": (0.002, None)}
    with ThreadPoolExecutor(2) as ex:
        runs = ex.map(lambda c: _heating(*c, tmp), cases.values())
        return dict(zip(cases, runs))


def test_at_a_margin_of_0_01_the_active_release_protects_the_hot_pad(hot):
    r = hot["0.01"]
    kinds = [m.split(":", 1)[0] for _, name, m in r["events"] if name == "fault"]
    assert kinds == ["self_locking"], r["events"]  # never plant_self_locked
    (t_trip, _, _), (t_start, _, start), (t_end, _, end) = r["events"]
    assert t_start == t_trip and start.startswith("releasing actively")
    assert end.startswith("released: force ") and end.endswith("; safe state"), end
    force_end = float(end.split("force ")[1].split(" N")[0])
    elapsed = float(end.split("after ")[1].split(" s")[0])
    assert force_end < 200.0 and 0.0 < elapsed < 1.0, end  # the threshold, inside the time limit
    assert elapsed == pytest.approx(t_end - t_trip, abs=1.5e-3)
    after = r["t_s"] >= t_trip
    assert np.max(r["plant_mu"][after]) < TAN_ALPHA  # the plant's mu peaked below self-locking
    # the output enabled only during the release, 0 V and disabled from its end to the end of the run
    during = after & (r["t_s"] < t_end - 1e-9)
    assert r["enabled"][during].all() and np.min(r["voltage_v"][during]) < 0.0  # released actively
    done = r["t_s"] >= t_end - 1e-9
    assert not r["enabled"][done].any() and (r["voltage_v"][done] == 0.0).all()
    assert r["summary"]["loop"]["final_state"] == "fault"
    assert math.isclose(r["summary"]["loop"]["simulated_s"], 125.001, abs_tol=1e-6)  # the profile's end


def test_at_a_margin_of_0_01_the_0_v_release_at_once_lets_the_plant_self_lock(hot):
    r = hot["0.01, at once"]
    kinds = [m.split(":", 1)[0] for _, name, m in r["events"] if name == "fault"]
    assert kinds == ["self_locking", "plant_self_locked"], r["events"]  # during the 0 V release
    assert not any(name == "release" for _, name, _ in r["events"])
    t_trip = r["events"][0][0]
    assert t_trip == hot["0.01"]["events"][0][0]  # the same trip: the release alone differs
    assert not r["enabled"][r["t_s"] >= t_trip].any()


def test_at_the_default_margin_the_plant_self_locks_before_the_guard_trips(hot):
    r = hot["0.002"]
    assert [m.split(":", 1)[0] for _, name, m in r["events"]] == ["plant_self_locked"], r["events"]


# ------------------------------------------------------------------ in process
class _Capture(NullSink):
    def __init__(self):
        self.rows = []

    def log_tick(self, values):
        self.rows.append(values)


class _HookClock(SimulatedClock):
    """A simulated clock that calls ``hook(runner)`` before each tick (the requests of other threads)."""

    def __init__(self, hook=None):
        super().__init__()
        self.hook, self.runner = hook, None

    def sleep_until(self, t_s):
        super().sleep_until(t_s)
        if self.hook is not None and self.runner is not None:
            self.hook(self.runner)


def _run(overrides=(), n=4000, hook=None, safety_cls=Safety, scheduling_cls=Scheduling):
    """The loop on the model backend, a 5 kN step at 0 s, the gain scheduler's guard set to trip in the
    first hold; the runner and its records (without the exit record)."""
    config, _ = load_config(overrides=TRIPS + list(overrides))
    driver = ModelDriver(config)
    driver.open()
    prof = step(5000.0, 0.0)
    clock = _HookClock(hook)
    sink = _Capture()
    runner = LoopRunner(cycle=ControlCycle(driver, PID(config.controller, config.dt_s), prof.value),
                        safety=safety_cls(config, on_bus=False), clock=clock, rate_hz=config.loop.rate_hz, n_ticks=n,
                        sink=sink, epoch_offset_ns=0, auto_arm=True, with_plant=True, stop=threading.Event(),
                        programme=prof, scheduling=scheduling_cls(config))
    clock.runner = runner
    runner.run()
    driver.close()
    rows = np.array([[float(v) for v in row] for row in sink.rows[:-1]])
    return runner, rows


def _releases(runner) -> list[tuple[float, str]]:
    return [(t, m) for t, _, name, m in runner.report.events if name == "release"]


def _trip_tick(rows) -> int:
    return int(np.argmax(rows[:, F["loop_state"]] == FAULT_CODE))


def _end_tick(rows, k_trip) -> int:
    """The first tick from the trip with the output disabled."""
    off = np.flatnonzero(rows[k_trip:, F["output_enabled"]] == 0.0)
    return k_trip + int(off[0])


def _check_release_then_safe_state(rows, k_trip, k_end):
    """In fault from the trip; on 0 N, the output enabled, until the end; 0 V, disabled from there."""
    assert (rows[k_trip:, F["loop_state"]] == FAULT_CODE).all()
    assert (rows[k_trip:, F["setpoint_n"]] == 0.0).all()  # the profile cancelled
    assert (rows[k_trip:k_end, F["output_enabled"]] == 1.0).all()
    assert (rows[k_end:, F["output_enabled"]] == 0.0).all() and (rows[k_end:, F["voltage_cmd_v"]] == 0.0).all()


def test_the_release_ends_at_the_force_threshold_when_that_comes_first():
    runner, rows = _run()  # 200 N, 1 s
    assert runner.report.fault_kind == "self_locking" and runner.report.final_state == "fault"
    k_trip = _trip_tick(rows)
    k_end = _end_tick(rows, k_trip)
    _check_release_then_safe_state(rows, k_trip, k_end)
    f = rows[:, F["force_n"]]
    assert f[k_trip] > 4000.0  # tripped in the 5 kN hold
    assert f[k_end] < 200.0 <= f[k_end - 1]  # ended on the first sample below the threshold
    assert (k_end - k_trip) * 1e-3 < 1.0  # before the time limit
    assert rows[k_trip:k_end, F["voltage_cmd_v"]].min() < 0.0  # driven out, not left to back out
    (t0, start), (t1, end) = _releases(runner)
    assert start.startswith("releasing actively") and end.startswith("released: force ")
    assert t1 - t0 == pytest.approx((k_end - k_trip) * 1e-3, abs=1e-9)


def test_the_release_ends_at_the_time_limit_when_that_comes_first():
    runner, rows = _run(["safety.self_lock_release_s=0.02"])
    k_trip = _trip_tick(rows)
    k_end = _end_tick(rows, k_trip)
    _check_release_then_safe_state(rows, k_trip, k_end)
    assert k_end - k_trip == 20  # 20 ms at 1 kHz
    assert rows[k_end, F["force_n"]] > 200.0  # not released yet: the limit ended it
    (_, end), = _releases(runner)[1:]
    assert end.startswith("release time limit: force ") and "safety.self_lock_release_s" in end, end


def test_a_threshold_above_the_force_ends_the_release_on_the_next_tick():
    runner, rows = _run(["safety.self_lock_release_force_n=20000"])
    k_trip = _trip_tick(rows)
    assert _end_tick(rows, k_trip) == k_trip + 1  # the trip's tick drives on 0 N once, the next one ends it
    _check_release_then_safe_state(rows, k_trip, k_trip + 1)


def _after_release(ms: int, act):
    """A hook: ``act(runner)`` once, ``ms`` ticks into the release."""
    state = {"done": False}

    def hook(runner):
        t0 = runner._release_t0
        if t0 is not None and not state["done"] and runner.clock.now() - t0 >= ms * 1e-3 - 1e-9:
            state["done"] = True
            act(runner)
    return hook


@pytest.mark.parametrize("name, act, kind", [
    ("an E-stop", lambda r: r.request_estop(), "estop"),
    ("a disarm", lambda r: r.request_disarm(), "self_locking"),
])
def test_an_estop_or_a_disarm_during_the_release_is_the_safe_state_at_once(name, act, kind):
    runner, rows = _run(hook=_after_release(10, act))
    k_trip = _trip_tick(rows)
    k_end = _end_tick(rows, k_trip)
    assert k_end == k_trip + 10, name  # on the tick the request was applied
    _check_release_then_safe_state(rows, k_trip, k_end)
    assert rows[k_end, F["force_n"]] > 200.0  # cut short, not released
    assert runner.report.fault_kind == kind and runner.safety.state is LoopState.FAULT  # still latched
    (_, end), = _releases(runner)[1:]
    assert end.startswith(f"release cut short by {'estop' if kind == 'estop' else 'a disarm'}: force "), end


class _LimitAfter(Safety):
    """Safety with a detection injected from a time on (the loop's own check, in fault or not)."""

    at_s = math.inf

    def check(self, sample, health, now_s):
        if now_s >= self.at_s - 1e-9:
            return "limit", "injected"
        return super().check(sample, health, now_s)


def test_another_detection_during_the_release_cuts_it_short():
    runner, rows = _run()
    k_trip = _trip_tick(rows)

    class Late(_LimitAfter):
        at_s = (k_trip + 5) * 1e-3
    runner, rows = _run(safety_cls=Late)
    assert _end_tick(rows, k_trip) == k_trip + 5
    _check_release_then_safe_state(rows, k_trip, k_trip + 5)
    assert runner.report.fault_kind == "limit" and runner.report.fault_counts == {"self_locking": 1, "limit": 1}
    (_, end), = _releases(runner)[1:]
    assert end.startswith("release cut short by limit: force "), end


def test_an_estop_during_the_release_is_the_safe_state_on_the_bus_at_once():
    rig = FaultRig(overrides=TRIPS, profile=step(5000.0, 0.01))
    rig.runner.scheduling = Scheduling(rig.config)
    ticks = {}

    def press(rig_, tick):
        r = rig_.runner
        if r._release_t0 is not None and "trip" not in ticks:
            ticks["trip"] = tick - 1  # the release began on the tick before
        if ticks.get("trip") is not None and tick == ticks["trip"] + 10:
            r._estop_req.set()  # what request_estop() sets from another thread
            ticks["press"] = tick
    rig.on_tick_hooks.append(press)
    try:
        rep = rig.run(4000)
        k_trip, k_press = ticks["trip"], ticks["press"]
        assert rep.fault_kind == "estop" and rep.fault_counts == {"self_locking": 1, "estop": 1}
        # during the release the commands on the bus keep the output enabled; from the E-stop, 0 V disabled
        during = [f for t, f in rig.sent if k_trip <= t < k_press and f.name == "PC_DriverCmd"]
        assert len(during) == 10 and all(f.signals["Cmd_OutputEnable"] == 1 for f in during)
        assert rig.safe_state_tick(k_trip) == k_press
        assert all(f.signals["Cmd_OutputEnable"] == 0 and f.signals["Cmd_Voltage"] == 0
                   for f in rig.commands_after(k_press - 1))
        estops = [t for t, fr in rig.sent if fr.name == "PC_EStop" and fr.signals["PcEStop_Active"] == 1]
        assert estops and estops[0] == k_press
    finally:
        rig.close()


# ------------------------------------------------------------------ release_s 0: today's safe state
class _OrdinaryKind(Scheduling):
    """The guard's trip reported under a kind that never releases: the ordinary safe state, on the
    same tick, with the estimate updated as the real trip updates it."""

    def observe(self, sample, setpoint_n):
        fault = super().observe(sample, setpoint_n)
        return None if fault is None else ("limit", fault[1])


def test_release_s_0_is_the_ordinary_safe_state_at_once_bit_for_bit():
    r0, rows0 = _run(["safety.self_lock_release_s=0"])
    ordinary, rows1 = _run(scheduling_cls=_OrdinaryKind)  # release on: it would release a self_locking fault
    k_trip = _trip_tick(rows0)
    assert r0.report.fault_kind == "self_locking" and ordinary.report.fault_kind == "limit"
    assert _releases(r0) == []
    # every field but the tick's own compute time, every tick
    keep = [j for name, j in F.items() if name != "compute_us"]
    assert rows0.shape == rows1.shape
    assert np.array_equal(rows0[:, keep], rows1[:, keep], equal_nan=True)
    assert (rows0[k_trip:, F["output_enabled"]] == 0.0).all() and (rows0[k_trip:, F["voltage_cmd_v"]] == 0.0).all()
    # the release changes nothing before the trip
    _, rows_rel = _run()
    assert _trip_tick(rows_rel) == k_trip
    assert np.array_equal(rows0[:k_trip][:, keep], rows_rel[:k_trip][:, keep], equal_nan=True)
