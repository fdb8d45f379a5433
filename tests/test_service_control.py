"""The control socket end to end: ewbctl's client against a ControlServer whose fake daemon uses
validate_request and a bounded queue to a ticking 1 kHz fake loop; hostile clients on the side."""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import queue
import socket
import stat
import threading
import time
from dataclasses import asdict

import pytest

from ewbd.service import ewbctl
from ewbd.service.control import ControlServer, ControlSocketError
from ewbd.service.protocol import Limits, RequestError, validate_request

LIMITS = Limits(min_setpoint_n=0.0, max_setpoint_n=12000.0, max_profile_points=1000,
                settable={"controller.kp": (0.0, 1e-3)})


class FakeDaemon:
    """The daemon's side: handler (validate, queue) and a 1 kHz loop thread applying commands."""

    def __init__(self, period_s: float = 0.001):
        self.q: queue.Queue = queue.Queue(maxsize=64)
        self.state = {"state": "disarmed", "setpoint_n": 0.0, "profile": None, "log_rotations": 0,
                      "controller.kp": 2.89e-4, "fault": None}
        self.handled = 0
        self.period_s = period_s
        self.ticks = 0
        self.lateness: list[float] = []
        self._done = threading.Event()
        self.thread = threading.Thread(target=self._loop, name="fake-loop", daemon=True)

    def handler(self, req: dict) -> dict:
        self.handled += 1
        try:
            cmd = validate_request(req, LIMITS)
        except RequestError as exc:
            return {"ok": False, "error": str(exc)}
        if cmd.name == "status":
            return {"ok": True, **self.state, "ticks": self.ticks}
        try:
            self.q.put_nowait(cmd)
        except queue.Full:
            return {"ok": False, "error": "busy: command queue full"}
        return {"ok": True, "message": f"{cmd.name}: queued"}

    def _apply(self, cmd) -> None:
        st = self.state
        if cmd.name == "arm" and st["state"] == "disarmed":
            st["state"] = "armed"
        elif cmd.name == "disarm":
            st["state"] = "disarmed" if st["state"] != "fault" else "fault"
            st["setpoint_n"] = 0.0
        elif cmd.name == "reset" and st["state"] == "fault":
            st["state"], st["fault"] = "disarmed", None
        elif cmd.name == "setpoint":
            st["setpoint_n"], st["profile"] = cmd.value, None
        elif cmd.name == "run":
            st["profile"] = cmd.profile.name
        elif cmd.name == "stop":
            st["profile"], st["setpoint_n"] = None, 0.0
        elif cmd.name == "log_rotate":
            st["log_rotations"] += 1
        elif cmd.name == "set":
            st[cmd.key] = cmd.value

    def _loop(self) -> None:
        try:  # as the daemon's loop thread does (root or CAP_SYS_NICE); fine without
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        except (OSError, AttributeError):
            pass
        t0 = time.monotonic()
        k = 0
        while not self._done.is_set():
            k += 1
            deadline = t0 + k * self.period_s
            d = deadline - time.monotonic()
            if d > 0:
                time.sleep(d)
            self.lateness.append(time.monotonic() - deadline)
            while True:
                try:
                    self._apply(self.q.get_nowait())
                except queue.Empty:
                    break
            self.ticks = k
            late = self.lateness[-1]
            if late > self.period_s:  # overrun: skip the missed periods, as the real loop does
                k += int(late / self.period_s)

    def settle(self) -> None:
        """Wait until the loop has taken every queued command."""
        end = time.monotonic() + 2
        while time.monotonic() < end and (not self.q.empty() or False):
            time.sleep(0.002)
        t = self.ticks
        while self.ticks < t + 2 and time.monotonic() < end:
            time.sleep(0.001)

    def start(self):
        self.thread.start()
        return self

    def stop(self):
        self._done.set()
        self.thread.join(2)


@pytest.fixture
def daemon():
    d = FakeDaemon().start()
    yield d
    d.stop()


@pytest.fixture
def server(tmp_path, daemon):
    srv = ControlServer(str(tmp_path / "control.sock"), daemon.handler, max_reply_backlog_bytes=64 << 10)
    srv.start()
    yield srv
    srv.stop()


