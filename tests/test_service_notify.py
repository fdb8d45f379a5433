"""sd_notify on a datagram socket the test owns (path and abstract), and the progress-gated watchdog."""
from __future__ import annotations

import os
import socket
import threading
import time
import uuid

import pytest

from ewbd.service.notify import Notifier, WatchdogMonitor


def _fields(datagram: bytes) -> dict[str, str]:
    return dict(line.split("=", 1) for line in datagram.decode().split("\n") if line)


@pytest.fixture(params=["path", "abstract"])
def notify_socket(request, tmp_path):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if request.param == "path":
        addr = str(tmp_path / "notify.sock")
        s.bind(addr)
        env_value = addr
    else:
        name = f"ewbd-test-{uuid.uuid4().hex}"
        s.bind(b"\0" + name.encode())
        env_value = "@" + name
    s.settimeout(2.0)
    yield s, env_value
    s.close()


def _recv_all(s: socket.socket, wait_s: float = 0.05) -> list[dict[str, str]]:
    out = []
    s.settimeout(wait_s)
    try:
        while True:
            out.append(_fields(s.recv(4096)))
    except socket.timeout:
        pass
    return out


def test_fields(notify_socket) -> None:
    s, addr = notify_socket
    n = Notifier({"NOTIFY_SOCKET": addr})
    assert n.enabled and n.watchdog_interval_s is None
    assert n.ready("loop ticking")
    f = _fields(s.recv(4096))
    assert f["READY"] == "1" and f["STATUS"] == "loop ticking" and f["MAINPID"] == str(os.getpid())
    assert n.status("disarmed\nsetpoint 0 N")
    assert _fields(s.recv(4096)) == {"STATUS": "disarmed setpoint 0 N"}  # one field: no injected lines
    assert n.stopping()
    assert _fields(s.recv(4096)) == {"STOPPING": "1"}
    assert n.watchdog()
    assert _fields(s.recv(4096)) == {"WATCHDOG": "1"}
    assert n.send(EXTEND_TIMEOUT_USEC=5_000_000, STATUS="safe state")
    assert _fields(s.recv(4096)) == {"EXTEND_TIMEOUT_USEC": "5000000", "STATUS": "safe state"}
    assert n.sent == 5 and n.errors == 0


def test_disabled_without_socket() -> None:
    n = Notifier({})
    assert not n.enabled and not n.ready() and not n.watchdog() and n.errors == 0
    assert not Notifier({"NOTIFY_SOCKET": "relative/path"}).enabled


def test_watchdog_usec_and_pid() -> None:
    assert Notifier({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "2000000"}).watchdog_interval_s == 2.0
    assert Notifier({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "2000000",
                     "WATCHDOG_PID": str(os.getpid())}).watchdog_interval_s == 2.0
    assert Notifier({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "2000000",
                     "WATCHDOG_PID": str(os.getpid() + 1)}).watchdog_interval_s is None  # meant for another process
    assert Notifier({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "junk"}).watchdog_interval_s is None
    assert Notifier({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "0"}).watchdog_interval_s is None


def test_unset_environment(monkeypatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", "@ewbd-test-unset")
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    n = Notifier(unset_environment=True)
    assert n.enabled and n.watchdog_interval_s == 2.0
    assert "NOTIFY_SOCKET" not in os.environ and "WATCHDOG_USEC" not in os.environ


def test_vanished_socket_never_raises(tmp_path) -> None:
    path = str(tmp_path / "gone.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.ready()
    s.close()
    os.unlink(path)
    assert not n.watchdog() and not n.status("x")
    assert n.errors == 2 and "gone.sock" in n.last_error


class _FakeLoop(threading.Thread):
    def __init__(self):
        super().__init__(daemon=True)
        self.ticks = 0
        self.running = threading.Event()
        self.running.set()
        self.done = threading.Event()

    def run(self):
        while not self.done.is_set():
            if self.running.is_set():
                self.ticks += 1
            time.sleep(0.001)


def test_watchdog_pings_while_progress_and_stops_when_stalled(notify_socket) -> None:
    s, addr = notify_socket
    watchdog_s = 0.3
    n = Notifier({"NOTIFY_SOCKET": addr, "WATCHDOG_USEC": str(int(watchdog_s * 1e6))})
    loop = _FakeLoop()
    loop.start()
    mon = WatchdogMonitor(n, lambda: loop.ticks)
    assert mon.interval_s == pytest.approx(watchdog_s / 3)
    mon.start()
    try:
        time.sleep(2 * watchdog_s)
        pings = [f for f in _recv_all(s) if f == {"WATCHDOG": "1"}]
        assert len(pings) >= 2 * 2, pings  # at least twice per WatchdogSec (WatchdogSec/3 nominal)
        loop.running.clear()  # the loop stalls
        time.sleep(mon.interval_s * 1.5)
        _recv_all(s)  # at most one ping in flight from before the stall
        time.sleep(2 * watchdog_s)
        assert _recv_all(s) == [], "pinged without progress"
        assert mon.stalls >= 4
        loop.running.set()  # progress again: pings resume
        time.sleep(3 * mon.interval_s)
        assert _recv_all(s)
    finally:
        mon.stop()
        loop.done.set()
    assert not mon.is_alive()


def test_watchdog_explicit_interval_and_errors(notify_socket) -> None:
    s, addr = notify_socket
    n = Notifier({"NOTIFY_SOCKET": addr})  # no WATCHDOG_USEC: only an explicit interval pings
    assert WatchdogMonitor(n, lambda: 0).interval_s is None
    count = iter(range(1, 1 << 30))

    def progress():
        v = next(count)
        if v == 3:
            raise RuntimeError("broken counter")
        return v

    mon = WatchdogMonitor(n, progress, interval_s=0.02)
    mon.start()
    time.sleep(0.2)
    mon.stop()
    assert mon.pings >= 4 and mon.errors == 1
    assert len(_recv_all(s)) == mon.pings


def test_monitor_without_watchdog_exits() -> None:
    mon = WatchdogMonitor(Notifier({}), lambda: 1)
    mon.start()
    mon.join(1.0)
    assert not mon.is_alive() and mon.pings == 0
