"""`ewbd serve` end to end: notify protocol (READY, STATUS, WATCHDOG, STOPPING) on a socket
the test owns, every control command through ewbctl's client, bad requests, many clients."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path


from ewbd.service.ewbctl import main as ewbctl_main
from ewbd.service.ewbctl import ControlClient, request
from ewbd.mcaplog.reader import read_log
from tests.harness.speed import arm_gate_settings
from tests.test_service_notify import _fields

ROOT = Path(__file__).resolve().parents[1]


class NotifyListener(threading.Thread):
    def __init__(self, path: Path):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, dict]] = []
        self.done = threading.Event()

    def run(self):
        while not self.done.is_set():
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                continue
            fields = _fields(data)
            self.messages.append((time.time(), fields))

    def times(self, key, value=None):
        return [t for t, f in self.messages if key in f and (value is None or f[key] == value)]


def _start(tmp_path, extra_cfg="", backend="sim", watchdog_usec=1_000_000, env_extra=None, open_gate=False):
    """`ewbd serve` on ``backend``, once READY. ``open_gate``: the arming gate off (arm at once), for
    a test that judges what arming does, not whether the host is punctual: on a loaded host the
    1 kHz loop may overrun more than the gate's 1 % for many seconds."""
    cfg = tmp_path / "ewbd.yaml"
    cfg.write_text(f"logging:\n  directory: {tmp_path / 'logs'}\nservice:\n  socket: {tmp_path / 'ctl.sock'}\n"
                   f"  backend: {backend}\n" + extra_cfg)
    listener = NotifyListener(tmp_path / "notify.sock")
    listener.start()
    env = dict(os.environ, NOTIFY_SOCKET=str(tmp_path / "notify.sock"), WATCHDOG_USEC=str(watchdog_usec),
               EWBD_OPENED_FILE=str(tmp_path / "opened"), PYTHONPATH=str(ROOT))
    env.update(env_extra or {})
    code = "import tests.slow_backend, tests.stall_hook, sys; from ewbd.cli import main; sys.exit(main(sys.argv[1:]))"
    sets = [a for k, v in arm_gate_settings(None).items() for a in ("--set", f"{k}={v}")] if open_gate else []
    proc = subprocess.Popen([sys.executable, "-c", code, "serve", "--config", str(cfg), *sets], env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sock = str(tmp_path / "ctl.sock")
    deadline = time.monotonic() + 30
    while not listener.times("READY", "1") and time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(proc.stderr.read())
        time.sleep(0.05)
    assert listener.times("READY", "1"), "no READY=1 within 30 s"
    return proc, listener, sock


def _stop(proc, listener):
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    listener.done.set()
    return proc.returncode, err


def call(sock, **req):
    return request(sock, req)


def arm(sock, within_s=10.0):
    """Arm, retrying while the loop is not on time yet (the arming gate, loop.arm_gate: each try
    already waits for it up to service.arm_wait_s); the last reply."""
    deadline = time.monotonic() + within_s
    while True:
        rep = call(sock, cmd="arm")
        if rep["ok"] or "not on time" not in rep["error"] or time.monotonic() > deadline:
            return rep
        time.sleep(0.05)


def test_ready_only_after_the_driver_is_up_then_watchdog_and_stopping(tmp_path):
    t_start = time.time()
    proc, listener, sock = _start(tmp_path, backend="slowsim")
    try:
        t_opened = float((tmp_path / "opened").read_text())
        [t_ready] = listener.times("READY", "1")
        assert t_opened - t_start >= 1.4           # the backend took its time ...
        assert t_ready >= t_opened                 # ... and READY came after it, not before
        assert call(sock, cmd="status")["tick"] > 0
        time.sleep(3.0)
        pings = [t for t in listener.times("WATCHDOG", "1") if t > t_ready + 0.5]
        # WatchdogSec = 1 s: at least two pings in every second
        window_start = t_ready + 0.5
        while window_start + 1.0 < time.time():
            assert sum(window_start <= t < window_start + 1.0 for t in pings) >= 2
            window_start += 0.5
        assert any("STATUS" in f and "Hz" in f["STATUS"] for _, f in listener.messages)
        # a stalled loop: the pings stop (systemd would kill and restart the service)
        assert call(sock, cmd="test_stall", seconds=2.5)["ok"]
        t_stall = time.time()
        time.sleep(3.5)
        during = [t for t in listener.times("WATCHDOG", "1") if t_stall + 0.4 < t < t_stall + 2.4]
        assert during == [], during
        after = [t for t in listener.times("WATCHDOG", "1") if t > t_stall + 2.6]
        assert after, "pings resume once the loop ticks again"
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    assert listener.times("STOPPING", "1")


def test_every_command_and_bad_requests_change_nothing(tmp_path):
    proc, listener, sock = _start(tmp_path, extra_cfg="safety:\n  max_force_n: 4000.0\n", open_gate=True)
    try:
        st = call(sock, cmd="status")
        assert st["ok"] and st["state"] == "disarmed"   # serve never arms by itself
        rep = arm(sock)
        assert rep["ok"], rep
        assert call(sock, cmd="setpoint", value=1500.0)["ok"]
        deadline = time.monotonic() + 10
        while abs(call(sock, cmd="status")["force_n"] - 1500.0) > 0.02 * 1500.0 and time.monotonic() < deadline:
            time.sleep(0.1)
        st = call(sock, cmd="status")
        assert st["state"] == "armed" and abs(st["force_n"] - 1500.0) <= 0.02 * 1500.0
        # bad requests: an error reply, and the state is unchanged
        before = call(sock, cmd="status")
        for bad in ({"cmd": "setpoint", "value": 1e9}, {"cmd": "setpoint", "value": "lots"}, {"cmd": "fly"},
                    {"cmd": "run", "profile": "/etc/passwd"}, {"cmd": "set", "key": "controller.kp", "value": 1.0},
                    {"cmd": "set", "key": "plant.mu", "value": 0.4}, {"nocmd": 1}):
            rep = request(sock, bad)
            assert rep["ok"] is False and rep["error"], bad
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(sock)
            s.sendall(b"{not json\n")
            assert json.loads(s.makefile().readline())["ok"] is False
        after = call(sock, cmd="status")
        assert (after["state"], after["setpoint_n"], after["source"]) == \
               (before["state"], before["setpoint_n"], before["source"])
        assert call(sock, cmd="set", key="controller.kp", value=3.0e-4)["ok"]
        rep = call(sock, cmd="run", profile={"points": [[0, 1500], [0.2, 2500], [1.0, 2500]], "name": "ramp"})
        assert rep["ok"] and rep["profile"] == "ramp"
        assert call(sock, cmd="status")["source"] == "profile ramp"
        assert call(sock, cmd="stop")["ok"] and call(sock, cmd="status")["setpoint_n"] == 0.0
        first_log = call(sock, cmd="status")["log_file"]
        assert call(sock, cmd="log_rotate")["ok"]
        deadline = time.monotonic() + 10
        while call(sock, cmd="status")["log_file"] == first_log and time.monotonic() < deadline:
            time.sleep(0.1)
        assert call(sock, cmd="status")["log_file"] != first_log
        # a fault: force beyond safety.max_force_n (4 kN); then arming is refused until reset
        assert call(sock, cmd="setpoint", value=6000.0)["ok"]
        deadline = time.monotonic() + 10
        while call(sock, cmd="status")["state"] != "fault" and time.monotonic() < deadline:
            time.sleep(0.05)
        st = call(sock, cmd="status")
        assert st["state"] == "fault" and "force" in st["fault"]
        rep = call(sock, cmd="arm")
        assert rep["ok"] is False and "fault" in rep["error"]
        assert call(sock, cmd="status")["state"] == "fault"
        assert call(sock, cmd="reset")["ok"] and call(sock, cmd="status")["state"] == "disarmed"
        assert call(sock, cmd="disarm")["ok"]
        # ewbctl's command line on the same daemon
        assert ewbctl_main(["--socket", sock, "status"]) == 0
        assert ewbctl_main(["--socket", sock, "setpoint", "99999"]) == 1
        assert ewbctl_main(["--socket", str(tmp_path / "nope.sock"), "status"]) == 2
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    logs = sorted((tmp_path / "logs").glob("ewbd-*.mcap"))
    assert len(logs) == 2
    events = [e.message for lg in logs for e in read_log(lg).events]
    assert any("armed" in m for m in events) and any(m.startswith("limit") for m in events)


def test_many_clients_and_a_client_that_never_reads(tmp_path):
    proc, listener, sock = _start(tmp_path)
    try:
        tick0, t0 = call(sock, cmd="status")["tick"], time.monotonic()
        hostile = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        hostile.connect(sock)
        hostile.setblocking(False)
        stop = threading.Event()

        def flood():
            line = b'{"cmd": "status"}\n' * 100
            while not stop.is_set():
                try:
                    hostile.send(line)
                except (BlockingIOError, BrokenPipeError, ConnectionResetError, OSError):
                    time.sleep(0.01)
        flooder = threading.Thread(target=flood, daemon=True)
        flooder.start()
        served = []

        errors = []

        barrier = threading.Barrier(50)

        def client(i):
            n = 0
            with ControlClient(sock, timeout_s=20) as c:  # 50 connections open at once
                barrier.wait(20)
                for _ in range(10):
                    rep = c.call({"cmd": "status"})
                    if rep["ok"]:
                        n += 1
                    else:
                        errors.append(rep)
            served.append(n)
        threads = [threading.Thread(target=client, args=(i,)) for i in range(50)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        stop.set()
        assert served == [10] * 50, errors[:3]
        st = call(sock, cmd="status")
        elapsed = time.monotonic() - t0
        # the loop kept ticking all along: the tick count follows the clock (skipped periods aside)
        assert st["tick"] - tick0 >= 0.8 * elapsed * 1000, (st["tick"] - tick0, elapsed)
        hostile.close()
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err


def test_log_rotation_keeps_within_the_retention(tmp_path):
    # a retention of ~1 kB: every rotation deletes the older files, the current one stays
    proc, listener, sock = _start(tmp_path, extra_cfg="  log_keep_gb: 1.0e-6\n")
    try:
        seen = []
        for _ in range(3):
            old = call(sock, cmd="status")["log_file"]
            assert call(sock, cmd="log_rotate")["ok"]
            deadline = time.monotonic() + 10
            while call(sock, cmd="status")["log_file"] == old and time.monotonic() < deadline:
                time.sleep(0.1)
            seen.append(call(sock, cmd="status")["log_file"])
            time.sleep(0.3)
        files = sorted(p.name for p in (tmp_path / "logs").glob("ewbd-*.mcap"))
        assert files == [Path(seen[-1]).name]
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err


def test_a_restart_says_why_the_previous_instance_ended(tmp_path):
    """The unit's ExecStopPost= leaves "$SERVICE_RESULT $EXIT_CODE $EXIT_STATUS" in
    $STATE_DIRECTORY/last-exit: the next instance logs it (journal and MCAP).
    A stop by signal while a fault is latched still exits 0 (`systemctl stop` must not fail)."""
    state = tmp_path / "state"
    state.mkdir()
    (state / "last-exit").write_text("watchdog killed ABRT\n")
    proc, listener, sock = _start(tmp_path, extra_cfg="safety:\n  max_force_n: 2000.0\n",
                                  env_extra={"STATE_DIRECTORY": str(state)}, open_gate=True)
    try:
        assert arm(sock)["ok"]
        assert call(sock, cmd="setpoint", value=3000.0)["ok"]  # beyond safety.max_force_n: a fault
        deadline = time.monotonic() + 10
        while call(sock, cmd="status")["state"] != "fault" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert call(sock, cmd="status")["state"] == "fault"
        log = call(sock, cmd="status")["log_file"]
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err
    assert "restarted after: watchdog (killed ABRT)" in err
    assert any(e.name == "service" and e.message == "restarted after: watchdog (killed ABRT)"
               for e in read_log(log).events)


def _timed(fn, *args, **kwargs):
    t0 = time.monotonic()
    out = fn(*args, **kwargs)
    return out, time.monotonic() - t0


def _stall(sock, seconds):
    """The loop stalls for ``seconds`` at its next tick (tests/stall_hook.py): a gap that closes the
    arming gate for a window (1 s) from the stalled tick."""
    assert call(sock, cmd="test_stall", seconds=seconds)["ok"]
    time.sleep(0.05)  # the arm that follows reaches the loop after the stall began


def test_an_arm_waits_for_the_gate_then_arms_or_is_refused_with_the_figures(tmp_path, capsys):
    """`ewbctl arm` while the arming gate is closed gets a deferred reply: armed when the gate opens
    within service.arm_wait_s (1.5 s), refused with the measured figures and the remedies after it
    (below service.request_timeout_s, 2 s); an E-stop meanwhile is never queued and refuses the arm."""
    proc, listener, sock = _start(tmp_path, extra_cfg="loop:\n  rate_hz: 200.0\n")
    try:
        assert arm(sock)["ok"] and call(sock, cmd="disarm")["ok"]  # the gate is open once the loop has run
        # a stall of 0.3 s: the gate stays closed for 1 s from it, ~0.7 s after the loop resumes
        _stall(sock, 0.3)
        rep, took_s = _timed(call, sock, cmd="arm")
        assert rep == {"ok": True, "state": "armed", "setpoint_n": 0.0}, rep
        assert 0.5 < took_s < 1.9, took_s  # it waited for the gate, within the bound
        assert call(sock, cmd="disarm")["ok"]

        # an E-stop while an arm waits: answered at once, and the arm is refused
        _stall(sock, 0.3)
        waiting: dict = {}
        t = threading.Thread(target=lambda: waiting.update(rep=call(sock, cmd="arm")))
        t.start()
        time.sleep(0.5)
        rep, took_s = _timed(call, sock, cmd="estop")
        assert rep["ok"] and rep["state"] == "fault" and took_s < 0.5, (rep, took_s)
        t.join(5)
        assert waiting["rep"] == {"ok": False, "error": "cannot arm: an E-stop came while the arm waited for "
                                                        "the arming gate"}, waiting
        assert call(sock, cmd="reset")["ok"]

        # a second stall 0.8 s into the wait: the gate stays closed 1 s from it, past the bound (1.5 s
        # from the server taking the request)
        _stall(sock, 0.3)
        refused: dict = {}
        t = threading.Thread(target=lambda: refused.update(out=_timed(ewbctl_main, ["--socket", sock, "arm"])))
        t.start()
        time.sleep(0.8)
        _stall(sock, 0.3)
        t.join(10)
        status, took_s = refused["out"]
        assert status == 1 and 1.4 < took_s < 1.95, (status, took_s)  # the loop's answer, not the server's timeout
        err = capsys.readouterr().err
        for text in ("ewbctl: arm: cannot arm: the loop is not on time: over its last 1 s",
                     "% of its ticks overran", "at most 1 %: loop.arm_gate.max_overrun_share",
                     "the longest gap between two ticks was", "(at most 5: loop.arm_gate.max_gap_periods)",
                     "loop.realtime.sched_fifo_priority", "loop.realtime.cpu_affinity", "a lower loop.rate_hz (now 200 Hz)"):
            assert text in err, (text, err)
        assert call(sock, cmd="status")["state"] == "disarmed"
    finally:
        rc, err = _stop(proc, listener)
    assert rc == 0, err


def test_every_command_has_exactly_one_handler():
    """A command added to the protocol's COMMANDS without a handler in the service fails here."""
    from ewbd.service.protocol import COMMANDS
    from ewbd.service.serve import Service
    assert not set(Service.IN_SERVER) & set(Service.IN_LOOP)
    assert set(Service.IN_LOOP) == set(COMMANDS) - set(Service.IN_SERVER)
    assert set(Service.IN_SERVER) <= set(COMMANDS)
