"""The shared runtime: the parts that `ewbd run` (ewbd/daemon.py) and `ewbd serve`
(ewbd/service/serve.py) both assemble.

Opening the backend, making the logger and the runner, running the loop in its own thread
with the signals and the terminal printers in the main thread, and the safe close. The rule:
each part is made here, once; the two commands choose the parts and their order, and import
nothing of each other.
"""
from __future__ import annotations

import platform
import queue
import signal
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import yaml

from ewbd import __version__
from ewbd.config import EwbdConfig
from ewbd.controller import PID
from ewbd.drivers import BACKENDS, MotorDriver
from ewbd.errors import ConfigError
from ewbd.events import level_name
from ewbd.loop.arm_gate import ArmGate
from ewbd.loop.clock import Clock, MonotonicClock, SimulatedClock
from ewbd.loop.cycle import ControlCycle
from ewbd.loop.realtime import GcGuard, apply_process_settings, apply_thread_settings
from ewbd.loop.runner import WARNING, LoopReport, LoopRunner
from ewbd.loop.scheduling import Scheduling
from ewbd.loop.sink import LoggerStats, LogSink
from ewbd.loop.stop_signals import EarlySignals, StopSignalHandlers
from ewbd.profiles import Profile
from ewbd.programmes import planned_envelope
from ewbd.safety import Safety, check_timeouts_fit_rate

if TYPE_CHECKING:
    from ewbd.live import LiveControl, LiveView
    from ewbd.mcaplog.writer import McapLogger

__all__ = ["EarlySignals", "EventPrinter", "backend_class", "make_runner", "new_logger", "open_backend", "run_threaded",
           "safe_close", "start_live_view"]


def backend_class(backend: str) -> type[MotorDriver]:
    """The driver class registered under ``backend``; an unknown name is bad input."""
    if backend not in BACKENDS:
        raise ConfigError(f"--backend {backend}: unknown (available: {', '.join(sorted(BACKENDS))})")
    return BACKENDS[backend]


def open_backend(config: EwbdConfig, backend: str, channel: str | None, fast: bool) -> MotorDriver:
    """The driver, opened: raises before anything else starts (missing interface, no heartbeat...)."""
    cls = backend_class(backend)
    if fast and not cls.supports_fast:
        raise ConfigError(f"--fast needs a backend with a simulated clock (sim), not {backend}")
    if cls.on_bus:
        check_timeouts_fit_rate(config)
    driver = cls(config, channel=channel)
    driver.open()
    return driver


