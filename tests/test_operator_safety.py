"""Operator safety semantics (issue 9): arming never moves the brake, a second arm changes
nothing, disarm and faults cancel the profile, E-stop and disarm are never refused, the
log's last command is the safe state, metadata stays true, notify in `ewbd run`.

Service behaviour is tested on the real `ewbd serve` (a subprocess on the model backend,
real time): forces are judged with margins a loaded machine keeps (200 N against a 3 kN
or 5 kN demand). Loop semantics (E-stop frame and its timing, on-time arming, the exit
record) are tested in process on a simulated clock, deterministically.
"""
from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from ewbd.config import load_config
from ewbd.controller import PID
from ewbd.runtime import EventPrinter
from ewbd.drivers.model import ModelDriver
from ewbd.loop.arm_gate import ArmGate
from ewbd.loop.clock import SimulatedClock
from ewbd.loop.cycle import ControlCycle
from ewbd.loop.runner import LoopRunner, NullSink
from ewbd.mcaplog.reader import read_log
from ewbd.mcaplog.records import FIELD_INDEX, LOOP_STATE_CODES
from ewbd.profiles import step
from ewbd.safety import LoopState, Safety
from tests.faultrig import FaultRig
from tests.harness.speed import arm_gate_settings
from tests.test_daemon import _LateClock
from tests.test_serve import NotifyListener, _start, _stop, arm, call

ROOT = Path(__file__).resolve().parents[1]
EWBD = [sys.executable, "-m", "ewbd"]


def _status_for(sock, seconds: float, every_s: float = 0.05) -> list[dict]:
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        out.append(call(sock, cmd="status"))
        time.sleep(every_s)
    return out


def _wait(sock, pred, within_s: float = 10.0) -> dict:
    end = time.monotonic() + within_s
    while True:
        st = call(sock, cmd="status")
        if pred(st) or time.monotonic() > end:
            return st
        time.sleep(0.05)


# ------------------------------------------------------------------ the service
def test_arming_never_moves_the_brake(tmp_path):
    proc, listener, sock = _start(tmp_path, open_gate=True)
    try:
        # a setpoint or a run sent while disarmed is refused, with the reason
        for req in ({"cmd": "setpoint", "value": 3000.0}, {"cmd": "run", "profile": "step:5000@0.2"}):
            rep = call(sock, **req)
            assert rep["ok"] is False and "disarmed" in rep["error"] and "arm first" in rep["error"], rep
        assert call(sock, cmd="status")["setpoint_n"] == 0.0
        rep = arm(sock)
        assert rep["ok"] and rep["setpoint_n"] == 0.0, rep
        # for a second after arm: setpoint 0 N, force below 200 N
        samples = _status_for(sock, 1.0)
        assert all(s["state"] == "armed" and s["setpoint_n"] == 0.0 for s in samples)
        assert max(abs(s["force_n"]) for s in samples) < 200.0

        # disarm mid-profile, re-arm: 0 N, the profile is gone
        assert call(sock, cmd="run", profile="step:5000@0.2")["ok"]
        st = _wait(sock, lambda s: s["force_n"] > 2000.0)
        assert st["force_n"] > 2000.0, st
        assert call(sock, cmd="disarm")["ok"]
        st = call(sock, cmd="status")
        assert st["state"] == "disarmed" and st["setpoint_n"] == 0.0 and st["source"] == "setpoint 0 N", st
        # unpowered, the wedge backs off by itself (tan alpha > mu): ~1.5 s from 5 kN to 200 N
        st = _wait(sock, lambda s: abs(s["force_n"]) < 200.0, within_s=10.0)
        assert abs(st["force_n"]) < 200.0 and st["state"] == "disarmed", st
        assert arm(sock)["ok"]
        samples = _status_for(sock, 1.0)
        assert all(s["setpoint_n"] == 0.0 and s["source"] == "setpoint 0 N" for s in samples)
        assert max(abs(s["force_n"]) for s in samples) < 200.0
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err


