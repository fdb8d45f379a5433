"""`ewbd run`: the daemon on a backend, a profile, a log; signals; the summary.

Order matters for bad input: everything is validated first, then the backend opened,
then the log file created; a failure at any step leaves nothing behind.
"""
from __future__ import annotations

import platform
import queue
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from ewbd import __version__
from ewbd.config import EwbdConfig
from ewbd.controller import PID
from ewbd.drivers import BACKENDS
from ewbd.engine import checked_ticks, n_ticks
from ewbd.errors import ConfigError
from ewbd.loop.clock import MonotonicClock, SimulatedClock
from ewbd.loop.cycle import ControlCycle
from ewbd.loop.realtime import GcGuard, apply_process_settings, apply_thread_settings
from ewbd.loop.scheduling import Scheduling
from ewbd.loop.runner import WARNING, LoopReport, LoopRunner, NullSink
from ewbd.mcaplog.writer import check_log_path
from ewbd.profiles import Profile
from ewbd.errors import ProfileError
from ewbd.events import level_name
from ewbd.safety import DETECTIONS, Safety, check_timeouts_fit_rate
from ewbd.service.notify import LoopNotifier, Notifier


@dataclass
class RunOptions:
    backend: str = "sim"
    channel: str | None = None
    profile: Profile | None = None
    duration_s: float | None = None
    log_path: Path | None = None
    fast: bool = False
    live: bool = False
    config_file: str | None = None
    overwrite: bool = False  # replace an existing log file (--overwrite); refused otherwise
    live_view: tuple[str, int] | None = None  # (host, port): serve the channels to Foxglove (ewbd/live.py)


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


def _pctl(values, q) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else float("nan")


def loop_summary(rep: LoopReport, rate_hz: float) -> dict:
    return {"ticks": rep.ticks, "ticks_executed": rep.ticks_executed, "rate_hz": rate_hz,
            "simulated_s": rep.ticks / rate_hz, "wall_s": rep.wall_s,  # loop start to log closed
            "realtime_factor": (rep.ticks / rate_hz) / rep.wall_s if rep.wall_s > 0 else float("nan"),
            "overruns": rep.overruns, "skipped_periods": rep.skipped_periods,
            "lateness_us_p50": _pctl(rep.lateness_us, 50), "lateness_us_p99": _pctl(rep.lateness_us, 99),
            "lateness_us_max": rep.max_lateness_us, "compute_us_p50": _pctl(rep.compute_us, 50),
            "compute_us_p99": _pctl(rep.compute_us, 99), "read_us_p50": _pctl(rep.read_us, 50),
            "read_us_p99": _pctl(rep.read_us, 99), "update_us_p50": _pctl(rep.update_us, 50),
            "update_us_p99": _pctl(rep.update_us, 99), "write_us_p50": _pctl(rep.write_us, 50),
            "write_us_p99": _pctl(rep.write_us, 99),
            "final_state": rep.final_state, "fault_cause": rep.fault_cause, "stopped_by": rep.stopped_by}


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


class _EventPrinter(threading.Thread):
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


def open_backend(config: EwbdConfig, backend: str, channel: str | None, fast: bool):
    """The driver, opened: raises before anything else starts (missing interface, no heartbeat...)."""
    if backend not in BACKENDS:
        raise ConfigError(f"--backend {backend}: unknown (available: {', '.join(sorted(BACKENDS))})")
    cls = BACKENDS[backend]
    if fast and not cls.supports_fast:
        raise ConfigError(f"--fast needs a backend with a simulated clock (sim), not {backend}")
    if cls.on_bus:
        check_timeouts_fit_rate(config)
    driver = cls(config, channel=channel)
    driver.open()
    return driver


def new_logger(path: Path, config: EwbdConfig, raw_config: dict, pid: PID, driver, *, blocking: bool,
               config_file: str | None, run_info: dict[str, str], keep_columns: bool = False,
               live_socket: str | None = None):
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


def make_runner(config: EwbdConfig, driver, pid: PID, programme: Profile | None, *, fast: bool,
                n_ticks: int | None, sink, auto_arm: bool, live: bool,
                requests: "queue.Queue | None" = None) -> LoopRunner:
    """The loop on this driver; ``programme`` (`ewbd run`'s profile) starts when auto-arm arms."""
    clock = SimulatedClock() if fast else MonotonicClock()
    # log_time = epoch at start + loop-clock time since start: never jumps
    epoch_offset_ns = time.time_ns() - int(clock.now() * 1e9)
    return LoopRunner(cycle=ControlCycle(driver, pid, _zero), safety=Safety(config, on_bus=driver.on_bus),
                      clock=clock, rate_hz=config.loop.rate_hz, n_ticks=n_ticks, sink=sink,
                      epoch_offset_ns=epoch_offset_ns, auto_arm=auto_arm, with_plant=driver.plant_state() is not None,
                      stop=threading.Event(), status=queue.Queue(maxsize=1) if live else None,
                      status_interval_s=config.loop.status_interval_s, requests=requests,
                      programme=programme, arm_after_ticks=config.loop.arm_after_ticks,
                      scheduling=Scheduling(config) if config.scheduling.enabled else None)