def _versions() -> dict[str, str]:
    """From the installed distributions' metadata: importing python-control alone costs a second."""
    from importlib.metadata import PackageNotFoundError, version
    out = {"ewbd": __version__, "python": platform.python_version(), "platform": platform.platform()}
    for dist in ("numpy", "scipy", "control", "python-can", "cantools", "mcap", "pydantic"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = "not installed"
    return out


def new_logger(path: Path, config: EwbdConfig, raw_config: dict, pid: PID, driver: MotorDriver, *, blocking: bool,
               config_file: str | None, run_info: dict[str, str], keep_columns: bool = False,
               live_socket: str | None = None) -> "McapLogger":
    """An MCAP logger (not yet started) with the run's metadata and config attachments
    (``keep_columns``: the writer hands back what it wrote, for `ewbd run`'s step table)."""
    from ewbd.mcaplog.writer import McapLogger
    effective = yaml.safe_dump(raw_config, sort_keys=False)
    meta = {"config": {"yaml": effective, **run_info}, "versions": _versions(),
            "controller": {k: repr(v) for k, v in pid.coefficients().items()}}
    attachments = [("effective-config.yaml", "application/yaml", effective.encode())]
    if config_file:
        attachments.append((Path(config_file).name, "application/yaml", Path(config_file).read_bytes()))
    return McapLogger(path, metadata=meta, attachments=attachments, with_plant=driver.plant_state() is not None,
                      blocking=blocking, batch_ticks=config.logging.batch_ticks,
                      max_queued_batches=config.logging.max_queued_batches, keep_columns=keep_columns,
                      live_socket=live_socket, with_bus=driver.records_frames)


def _zero(_t_s: float) -> float:
    return 0.0


def make_runner(config: EwbdConfig, driver: MotorDriver, pid: PID, programme: Profile | None, *, fast: bool,
                n_ticks: int | None, sink: LogSink, auto_arm: bool, live: bool,
                requests: "queue.Queue | None" = None) -> LoopRunner:
    """The loop on this driver; ``programme`` (`ewbd run`'s profile) starts when auto-arm arms."""
    clock: Clock = SimulatedClock() if fast else MonotonicClock()
    # log_time = epoch at start + loop-clock time since start: never jumps
    epoch_offset_ns = time.time_ns() - int(clock.now() * 1e9)
    safety = Safety(config, on_bus=driver.on_bus, experiment=planned_envelope(programme, config))  # held to its plan
    return LoopRunner(cycle=ControlCycle(driver, pid, _zero), safety=safety,
                      clock=clock, rate_hz=config.loop.rate_hz, n_ticks=n_ticks, sink=sink,
                      epoch_offset_ns=epoch_offset_ns, auto_arm=auto_arm, with_plant=driver.plant_state() is not None,
                      stop=threading.Event(), status=queue.Queue(maxsize=1) if live else None,
                      status_interval_s=config.loop.status_interval_s, requests=requests,
                      programme=programme,
                      arm_gate=ArmGate(config.loop.arm_gate, config.loop.rate_hz, config.loop.realtime),
                      scheduling=Scheduling(config) if config.scheduling.enabled else None)


def start_live_view(host: str, port: int, driver: MotorDriver, control: "LiveControl | None" = None) -> "LiveView":
    """The live-view process (ewbd/live.py), with ``control`` its operator console (``ewbd serve``),
    its URL on stderr once it listens."""
    from ewbd.live import LiveView
    view = LiveView(host, port, with_plant=driver.plant_state() is not None, control=control).start()
    print(f"ewbd: live view on {view.url}", file=sys.stderr, flush=True)
    return view


def safe_close(driver: MotorDriver, sink: LogSink) -> LoggerStats:
    """Safe state on the driver, then close it and the log (whatever failed before)."""
    try:
        driver.safe_state()
    except Exception:  # noqa: BLE001  a dead backend is already safe
        pass
    finally:
        driver.close()
    return sink.close()


# ---------------------------------------------------------------------- signals


class _LoopSignals(StopSignalHandlers):
    """SIGINT/SIGTERM while the loop runs: the first names the stop; every one sets the stop
    flag and calls ``on_signal(signum)`` (e.g. systemd's STOPPING=1)."""

    def __init__(self, runner: LoopRunner, on_signal: Callable[[int], object] | None) -> None:
        super().__init__()
        self.runner, self.on_signal = runner, on_signal

    def handle(self, signum: int, _frame: object = None) -> None:
        super().handle(signum)
        if self.runner.stop_reason is None:
            self.runner.stop_reason = self.received[0]
        self.runner.stop.set()
        if self.on_signal is not None:
            self.on_signal(signum)


# ---------------------------------------------------------------------- the terminal


class _StatusLine(threading.Thread):
    """Live view on a terminal: reads the loop's size-1 status queue, never blocks the loop."""

    def __init__(self, q: queue.Queue, stream):
        super().__init__(name="ewbd-status", daemon=True)
        self.q, self.stream, self.done = q, stream, threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            try:
                s = self.q.get(timeout=0.2)
            except queue.Empty:
                continue
            self.stream.write(f"\r{s['t_s']:8.2f} s  {s['state']:<8}  setpoint {s['setpoint_n']:8.0f} N  "
                              f"force {s['force_n']:8.0f} N  late {s['lateness_us']:7.1f} us  "
                              f"overruns {s['overruns']}   ")
            self.stream.flush()
        self.stream.write("\n")


_WAKE = object()  # put after done is set: the printer ends at once instead of at its next 0.1 s timeout


class EventPrinter(threading.Thread):
    """The log line of every event (state changes, warnings, faults), off the loop thread.

    Overruns are summarized: at most one line per ``overrun_interval_s`` with the count since
    the previous line (the /ewb/events channel and the counters keep every one)."""

    def __init__(self, q: queue.Queue, stream, overrun_interval_s: float = 1.0):
        super().__init__(name="ewbd-events", daemon=True)
        self.q, self.stream, self.done = q, stream, threading.Event()
        self.overrun_interval_s = overrun_interval_s
        self._overruns: list[tuple[float, str]] = []  # (run time, message) since the last line
        self._overrun_line_s = -float("inf")            # run time of the last overrun line

    def _line(self, t: float, level: int, name: str, message: str) -> None:
        self.stream.write(f"ewbd: {level_name(level)}: [{t:9.3f} s] {name}: {message}\n")

    def _flush_overruns(self, t: float) -> None:
        n = len(self._overruns)
        if n == 1:
            self._line(self._overruns[0][0], 3, "overrun", self._overruns[0][1])
        elif n > 1:
            t0 = self._overruns[0][0]
            self._line(t, 3, "overrun", f"{n} overruns in the last {t - t0:.1f} s (latest: {self._overruns[-1][1]})")
        self._overruns.clear()
        self._overrun_line_s = t

    def run(self) -> None:
        while True:
            try:
                item = self.q.get(timeout=0.1)
                if item is _WAKE:
                    raise queue.Empty  # stop now, not at the next timeout
                t, level, name, message = item
            except queue.Empty:
                if self._overruns and self._overruns[-1][0] - self._overrun_line_s >= self.overrun_interval_s:
                    self._flush_overruns(self._overruns[-1][0])
                    self.stream.flush()
                if self.done.is_set():
                    self._flush_overruns(self._overruns[-1][0] if self._overruns else 0.0)
                    self.stream.flush()
                    return
                continue
            if name == "overrun":
                self._overruns.append((t, message))
                if t - self._overrun_line_s >= self.overrun_interval_s:
                    self._flush_overruns(t)
            else:
                self._line(t, level, name, message)
            self.stream.flush()

    def finish(self) -> None:
        """Stop once the lines queued are out (at most a second more)."""
        self.done.set()
        try:
            self.q.put_nowait(_WAKE)
        except queue.Full:  # lines still to print: it sees done once they are out
            pass
        self.join(1.0)


class _Printers:
    """The terminal's threads of a run: the status line (with --live on a terminal) and the event lines."""

    def __init__(self, runner: LoopRunner) -> None:
        self.status = _StatusLine(runner.status, sys.stderr) if runner.status is not None else None
        self.events = EventPrinter(runner.event_lines, sys.stderr)

    def start(self) -> None:
        if self.status:
            self.status.start()
        self.events.start()

    def finish(self) -> None:
        if self.status:
            self.status.done.set()
            self.status.join(1.0)
        self.events.finish()


# ---------------------------------------------------------------------- the threaded run


def _run_loop(runner: LoopRunner, rt, fast: bool, warnings: list[str], result: dict) -> None:
    """The loop thread: its real-time settings, then the loop; the report or the error into ``result``."""
    if not fast:
        for w in apply_thread_settings(rt):
            warnings.append(w)
            runner.event(runner.clock.now(), WARNING, "realtime", w)
    try:
        with GcGuard(rt.gc):
            result["report"] = runner.run()
    except BaseException as exc:  # noqa: BLE001  (reported by the main thread)
        result["error"] = exc


def run_threaded(runner: LoopRunner, config: EwbdConfig, fast: bool, warnings: list[str],
                 on_signal: Callable[[int], object] | None = None,
                 early: EarlySignals | None = None) -> LoopReport:
    """The loop in its own thread (real-time settings apply to it only); signals here in the main thread."""
    rt = config.loop.realtime
    if not fast:
        warnings.extend(apply_process_settings(rt))
    for w in warnings:
        print(f"ewbd: warning: {w}", file=sys.stderr)
    signals = _LoopSignals(runner, on_signal).install()
    if early is not None and early.received:  # asked to stop before the loop could listen
        signals.handle(signal.Signals[early.received[0]])
    printers = _Printers(runner)
    printers.start()
    result: dict = {}
    loop = threading.Thread(target=_run_loop, args=(runner, rt, fast, warnings, result), name="ewbd-loop")
    loop.start()
    try:
        while loop.is_alive():
            loop.join(0.1)
    finally:
        runner.stop.set()
        loop.join()
        signals.restore()
        printers.finish()
    if "error" in result:
        raise result["error"]
    rep = result["report"]
    rep.stopped_by = signals.received[0] if signals.received else None
    return rep