def test_a_second_arm_changes_nothing(tmp_path):
    proc, listener, sock = _start(tmp_path, open_gate=True)
    try:
        assert arm(sock)["ok"]
        assert call(sock, cmd="setpoint", value=3000.0)["ok"]
        # settled: within 1 % and the integral no longer moving much
        _wait(sock, lambda s: abs(s["force_n"] - 3000.0) < 0.005 * 3000.0, within_s=15.0)
        time.sleep(1.0)
        held = _status_for(sock, 1.0)
        before = held[-1]
        assert before["i_term_v"] > 0.1, before  # the integral carries the load (0.27 V at 3 kN)
        rep = call(sock, cmd="arm")
        assert rep == {"ok": True, "state": "armed", "message": "already armed"}, rep
        after = _status_for(sock, 1.0)
        # within 1 % (a reset sags it by ~20 %); a host stall on a shared machine may disturb
        # any second alike: the second after the arm no worse than the second before it
        dev_before = np.percentile([abs(s["force_n"] - 3000.0) for s in held], 90)
        dev_after = [abs(s["force_n"] - 3000.0) for s in after]
        assert np.median(dev_after) < 0.01 * 3000.0, dev_after
        assert np.percentile(dev_after, 90) <= max(0.01 * 3000.0, 1.5 * dev_before), (dev_before, dev_after)
        # unchanged: a reset would drop it to 0 V (and the force would sag by ~500 N)
        assert abs(after[0]["i_term_v"] - before["i_term_v"]) < 0.02 * before["i_term_v"] + 1e-3, \
            (before["i_term_v"], after[0]["i_term_v"])
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    [log] = sorted((tmp_path / "logs").glob("ewbd-*.mcap"))
    armed_events = [e for e in read_log(log).events if e.name == "state" and e.message == "armed"]
    assert len(armed_events) == 1  # no second `state: armed`


