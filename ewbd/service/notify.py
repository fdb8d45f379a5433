"""sd_notify(3) without a dependency, and a watchdog that only pings while the loop makes progress.

``NOTIFY_SOCKET`` is a datagram AF_UNIX address: a filesystem path, or an abstract name
written with a leading ``@``. Without it (not started by systemd, or ``Type=`` not notify)
every call is a cheap no-op. Sending never raises: a vanished socket is counted in
``Notifier.errors`` (the last one in ``last_error``), never reported into the caller.

``WatchdogMonitor`` pings ``WATCHDOG=1`` every WatchdogSec/3 but only when the loop's tick
count has advanced since the previous ping: a stalled loop stops the pings and systemd
kills and (``Restart=on-failure``) restarts the service, whose loop thread may be stuck
with the brake armed -- the firmware's own command timeout is what puts it in the safe state.
"""
from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable, Mapping

__all__ = ["LoopNotifier", "Notifier", "WatchdogMonitor"]


def _address(raw: str) -> str | bytes | None:
    if not raw:
        return None
    if raw[0] == "@":  # abstract namespace: leading NUL, no terminating NUL
        return b"\0" + raw[1:].encode()
    if raw[0] == "/":
        return raw
    return None  # sd_notify ignores anything else too (e.g. vsock: not supported here)


class Notifier:
    """``Notifier()`` reads the environment once; ``unset_environment=True`` removes
    NOTIFY_SOCKET/WATCHDOG_* afterwards so child processes (the log writer) do not inherit them."""

    def __init__(self, env: Mapping[str, str] | None = None, *, unset_environment: bool = False):
        env = os.environ if env is None else env
        self.socket_path = env.get("NOTIFY_SOCKET") or None
        self._addr = _address(self.socket_path or "")
        self._watchdog_s: float | None = None
        usec, pid = env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID")
        try:
            if usec and int(usec) > 0 and (not pid or int(pid) == os.getpid()):
                self._watchdog_s = int(usec) / 1e6
        except ValueError:
            self._watchdog_s = None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self.sent = 0
        self.errors = 0
        self.last_error: str | None = None
        if unset_environment and env is os.environ:
            for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(k, None)

    @property
    def enabled(self) -> bool:
        return self._addr is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """WatchdogSec= of the unit in seconds (ping at a third of it), or None when not asked for."""
        return self._watchdog_s

    def send(self, **fields: object) -> bool:
        """``send(READY=1, STATUS="...")``: one datagram; True when sent. Newlines in values become spaces."""
        if self._addr is None:
            return False
        msg = "\n".join(f"{k}={str(v).replace(chr(10), ' ')}" for k, v in fields.items()).encode()
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                    self._sock.setblocking(False)  # never wait on a full receive queue
                self._sock.sendto(msg, self._addr)
            except OSError as exc:
                self.errors += 1
                self.last_error = f"{self.socket_path}: {exc.strerror or exc}"
                return False
            self.sent += 1
            return True

    def ready(self, status: str | None = None) -> bool:
        return self.send(READY=1, MAINPID=os.getpid(), **({"STATUS": status} if status else {}))

    def status(self, text: str) -> bool:
        return self.send(STATUS=text)

    def stopping(self, status: str | None = None) -> bool:
        return self.send(STOPPING=1, **({"STATUS": status} if status else {}))

    def watchdog(self) -> bool:
        return self.send(WATCHDOG=1)

    def extend_timeout(self, seconds: float) -> bool:
        """Ask for more time in the current start/stop phase (EXTEND_TIMEOUT_USEC)."""
        return self.send(EXTEND_TIMEOUT_USEC=int(seconds * 1e6))

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None


class WatchdogMonitor(threading.Thread):
    """Pings ``WATCHDOG=1`` every ``interval_s`` (default WatchdogSec/3) only if ``progress()`` advanced.

    Counters: ``pings`` sent, ``stalls`` (intervals without progress: no ping), ``errors``
    (progress() raised or the datagram could not be sent). With no watchdog configured and
    no ``interval_s`` the thread exits at once.
    """

    def __init__(self, notifier: Notifier, progress: Callable[[], int], interval_s: float | None = None):
        super().__init__(name="ewbd-watchdog", daemon=True)
        self.notifier = notifier
        self.progress = progress
        wd = notifier.watchdog_interval_s
        self.interval_s = interval_s if interval_s is not None else (wd / 3.0 if wd else None)
        if self.interval_s is not None and not self.interval_s > 0:
            raise ValueError(f"watchdog interval {self.interval_s!r}: must be > 0")
        self._stop_evt = threading.Event()
        self.pings = 0
        self.stalls = 0
        self.errors = 0
        self.last_progress: int | None = None

    def _read(self) -> int | None:
        try:
            return int(self.progress())
        except Exception:  # noqa: BLE001  (a broken progress source counts as no progress)
            self.errors += 1
            return None

    def run(self) -> None:
        if self.interval_s is None or not self.notifier.enabled:
            return
        self.last_progress = self._read()
        next_t = time.monotonic() + self.interval_s
        while not self._stop_evt.wait(max(0.0, next_t - time.monotonic())):
            next_t += self.interval_s
            now = time.monotonic()
            if next_t < now:  # we were descheduled for a long time: do not burst
                next_t = now + self.interval_s
            p = self._read()
            if p is not None and (self.last_progress is None or p > self.last_progress):
                self.last_progress = p
                if self.notifier.watchdog():
                    self.pings += 1
                else:
                    self.errors += 1
            else:
                self.stalls += 1

    def stop(self, timeout: float | None = 1.0) -> None:
        self._stop_evt.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout)


class LoopNotifier(threading.Thread):
    """What every mode tells systemd about a loop (``ewbd run`` and ``ewbd serve`` alike):
    READY=1 once the backend is up and the loop ticks, STATUS= every ``interval_s``, WATCHDOG=1
    while ticks advance (``WatchdogMonitor``), STOPPING=1 on ``stop()``. Without NOTIFY_SOCKET
    it does nothing (the thread is not even started)."""

    def __init__(self, notifier: Notifier, runner, interval_s: float, describe: Callable[[], str]):
        super().__init__(name="ewbd-notify", daemon=True)
        self.notifier, self.runner, self.interval_s, self.describe = notifier, runner, interval_s, describe
        self.ready_sent = False
        self._stop_evt = threading.Event()
        self.watchdog = WatchdogMonitor(notifier, lambda: runner.tick_count) \
            if notifier.enabled and notifier.watchdog_interval_s else None

    def status_text(self) -> str:
        r = self.runner
        return (f"{r.safety.state.value}; {r.rate_hz:g} Hz; tick {r.tick_count}; overruns {r.overruns}; "
                f"{self.describe()}")

    def start(self) -> None:
        if not self.notifier.enabled:
            return
        super().start()
        if self.watchdog is not None:
            self.watchdog.start()

    def run(self) -> None:
        n, r = self.notifier, self.runner
        while not self._stop_evt.wait(self.interval_s):
            if not self.ready_sent and r.tick_count > 0:
                n.ready(f"{r.safety.state.value}, {r.rate_hz:g} Hz")
                self.ready_sent = True
            if self.ready_sent:
                n.status(self.status_text())

    def stop(self) -> None:
        self.notifier.stopping("stopping")
        self._stop_evt.set()
        if self.watchdog is not None:
            self.watchdog.stop()
        if self.is_alive():
            self.join(1.0)