def _ctl(server, *argv: str) -> int:
    return ewbctl.main(["--socket", server.address, *argv])


def test_every_command_through_ewbctl(server, daemon, tmp_path, capsys) -> None:
    assert _ctl(server, "status") == 0
    assert "state" in capsys.readouterr().out
    assert _ctl(server, "arm") == 0
    daemon.settle()
    assert daemon.state["state"] == "armed"
    assert _ctl(server, "setpoint", "5000") == 0
    daemon.settle()
    assert daemon.state["setpoint_n"] == 5000.0
    assert _ctl(server, "run", "step:5000@0.2") == 0
    daemon.settle()
    assert daemon.state["profile"] == "step:5000@0.2"
    assert _ctl(server, "run", "programme") == 0
    daemon.settle()
    assert daemon.state["profile"] == "programme"
    table = tmp_path / "ramp.yaml"
    table.write_text("points:\n  - [0.0, 0.0]\n  - [0.5, 3000]\n  - [1.0, 3000]\n")
    assert _ctl(server, "run", str(table)) == 0  # ewbctl reads the file, the daemon gets the points
    daemon.settle()
    assert daemon.state["profile"] == "ramp.yaml"
    assert _ctl(server, "stop") == 0
    assert _ctl(server, "log", "rotate") == 0
    assert _ctl(server, "set", "controller.kp", "3e-4") == 0
    assert _ctl(server, "disarm") == 0
    daemon.settle()
    assert daemon.state["profile"] is None and daemon.state["log_rotations"] == 1
    assert daemon.state["controller.kp"] == 3e-4 and daemon.state["state"] == "disarmed"
    daemon.state.update(state="fault", fault="overcurrent")
    assert _ctl(server, "reset") == 0
    daemon.settle()
    assert daemon.state["state"] == "disarmed"
    capsys.readouterr()
    assert ewbctl.main(["--json", "--socket", server.address, "status"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["ok"] is True and rep["state"] == "disarmed"
    # the client function with a request id
    assert ewbctl.request(server.address, {"cmd": "status", "id": "abc"})["id"] == "abc"


def _snapshot(d: FakeDaemon) -> dict:
    d.settle()
    return dict(d.state)


@pytest.mark.parametrize("argv, fragment", [
    (["setpoint", "13000"], "outside"),
    (["setpoint", "-1"], "outside"),
    (["run", "step:20000@0.1"], "outside"),
    (["run", "step:banana"], "expected step"),
    (["set", "controller.ki", "1"], "not settable"),
    (["set", "controller.kp", "1"], "outside"),
])
def test_refused_by_the_daemon(server, daemon, argv, fragment, capsys) -> None:
    before = _snapshot(daemon)
    assert _ctl(server, *argv) == 1
    assert fragment in capsys.readouterr().err
    assert _snapshot(daemon) == before


def test_raw_bad_requests(server, daemon) -> None:
    before = _snapshot(daemon)
    handled = daemon.handled
    with socket.socket(socket.AF_UNIX) as s:
        s.connect(server.address)
        s.sendall(b'{"cmd": "arm"\n[1, 2]\n"arm"\n{"cmd": "setpoint", "value": NaN}\n\n')
        f = s.makefile("rb")
        replies = [json.loads(f.readline()) for _ in range(5)]
    assert all(r["ok"] is False for r in replies)
    assert "malformed JSON" in replies[0]["error"] and "JSON object" in replies[1]["error"]
    assert "JSON object" in replies[2]["error"] and "NaN" in replies[3]["error"]
    assert "empty request line" in replies[4]["error"]  # every line gets a reply, an empty one too
    assert daemon.handled == handled  # the handler never saw them
    for req in ({"cmd": "launch"}, {"cmd": 3}, {}, {"cmd": "setpoint", "value": True},
                {"cmd": "setpoint", "value": "5000"}, {"cmd": "setpoint"}, {"cmd": "arm", "force": 1},
                {"cmd": "setpoint", "value": 10 ** 400},
                {"cmd": "run", "profile": "/etc/passwd"}, {"cmd": "run", "profile": "ramp.yaml"},
                {"cmd": "run", "profile": {"points": [[0, 0], [1, 1e6]]}},
                {"cmd": "run", "profile": {"points": [[0, 0]] * 1001}},
                {"cmd": "run", "profile": {"points": "x"}}, {"cmd": "run", "profile": 5}):
        rep = ewbctl.request(server.address, req)
        assert rep["ok"] is False and rep["error"], req
    assert _snapshot(daemon) == before
    assert server.stats.bad_requests == 5


def test_usage_and_connection_errors(tmp_path, capsys) -> None:
    missing = str(tmp_path / "nope.sock")
    assert ewbctl.main(["--socket", missing, "status"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"ewbctl: cannot connect to {missing}: No such file or directory (is ewbd serve running?)"
    assert ewbctl.main(["--socket", missing]) == 2  # no command
    assert ewbctl.main(["--socket", missing, "setpoint", "much"]) == 2
    assert ewbctl.main(["--socket", missing, "run", str(tmp_path / "absent.yaml")]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert ewbctl.main(["--help"]) == 0


def test_default_socket_from_env(monkeypatch, server, capsys) -> None:
    monkeypatch.setenv("EWBD_SOCKET", server.address)
    assert ewbctl.main(["status"]) == 0
    monkeypatch.delenv("EWBD_SOCKET")
    assert ewbctl._parser().parse_args(["status"]).socket == "/run/ewbd/control.sock"


def test_socket_file_handling(tmp_path) -> None:
    path = str(tmp_path / "c.sock")
    h = lambda req: {"ok": True}  # noqa: E731
    # a stale socket (nobody listening) is replaced
    stale = socket.socket(socket.AF_UNIX)
    stale.bind(path)
    stale.close()
    srv = ControlServer(path, h, mode=0o600).start()
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600 and stat.S_ISSOCK(os.stat(path).st_mode)
    # a live one is not stolen
    with pytest.raises(ControlSocketError, match="another server"):
        ControlServer(path, h).start()
    assert ewbctl.request(path, {"cmd": "status"}) == {"ok": True}
    srv.stop()
    assert not os.path.exists(path)
    # not a socket: left alone
    with open(path, "w") as f:
        f.write("data")
    with pytest.raises(ControlSocketError, match="not a socket"):
        ControlServer(path, h).start()
    os.unlink(path)
    with pytest.raises(ControlSocketError, match="group 'no-such-group-ewbd' does not exist"):
        ControlServer(path, h, group="no-such-group-ewbd").start()
    with pytest.raises(ControlSocketError, match="does not exist"):
        ControlServer(str(tmp_path / "no" / "dir.sock"), h).start()
    # own group by name: allowed
    import grp
    g = grp.getgrgid(os.getgid()).gr_name
    srv = ControlServer(path, h, group=g).start()
    assert os.stat(path).st_gid == os.getgid()
    srv.stop()
    assert [n for n in os.listdir(tmp_path)] == []  # no temporary names left behind


def test_long_line_max_clients_idle(tmp_path) -> None:
    path = str(tmp_path / "c.sock")
    srv = ControlServer(path, lambda r: {"ok": True}, max_clients=3, max_line_bytes=1024, client_timeout_s=0.5).start()
    try:
        with socket.socket(socket.AF_UNIX) as s:
            s.connect(path)
            s.sendall(b'{"cmd":"status"}\n' + b"x" * 5000)
            s.settimeout(2)
            data = b""
            while chunk := s.recv(4096):
                data += chunk
            lines = [json.loads(x) for x in data.splitlines()]
            assert lines[0] == {"ok": True} and "longer than 1024" in lines[1]["error"] and len(lines) == 2
        held = []
        for _ in range(3):
            c = ewbctl.ControlClient(path)
            assert c.call({"cmd": "status"}) == {"ok": True}
            held.append(c)
        with socket.socket(socket.AF_UNIX) as s:  # the fourth
            s.connect(path)
            s.settimeout(2)
            rep = json.loads(s.makefile("rb").readline())
            assert rep["ok"] is False and "too many clients" in rep["error"]
        time.sleep(1.0)  # the three are idle: closed
        for c in held:
            with pytest.raises(ewbctl.ClientError):
                c.call({"cmd": "status"})
            c.close()
        assert srv.stats.dropped_idle == 3 and srv.stats.rejected_full == 1 and srv.stats.dropped_long_line == 1
        assert ewbctl.request(path, {"cmd": "status"}) == {"ok": True}
    finally:
        srv.stop()


# ------------------------------------------------------------------ load: clients in other processes
def _client_proc(path: str, n: int, go, out) -> None:
    try:
        got = 0
        go.wait(30)
        with ewbctl.ControlClient(path, timeout_s=30) as c:
            for i in range(n):
                req = {"cmd": "status", "id": i} if i % 2 else {"cmd": "setpoint", "value": float(i), "id": i}
                rep = c.call(req)
                if rep.get("id") == i and (rep["ok"] or "busy" in rep.get("error", "")):
                    got += 1
        out.send(("ok", got))
    except Exception as exc:  # noqa: BLE001
        out.send(("error", repr(exc)))


def _hostile_proc(path: str, go, out) -> None:
    """Connects, floods requests, never reads."""
    s = socket.socket(socket.AF_UNIX)
    s.connect(path)
    go.wait(30)
    line = b'{"cmd":"status"}\n' * 256
    sent = 0
    try:
        end = time.monotonic() + 30
        while time.monotonic() < end:
            s.sendall(line)
            sent += len(line)
        out.send(("not dropped", sent))
    except OSError as exc:
        out.send(("dropped", type(exc).__name__, sent))


def _lateness(d: FakeDaemon, seconds: float) -> list[float]:
    i = len(d.lateness)
    time.sleep(seconds)
    return sorted(d.lateness[i:])


def test_50_clients_and_a_hostile_one(server, daemon) -> None:
    import sys
    # what ewbd serve does: a thread holding the GIL gives it up after 200 us, not 5 ms
    old_interval = sys.getswitchinterval()
    sys.setswitchinterval(2e-4)
    try:
        _load(server, daemon)
    finally:
        sys.setswitchinterval(old_interval)


def _load(server, daemon) -> None:
    ctx = mp.get_context("fork")
    n_req = 200
    hostile_r, hostile_w = ctx.Pipe(duplex=False)
    go = ctx.Event()
    hostile = ctx.Process(target=_hostile_proc, args=(server.address, go, hostile_w))
    hostile.start()
    pipes, procs = [], []
    for _ in range(50):  # forking holds the GIL: fork them all first, measure once they go
        r, w = ctx.Pipe(duplex=False)
        p = ctx.Process(target=_client_proc, args=(server.address, n_req, go, w))
        p.start()
        pipes.append(r)
        procs.append(p)
    idle = _lateness(daemon, 0.5)  # this machine's own noise, as a reference
    t_start, ticks_start, lat_start = time.monotonic(), daemon.ticks, len(daemon.lateness)
    go.set()
    results = [r.recv() if r.poll(60) else ("timeout",) for r in pipes]
    elapsed, ticks = time.monotonic() - t_start, daemon.ticks - ticks_start
    lat = sorted(daemon.lateness[lat_start:])
    for p in procs:
        p.join(5)
    assert hostile_r.poll(30)
    h = hostile_r.recv()
    hostile.join(5)
    assert results == [("ok", n_req)] * 50
    assert h[0] == "dropped", h
    assert server.stats.dropped_backlog >= 1
    p99, worst = lat[int(0.99 * (len(lat) - 1))], lat[-1]
    idle_p99 = idle[int(0.99 * (len(idle) - 1))]
    print(f"\nload: {elapsed:.2f} s, {ticks} ticks, lateness p50 {lat[len(lat) // 2] * 1e6:.0f} us "
          f"p99 {p99 * 1e6:.0f} us max {worst * 1e6:.0f} us (idle p99 {idle_p99 * 1e6:.0f} us "
          f"max {idle[-1] * 1e6:.0f} us), server {asdict(server.stats)}")
    # function, not timing (timing is measured in bench/bench_control_socket.py and
    # bench/bench_serve_load.py): the loop kept ticking through the load, never stalled for long
    assert len(lat) >= 0.5 * elapsed / daemon.period_s, (len(lat), elapsed)
    assert worst < 2.0