def test_estop_and_disarm_are_never_refused(tmp_path):
    """With the loop stalled and the request queue full (requests answered "busy"), an E-stop
    is still taken: it is applied at the next tick, latched until reset; disarm likewise.
    (Each client has at most one request in the queue, so filling its 64 places takes more
    than the default 64 clients.)"""
    proc, listener, sock = _start(tmp_path, extra_cfg="  max_clients: 100\n", open_gate=True)
    try:
        assert arm(sock)["ok"]
        assert call(sock, cmd="setpoint", value=1500.0)["ok"]
        _wait(sock, lambda s: s["force_n"] > 1000.0)
        assert call(sock, cmd="test_stall", seconds=1.5)["ok"]  # tests/stall_hook.py
        time.sleep(0.1)
        busy = []

        def spam():
            for _ in range(40):
                rep = call(sock, cmd="setpoint", value=1500.0)
                if not rep["ok"] and "busy" in rep["error"]:
                    busy.append(rep)
                    return
        threads = [threading.Thread(target=spam) for _ in range(90)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert busy, "the request queue never filled"
        t0 = time.monotonic()
        rep = call(sock, cmd="estop")
        assert rep["ok"] and rep["state"] == "fault", rep
        assert time.monotonic() - t0 < 1.8  # answered as the loop resumes, not after a queue
        st = call(sock, cmd="status")
        assert st["state"] == "fault" and "E-stop" in st["fault"] and st["setpoint_n"] == 0.0, st
        assert st["faults"].get("estop") == 1
        rep = call(sock, cmd="arm")
        assert rep["ok"] is False and "reset" in rep["error"]
        assert call(sock, cmd="reset")["ok"]
        assert call(sock, cmd="status")["state"] == "disarmed"
        # disarm while the loop is stalled: answered once the loop ticks again, never "busy"
        assert arm(sock)["ok"]
        assert call(sock, cmd="test_stall", seconds=1.0)["ok"]
        time.sleep(0.1)
        rep = call(sock, cmd="disarm")
        assert rep == {"ok": True, "state": "disarmed"}, rep
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err


def test_config_metadata_after_a_set_and_a_rotation_is_the_effective_one(tmp_path):
    proc, listener, sock = _start(tmp_path, open_gate=True)
    try:
        kp = 2.9123456789012345e-4
        assert call(sock, cmd="set", key="controller.kp", value=kp)["ok"]
        old = call(sock, cmd="status")["log_file"]
        assert call(sock, cmd="log_rotate")["ok"]
        st = _wait(sock, lambda s: s["log_file"] != old)
        assert st["log_file"] != old
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    new = read_log(st["log_file"])
    cfg = yaml.safe_load(new.metadata["config"]["yaml"])
    assert cfg["controller"]["kp"] == kp  # exactly, not %g
    assert float(new.metadata["controller"]["kp"]) == kp
    first = read_log(old)
    assert any(e.name == "set" and repr(kp) in e.message for e in first.events)


# ------------------------------------------------------------------ `ewbd run`
def _run(args, **kw):
    return subprocess.run(EWBD + args, capture_output=True, text=True, timeout=kw.pop("timeout", 120), cwd=kw.pop(
        "cwd", ROOT), **kw)


@pytest.mark.parametrize("spec, word", [("step:20000", "outside"), ("step:-5000", "outside")])
def test_run_bounds_its_profile_like_the_service(tmp_path, spec, word):
    log = tmp_path / "x.mcap"
    p = _run(["--fast", "--profile", spec, "--log", str(log)], cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    [line] = p.stderr.strip().splitlines()
    assert word in line and "service.max_setpoint_n" in line, line
    assert sorted(tmp_path.iterdir()) == []  # nothing created (no log, no runs/)


def test_a_fault_ends_the_log_with_the_safe_state_command(tmp_path):
    log = tmp_path / "fault.mcap"
    p = _run(["--fast", "--profile", "step:5000", "--set", "safety.max_force_n=3000", "--log", str(log), "--json"])
    assert p.returncode == 1, p.stderr
    ctl = read_log(log)["/ewb/control"]
    assert ctl["voltage_cmd_v"][-1] == 0.0 and not ctl["output_enabled"][-1]
    states = ctl["loop_state"]
    assert states[-1] == LOOP_STATE_CODES["fault"]
    assert set(np.unique(states)) == {LOOP_STATE_CODES["armed"], LOOP_STATE_CODES["fault"]}
    # from the fault on: 0 V, disabled, setpoint 0 N (the profile is cancelled)
    k = int(np.argmax(states == LOOP_STATE_CODES["fault"]))
    assert (ctl["voltage_cmd_v"][k:] == 0).all() and not ctl["output_enabled"][k:].any()
    assert (ctl["setpoint_n"][k:] == 0).all()


def test_run_speaks_the_notify_protocol(tmp_path):
    listener = NotifyListener(tmp_path / "notify.sock")
    listener.start()
    env = dict(os.environ, NOTIFY_SOCKET=str(tmp_path / "notify.sock"), WATCHDOG_USEC="600000")
    try:
        # the notify protocol is the point, not arming: on a loaded host the gate may stay closed for the
        # whole run (exit 4, never armed), so it is off here
        gate_off = [a for k, v in arm_gate_settings(None).items() for a in ("--set", f"{k}={v}")]
        p = _run(["--duration", "2", "--profile", "step:1000", "--log", "none", *gate_off], env=env)
    finally:
        time.sleep(0.2)
        listener.done.set()
    assert p.returncode == 0, p.stderr
    [t_ready] = listener.times("READY", "1")
    [t_stop] = listener.times("STOPPING", "1")[:1]
    pings = [t for t in listener.times("WATCHDOG", "1") if t_ready <= t <= t_stop]
    assert len(pings) >= 5, pings  # every 0.2 s over ~2 s
    assert any("STATUS" in f and "step:1000" in f["STATUS"] for _, f in listener.messages)


def test_timeouts_that_cannot_hold_at_the_rate_are_refused(tmp_path):
    for args, key in ((["--backend", "vcan", "--rate", "200", "--log", "none"], "can.telemetry_timeout_s 0.005 s"),
                      (["firmware-sim", "--rate", "40", "--duration", "1"], "can.command_timeout_s 0.02 s")):
        p = _run(args, cwd=tmp_path)
        assert p.returncode == 2, (args, p.stderr)
        [line] = p.stderr.strip().splitlines()
        assert key in line and "loop.rate_hz" in line, line
    assert sorted(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ in process
class _WallClock(_LateClock):
    """The late-waking simulated clock, claiming to be a real one (so on-time arming applies)."""

    simulated = False


def _runner(config, clock, n, sink=None, auto_arm=True, prof=None):
    driver = ModelDriver(config)
    driver.open()
    pid = PID(config.controller, config.dt_s)
    prof = prof or step(1000.0, 0.0)
    return LoopRunner(cycle=ControlCycle(driver, pid, prof.value), safety=Safety(config, on_bus=False),
                      clock=clock, rate_hz=config.loop.rate_hz, n_ticks=n, sink=sink or NullSink(), epoch_offset_ns=0,
                      auto_arm=auto_arm, with_plant=True, stop=threading.Event(), programme=prof,
                      arm_gate=ArmGate(config.loop.arm_gate, config.loop.rate_hz, config.loop.realtime))


class _Capture(NullSink):
    def __init__(self):
        self.rows = []

    def log_tick(self, values):
        self.rows.append(values)


def test_auto_arm_waits_for_an_on_time_loop_and_the_programme_starts_then():
    # a window of 50 ticks: at 1 % any overrun in it closes the gate (tests/test_arm_gate.py: the rule)
    config, _ = load_config(overrides=["loop.arm_gate.window_s=0.05"])
    # wake-ups 3 and 30 overrun (each late by 2.5 periods)
    clock = _WallClock({3: 0.0025, 30: 0.0025})
    sink = _Capture()
    runner = _runner(config, clock, 200, sink)
    rep = runner.run()
    rows = np.array(sink.rows[:-1], dtype=float)
    f = FIELD_INDEX
    armed = rows[:, f["loop_state"]] == LOOP_STATE_CODES["armed"]
    k_arm = int(rows[np.argmax(armed), f["tick"]])
    # tick 3 overran (skipping 2 periods), so wake-up 30 is tick 32, which overran again: the 50-tick
    # window is free of overruns from tick 83 on -> armed at tick 83
    assert k_arm == 83, k_arm
    assert (rows[~armed, f["setpoint_n"]] == 0).all() and (rows[~armed, f["voltage_cmd_v"]] == 0).all()
    # the programme (a step at 0 s) starts at arming; the run lasts its ticks from there
    assert rows[armed, f["setpoint_n"]][0] == 1000.0
    assert rep.ticks == k_arm + 200
    assert rep.final_state == "armed"


def test_arm_is_refused_until_the_loop_is_on_time():
    config, _ = load_config(overrides=["loop.arm_gate.window_s=0.1"])
    clock = _WallClock({})
    runner = _runner(config, clock, 50, auto_arm=False)
    runner.run()
    why = runner.arm(clock.now())
    assert why is not None and "not on time" in why and "run 50 ticks" in why and "at least 100" in why \
        and "loop.arm_gate.window_s" in why, why
    assert runner.safety.state is LoopState.DISARMED
    runner.n_ticks = 150
    runner.run()
    assert runner.arm(clock.now()) is None and runner.safety.state is LoopState.ARMED


def test_estop_sends_pc_estop_and_latches_within_one_tick():
    rig = FaultRig()
    k_req = 300

    def press(rig_, tick):
        if tick == k_req:
            rig_.runner._estop_req.set()  # what request_estop() sets from another thread
    rig.on_tick_hooks.append(press)
    try:
        rep = rig.run(600)
        assert rep.final_state == "fault" and rig.runner.safety.fault_kind == "estop"
        estops = [t for t, fr in rig.sent if fr.name == "PC_EStop" and fr.signals["PcEStop_Active"] == 1]
        assert estops and estops[0] == k_req, estops
        assert rig.safe_state_tick(k_req) == k_req
        assert all(fr.signals["Cmd_OutputEnable"] == 0 and fr.signals["Cmd_Voltage"] == 0
                   for fr in rig.commands_after(k_req))
        assert "E-stop" in rep.fault_cause and rep.fault_counts == {"estop": 1}
        assert rig.runner.source.describe() == "setpoint 0 N"
        why = rig.runner.arm(rig.clock.now())
        assert why is not None and "reset" in why
        assert rig.runner.reset_fault(rig.clock.now())
    finally:
        rig.close()


def test_the_exit_record_is_the_safe_state_command():
    config, _ = load_config()
    sink = _Capture()
    clock = SimulatedClock()
    runner = _runner(config, clock, 500, sink)
    runner.run()
    last = sink.rows[-1]
    f = FIELD_INDEX
    assert last[f["voltage_cmd_v"]] == 0.0 and last[f["output_enabled"]] is False
    assert last[f["tick"]] == 500 and last[f["log_time_ns"]] == 500 * 1_000_000  # the tick that would follow
    assert last[f["loop_state"]] == LOOP_STATE_CODES["disarmed"]
    assert runner.report.final_state == "armed"  # the run ended armed; the exit disarmed it
    assert any(e[2] == "state" and "end of the run" in e[3] for e in runner.report.events)


def test_the_exit_record_counts_the_runs_own_overruns():
    """The exit record carries the run's overruns like every tick record (it logged the previous
    run's report, so 0 in a first run, before issue 19)."""
    config, _ = load_config(overrides=["loop.arm_gate.window_s=0"])
    sink = _Capture()
    runner = _runner(config, _WallClock({5: 0.0025, 40: 0.0015}), 100, sink)
    rep = runner.run()
    f = FIELD_INDEX
    assert rep.overruns == 2
    assert sink.rows[-2][f["overruns"]] == 2 and sink.rows[-1][f["overruns"]] == 2


def test_overrun_lines_are_summarized_once_per_second():
    q = __import__("queue").Queue()
    out = io.StringIO()
    printer = EventPrinter(q, out)
    # 281 overruns over a minute of run time, and a state change among them
    times = np.sort(np.random.default_rng(1).uniform(0.0, 60.0, 281))
    for i, t in enumerate(times):
        q.put((float(t), 3, "overrun", f"tick {i} overran: skipped 1 period(s)"))
        if i == 100:
            q.put((float(t), 2, "state", "disarmed: requested"))
    printer.start()
    time.sleep(0.5)
    printer.done.set()
    printer.join(5)
    lines = out.getvalue().splitlines()
    over = [ln for ln in lines if "overrun" in ln]
    assert len(over) <= 61, len(over)
    counted = sum(int(ln.split("overrun: ")[1].split()[0]) if "overruns in the last" in ln else 1 for ln in over)
    assert counted == 281
    assert any("disarmed: requested" in ln for ln in lines)


def test_a_stop_while_the_backend_opens_still_ends_cleanly(tmp_path):
    """SIGTERM before the loop's handlers are in: remembered, the loop stops at once, the log
    is complete (no traceback, no half-written file)."""
    log = tmp_path / "early.mcap"
    # as the console script's entry does (ewbd.cli.entry): the stop signals first, then every import
    # (here the test's backend too: at load 9 its imports alone took 1.4-2.6 s)
    code = ("import sys; from ewbd.loop.stop_signals import EarlySignals; early = EarlySignals().install(); "
            "import tests.slow_backend; from ewbd.cli import main; sys.exit(main(sys.argv[1:], early=early))")
    env = dict(os.environ, EWBD_OPENED_FILE=str(tmp_path / "opened"), EWBD_SLOW_OPEN_S="2.0", PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", code, "run", "--backend", "slowsim", "--duration", "30",
                             "--log", str(log), "--json"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)  # python is up, the backend is still opening
    assert not (tmp_path / "opened").exists()
    proc.send_signal(__import__("signal").SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["loop"]["stopped_by"] == "SIGTERM" and summary["loop"]["ticks"] <= 2, summary["loop"]
    data = read_log(log)
    assert not data.truncated
    assert "Traceback" not in err


def _catches(pid: int, signum: int) -> bool:
    """Whether process ``pid`` has a handler for ``signum`` (SigCgt in /proc/PID/status)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = next(int(line.split()[1], 16) for line in status.splitlines() if line.startswith("SigCgt:"))
    return bool(mask >> (signum - 1) & 1)


def _maps_a_heavy_library(pid: int) -> bool:
    """Whether numpy's or pydantic's compiled libraries are mapped into process ``pid`` yet."""
    try:
        maps = Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False
    return "/numpy" in maps or "/pydantic_core" in maps


def test_a_stop_as_soon_as_the_entry_listens_ends_cleanly(tmp_path):
    """The entry installs its stop handlers before the heavy imports (numpy, pydantic, can): no
    heavy library is loaded before SIGTERM is caught, and SIGTERM at the first moment it is ends
    the run cleanly: exit 0, the stop in the summary, a complete log."""
    import signal
    log = tmp_path / "first.mcap"
    proc = subprocess.Popen(EWBD + ["run", "--duration", "30", "--log", str(log), "--json"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    heavy_before_handler = False
    while proc.poll() is None and time.monotonic() < deadline:
        heavy = _maps_a_heavy_library(proc.pid)  # first: a library mapped now and no handler after it is a miss
        if _catches(proc.pid, signal.SIGTERM):
            break
        heavy_before_handler |= heavy
        time.sleep(0.0005)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["loop"]["stopped_by"] == "SIGTERM" and summary["loop"]["ended"] == "signal SIGTERM", summary["loop"]
    assert summary["loop"]["ticks"] <= 2, summary["loop"]
    assert not read_log(log).truncated
    assert "Traceback" not in err
    assert not heavy_before_handler, "numpy or pydantic was loaded before SIGTERM was caught"