def _zero(_t_s: float) -> float:
    return 0.0


def check_profile_limits(profile: Profile, config: EwbdConfig) -> None:
    """`ewbd run` bounds its profile as the service bounds a client's (service.min/max_setpoint_n)."""
    from ewbd.service.protocol import RequestError, check_profile_forces
    try:
        check_profile_forces(profile, config.service)
    except RequestError as exc:
        raise ProfileError(f"{exc} (service.min_setpoint_n, service.max_setpoint_n)") from None


def safe_close(driver, sink) -> object:
    """Safe state on the driver, then close it and the log (whatever failed before)."""
    try:
        driver.safe_state()
    except Exception:  # noqa: BLE001  a dead backend is already safe
        pass
    finally:
        driver.close()
    return sink.close()


def run(config: EwbdConfig, raw_config: dict, opts: RunOptions) -> dict:
    """Run the daemon; returns the summary (its loop.final_state tells whether it ended in a fault)."""
    profile = opts.profile
    check_profile_limits(profile, config)
    duration = profile.duration_s if opts.duration_s is None else opts.duration_s
    checked_ticks(duration, config.loop.rate_hz,
                  f"profile {profile.name}" if opts.duration_s is None else f"--duration {duration:g}")
    if opts.log_path is not None:
        check_log_path(opts.log_path, overwrite=opts.overwrite)
    warnings = list(config.plant.warnings())
    early = EarlySignals().install()  # a stop while the backend opens must still finalize the log
    if opts.log_path is not None:  # the writer's interpreter and imports overlap the backend's opening
        from ewbd.mcaplog._spawn import start_ahead
        start_ahead()
    try:
        driver = open_backend(config, opts.backend, opts.channel, opts.fast)
    except BaseException:
        early.restore()
        raise
    sink = NullSink()
    view = None
    try:
        pid = profile.make_controller(config)  # the PID, or an experiment's voltage programme
        if opts.live_view is not None:
            view = start_live_view(*opts.live_view, driver)
        if opts.log_path is not None:
            sink = new_logger(opts.log_path, config, raw_config, pid, driver, blocking=opts.fast,
                              config_file=opts.config_file, keep_columns=True,
                              live_socket=view.socket_path if view is not None else None,
                              run_info={"backend": opts.backend, "profile": profile.name,
                                        "duration_s": repr(duration), "fast": str(opts.fast)})
            sink.start()
        runner = make_runner(config, driver, pid, profile, fast=opts.fast,
                             n_ticks=n_ticks(duration, config.loop.rate_hz), sink=sink,
                             auto_arm=config.loop.auto_arm, live=opts.live)
        notify = LoopNotifier(Notifier(unset_environment=True), runner, config.loop.status_interval_s,
                              lambda: f"profile {profile.name}")
        notify.start()
        try:
            rep = run_threaded(runner, config, opts.fast, warnings,
                               on_signal=lambda s: notify.notifier.stopping("stopping: safe state"), early=early)
        finally:
            notify.stop()
    finally:
        stats = safe_close(driver, sink)
        early.restore()  # only now: a stop signal until here must not kill a log being closed
        live = view.stop() if view is not None else None
    # the run's own speed: from the loop's start until the last tick is in the file
    rep.wall_s = time.perf_counter() - runner.wall0_s
    summary = {"backend": opts.backend, "profile": profile.name, "fast": opts.fast,
               "log": str(opts.log_path) if opts.log_path else None, "warnings": warnings,
               "loop": loop_summary(rep, config.loop.rate_hz),
               "faults": {kind: rep.fault_counts.get(kind, 0) for kind in DETECTIONS},
               "events": [{"t_s": t - runner.start_s, "level": lv, "name": n, "message": m}
                          for t, lv, n, m in rep.events if lv >= WARNING or n == "state"][-200:]}
    summary["loop"]["spin_s"] = runner.clock.spin_s  # CPU time the hybrid wait spun (ewbd.loop.clock)
    counters = driver.counters()
    if counters:
        summary["driver"] = counters
    if stats is not None:
        summary["logger"] = {"ticks_logged": stats.ticks_logged, "ticks_dropped": stats.ticks_dropped,
                             "batches_dropped": stats.batches_dropped, "events_logged": stats.events_logged,
                             "bytes_written": stats.bytes_written, "writer_error": stats.writer_error,
                             "bus_frames_logged": stats.frames_logged, "bus_frames_dropped": stats.frames_dropped}
        summary["log_data"] = stats.log  # what the file holds, in memory (not JSON: cmd_run takes it out)
    if live is not None:
        summary["live"] = {**live, "dropped": stats.live_dropped}
    return summary


