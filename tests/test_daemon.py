"""The daemon on the model plant: loop timing, MCAP content, --fast vs the engine, signals, bad input."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ewbd.config import load_config
from ewbd.controller import PID
from ewbd.drivers.model import ModelDriver
from ewbd.engine import simulate
from ewbd.loop.clock import Deadlines, SimulatedClock
from ewbd.loop.cycle import ControlCycle
from ewbd.mcaplog.records import FIELD_INDEX
from ewbd.programmes import n_ticks
from ewbd.loop.runner import LoopRunner, NullSink
from ewbd.mcaplog.reader import read_log
from ewbd.metrics import metrics_of_result
from ewbd.profiles import step
from ewbd.safety import Safety
from tests.test_mcaplog import TOPIC_FIELDS  # the stable topics and fields, one list

EWBD = [sys.executable, "-m", "ewbd"]
ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------- loop timing, injected clock
def test_deadlines_are_absolute_and_overruns_skip_missed_periods():
    dl = Deadlines(10.0, 0.001)
    assert dl.advance(10.0005) == 0 and dl.deadline_s == pytest.approx(10.001)
    # the tick starting at 10.001 ends 3.5 periods later: 3 deadlines missed, none caught up
    assert dl.advance(10.0045) == 3
    assert dl.deadline_s == pytest.approx(10.005) and dl.overruns == 1 and dl.skipped == 3
    assert dl.advance(10.0051) == 0 and dl.deadline_s == pytest.approx(10.006)


class _SlowDriver(ModelDriver):
    """Model backend whose read takes simulated time: lateness and overruns on an injected clock."""

    def __init__(self, config, clock, slow_ticks: dict[int, float]):
        super().__init__(config)
        self.clock, self.slow, self.reads = clock, slow_ticks, 0

    def read(self, now_s):
        s = super().read(now_s)
        self.clock.advance(self.slow.get(self.reads, 0.0))
        self.reads += 1
        return s


def _runner(config, driver, clock, n, sink=None):
    pid = PID(config.controller, config.dt_s)
    driver.open()
    return LoopRunner(cycle=ControlCycle(driver, pid, step(1000.0).value), safety=Safety(config, on_bus=False), clock=clock,
                      rate_hz=config.loop.rate_hz, n_ticks=n, sink=sink or NullSink(), epoch_offset_ns=0,
                      auto_arm=True, with_plant=True, stop=threading.Event())


class _LateClock(SimulatedClock):
    """Wakes late by a given amount on given sleeps (the n-th call of sleep_until)."""

    def __init__(self, late: dict[int, float]):
        super().__init__()
        self.late, self.calls = late, 0

    def sleep_until(self, t_s):
        super().sleep_until(t_s)
        self.t += self.late.get(self.calls, 0.0)
        self.calls += 1


def test_loop_counts_overruns_and_skips_on_injected_clock():
    config, _ = load_config()
    clock = _LateClock({30: 0.0003})  # the 31st wake-up is 300 us late
    # read 5 takes 3.5 periods: an overrun that skips 3 periods
    driver = _SlowDriver(config, clock, {5: 0.0035})
    rep = _runner(config, driver, clock, 50).run()
    assert rep.overruns == 1 and rep.skipped_periods == 3
    assert rep.ticks == 50  # the loop ends at the same tick index: skipped periods are not run
    assert driver.reads == 50 - 3 + 1  # the skipped periods are not read; the exit tick reads once more
    lat = np.asarray(rep.lateness_us)
    assert lat.max() == pytest.approx(300.0, abs=1e-2)
    assert np.count_nonzero(lat > 1e-3) == 1
    # the plant kept moving with the held voltage over the skipped periods
    assert driver.plant.steps == 49 + 1  # (+1: the exit tick, one period later)


def test_fast_loop_equals_the_engine_sample_by_sample():
    config, _ = load_config()
    prof = step(2000.0)
    ref = simulate(config, prof)

    class Capture(NullSink):
        def __init__(self):
            self.rows = []

        def log_tick(self, values):
            self.rows.append(values)

    sink = Capture()
    clock = SimulatedClock()
    driver = ModelDriver(config)
    pid = PID(config.controller, config.dt_s)
    driver.open()
    runner = LoopRunner(cycle=ControlCycle(driver, pid, prof.value), safety=Safety(config, on_bus=False), clock=clock,
                        rate_hz=1000.0, n_ticks=n_ticks(prof.duration_s, 1000.0), sink=sink, epoch_offset_ns=0,
                        auto_arm=True, with_plant=True, stop=threading.Event())
    runner.run()
    rows = np.array(sink.rows, dtype=float)
    # every tick, then the safe-state command the run ended with
    assert rows.shape[0] == len(ref.t_s) + 1
    f = FIELD_INDEX
    np.testing.assert_array_equal(rows[:-1, f["force_n"]], ref.force_n)
    np.testing.assert_array_equal(rows[:-1, f["voltage_cmd_v"]], ref.voltage_cmd_v)
    assert rows[-1, f["voltage_cmd_v"]] == 0.0 and rows[-1, f["output_enabled"]] == 0.0
    assert (rows[:-1, f["output_enabled"]] == 1.0).all() and (rows[:-1, f["loop_state"]] == 1).all()


# ---------------------------------------------------------------- the command line
def _run(args, **kw):
    return subprocess.run(EWBD + args, capture_output=True, text=True, timeout=kw.pop("timeout", 120), **kw)


@pytest.fixture(scope="module")
def fast_full_step(tmp_path_factory):
    log = tmp_path_factory.mktemp("fast") / "step.mcap"
    p = _run(["--fast", "--profile", "step:10217", "--log", str(log), "--json"])
    assert p.returncode == 0, p.stderr
    return log, json.loads(p.stdout)


def test_fast_full_step_gives_the_engines_metrics(fast_full_step):
    _, summary = fast_full_step
    config, _ = load_config()
    engine = [m.as_dict() for m in metrics_of_result(simulate(config, step(10217.0)))]
    assert len(summary["steps"]) == len(engine) == 1
    for key, value in engine[0].items():
        got = summary["steps"][0][key]
        if isinstance(value, float):
            # the log carries floats to ~1e-15 relative (its JSON text), the rest is one code path
            assert got == pytest.approx(value, rel=1e-9, abs=1e-9), key
        else:
            assert got == value, key
    assert summary["logger"]["ticks_dropped"] == 0
    assert summary["loop"]["ticks"] == 2101


def test_mcap_round_trip_every_topic_and_field(fast_full_step):
    log_path, _ = fast_full_step
    log = read_log(log_path)
    assert not log.truncated
    for topic, fields in TOPIC_FIELDS.items():
        assert sorted(log[topic].fields) == sorted(fields), topic
        assert len(log[topic]) == 2101 + 1  # every tick, then the safe-state command the run ended with
    ctl = log["/ewb/control"]
    assert ctl["voltage_cmd_v"][-1] == 0.0 and not ctl["output_enabled"][-1] and ctl["output_enabled"][:-1].all()
    # one log_time per tick across topics; telemetry's publish_time is the sample's own time
    lt = log["/ewb/telemetry"].log_time
    for topic in TOPIC_FIELDS:
        np.testing.assert_array_equal(log[topic].log_time, lt)
    assert np.all(np.diff(lt) == 1_000_000)
    np.testing.assert_array_equal(log["/ewb/telemetry"].publish_time, lt)  # model: sample time = tick time
    assert log["/ewb/telemetry"]["encoder_counts"].dtype == np.int64
    assert {"config", "versions", "controller"} <= set(log.metadata)
    assert float(log.metadata["controller"]["bi0"]) == pytest.approx(6.06e-4 * 1e-3 / 2)
    assert "effective-config.yaml" in log.attachments
    assert any(e.name == "state" and "armed" in e.message for e in log.events)
    from ewbd.mcaplog.cdr import fixed_dtype
    for topic, (name, enc, data) in log.schemas.items():
        assert enc == "ros2msg"
        if topic != "/ewb/events":  # every periodic topic is a fixed CDR struct
            assert fixed_dtype(data.decode()).names == tuple(TOPIC_FIELDS[topic])


def test_report_command_and_plot(fast_full_step, tmp_path):
    log_path, summary = fast_full_step
    png = tmp_path / "run.png"
    p = _run(["report", str(log_path), "--json", "--plot", str(png)])
    assert p.returncode == 0, p.stderr
    rep = json.loads(p.stdout)
    assert rep["steps"] == summary["steps"]
    assert png.stat().st_size > 10_000
    p = _run(["report", str(log_path)])
    assert "overshoot" in p.stdout or "OS %" in p.stdout


def test_foxglove_reader_opens_a_daemon_log(fast_full_step):
    from tests.test_mcaplog_foxglove import JS, _node
    node = _node()
    log_path, _ = fast_full_step
    out = subprocess.run([node, str(JS / "read_mcap.mjs"), str(log_path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    summary = json.loads(out.stdout)
    assert summary["ok"], summary["errors"]
    for topic, fields in TOPIC_FIELDS.items():
        assert summary["topics"][topic]["count"] == 2101 + 1
        assert sorted(summary["topics"][topic]["fields"]) == sorted(fields)
    assert summary["topics"]["/ewb/events"]["schema"] == "foxglove_msgs/msg/Log"


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_during_real_time_run_leaves_a_complete_file(tmp_path, sig):
    log = tmp_path / "rt.mcap"
    # a 2 kN step: a host stall of ~0.1 s (seen on shared VMs) holds the derivative kick that long, and
    # at full demand that alone overshoots past safety.max_force_n (a fault, correctly, not this test's point)
    proc = subprocess.Popen(EWBD + ["--duration", "60", "--profile", "step:2000", "--log", str(log), "--json"],
                            stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while (not log.exists() or log.stat().st_size < 20_000) and time.monotonic() < deadline:
        time.sleep(0.1)  # wait for at least one flushed chunk: the loop is running
    time.sleep(0.5)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["loop"]["stopped_by"] == sig.name
    data = read_log(log)
    assert not data.truncated  # summary and footer written
    n = len(data["/ewb/telemetry"])
    assert n == summary["logger"]["ticks_logged"] and n > 100
    assert summary["loop"]["final_state"] in ("armed", "disarmed")
    # the log itself shows the safe state was commanded: its last command is 0 V, output off,
    # after the event that says why
    ctl = data["/ewb/control"]
    assert ctl["voltage_cmd_v"][-1] == 0.0 and not ctl["output_enabled"][-1] and ctl["loop_state"][-1] == 0
    if summary["loop"]["final_state"] == "armed":  # (arming waits for an on-time loop: late on a busy host)
        assert ctl["output_enabled"][-2]  # the tick before it was still driving the motor
        assert any(e.name == "state" and f"stopped by {sig.name}" in e.message for e in data.events)


# ---------------------------------------------------------------- how a run ends (issue 19)
@pytest.mark.parametrize("args, ended, status", [
    (["--fast", "--profile", "step:1000@0.1"], "programme end", 0),
    (["--fast", "--profile", "step:1000@0.1", "--duration", "0.5"], "duration", 0),
    (["--fast", "--duration", "0.3", "--set", "loop.auto_arm=false"], "disarmed: loop.auto_arm is off", 0),
    (["--fast", "--profile", "step:5000", "--set", "safety.max_force_n=3000"], "fault: limit: force ", 1),
])
def test_every_run_says_how_it_ended_with_its_exit_status(args, ended, status):
    p = _run(args + ["--log", "none", "--json"])
    assert p.returncode == status, p.stderr
    lp = json.loads(p.stdout)["loop"]
    assert lp["ended"].startswith(ended), lp["ended"]
    assert lp["never_armed"] is None
    text = _run(args + ["--log", "none"])
    assert f"  ended: {ended}" in text.stdout, text.stdout


def test_a_run_that_never_arms_exits_4_and_says_why_and_what_to_change():
    """Every read slower than the period: every tick overruns, the arming gate never opens, the
    programme never runs -- not a success (it was 0 before issue 19)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), EWBD_SLOW_READ_S="0.002")
    code = "import tests.slow_backend, sys; from ewbd.cli import main; sys.exit(main(sys.argv[1:]))"
    p = subprocess.run([sys.executable, "-c", code, "run", "--backend", "slowreadsim", "--duration", "0.5",
                        "--log", "none", "--json"], capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    assert p.returncode == 4, p.stderr
    lp = json.loads(p.stdout)["loop"]
    assert lp["ended"] == f"never armed: {lp['never_armed']}" and lp["final_state"] == "disarmed"
    for text in ("the loop is not on time: over its last", "% of its ticks overran",
                 "loop.arm_gate.max_overrun_share", "the longest gap between two ticks was",
                 "loop.realtime.sched_fifo_priority", "loop.realtime.cpu_affinity", "a lower loop.rate_hz (now 1000 Hz)"):
        assert text in lp["never_armed"], (text, lp["never_armed"])
    [line] = [ln for ln in p.stderr.splitlines() if ln.startswith("ewbd: error:")]
    assert line == f"ewbd: error: run {lp['ended']}"


@pytest.mark.parametrize("args, fragment", [
    (["--set", "plant.nosuch=1"], "plant.nosuch"),
    (["--set", "controller.kp=abc"], "controller.kp"),
    (["--rate", "0"], "loop.rate_hz"),
    (["--rate", "-100"], "loop.rate_hz"),
    (["--duration", "-1"], "--duration"),
    (["--set", "plant.mu=0.5"], "self-locks"),
    (["--profile", "step:lots"], "profile"),
    (["--profile", "missing-profile.yaml"], "profile"),
    (["--config", "/nonexistent/ewbd.yaml"], "/nonexistent/ewbd.yaml"),
    (["--backend", "nosuch"], "--backend"),
])
def test_bad_input_exits_2_with_one_line_and_no_file(tmp_path, args, fragment):
    log = tmp_path / "bad.mcap"
    p = _run(args + ["--log", str(log), "--duration", "1"] if "--duration" not in args else args + ["--log", str(log)],
             cwd=tmp_path)
    assert p.returncode == 2, (p.stdout, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0] and "Traceback" not in p.stderr
    assert not log.exists() and list(tmp_path.iterdir()) == []


def test_unwritable_log_path_exits_2(tmp_path):
    for target in (tmp_path / "no" / "dir" / "x.mcap", tmp_path):
        p = _run(["--duration", "1", "--log", str(target)])
        assert p.returncode == 2 and "log file" in p.stderr and len(p.stderr.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


def test_report_of_a_missing_or_bad_file_exits_2(tmp_path):
    p = _run(["report", str(tmp_path / "none.mcap")])
    assert p.returncode == 2 and "not found" in p.stderr
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    p = _run(["report", str(junk)])
    assert p.returncode == 2 and "Traceback" not in p.stderr


def test_model_backend_holds_a_command_only_for_the_watchdog_time():
    config, _ = load_config()
    held, cut = ModelDriver(config), ModelDriver(config)
    for d in (held, cut):
        d.open()
        d.enable()
        d.read(0.0)
        d.command_voltage(6.0)
    # 6 V for the 20 periods of can.command_timeout_s (the first command and 19 more), then 0 V,
    # vs one command and a 100 ms stall
    for k in range(1, 101):
        held.read(k * 1e-3)
        if k < 20:
            held.command_voltage(6.0)
        else:
            held.command_voltage(0.0)
    cut.read(0.100)
    assert cut.plant.steps == held.plant.steps == 100
    np.testing.assert_allclose(cut.plant.x, held.plant.x, rtol=1e-12, atol=1e-15)