def start_live_view(host: str, port: int, driver):
    """The live-view process (ewbd/live.py), its URL on stderr once it listens."""
    from ewbd.live import LiveView
    view = LiveView(host, port, with_plant=driver.plant_state() is not None).start()
    print(f"ewbd: live view on {view.url}", file=sys.stderr, flush=True)
    return view


class EarlySignals:
    """SIGINT/SIGTERM before the loop's own handlers are in (backend opening, log starting):
    remembered and honoured as soon as the loop runs (it then stops at once, in the safe
    state, with a complete log), instead of killing the process half-way."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.received: list[str] = []
        self._old: dict = {}

    def install(self) -> "EarlySignals":
        for s in self.SIGNALS:
            self._old[s] = signal.signal(s, self._note)
        return self

    def _note(self, signum, _frame) -> None:
        self.received.append(signal.Signals(signum).name)

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old.clear()


def run_threaded(runner: LoopRunner, config, fast: bool, warnings: list[str], on_signal=None,
                 early: EarlySignals | None = None) -> LoopReport:
    """The loop in its own thread (real-time settings apply to it only); signals here in the main thread."""
    result: dict = {}
    rt = config.loop.realtime
    stop = runner.stop

    def body() -> None:
        if not fast:
            for w in apply_thread_settings(rt):
                warnings.append(w)
                runner.event(runner.clock.now(), WARNING, "realtime", w)
        try:
            with GcGuard(rt.gc):
                result["report"] = runner.run()
        except BaseException as exc:  # noqa: BLE001  (reported by the main thread)
            result["error"] = exc

    if not fast:
        warnings.extend(apply_process_settings(rt))
    for w in warnings:
        print(f"ewbd: warning: {w}", file=sys.stderr)
    stopped_by: list[str] = []

    def handle(signum, _frame) -> None:
        stopped_by.append(signal.Signals(signum).name)
        if runner.stop_reason is None:
            runner.stop_reason = stopped_by[0]
        stop.set()
        if on_signal is not None:
            on_signal(signum)

    old = {s: signal.signal(s, handle) for s in (signal.SIGINT, signal.SIGTERM)}
    if early is not None and early.received:  # asked to stop before the loop could listen
        handle(getattr(signal, early.received[0]), None)
    viewer = _StatusLine(runner.status, sys.stderr) if runner.status is not None else None
    if viewer:
        viewer.start()
    printer = _EventPrinter(runner.event_lines, sys.stderr)
    printer.start()
    loop = threading.Thread(target=body, name="ewbd-loop")
    loop.start()
    try:
        while loop.is_alive():
            loop.join(0.1)
    finally:
        stop.set()
        loop.join()
        for s, h in old.items():
            signal.signal(s, h)
        if viewer:
            viewer.done.set()
            viewer.join(1.0)
        printer.done.set()
        try:
            printer.q.put_nowait(_WAKE)
        except queue.Full:  # lines still to print: it sees done once they are out
            pass
        printer.join(1.0)
    if "error" in result:
        raise result["error"]
    rep = result["report"]
    rep.stopped_by = stopped_by[0] if stopped_by else None
    return rep


def format_summary(summary: dict) -> str:
    lp = summary["loop"]
    lines = [f"run: backend {summary['backend']}, profile {summary['profile']}, "
             f"{'fast (simulated clock)' if summary['fast'] else 'real time'}, {lp['ticks']} ticks at {lp['rate_hz']:g} Hz"
             + (f", stopped by {lp['stopped_by']}" if lp["stopped_by"] else ""),
             f"  loop: lateness p50 {lp['lateness_us_p50']:.1f} us, p99 {lp['lateness_us_p99']:.1f} us, "
             f"max {lp['lateness_us_max']:.1f} us; compute p50 {lp['compute_us_p50']:.1f} us, "
             f"p99 {lp['compute_us_p99']:.1f} us (read {lp['read_us_p50']:.1f}, update {lp['update_us_p50']:.1f}, "
             f"write {lp['write_us_p50']:.1f} us p50); overruns {lp['overruns']} ({lp['skipped_periods']} periods skipped)",
             f"  ticks executed {lp['ticks_executed']} of {lp['ticks']}; wall time loop + log {lp['wall_s']:.3f} s "
             f"({lp['realtime_factor']:.1f}x real time)",
             f"  state at the end: {lp['final_state']}" + (f" ({lp['fault_cause']})" if lp["fault_cause"] else "")
             + "; on exit 0 V commanded, then the output disabled"]
    lg = summary.get("logger")
    if lg:
        lines.append(f"  log: {summary['log']}: {lg['ticks_logged']} ticks, {lg['bytes_written']} bytes, "
                     f"dropped {lg['ticks_dropped']} ticks" + (f", writer error: {lg['writer_error']}"
                                                                 if lg["writer_error"] else ""))
    return "\n".join(lines)
